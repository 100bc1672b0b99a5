"""The service's API tests on every backend: ``service_client(tmp_path, backend, devices)``.

- ``embedded``: SQLite and the in-process job queue (``slcapture serve`` as a new user runs it).
- ``stub``: the API on a Dramatiq ``StubBroker`` and a Dramatiq ``Worker`` in this process
  (threads) running the jobs with its own worker ``Services`` — the real message path, no
  server.
- ``redis-pg``: PostgreSQL and Redis on loopback (``.ci/run`` starts them; see
  ``servers``), the API over them and ``slcapture worker`` processes running the jobs.
  Skipped, saying why, where the servers cannot be reached.

Calling ``service_client`` again with the same ``tmp_path`` is a restart: the same database
and data directory.
"""

from __future__ import annotations

import contextlib
import functools
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from slcapture.service import Settings, create_app
from slcapture.service.devices import DeviceManager

REPO = Path(__file__).resolve().parent.parent

#: where the integration servers are (``.ci/run`` starts them there)
REDIS_URL = os.environ.get("SLCAPTURE_TEST_REDIS", "redis://127.0.0.1:56379/15")
PG_URL = os.environ.get("SLCAPTURE_TEST_POSTGRES",
                        "postgresql+psycopg://postgres@127.0.0.1:55432/postgres")

BACKENDS = ["embedded", "stub", pytest.param("redis-pg", marks=pytest.mark.integration)]

_databases: dict[Path, str] = {}


def servers_or_skip() -> None:
    """Skip the test (with the reason) unless Redis and PostgreSQL answer on loopback."""
    why = _servers_down()
    if why:
        pytest.skip(why)


@functools.cache
def _servers_down() -> str | None:
    import redis
    from sqlalchemy import create_engine, text

    try:
        redis.Redis.from_url(REDIS_URL, socket_connect_timeout=2).ping()
    except Exception as exc:
        return f"no Redis at {REDIS_URL} ({exc}); .ci/run starts one"
    try:
        engine = create_engine(PG_URL, connect_args={"connect_timeout": 3})
        with engine.connect() as conn:
            conn.execute(text("select 1"))
        engine.dispose()
    except Exception as exc:
        return f"no PostgreSQL at {PG_URL} ({type(exc).__name__}); .ci/run starts one"
    return None


def fresh_pg_database() -> str:
    """A new, empty PostgreSQL database on the test server; its SQLAlchemy URL."""
    from sqlalchemy import create_engine, text

    name = f"slc_test_{uuid.uuid4().hex[:12]}"
    engine = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    engine.dispose()
    return PG_URL.rsplit("/", 1)[0] + f"/{name}"


def _database(tmp_path: Path, backend: str) -> str | None:
    if backend != "redis-pg":
        return None
    if tmp_path not in _databases:
        _databases[tmp_path] = fresh_pg_database()
    return _databases[tmp_path]


def worker_process(data_dir: Path, database: str, broker: str = REDIS_URL,
                   threads: int = 1, **env) -> subprocess.Popen:
    """``slcapture worker`` in a new process (its output to ``data_dir/../worker-*.log``)."""
    log = open(data_dir.parent / f"worker-{uuid.uuid4().hex[:6]}.log", "wb")
    return subprocess.Popen(
        [sys.executable, "-m", "slcapture", "worker", "--broker", broker, "--database",
         database, "--data-dir", str(data_dir), "--threads", str(threads)],
        cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
        env={**os.environ, "SLCAPTURE_BROKER_HEARTBEAT_S": "1", **env})


def stop_process(proc: subprocess.Popen, timeout_s: float = 15) -> None:
    proc.terminate()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


@contextlib.contextmanager
def service_client(tmp_path: Path, backend: str = "embedded",
                   devices: DeviceManager | None = None, **settings):
    """A ``TestClient`` of the service on ``backend`` (with its workers while it is open)."""
    data_dir = tmp_path / "data"
    devices = devices or DeviceManager([])
    if backend == "embedded":
        s = Settings(data_dir=data_dir, open_devices=False, **settings)
        with TestClient(create_app(s, devices=devices)) as c:
            yield c
        return
    if backend == "stub":
        from dramatiq.brokers.stub import StubBroker

        from slcapture.service.app import Services
        from slcapture.service.broker import serve_broker

        broker = StubBroker()
        # short heartbeats and lease: a job left running by a "dead" worker is taken over
        # within seconds
        s = Settings(data_dir=data_dir, open_devices=False, broker_heartbeat_s=1,
                     lease_ttl_s=1.5, **settings)
        with TestClient(create_app(s, devices=devices, broker=broker)) as c:
            worker_services = Services(s, broker=broker, role="worker")
            worker = serve_broker(worker_services.jobs, threads=2)
            try:
                yield c
            finally:
                worker.stop()
                worker_services.jobs.unserve()
                worker_services.close()
        return
    if backend == "redis-pg":
        servers_or_skip()
        database = _database(tmp_path, backend)
        s = Settings(data_dir=data_dir, open_devices=False, database=database,
                     broker=REDIS_URL, broker_heartbeat_s=1, lease_ttl_s=1.5, **settings)
        data_dir.mkdir(parents=True, exist_ok=True)
        proc = worker_process(data_dir, database)  # its start overlaps the API's
        try:
            with TestClient(create_app(s, devices=devices)) as c:
                yield c
        finally:
            stop_process(proc)
        return
    raise ValueError(f"unknown backend {backend!r}")


def wait_job(c, job_id: str, timeout_s: float = 90) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        j = c.get(f"/v1/jobs/{job_id}").json()
        if j["state"] in ("done", "failed", "cancelled"):
            return j
        time.sleep(0.1)
    return j
