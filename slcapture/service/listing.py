"""Lists with cursor pagination: newest first, ``limit`` items a page, ``next_cursor`` on.

A page is ``{"items": [...], "next_cursor": str | None}``. The cursor is an
opaque token naming the last item of the page (its ``created_at`` and ``id``;
ordering by both makes it stable when two rows share a time); passing it as
``?cursor=`` gives the items after it. Rows added meanwhile appear on no
later page (they are newer) and no row is given twice. Stations, named by
people, are listed by id instead (``by_id=True``).
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable
from datetime import datetime

from sqlalchemy import and_, or_

from slcapture.service.db import Database
from slcapture.service.errors import ApiError

__all__ = ["DEFAULT_LIMIT", "MAX_LIMIT", "decode_cursor", "encode_cursor", "page"]

DEFAULT_LIMIT = 50
MAX_LIMIT = 1000


def encode_cursor(created_at: datetime | None, row_id: str) -> str:
    raw = json.dumps([None if created_at is None else created_at.isoformat(), row_id])
    return base64.urlsafe_b64encode(raw.encode()).decode().rstrip("=")


def decode_cursor(cursor: str) -> tuple[datetime | None, str]:
    """``(created_at, id)`` of a cursor; 422 ``invalid_request`` when it is not one of ours."""
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        when, row_id = json.loads(raw)
        if not isinstance(row_id, str):
            raise ValueError(row_id)
        return (None if when is None else datetime.fromisoformat(when)), row_id
    except (ValueError, TypeError, UnicodeDecodeError):
        raise ApiError(422, "invalid_request",
                       "cursor is not a cursor this server gave (pass next_cursor as it is)",
                       [{"field": "query.cursor", "problem": "not a cursor of this list"}],
                       ) from None


def page(db: Database, stmt, model, *, limit: int, cursor: str | None,
         to_json: Callable, by_id: bool = False) -> dict:
    """One page of ``stmt`` (a ``select(model)`` with its filters) as ``{"items",
    "next_cursor"}``; ``to_json(row)`` makes an item."""
    if by_id:
        if cursor is not None:
            stmt = stmt.where(model.id > decode_cursor(cursor)[1])
        stmt = stmt.order_by(model.id.asc())
    else:
        if cursor is not None:
            when, row_id = decode_cursor(cursor)
            if when is None:
                raise ApiError(422, "invalid_request", "cursor is not a cursor of this list",
                               [{"field": "query.cursor", "problem": "not a cursor of this list"}])
            stmt = stmt.where(or_(model.created_at < when,
                                  and_(model.created_at == when, model.id < row_id)))
        stmt = stmt.order_by(model.created_at.desc(), model.id.desc())
    rows = db.scalars(stmt.limit(limit + 1))
    more = len(rows) > limit
    rows = rows[:limit]
    last = rows[-1] if rows and more else None
    next_cursor = None if last is None else encode_cursor(
        None if by_id else last.created_at, last.id)
    return {"items": [to_json(r) for r in rows], "next_cursor": next_cursor}
