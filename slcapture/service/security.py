"""API keys: created once, stored hashed, checked per route by scope.

A key reads ``slc_<key id>_<secret>``; the database keeps the key id, a
per-key random salt and ``sha256(salt || secret)`` — never the secret, so a
leaked database gives no usable key. Scopes nest: ``admin`` ⊇ ``operator`` ⊇
``station`` (``station`` measures; ``operator`` also captures and calibrates;
``admin`` also manages keys and devices).

Clients send ``Authorization: Bearer KEY`` or ``X-API-Key: KEY``. When the
settings do not require keys (loopback, no ``--require-keys``) a request
without a key is let through as the open ``admin`` principal; a key that is
sent is checked in every mode (a wrong one is a 401, a station key stays a
station key).
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import select

from slcapture.service.db import ApiKeyRow, Database, utcnow
from slcapture.service.errors import ApiError

__all__ = [
    "SCOPES",
    "Principal",
    "create_key",
    "list_keys",
    "require_scope",
    "revoke_key",
    "scope_allows",
    "verify_key",
]

#: scopes from least to most powerful
SCOPES = ("station", "operator", "admin")
_KEY_RE = re.compile(r"^slc_([0-9a-f]{12})_([A-Za-z0-9_-]{20,100})$")


@dataclass(frozen=True)
class Principal:
    """Who is calling: a key id (``None`` in open mode), its scope and the station it is
    bound to (``None``: any)."""

    key_id: str | None
    scope: str
    station_id: str | None = None


def scope_allows(held: str, needed: str) -> bool:
    """Whether a key of scope ``held`` may call a route that needs ``needed``."""
    if held not in SCOPES or needed not in SCOPES:
        raise ValueError(f"scope must be one of {', '.join(SCOPES)}; got {held!r}, {needed!r}")
    return SCOPES.index(held) >= SCOPES.index(needed)


def _digest(salt_hex: str, secret: str) -> str:
    return hashlib.sha256(bytes.fromhex(salt_hex) + secret.encode("utf-8")).hexdigest()


def create_key(db: Database, scope: str, name: str = "",
               station_id: str | None = None) -> tuple[ApiKeyRow, str]:
    """A new key of ``scope`` (a ``station`` key optionally bound to ``station_id``): the
    stored row and the key text (shown once, never stored)."""
    if scope not in SCOPES:
        raise ValueError(f"scope must be one of {', '.join(SCOPES)}, got {scope!r}")
    if station_id is not None and scope != "station":
        raise ValueError(f"only a station key can be bound to a station, not a {scope} key")
    key_id = secrets.token_hex(6)
    secret = secrets.token_urlsafe(32)
    salt = secrets.token_hex(16)
    row = ApiKeyRow(id=key_id, name=name, scope=scope, salt=salt, digest=_digest(salt, secret),
                    station_id=station_id)
    with db.session() as s:
        s.add(row)
    return row, f"slc_{key_id}_{secret}"


def verify_key(db: Database, token: str) -> ApiKeyRow | None:
    """The live key row for ``token``, or ``None`` when malformed, unknown, wrong or revoked."""
    m = _KEY_RE.match(token.strip())
    if not m:
        return None
    row = db.get(ApiKeyRow, m.group(1))
    if row is None or row.revoked_at is not None:
        return None
    if not hmac.compare_digest(row.digest, _digest(row.salt, m.group(2))):
        return None
    return row


def list_keys(db: Database) -> list[ApiKeyRow]:
    return db.scalars(select(ApiKeyRow).order_by(ApiKeyRow.created_at))


def revoke_key(db: Database, key_id: str) -> bool:
    """Revoke a key; ``False`` when there is no live key of that id."""
    with db.session() as s:
        row = s.get(ApiKeyRow, key_id)
        if row is None or row.revoked_at is not None:
            return False
        row.revoked_at = utcnow()
    return True


_bearer = HTTPBearer(auto_error=False, description="Authorization: Bearer KEY")
_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="X-API-Key: KEY")


def require_scope(needed: str):
    """A FastAPI dependency that admits callers whose key's scope covers ``needed``."""
    if needed not in SCOPES:
        raise ValueError(f"scope must be one of {', '.join(SCOPES)}, got {needed!r}")

    def dependency(
        request: Request,
        bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
        header: Annotated[str | None, Depends(_header)],
    ) -> Principal:
        services = request.app.state.services
        token = header or (bearer.credentials if bearer is not None else None)
        if not token and not services.settings.keys_required:
            return Principal(None, "admin")
        if not token:
            raise ApiError(401, "unauthorized",
                           "this server requires an API key: send 'Authorization: Bearer KEY' or "
                           "'X-API-Key: KEY' (create one with 'slcapture keys create --scope S')")
        row = verify_key(services.db, token)
        if row is None:
            raise ApiError(401, "unauthorized", "the API key is unknown, malformed or revoked")
        if not scope_allows(row.scope, needed):
            raise ApiError(403, "forbidden",
                           f"this route needs a key of scope '{needed}' or higher; "
                           f"the key has scope '{row.scope}'")
        return Principal(row.id, row.scope, row.station_id)

    return dependency
