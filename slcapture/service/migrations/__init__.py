"""Alembic migrations of the service's database (``alembic.ini``-free: see ``env.py``)."""
