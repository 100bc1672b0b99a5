"""``slcapture keys``: create, list and revoke the service's API keys."""

from __future__ import annotations

import argparse
import json
import os

from slcapture.cli import CliError
from slcapture.cli.cmd_serve import _settings_from_args, add_store_flags

__all__ = ["register"]


def register(subparsers) -> None:
    p = subparsers.add_parser("keys", help="manage the service's API keys",
                              description="Keys are stored hashed; a new key is printed once.")
    sub = p.add_subparsers(dest="keys_command", metavar="ACTION")
    sub.required = True
    c = sub.add_parser("create", help="create a key and print it (once)")
    c.add_argument("--scope", required=True, choices=("station", "operator", "admin"),
                   help="station: measure; operator: + capture, calibrate; admin: + keys, devices")
    c.add_argument("--name", default="", help="a label to recognise the key by")
    c.add_argument("--station", default=None, metavar="ID",
                   help="bind a station key to this station (it measures, tares and lists "
                        "only there)")
    c.add_argument("--json", action="store_true", help="print JSON to stdout")
    c.add_argument("--init", action="store_true",
                   help="create the data directory and its database when they do not exist "
                        "yet (the first key of a new install); without it a missing one is "
                        "refused, so that a mistyped --data-dir creates nothing")
    add_store_flags(c)
    c.set_defaults(handler=create)
    ls = sub.add_parser("list", help="list keys (never their secrets)")
    ls.add_argument("--json", action="store_true", help="print JSON to stdout")
    add_store_flags(ls)
    ls.set_defaults(handler=list_)
    r = sub.add_parser("revoke", help="revoke a key by its id")
    r.add_argument("key_id")
    add_store_flags(r)
    r.set_defaults(handler=revoke)


def _db(args: argparse.Namespace):
    """The service's database; refused (exit 2) when the data dir or its SQLite file does not
    exist, unless ``keys create --init``."""
    from slcapture.service.db import Database

    settings = _settings_from_args(args)
    if not getattr(args, "init", False):
        if not settings.data_dir.is_dir():
            raise CliError(f"no data directory {settings.data_dir}: check --data-dir (or "
                           "create a new install with 'slcapture keys create --init …')")
        sqlite_file = settings.database_url.removeprefix("sqlite:///")
        if settings.database_url.startswith("sqlite:///") and not os.path.isfile(sqlite_file):
            raise CliError(f"no database {sqlite_file}: check --data-dir / --database (or "
                           "create a new install with 'slcapture keys create --init …')")
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    db = Database(settings.database_url)
    db.create_all()
    return db


def create(args: argparse.Namespace) -> int:
    from slcapture.service.security import create_key

    if args.station is not None:
        from slcapture.service.stations import STATION_RE

        if args.scope != "station":
            raise CliError("--station binds a station key; use it with --scope station")
        if not STATION_RE.match(args.station):
            raise CliError("--station must be 1–80 letters, digits, '_', '.' or '-'")
    db = _db(args)
    try:
        row, key = create_key(db, args.scope, args.name, args.station)
    finally:
        db.dispose()
    if args.json:
        print(json.dumps({"id": row.id, "scope": row.scope, "name": row.name,
                          "station_id": row.station_id, "key": key}))
    else:
        print(key)
    return 0


def list_(args: argparse.Namespace) -> int:
    from slcapture.service.security import list_keys

    db = _db(args)
    try:
        rows = list_keys(db)
    finally:
        db.dispose()
    items = [{"id": r.id, "scope": r.scope, "name": r.name, "station_id": r.station_id,
              "created_at": r.created_at.isoformat(),
              "revoked_at": r.revoked_at.isoformat() if r.revoked_at else None} for r in rows]
    if args.json:
        print(json.dumps(items))
    else:
        for it in items:
            state = "revoked" if it["revoked_at"] else "live"
            where = f"@{it['station_id']}" if it["station_id"] else ""
            print(f"{it['id']}  {it['scope'] + where:<8}  {state:<7}  {it['created_at']}  "
                  f"{it['name']}")
    return 0


def revoke(args: argparse.Namespace) -> int:
    from slcapture.service.security import revoke_key

    db = _db(args)
    try:
        if not revoke_key(db, args.key_id):
            raise CliError(f"no live key {args.key_id!r} (see 'slcapture keys list')")
    finally:
        db.dispose()
    print(f"revoked key {args.key_id}")
    return 0
