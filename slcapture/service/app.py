"""The app factory: ``create_app(settings)`` builds the FastAPI app; its lifespan opens resources.

Start-up (lifespan): the data directory's exclusive lock (``slcapture.service.lock``: one
server per data directory), data directory and database tables, a refusal to run
without keys beyond loopback, restart recovery of jobs, the job worker, and
one grabber thread per configured device. Shutdown stops the grabbers (each
reports why it ended) and the worker, and disposes of the engine.

Everything the routes need hangs off ``app.state.services`` (a ``Services``)
and is reached through the dependencies in ``slcapture.service.deps``, so
tests can swap a device with ``app.dependency_overrides[get_devices]``.
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from sqlalchemy import select

from slcapture import __version__
from slcapture.service.cache import Caches
from slcapture.service.compute import Compute
from slcapture.service.db import ApiKeyRow, Database
from slcapture.service.devices import DeviceManager
from slcapture.service.errors import install_error_handlers
from slcapture.service.files import DataDir
from slcapture.service.hosts import TrustedHosts
from slcapture.service.jobs import JobQueue
from slcapture.service.lease import Leader, Lease
from slcapture.service.limits import BodyLimit
from slcapture.service.lock import acquire as acquire_lock
from slcapture.service.observe import Metrics, RequestId
from slcapture.service.settings import Settings
from slcapture.service.tidy import TidyJSONResponse

__all__ = ["Services", "StartupError", "check_startup", "create_app"]

log = logging.getLogger(__name__)
STATIC = Path(__file__).resolve().parent / "static"


class StartupError(RuntimeError):
    """The service refuses to start (e.g. beyond loopback with no API keys)."""


class Services:
    """The resources of one running service (settings, database, files, devices, jobs, caches)."""

    def __init__(self, settings: Settings, devices: DeviceManager | None = None, *,
                 broker=None, role: str = "api", metrics: Metrics | None = None) -> None:
        """``role``: ``api`` (a server: the data dir's lock, devices) or ``worker`` (``slcapture
        worker``: jobs only). ``broker`` (a Dramatiq broker) replaces ``settings.broker``."""
        from slcapture.service.workflows import job_kinds

        if role not in ("api", "worker"):
            raise ValueError(f"role must be 'api' or 'worker', got {role!r}")
        if settings.edge and role == "api" and broker is None and settings.broker is None:
            raise StartupError("an edge node needs a broker: its frames go to workers on "
                               "other machines (give --broker redis://HOST:6379/0)")
        self.settings = settings
        self.role = role
        # before anything else: a second server on this data dir would resume our jobs. On a
        # broker the replicas share the database and the data store: a leader lease there
        # (``self.leader``) decides which one recovers jobs, instead of this machine's flock
        shared = settings.broker is not None or broker is not None
        self._lock = acquire_lock(settings.data_dir) if role == "api" and not shared else None
        try:
            self.data = DataDir(settings.data_dir)
            self.db = Database(settings.database_url)
            self.db.create_all()
        except BaseException:
            if self._lock is not None:
                self._lock.release()
            raise
        self.caches = Caches(self)
        #: where measurements run (a process pool or here) and the bound on heavy work here
        self.compute = Compute(settings.compute_workers if role == "api" else 0,
                               settings.compute_slots)
        if broker is None and settings.broker is not None:
            from slcapture.service.broker import make_broker

            broker = make_broker(settings.broker, settings.broker_heartbeat_s)
        if broker is not None:
            from slcapture.service.broker import DramatiqQueue

            self.jobs = DramatiqQueue(self.db, job_kinds(self), broker,
                                      max_attempts=settings.job_max_attempts,
                                      stale_after_s=2 * settings.broker_heartbeat_s)
        else:
            self.jobs = JobQueue(self.db, job_kinds(self), settings.job_max_attempts)
        #: this process's metrics (``/metrics``; a worker's on ``--metrics-port``)
        self.metrics = metrics if metrics is not None else Metrics()
        self.jobs.on_finished = self.metrics.job_finished
        if role == "api":
            self.metrics.watch_queue(self)
        self.leader: Leader | None = None
        if self.jobs.remote and role == "api" and not settings.edge:
            self.leader = Leader(Lease(self.db, "recovery", ttl_s=settings.lease_ttl_s),
                                 self.jobs.recover)
        self._own_devices = devices is None
        self.devices = devices if devices is not None else DeviceManager([])

    def open_devices(self) -> None:
        if self._own_devices and self.settings.open_devices:
            self.devices = DeviceManager.open(self.settings.devices,
                                              rate_hz=self.settings.grab_rate_hz,
                                              idle_after_s=self.settings.grab_idle_s)
        if self.settings.sim_calibration:
            from slcapture.service.workflows import register_simulator_calibrations

            register_simulator_calibrations(self)

    def recover(self) -> None:
        """Start-up recovery of jobs: here (embedded, under the data dir's lock) or by the
        leader of the replicas (each of its turns); an edge node leaves it to the replicas."""
        if self.settings.edge:
            return
        if self.leader is None:
            self.jobs.recover()
        else:
            self.leader.start()

    def close(self) -> None:
        if self.leader is not None:
            self.leader.stop()
        self.jobs.stop()
        self.compute.close()
        if self._own_devices:
            self.devices.close()
        self.db.dispose()
        if self._lock is not None:
            self._lock.release()


def check_startup(settings: Settings, db: Database) -> None:
    """Raise ``StartupError`` when keys are required but none exists."""
    if not settings.keys_required:
        return
    live = db.scalars(select(ApiKeyRow).where(ApiKeyRow.revoked_at.is_(None)).limit(1))
    if not live:
        why = ("--require-keys is set" if settings.require_keys
               else f"the server would listen on {settings.host}, which is not loopback")
        raise StartupError(
            f"refusing to start without API keys: {why}. Create one first with "
            f"'slcapture keys create --scope admin --data-dir {settings.data_dir}'"
            + (f" --database {settings.database}" if settings.database else "")
        )


def create_app(settings: Settings | None = None, *, devices: DeviceManager | None = None,
               broker=None) -> FastAPI:
    """The service app. ``devices`` replaces the configured cameras (tests, embedding);
    ``broker`` (a Dramatiq broker, e.g. a ``StubBroker`` in tests) the one of
    ``settings.broker``."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        services = Services(settings, devices, broker=broker, metrics=metrics)
        try:
            check_startup(settings, services.db)
            services.recover()
            if settings.start_jobs:
                services.jobs.start()
            services.compute.start()
            services.open_devices()
        except BaseException:
            services.close()
            raise
        app.state.services = services
        log.info("slcapture service %s: data in %s, %d device(s), keys %s", __version__,
                 services.data.root, len(services.devices.ids()),
                 "required" if settings.keys_required else "not required (loopback demo)")
        try:
            yield
        finally:
            services.close()

    app = FastAPI(
        title="slcapture",
        version=__version__,
        description="Structured-light capture, calibration sessions, primitive refinement and "
                    "box dimensioning (API v1).",
        lifespan=lifespan,
        default_response_class=TidyJSONResponse,  # floats to 12 significant digits
        docs_url=None,  # /docs and /redoc come from routes/web.py, with local assets
        redoc_url=None,
    )
    metrics = Metrics()
    install_error_handlers(app)
    # uploads are zips up to max_upload_bytes; the multipart envelope adds a little
    app.add_middleware(BodyLimit, max_bytes=settings.max_upload_bytes + 1024 * 1024,
                       upload_limit_bytes=settings.max_upload_bytes)
    # outermost: a request for a name this server is not (DNS rebinding) goes no further
    app.add_middleware(TrustedHosts, listen_host=settings.host,
                       allowed=list(settings.allowed_hosts))
    # outside even that: every answer carries its X-Request-ID and is timed
    app.add_middleware(RequestId, metrics=metrics)
    from slcapture.service.routes import KEY_ROUTER, ROUTERS

    for router in ROUTERS:
        app.include_router(router)
    if settings.keys_required:  # open mode has no key management at all: keys come from the CLI
        app.include_router(KEY_ROUTER)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    from slcapture.service.routes.web import DOCS_ASSETS, DOCS_PREFIX

    app.mount(DOCS_PREFIX, StaticFiles(directory=str(DOCS_ASSETS)), name="docs-static")
    return app
