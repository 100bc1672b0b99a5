"""The service's API tests on every backend: ``service_client(tmp_path, backend, devices)``.

- ``embedded``: SQLite and the in-process job queue (``slcapture serve`` as a new user runs it).
- ``stub``: the API on a Dramatiq ``StubBroker`` and a Dramatiq ``Worker`` in this process
  (threads) running the jobs with its own worker ``Services`` — the real message path, no
  server.
- ``redis-pg``: PostgreSQL and Redis on loopback (``.ci/run`` starts them; see
  ``servers``), the API over them and a ``slcapture worker`` process running the jobs.
  Skipped, saying why, where the servers cannot be reached. One database (migrated once),
  one data directory, one Redis db and one worker process (2 threads) serve the whole test
  session (``RedisPgCluster``): a test starts on emptied tables, an empty data directory
  and a flushed Redis db, not on new processes (CI's time budget). So on ``redis-pg`` the
  data directory is ``c.app.state.services.data.root``, not ``tmp_path / "data"``, and
  ``**settings`` apply to the API only: the shared worker runs with its own environment.

Calling ``service_client`` again with the same ``tmp_path`` is a restart: the same database
and data directory.

``API_BACKENDS`` (embedded and redis-pg) parametrises the ``backend`` fixture
(``tests/conftest.py``): an API test takes ``backend`` and opens ``service_client(tmp_path,
backend, …)``, and so runs on each; ``BACKENDS`` adds ``stub`` where it is cheap.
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

REDIS_PG = pytest.param("redis-pg", marks=pytest.mark.integration)
BACKENDS = ["embedded", "stub", REDIS_PG]
API_BACKENDS = ["embedded", REDIS_PG]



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


def drop_pg_database(url: str) -> None:
    from sqlalchemy import create_engine, text

    name = url.rsplit("/", 1)[1]
    engine = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    engine.dispose()


class RedisPgCluster:
    """What the ``redis-pg`` tests of one session share: a PostgreSQL database migrated once,
    a data directory, a Redis db and one ``slcapture worker`` process; ``reset()`` empties
    them for the next test."""

    def __init__(self, root: Path) -> None:
        from slcapture.service.db import Database

        self.database = fresh_pg_database()
        self.data_dir = root / "data"
        self.data_dir.mkdir(parents=True, exist_ok=True)
        db = Database(self.database)
        db.create_all()  # the migrations, once
        self.tables = _table_names()
        db.dispose()
        self.owner: Path | None = None
        self.worker = worker_process(self.data_dir, self.database, threads=2)

    def reset(self, owner: Path) -> None:
        """Empty tables, data directory and Redis db for the test of ``owner`` (its tmp_path);
        a second call for the same owner (a restart within the test) keeps everything."""
        import shutil

        import redis
        from sqlalchemy import create_engine, text

        if self.owner == owner:
            return
        if self.worker.poll() is not None:
            raise RuntimeError(f"the shared slcapture worker exited with "
                               f"{self.worker.returncode}; see {self.data_dir.parent}")
        redis.Redis.from_url(REDIS_URL).flushdb()
        engine = create_engine(self.database)
        with engine.begin() as conn:
            conn.execute(text("TRUNCATE " + ", ".join(f'"{t}"' for t in self.tables)))
        engine.dispose()
        for sub in self.data_dir.iterdir():
            if sub.is_dir():
                for item in sub.iterdir():
                    shutil.rmtree(item) if item.is_dir() else item.unlink()
        self.owner = owner

    def close(self) -> None:
        stop_process(self.worker)
        drop_pg_database(self.database)


def _table_names() -> list[str]:
    from slcapture.service.db import Base

    return [t.name for t in Base.metadata.sorted_tables]


_cluster: list[RedisPgCluster] = []


def redis_pg_cluster(root_factory) -> RedisPgCluster:
    """The session's ``RedisPgCluster`` (started on first use under ``root_factory()``)."""
    if not _cluster:
        _cluster.append(RedisPgCluster(root_factory()))
    return _cluster[0]


def close_cluster() -> None:
    """Stop the shared worker and drop the shared database (the session's end)."""
    while _cluster:
        _cluster.pop().close()


#: set by ``tests/conftest.py``: where the shared cluster keeps its data directory
CLUSTER_ROOT: list = []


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
        cluster = redis_pg_cluster(CLUSTER_ROOT[0])
        cluster.reset(tmp_path)
        s = Settings(**{"data_dir": cluster.data_dir, "open_devices": False,
                        "database": cluster.database, "broker": REDIS_URL,
                        "broker_heartbeat_s": 1, "lease_ttl_s": 1.5, **settings})
        with TestClient(create_app(s, devices=devices)) as c:
            yield c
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
