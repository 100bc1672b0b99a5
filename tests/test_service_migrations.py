"""Alembic migrations: a database of the last version without them upgrades without loss,
and the models agree with the migrations' head (a column without a revision fails here)."""

from __future__ import annotations

import shutil
import sqlite3

import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from fastapi.testclient import TestClient
from service_backends import fresh_pg_database, servers_or_skip

from slcapture.service import Settings, create_app
from slcapture.service.db import Base, Database, alembic_config
from slcapture.service.devices import DeviceManager

#: made by slcapture 0.1.0 (before Alembic): a recording, a calibration, station st-1 tared,
#: one measurement (Idempotency-Key legacy-1) and this station key
LEGACY = "databases/slcapture-0.1.0.sqlite"
LEGACY_KEY = "slc_d4e230007b91_Pu1lRrwXU3jVWy-fcRWWBUf3DROkjKVuZvQAfLf5JRQ"
LEGACY_MEASUREMENT = "meas_4c37e18ebfbff01f"


def _rows(path) -> dict[str, list]:
    con = sqlite3.connect(path)
    try:
        tables = [r[0] for r in con.execute(
            "select name from sqlite_master where type='table' and name != 'alembic_version'")]
        return {t: sorted(con.execute(f"select * from {t}").fetchall(), key=repr)
                for t in tables}
    finally:
        con.close()


def _head() -> str:
    return ScriptDirectory.from_config(alembic_config()).get_current_head()


def _revision(db: Database) -> str | None:
    with db.engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def _diff(db: Database, metadata=Base.metadata) -> list:
    with db.engine.connect() as conn:
        return compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}),
                                metadata)


def test_legacy_sqlite_database_upgrades_without_loss(tmp_path, fixtures_dir):
    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(fixtures_dir / LEGACY, data / "slcapture.db")
    before = _rows(data / "slcapture.db")
    assert before["measurements"] and before["api_keys"] and before["stations"]
    settings = Settings(data_dir=data, open_devices=False)
    with TestClient(create_app(settings, devices=DeviceManager([]))) as c:
        m = c.get(f"/v1/measurements/{LEGACY_MEASUREMENT}",
                  headers={"Authorization": f"Bearer {LEGACY_KEY}"})
        assert m.status_code == 200, m.text
        assert m.json()["station_id"] == "st-1"
        assert c.get("/v1/stations/st-1").json()["division_m"] == 0.001
        db = c.app.state.services.db
        assert _revision(db) == _head()
        assert _diff(db) == []
    after = _rows(data / "slcapture.db")
    for table, rows in before.items():  # every row of every table, unchanged (later
        # revisions append nullable columns: the legacy columns come first, as they were)
        assert [row[:len(old)] for row, old in zip(after[table], rows, strict=True)] == rows, \
            table


def test_legacy_database_missing_a_nullable_column_is_completed(tmp_path, fixtures_dir):
    """An older database without a nullable column of the baseline gets it (as that
    version's start-up did), then the stamp and the migrations."""
    path = tmp_path / "old.db"
    shutil.copy(fixtures_dir / LEGACY, path)
    con = sqlite3.connect(path)
    con.execute("alter table stations drop column division_m")
    con.commit()
    con.close()
    db = Database(f"sqlite:///{path}")
    db.upgrade()
    try:
        assert _revision(db) == _head() and _diff(db) == []
        with db.engine.connect() as conn:
            assert conn.execute(sa.text("select division_m from stations")).all() == [(None,)]
    finally:
        db.dispose()


def test_models_and_migrations_agree_on_sqlite(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'new.db'}")
    db.upgrade()
    try:
        assert _revision(db) == _head()
        assert _diff(db) == []
        # the check can fail: a column in the models that no revision adds is a difference
        md = sa.MetaData()
        for table in Base.metadata.tables.values():
            table.to_metadata(md)
        md.tables["jobs"].append_column(sa.Column("provenance", sa.JSON(), nullable=True))
        assert [d[0] for d in _diff(db, md)] == ["add_column"]
    finally:
        db.dispose()


@pytest.mark.integration
def test_models_and_migrations_agree_on_postgresql():
    servers_or_skip()
    db = Database(fresh_pg_database())
    try:
        db.upgrade()
        db.upgrade()  # again: nothing to do
        assert _revision(db) == _head()
        assert _diff(db) == []
    finally:
        db.dispose()
