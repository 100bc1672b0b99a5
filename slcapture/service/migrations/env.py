"""Alembic's environment: the service's models are the target; the connection comes from
``slcapture.service.db.Database.upgrade`` (``config.attributes["connection"]``) or, for the
``alembic`` command line, from ``-x url=…`` / ``SLCAPTURE_DATABASE``."""

from __future__ import annotations

import os

from alembic import context
from sqlalchemy import create_engine

from slcapture.service.db import Base, UTCDateTime

config = context.config
target_metadata = Base.metadata


def render_item(type_, obj, autogen_context):
    """Migrations name plain SQLAlchemy types (``UTCDateTime`` is a ``DateTime`` with time
    zone in the database): a revision must not import the models it migrates."""
    if type_ == "type" and isinstance(obj, UTCDateTime):
        return "sa.DateTime(timezone=True)"
    return False


def _configure(connection) -> None:
    context.configure(connection=connection, target_metadata=target_metadata,
                      render_item=render_item, compare_type=True,
                      render_as_batch=connection.dialect.name == "sqlite")


def run() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection)
        with context.begin_transaction():
            context.run_migrations()
        return
    url = context.get_x_argument(as_dictionary=True).get("url") or os.environ.get(
        "SLCAPTURE_DATABASE")
    if not url:
        raise SystemExit("give the database: alembic -x url=postgresql+psycopg://… or set "
                         "SLCAPTURE_DATABASE")
    engine = create_engine(url)
    with engine.connect() as conn:
        _configure(conn)
        with context.begin_transaction():
            context.run_migrations()
    engine.dispose()


run()
