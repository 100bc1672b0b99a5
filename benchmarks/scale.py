"""Scale-out on loopback: API replicas + Dramatiq workers on Redis and PostgreSQL against
the embedded single process, on the same frames; then the same run with a worker and an
API process killed in the middle.

Topologies (each started fresh, all on 127.0.0.1):

- ``embedded``: one ``slcapture serve`` (SQLite, the in-process pool of CPU-count
  measuring processes) — what a new user runs;
- ``scaled, W workers``: 2 × ``slcapture serve --broker`` (API replicas on one data
  directory and one PostgreSQL database) + W × ``slcapture worker`` (one thread each),
  Redis as the broker. Run with W = 1 and W = 2 (the measured 1 → 2 scaling).

Load: ``--stations`` simulated stations, each a thread sending ``--measurements``
dimensioning requests one after the other (the fixture box recording's frames, which the
simulator rendered — detection cached, a refinement per request), each with its own
Idempotency-Key; a station talks to replica ``i % 2`` and fails over to the other one
(retrying with the same key) when its replica does not answer, as a load balancer would.

Fault run (scaled, 2 workers): at a third of the measurements one worker is killed
(SIGKILL), at a half one API replica. Checked afterwards: every key stored exactly once
(as many measurements as keys, each station's count), no job left queued or running, and
the recovery times: how long the requests in flight at the worker kill took to finish after
it (their jobs are taken over when the dead worker's heartbeat is older than
``--heartbeat-s``), and how long the stations of the killed replica went without an answer.

Needs PostgreSQL and Redis as ``.ci/servers`` starts them (127.0.0.1:55432 and :56379).
Exit status 1 when a check fails. Run:

    .venv/bin/python benchmarks/scale.py            # 16 stations x 50 measurements
    .venv/bin/python benchmarks/scale.py --quick    # 4 x 6, a minute
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from service import BOX, CAL, free_port, percentile, zip_dir

REPO = Path(__file__).resolve().parent.parent
PG = os.environ.get("SLCAPTURE_TEST_POSTGRES",
                    "postgresql+psycopg://postgres@127.0.0.1:55432/postgres")
REDIS = os.environ.get("SLCAPTURE_BENCH_REDIS", "redis://127.0.0.1:56379/13")
RETRYABLE = {502, 503, 504}


class Procs:
    """The processes of one topology, with their logs in ``tmp``."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, args: list[str], env: dict | None = None) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "wb")
        p = subprocess.Popen([sys.executable, "-m", "slcapture", *args], cwd=REPO, stdout=log,
                             stderr=subprocess.STDOUT, env={**os.environ, **(env or {})})
        self.procs[name] = p
        return p

    def log_tail(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")[-1500:]

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.terminate()
        for p in self.procs.values():
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()


def wait_http(url: str, proc: subprocess.Popen, timeout_s: float = 90) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"{url}: the process exited with {proc.returncode}")
        try:
            if httpx.get(url, timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass  # not listening yet
        time.sleep(0.2)
    raise RuntimeError(f"{url} did not answer within {timeout_s:g} s")


def fresh_database() -> str:
    from sqlalchemy import create_engine, text

    name = f"slc_bench_{uuid.uuid4().hex[:10]}"
    engine = create_engine(PG, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    engine.dispose()
    return PG.rsplit("/", 1)[0] + f"/{name}"


def up(kind: str, workers: int, tmp: Path, heartbeat_s: float) -> tuple[Procs, list[str], dict]:
    """Start a topology; (its processes, the API base URLs, facts for the checks)."""
    procs = Procs(tmp)
    try:
        return _up(procs, kind, workers, tmp, heartbeat_s)
    except Exception:
        for n in procs.procs:
            print(f"--- {n} log ---\n{procs.log_tail(n)}")
        procs.stop()
        raise


def _up(procs: Procs, kind: str, workers: int, tmp: Path, heartbeat_s: float):
    data = tmp / "data"
    if kind == "embedded":
        port = free_port()
        p = procs.start("api0", ["serve", "--port", str(port), "--data-dir", str(data)])
        base = f"http://127.0.0.1:{port}"
        wait_http(base + "/v1/health", p)
        return procs, [base], {}
    import redis

    redis.Redis.from_url(REDIS).flushdb()
    database = fresh_database()
    env = {"SLCAPTURE_BROKER_HEARTBEAT_S": str(heartbeat_s),
           "SLCAPTURE_LEASE_TTL_S": str(heartbeat_s)}
    store = ["--broker", REDIS, "--database", database, "--data-dir", str(data)]
    bases = []
    for i in range(2):
        port = free_port()
        procs.start(f"api{i}", ["serve", "--port", str(port), *store], env)
        bases.append(f"http://127.0.0.1:{port}")
    for i in range(workers):
        mport = free_port()
        procs.start(f"worker{i}", ["worker", *store, "--metrics-port", str(mport)], env)
        wait_http(f"http://127.0.0.1:{mport}/metrics", procs.procs[f"worker{i}"])
    for i, base in enumerate(bases):
        wait_http(base + "/readyz", procs.procs[f"api{i}"])
    return procs, bases, {"database": database}


class Load:
    """``stations`` threads × ``measurements`` requests; latencies and failover gaps."""

    def __init__(self, bases, stations, measurements, rec_id, cal_id, tag) -> None:
        self.bases, self.stations, self.measurements = bases, stations, measurements
        self.rec_id, self.cal_id, self.tag = rec_id, cal_id, tag
        self.latencies: list[float] = []
        self.done_at: list[float] = []  # monotonic times of the answers
        self.finished: dict[str, float] = {}  # key -> answered at
        self.inflight: dict[str, float] = {}  # key -> sent at
        self.errors: list[str] = []
        self.gaps: list[tuple[float, float]] = []  # (first failure, next answer) per station
        self.sizes: list[float] = []
        self.lock = threading.Lock()

    def station(self, i: int) -> None:
        clients = [httpx.Client(base_url=b, timeout=180) for b in self.bases]
        first = i % len(self.bases)
        try:
            for j in range(self.measurements):
                key = f"{self.tag}-{i}-{j}"
                body = {"recording_id": self.rec_id, "frame": j % 2,
                        "calibration_id": self.cal_id, "station_id": f"{self.tag}-st{i}"}
                t0 = time.monotonic()
                with self.lock:
                    self.inflight[key] = t0
                failed_at = None
                answer = None
                for attempt in range(200):
                    c = clients[(first + attempt) % len(clients)]
                    try:
                        r = c.post("/v1/dimensioning", json=body,
                                   headers={"Idempotency-Key": key})
                    except httpx.TransportError:
                        r = None
                    if r is not None and r.status_code not in RETRYABLE:
                        answer = r
                        break
                    failed_at = failed_at or time.monotonic()
                    time.sleep(min(0.1 * (attempt + 1), 1.0))
                t1 = time.monotonic()
                with self.lock:
                    self.inflight.pop(key, None)
                    if failed_at is not None:
                        self.gaps.append((failed_at, t1))
                    if answer is None or answer.status_code != 200:
                        why = "no answer" if answer is None else answer.text[:200]
                        self.errors.append(f"{key}: {why}")
                        continue
                    self.latencies.append(t1 - t0)
                    self.done_at.append(t1)
                    self.finished[key] = t1
                    self.sizes.append(answer.json()["size_m"][0])
                if answer is not None and failed_at is not None:
                    first = (first + attempt) % len(clients)  # stay with the replica that answered
        finally:
            for c in clients:
                c.close()

    def run(self, on_progress=None) -> float:
        threads = [threading.Thread(target=self.station, args=(i,), daemon=True)
                   for i in range(self.stations)]
        t0 = time.monotonic()
        for t in threads:
            t.start()
        total = self.stations * self.measurements
        while any(t.is_alive() for t in threads):
            if on_progress is not None:
                on_progress(len(self.done_at), total)
            time.sleep(0.05)
        return time.monotonic() - t0


def check(bases, load: Load, facts: dict) -> list[str]:
    """Every key stored exactly once; no job left queued or running."""
    problems = list(load.errors)
    with httpx.Client(base_url=bases[-1], timeout=60) as c:
        for i in range(load.stations):
            station = f"{load.tag}-st{i}"
            ids, cursor = [], None
            while True:
                page = c.get("/v1/measurements", params={"station_id": station, "limit": 200,
                                                         **({"cursor": cursor} if cursor else {})}
                             ).json()
                ids += [m["id"] for m in page["items"]]
                cursor = page.get("next_cursor")
                if not cursor:
                    break
            if len(ids) != load.measurements or len(set(ids)) != len(ids):
                problems.append(f"{station}: {len(ids)} stored ({len(set(ids))} distinct) for "
                                f"{load.measurements} keys")
    if "database" in facts:
        from sqlalchemy import create_engine, text

        engine = create_engine(facts["database"])
        deadline = time.monotonic() + 60  # duplicates of a killed worker's jobs finish
        with engine.connect() as conn:
            while True:
                left = conn.execute(text("select count(*) from jobs where state in "
                                         "('queued', 'running')")).scalar()
                if not left or time.monotonic() > deadline:
                    break
                time.sleep(0.5)
                conn.commit()
            if left:
                problems.append(f"{left} job(s) still queued or running after the run")
            states = dict(conn.execute(text("select state, count(*) from jobs group by state")
                                       ).all())
            retried = conn.execute(text("select count(*) from jobs where attempts > 1")
                                   ).scalar()
            rows = conn.execute(text(  # the load's (the warm-up's are not keyed)
                "select count(*), count(distinct idempotency_key) from measurements where "
                "station_id like :tag"), {"tag": f"{load.tag}-st%"}).one()
        engine.dispose()
        facts.update(job_states=states, retried_jobs=retried, stored=rows[0],
                     distinct_keys=rows[1])
        if rows[0] != rows[1] or rows[0] != load.stations * load.measurements:
            problems.append(f"{rows[0]} measurements, {rows[1]} distinct keys, "
                            f"{load.stations * load.measurements} sent")
    return problems


def report(name: str, load: Load, wall: float) -> dict:
    lat = load.latencies
    out = {"p50": statistics.median(lat), "p95": percentile(lat, 95),
           "rate": len(lat) / wall}
    print(f"{name:<28} {len(lat):4d} ok  p50 {out['p50'] * 1000:6.0f} ms  "
          f"p95 {out['p95'] * 1000:6.0f} ms  {out['rate']:5.2f} measurements/s  "
          f"({wall:.0f} s)")
    return out


def run_topology(name, kind, workers, args, faults=False) -> tuple[dict, list[str]]:
    with tempfile.TemporaryDirectory(prefix="slc-scale-") as tmp:
        tmp = Path(tmp)
        if args.logs is not None:  # the processes' logs kept there, one folder a topology
            tmp = Path(args.logs) / name.replace(" ", "_").replace(",", "")
            tmp.mkdir(parents=True, exist_ok=True)
        procs, bases, facts = up(kind, workers, tmp, args.heartbeat_s)
        try:
            with httpx.Client(base_url=bases[0], timeout=120) as c:
                rec_id = c.post("/v1/recordings", files={"file": ("r.zip", zip_dir(BOX))}
                                ).json()["id"]
                cal_id = c.post("/v1/calibrations", files={"file": ("c.zip", zip_dir(CAL))}
                                ).json()["id"]
                for b in bases:  # warm every replica and worker (imports, caches)
                    for f in (0, 1):
                        for _ in range(max(1, workers)):
                            httpx.post(b + "/v1/dimensioning", timeout=120, json={
                                "recording_id": rec_id, "frame": f,
                                "calibration_id": cal_id}).raise_for_status()
            load = Load(bases, args.stations, args.measurements, rec_id, cal_id, "b")
            kills: dict[str, float] = {}
            in_flight_at_kill: dict[str, float] = {}

            def progress(done, total):
                if not faults:
                    return
                if "worker" not in kills and done >= total / 3:
                    procs.procs["worker0"].send_signal(signal.SIGKILL)
                    kills["worker"] = time.monotonic()
                    with load.lock:
                        in_flight_at_kill.update(load.inflight)
                if "api" not in kills and done >= total / 2:
                    procs.procs["api0"].send_signal(signal.SIGKILL)
                    kills["api"] = time.monotonic()

            wall = load.run(progress)
            out = report(name, load, wall)
            problems = check(bases[1:] if faults else bases, load, facts)
            out.update(facts)
            if faults:
                tw = kills.get("worker")
                # the requests in flight when the worker died: how long after it they ended
                out["worker_recovery_s"] = max(
                    (load.finished[k] - tw for k in in_flight_at_kill if k in load.finished),
                    default=0.0) if tw else None
                out["in_flight_at_worker_kill"] = len(in_flight_at_kill)
                ta = kills.get("api")
                gaps = [b - a for a, b in load.gaps if ta is not None and b >= ta]
                out["api_failover_s"] = max(gaps, default=0.0)
                out["failovers"] = len(gaps)
            return out, problems
        except Exception:
            for n in procs.procs:
                print(f"--- {n} log ---\n{procs.log_tail(n)}")
            raise
        finally:
            procs.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stations", type=int, default=16)
    ap.add_argument("--measurements", type=int, default=50, help="per station")
    ap.add_argument("--quick", action="store_true", help="4 stations x 6 measurements")
    ap.add_argument("--heartbeat-s", type=float, default=5.0,
                    help="a worker silent this long is dead (and the lease's ttl)")
    ap.add_argument("--logs", default=None, metavar="DIR",
                    help="keep each topology's data and process logs under DIR")
    ap.add_argument("--skip", action="append", default=[],
                    choices=("embedded", "scaled1", "scaled2", "faults"))
    args = ap.parse_args()
    if args.quick:
        args.stations, args.measurements = 4, 6
    print(f"{args.stations} stations x {args.measurements} measurements, {os.cpu_count()} "
          f"cores; same frames (fixture box recording, 2 frames)")
    results, problems = {}, []
    plan = [("embedded", "embedded (1 process)", "embedded", 0, False),
            ("scaled1", "2 API + 1 worker", "scaled", 1, False),
            ("scaled2", "2 API + 2 workers", "scaled", 2, False),
            ("faults", "2 API + 2 workers, faults", "scaled", 2, True)]
    for key, name, kind, workers, faults in plan:
        if key in args.skip:
            continue
        out, bad = run_topology(name, kind, workers, args, faults)
        results[key] = out
        problems += [f"{name}: {p}" for p in bad]
    if "scaled1" in results and "scaled2" in results:
        ratio = results["scaled2"]["rate"] / results["scaled1"]["rate"]
        print(f"1 -> 2 workers: throughput x{ratio:.2f}")
    if "faults" in results:
        f = results["faults"]
        print(f"fault run: worker killed with {f['in_flight_at_worker_kill']} request(s) in "
              f"flight, all answered within {f['worker_recovery_s']:.1f} s of the kill; API "
              f"replica killed: {f['failovers']} request(s) failed over, longest gap "
              f"{f['api_failover_s']:.1f} s; jobs {f.get('job_states')}, "
              f"{f.get('retried_jobs')} run more than once; {f.get('stored')} measurements "
              f"for {f.get('distinct_keys')} keys")
    if problems:
        print("FAILED checks:")
        for p in problems[:30]:
            print("  ", p)
        return 1
    print("every measurement stored exactly once; no job lost")
    return 0


if __name__ == "__main__":
    sys.exit(main())
