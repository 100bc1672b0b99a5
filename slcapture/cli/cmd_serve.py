"""``slcapture serve``: run the REST service and the workbench page."""

from __future__ import annotations

import argparse
import os

from slcapture.cli import CliError

__all__ = ["register"]


def _settings_from_args(args: argparse.Namespace):
    """Settings from the flags given; ``SLCAPTURE_*`` environment variables fill the rest."""
    from pydantic import ValidationError

    from slcapture.service.settings import Settings

    given = {}
    for flag, key in (("host", "host"), ("port", "port"), ("data_dir", "data_dir"),
                      ("database", "database"), ("device", "devices"),
                      ("allowed_host", "allowed_hosts"), ("broker", "broker")):
        value = getattr(args, flag, None)
        if value is not None:
            given[key] = value
    if getattr(args, "require_keys", False):
        given["require_keys"] = True
    if getattr(args, "edge", False):
        if args.device is None and "SLCAPTURE_DEVICES" not in os.environ:
            raise CliError("--edge needs --device URI (repeatable): the cameras plugged into "
                           "this machine")
        if args.broker is None and "SLCAPTURE_BROKER" not in os.environ:
            raise CliError("--edge needs --broker redis://HOST:6379/0: the queue its frames "
                           "go to")
        given["edge"] = True
    workers = getattr(args, "compute_workers", None)
    if workers is not None:
        given["compute_workers"] = workers
    elif args.command == "serve" and getattr(args, "broker", None) is not None:
        given["compute_workers"] = 0  # measurements run on the broker's workers
    elif args.command == "serve" and "SLCAPTURE_COMPUTE_WORKERS" not in os.environ:
        given["compute_workers"] = os.cpu_count() or 1
    try:
        return Settings(**given)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"])
        if not field:  # a rule across settings (e.g. --edge without --broker)
            raise CliError(f"invalid settings: {first['msg'].removeprefix('Value error, ')}"
                           ) from None
        raise CliError(f"invalid setting {field}: {first['msg']}") from None


def add_log_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log-format", choices=("text", "json"), default="text",
                   help="log lines as text (default) or one JSON object each, with the "
                        "request id and job id (for a log collector)")


def add_store_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", dest="data_dir", default=None,
                   help="directory for the database and files (default: ./slcapture-data, "
                        "or SLCAPTURE_DATA_DIR)")
    p.add_argument("--database", default=None,
                   help="SQLAlchemy URL (default: SQLite in the data directory)")


def register(subparsers) -> None:
    p = subparsers.add_parser("serve", help="run the REST service and workbench page",
                              description="Run the slcapture REST service (OpenAPI at /docs). "
                                          "Without --device it opens one simulated Astra.")
    p.add_argument("--host", default=None, help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="TCP port (default 8000)")
    add_store_flags(p)
    p.add_argument("--device", action="append", default=None, metavar="URI",
                   help="device URI to open (repeatable; default sim://astra?scene=box_on_floor)")
    p.add_argument("--require-keys", action="store_true",
                   help="require API keys even on loopback")
    p.add_argument("--allowed-host", action="append", default=None, metavar="NAME",
                   help="a Host header name to answer besides the loopback names and the "
                        "listen address (repeatable; '*.example.org', '*' for any)")
    p.add_argument("--compute-workers", type=int, default=None, metavar="N",
                   help="processes that measure boxes (default: the CPU count; 0: in the "
                        "request threads)")
    p.add_argument("--broker", default=None, metavar="URL",
                   help="Redis URL of a Dramatiq broker (redis://HOST:6379/0): measurements "
                        "and jobs run on 'slcapture worker' processes (default: in this "
                        "process)")
    p.add_argument("--edge", action="store_true",
                   help="run as an edge node: own the --device cameras of this machine, "
                        "capture there and queue the measurements for 'slcapture worker' "
                        "processes elsewhere (needs --broker and --database, and a --data-dir "
                        "shared with the workers); no job recovery here")
    add_log_flag(p)
    p.set_defaults(handler=run)


def _bind(host: str, port: int):
    """The listening socket, bound now (before the app starts jobs or opens cameras)."""
    import socket

    family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host.strip("[]"), port))
    except OSError as exc:
        sock.close()
        raise CliError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    sock.set_inheritable(True)
    return sock


def run(args: argparse.Namespace) -> int:
    """Start-up order: the data dir's lock (one server per data dir; with ``--broker`` the
    replicas share it and a leader lease in the database stands in), the key check, the
    port; only then the app's lifespan resumes jobs and opens the cameras."""
    import contextlib

    import uvicorn

    from slcapture.service.app import StartupError, check_startup, create_app
    from slcapture.service.db import Database
    from slcapture.service.lock import DataDirLocked, acquire
    from slcapture.service.observe import configure_logging

    configure_logging(args.log_format, args.verbose)
    settings = _settings_from_args(args)
    try:
        lock = (acquire(settings.data_dir) if settings.broker is None
                else contextlib.nullcontext())
    except DataDirLocked as exc:
        raise CliError(str(exc)) from None
    with lock:
        db = Database(settings.database_url)
        db.create_all()
        try:
            check_startup(settings, db)
        except StartupError as exc:
            raise CliError(str(exc)) from None
        finally:
            db.dispose()
        sock = _bind(settings.host, settings.port)
        try:
            # JSON logs: uvicorn's loggers go to the root handler (and its JSON formatter)
            config = uvicorn.Config(create_app(settings), host=settings.host,
                                    port=settings.port, log_level="info",
                                    **({"log_config": None} if args.log_format == "json"
                                       else {}))
            uvicorn.Server(config).run(sockets=[sock])
        finally:
            sock.close()
    return 0
