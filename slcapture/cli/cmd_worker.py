"""``slcapture worker``: run the service's jobs from a Dramatiq broker (Redis)."""

from __future__ import annotations

import argparse

from slcapture.cli import CliError

__all__ = ["register"]


def register(subparsers) -> None:
    from slcapture.cli.cmd_serve import add_log_flag, add_store_flags

    p = subparsers.add_parser(
        "worker", help="run the service's jobs (measurements, solves, refinements …) from Redis",
        description="Run jobs that 'slcapture serve --broker URL' replicas submit: box "
                    "measurements, calibration solves, refinements, station tares and "
                    "verifications. Any number of workers on any "
                    "machine that shares the database and the data directory; each "
                    "measurement is stored once. Stops on SIGTERM or Ctrl-C after its "
                    "current jobs.")
    p.add_argument("--broker", default=None, metavar="URL",
                   help="Redis URL of the Dramatiq broker, e.g. redis://127.0.0.1:6379/0 "
                        "(or SLCAPTURE_BROKER)")
    add_store_flags(p)
    p.add_argument("--threads", type=int, default=1, metavar="N",
                   help="jobs at once in this process (default 1: run one worker process per "
                        "core, the maths is CPU-bound)")
    p.add_argument("--metrics-port", type=int, default=None, metavar="PORT",
                   help="serve this worker's Prometheus metrics (job durations) on "
                        "127.0.0.1:PORT/metrics (default: none)")
    p.add_argument("--metrics-host", default="127.0.0.1", metavar="HOST",
                   help="address of the metrics port (default 127.0.0.1)")
    add_log_flag(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import logging
    import signal
    import threading

    from slcapture.cli.cmd_serve import _settings_from_args
    from slcapture.service.app import Services
    from slcapture.service.broker import serve_broker
    from slcapture.service.observe import configure_logging

    configure_logging(args.log_format, args.verbose)

    if args.threads < 1:
        raise CliError(f"--threads must be at least 1, got {args.threads}")
    settings = _settings_from_args(args)
    if settings.broker is None:
        raise CliError("slcapture worker needs a broker: give --broker redis://HOST:6379/0 "
                       "(or set SLCAPTURE_BROKER)")
    services = Services(settings, role="worker")
    try:
        services.jobs.ping()
    except Exception as exc:
        services.close()
        raise CliError(f"cannot reach the broker {settings.broker}: {exc}") from None
    if args.metrics_port is not None:
        from prometheus_client import start_http_server

        try:
            start_http_server(args.metrics_port, addr=args.metrics_host,
                              registry=services.metrics.registry)
        except OSError as exc:
            services.close()
            raise CliError(f"cannot serve metrics on {args.metrics_host}:{args.metrics_port}: "
                           f"{exc.strerror or exc}") from None
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    worker = serve_broker(services.jobs, threads=args.threads)
    logging.getLogger(__name__).info(
        "slcapture worker: %d thread(s) on %s, database %s, data in %s", args.threads,
        settings.broker, services.db.engine.url.render_as_string(hide_password=True),
        services.data.root)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        worker.stop()
        services.jobs.unserve()
        services.close()
    return 0
