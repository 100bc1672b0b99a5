"""Persistence: SQLAlchemy 2 models and the ``Database`` that owns the engine.

SQLite in the data directory by default (WAL, a busy time-out, shared across
threads); any SQLAlchemy URL works (``postgresql+psycopg://…``). Large
payloads (frames, patterns, overlays) live as files in the data directory;
rows keep ids, states and JSON results. Ids are strings with a prefix that
says what they name (``rec_…``, ``cal_…``, ``job_…``).
"""

from __future__ import annotations

import logging
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import ClassVar

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    String,
    Text,
    TypeDecorator,
    create_engine,
    event,
    inspect,
    text,
)
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker

__all__ = [
    "ApiKeyRow",
    "AttemptRow",
    "Base",
    "CalibrationActivationRow",
    "CalibrationRow",
    "Database",
    "DeviceCalibrationRow",
    "JobRow",
    "MeasurementRow",
    "RecordingRow",
    "RefinementRow",
    "SessionRow",
    "ShotRow",
    "StationRow",
    "UTCDateTime",
    "VerificationRow",
    "new_id",
    "utcnow",
]


def utcnow() -> datetime:
    return datetime.now(UTC)


def new_id(prefix: str) -> str:
    """``prefix_`` + 16 random hex digits."""
    return f"{prefix}_{secrets.token_hex(8)}"


class UTCDateTime(TypeDecorator):
    """Times stored and returned as UTC, whatever the database keeps (SQLite keeps no offset:
    without this a ``since`` with another offset would compare as text)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is None:
            return None
        if value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
        return value.astimezone(UTC)

    def process_result_value(self, value, dialect):
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    type_annotation_map: ClassVar[dict] = {datetime: UTCDateTime(), dict: JSON}


class ApiKeyRow(Base):
    __tablename__ = "api_keys"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    name: Mapped[str] = mapped_column(String(200), default="")
    scope: Mapped[str] = mapped_column(String(20))
    #: a station key bound to one station may measure and tare only that one
    station_id: Mapped[str | None] = mapped_column(String(80), default=None)
    salt: Mapped[str] = mapped_column(String(64))
    digest: Mapped[str] = mapped_column(String(128))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(default=None)


class RecordingRow(Base):
    __tablename__ = "recordings"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    frames: Mapped[int] = mapped_column(Integer)
    source: Mapped[str] = mapped_column(String(20))  # upload | capture | session
    device_id: Mapped[str | None] = mapped_column(String(80), default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class CalibrationRow(Base):
    __tablename__ = "calibrations"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    source: Mapped[str] = mapped_column(String(20))  # upload | session
    session_id: Mapped[str | None] = mapped_column(String(40), default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class DeviceCalibrationRow(Base):
    __tablename__ = "device_calibrations"
    device_id: Mapped[str] = mapped_column(String(80), primary_key=True)
    calibration_id: Mapped[str] = mapped_column(ForeignKey("calibrations.id"))
    activated_at: Mapped[datetime] = mapped_column(default=utcnow)


class CalibrationActivationRow(Base):
    """One activation of a calibration on a camera, keyed by the camera's serial (not by the
    position of its ``--device``); the newest one of a serial is its active calibration and
    the rows are its history."""

    __tablename__ = "calibration_activations"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    #: the device's serial ("" when the device reports none: then the device id keys it)
    device_serial: Mapped[str] = mapped_column(String(200), index=True, default="")
    device_id: Mapped[str] = mapped_column(String(80))
    calibration_id: Mapped[str] = mapped_column(ForeignKey("calibrations.id"))
    #: why the calibration is not this camera's, when the activation was forced
    forced: Mapped[str | None] = mapped_column(Text, default=None)
    #: when it was activated (``created_at``: the lists' cursor column)
    created_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)


class JobRow(Base):
    __tablename__ = "jobs"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    kind: Mapped[str] = mapped_column(String(40))
    state: Mapped[str] = mapped_column(String(20), index=True)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    stage: Mapped[str] = mapped_column(String(200), default="queued")
    params: Mapped[dict] = mapped_column(default=dict)
    result: Mapped[dict | None] = mapped_column(JSON, default=None)
    error: Mapped[str | None] = mapped_column(Text, default=None)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)


class SessionRow(Base):
    __tablename__ = "calibration_sessions"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    device_id: Mapped[str] = mapped_column(String(80))
    checkerboard: Mapped[dict | None] = mapped_column(JSON, default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class ShotRow(Base):
    __tablename__ = "calibration_shots"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("calibration_sessions.id"), index=True)
    emitter: Mapped[bool] = mapped_column(Boolean)
    reference_plane: Mapped[dict | None] = mapped_column(JSON, default=None)
    feedback: Mapped[dict] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class StationRow(Base):
    __tablename__ = "stations"
    id: Mapped[str] = mapped_column(String(80), primary_key=True)
    floor: Mapped[dict | None] = mapped_column(JSON, default=None)
    tared_at: Mapped[datetime | None] = mapped_column(default=None)
    #: the station's camera, where it looks (``[x, y, w, h]``) and its scale division
    device_id: Mapped[str | None] = mapped_column(String(80), default=None)
    roi: Mapped[list | None] = mapped_column(JSON, default=None)
    division_m: Mapped[float | None] = mapped_column(Float, default=None)
    #: the range of box dimensions the station measures (``box_too_small`` / ``box_too_large``)
    min_size_m: Mapped[float | None] = mapped_column(Float, default=None)
    max_size_m: Mapped[float | None] = mapped_column(Float, default=None)
    #: the share of the division a dimension's σ may reach (None: the service's default)
    sigma_share: Mapped[float | None] = mapped_column(Float, default=None)
    created_at: Mapped[datetime | None] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime | None] = mapped_column(default=utcnow)


class MeasurementRow(Base):
    __tablename__ = "measurements"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    station_id: Mapped[str | None] = mapped_column(String(80), index=True, default=None)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), unique=True, default=None)
    fingerprint: Mapped[str] = mapped_column(String(64), default="")
    result: Mapped[dict] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)


class AttemptRow(Base):
    """A measurement attempt that was refused (``core.trust``): logged, never a measurement."""

    __tablename__ = "attempts"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    station_id: Mapped[str | None] = mapped_column(String(80), index=True, default=None)
    code: Mapped[str] = mapped_column(String(40))
    message: Mapped[str] = mapped_column(Text, default="")
    #: the request's provenance and the checks' verdicts (JSON)
    details: Mapped[dict] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)


class VerificationRow(Base):
    """A verification of a station against a reference box (``core.verify``)."""

    __tablename__ = "verifications"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    station_id: Mapped[str] = mapped_column(String(80), index=True)
    #: the smallest division met (None: none)
    division_m: Mapped[float | None] = mapped_column(Float, default=None)
    result: Mapped[dict] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)


class RefinementRow(Base):
    __tablename__ = "refinements"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    result: Mapped[dict] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class LeaseRow(Base):
    """A leader lease (``slcapture.service.lease``): who holds ``name`` until when."""

    __tablename__ = "leases"
    name: Mapped[str] = mapped_column(String(80), primary_key=True)
    holder: Mapped[str] = mapped_column(String(200))
    expires_at: Mapped[datetime] = mapped_column()
    acquired_at: Mapped[datetime] = mapped_column(default=utcnow)


class Database:
    """The engine and a session factory for one SQLAlchemy URL."""

    def __init__(self, url: str) -> None:
        self.url = url
        kwargs: dict = {}
        if url.startswith("sqlite"):
            kwargs["connect_args"] = {"check_same_thread": False, "timeout": 30}
        self.engine = create_engine(url, **kwargs)
        if url.startswith("sqlite"):
            event.listen(self.engine, "connect", _sqlite_pragmas)
        self._factory = sessionmaker(self.engine, expire_on_commit=False)

    def create_all(self) -> None:
        """Bring the database to the newest schema: ``upgrade()`` (the Alembic migrations)."""
        self.upgrade()

    def upgrade(self, revision: str = "head") -> None:
        """Run the Alembic migrations (``slcapture/service/migrations``) up to ``revision``.

        A database of the last version before Alembic (tables but no ``alembic_version``)
        is adopted first: it is stamped with the baseline revision — after, on SQLite, the
        tables and nullable columns of the baseline it lacks are added, as that version's
        start-up did. Replicas starting together on PostgreSQL take turns (an advisory lock
        held for the transaction)."""
        from alembic import command
        from alembic.runtime.migration import MigrationContext

        cfg = alembic_config()
        logging.getLogger("alembic.runtime.plugins").setLevel(logging.WARNING)  # set-up chatter
        with self.engine.begin() as conn:
            if conn.dialect.name == "postgresql":
                conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": MIGRATION_LOCK})
            cfg.attributes["connection"] = conn
            current = MigrationContext.configure(conn).get_current_revision()
            if current is None and set(inspect(conn).get_table_names()) & set(
                    Base.metadata.tables):  # tables of the service, made before Alembic
                _adopt_legacy(conn)
                command.stamp(cfg, BASELINE_REVISION)
            command.upgrade(cfg, revision)

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A session committed on success and rolled back on an exception."""
        with self._factory() as s:
            try:
                yield s
                s.commit()
            except BaseException:
                s.rollback()
                raise

    def get(self, model: type[Base], key: str):
        with self.session() as s:
            return s.get(model, key)

    def stored_once(self, model: type[Base], key: str, make):
        """The ``result`` of ``model``'s row ``key``: the stored one if there is one, else
        ``make()``'s, which stores that row — or, when a duplicate of the same job stored it
        meanwhile (``make`` fails on the primary key), the duplicate's. For jobs whose row id
        is made from the job's: a job delivered twice answers once."""
        row = self.get(model, key)
        if row is not None:
            return row.result
        try:
            return make()
        except IntegrityError:
            row = self.get(model, key)
            if row is None:
                raise
            return row.result

    def scalars(self, statement) -> list:
        with self.session() as s:
            return list(s.scalars(statement))

    def dispose(self) -> None:
        self.engine.dispose()


#: the first revision: the schema of the last version before Alembic
BASELINE_REVISION = "0001"
MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
#: the PostgreSQL advisory lock key of a migration (any constant; ``b"slcmigr"`` as a number)
MIGRATION_LOCK = 0x736C636D696772


def alembic_config():
    """The Alembic ``Config`` of the service's migrations (no ``alembic.ini`` needed)."""
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    return cfg


def _baseline_schema() -> dict[str, list]:
    """The baseline revision's tables and columns (from an in-memory SQLite made by it)."""
    from alembic import command

    engine = create_engine("sqlite://")
    try:
        with engine.begin() as conn:
            cfg = alembic_config()
            cfg.attributes["connection"] = conn
            command.upgrade(cfg, BASELINE_REVISION)
            insp = inspect(conn)
            return {t: insp.get_columns(t) for t in insp.get_table_names()
                    if t != "alembic_version"}
    finally:
        engine.dispose()


def _adopt_legacy(conn) -> None:
    """Add to a pre-Alembic database what the baseline has and it lacks (SQLite only: the
    default store, whose older versions added nullable columns at start-up)."""
    insp = inspect(conn)
    have = set(insp.get_table_names())
    missing = []
    for table, columns in _baseline_schema().items():
        if table not in have:
            missing.append((table, None))
            continue
        names = {c["name"] for c in insp.get_columns(table)}
        missing += [(table, c) for c in columns if c["name"] not in names]
    if not missing:
        return
    if conn.dialect.name != "sqlite":
        what = ", ".join(t if c is None else f"{t}.{c['name']}" for t, c in missing)
        raise RuntimeError(f"the database predates the migrations and lacks {what}: upgrade "
                           "it with the slcapture version that made it first")
    tables = {t for t, c in missing if c is None}
    if tables:
        Base.metadata.create_all(conn, tables=[Base.metadata.tables[t] for t in tables])
    for table, column in missing:
        if column is None:
            continue
        if not column["nullable"]:
            raise RuntimeError(f"the database predates the migrations and lacks the required "
                               f"column {table}.{column['name']}")
        kind = column["type"].compile(dialect=conn.dialect)
        conn.execute(text(f'ALTER TABLE {table} ADD COLUMN "{column["name"]}" {kind}'))


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    cur = dbapi_connection.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.close()

