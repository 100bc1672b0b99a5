"""Operations: request ids, structured JSON logs, Prometheus metrics.

- **Request id**: ``RequestId`` (ASGI middleware) takes the request's ``X-Request-ID``
  (1–128 of ``A-Z a-z 0-9 . _ : -``; anything else is replaced) or makes one, answers with
  it in ``X-Request-ID`` and keeps it in a context variable while the request runs. A job
  submitted by the request carries it (``JobRow.params["_request_id"]``), so the worker's
  log lines of that job name the same id, and the job's own id.
- **JSON logs**: ``JsonFormatter`` writes one JSON object a line: ``ts``, ``level``,
  ``logger``, ``message``, and ``request_id`` / ``job_id`` when there are ones
  (``--log-format json`` of ``serve`` and ``worker``).
- **Metrics**: ``Metrics`` holds one registry per app (or worker process): request latency
  per route template, job durations by kind and outcome, measurement outcomes by reason
  code, and at scrape time the queue depth (jobs queued and running, and the broker's
  waiting messages).
"""

from __future__ import annotations

import contextvars
import json
import logging
import re
import time
import uuid
from datetime import UTC, datetime

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import GaugeMetricFamily

__all__ = [
    "JOB_ID",
    "REQUEST_ID",
    "JsonFormatter",
    "Metrics",
    "RequestId",
    "configure_logging",
]

log = logging.getLogger(__name__)

REQUEST_ID: contextvars.ContextVar[str | None] = contextvars.ContextVar("request_id",
                                                                        default=None)
JOB_ID: contextvars.ContextVar[str | None] = contextvars.ContextVar("job_id", default=None)
_VALID_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")
HEADER = "x-request-id"


class JsonFormatter(logging.Formatter):
    """One JSON object per log line, with the request and job ids of the context."""

    def format(self, record: logging.LogRecord) -> str:
        out = {"ts": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
               "level": record.levelname.lower(), "logger": record.name,
               "message": record.getMessage()}
        rid, jid = REQUEST_ID.get(), JOB_ID.get()
        if rid is not None:
            out["request_id"] = rid
        if jid is not None:
            out["job_id"] = jid
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, ensure_ascii=False)


def configure_logging(fmt: str, verbose: bool = False) -> None:
    """Log to stderr as ``text`` (the default) or ``json`` (one object a line)."""
    if fmt not in ("text", "json"):
        raise ValueError(f"log format must be 'text' or 'json', got {fmt!r}")
    root = logging.getLogger()
    if fmt == "json":
        for handler in root.handlers:
            handler.setFormatter(JsonFormatter())
    root.setLevel(logging.DEBUG if verbose else logging.INFO)


class RequestId:
    """ASGI middleware: the request id in (``X-Request-ID``, or a new one) and out; with
    ``metrics``, the request's latency by route template, method and status."""

    def __init__(self, app, metrics: Metrics | None = None) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        given = dict(scope.get("headers") or []).get(HEADER.encode())
        rid = given.decode("latin-1") if given is not None else ""
        if not _VALID_ID.match(rid):
            rid = uuid.uuid4().hex
        token = REQUEST_ID.set(rid)
        status = {"code": 500}
        started = time.perf_counter()

        async def send_with_id(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                headers = [(k, v) for k, v in message.get("headers", [])
                           if k.lower() != HEADER.encode()]
                headers.append((HEADER.encode(), rid.encode()))
                message = {**message, "headers": headers}
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            REQUEST_ID.reset(token)
            if self.metrics is not None:
                route = scope.get("route")
                template = getattr(route, "path", None) or "<unmatched>"
                self.metrics.requests.labels(scope.get("method", ""), template,
                                             str(status["code"])).observe(
                    time.perf_counter() - started)


class _QueueCollector:
    """The queue depth at scrape time, read from the job rows (and the broker)."""

    def __init__(self, services) -> None:
        self._services = services

    def collect(self):
        g = GaugeMetricFamily("slcapture_jobs", "jobs queued or running now", labels=["state"])
        try:
            depth = self._services.jobs.depth()
        except Exception as exc:  # a scrape must answer: the database is away
            log.warning("metrics: no queue depth: %s", exc)
            depth = {}
        for state, n in sorted(depth.items()):
            g.add_metric([state], n)
        yield g
        broker_depth = getattr(self._services.jobs, "broker_depth", None)
        if broker_depth is not None:
            b = GaugeMetricFamily("slcapture_broker_messages",
                                  "messages waiting in the broker's queue")
            try:
                n = broker_depth()
            except Exception as exc:
                log.warning("metrics: no broker depth: %s", exc)
                n = None
            if n is not None:
                b.add_metric([], n)
            yield b


#: latency buckets, seconds: a health check is milliseconds, a measurement about a second
LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
                     60.0, 120.0)


class Metrics:
    """The metrics of one app or worker process, in their own registry."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Histogram(
            "slcapture_http_request_duration_seconds", "HTTP request latency by route template",
            ["method", "route", "status"], buckets=LATENCY_BUCKETS_S, registry=self.registry)
        self.jobs = Histogram(
            "slcapture_job_duration_seconds", "job run time by kind and final state (in the "
            "process that ran it)", ["kind", "state"], buckets=LATENCY_BUCKETS_S,
            registry=self.registry)
        self.measurements = Counter(
            "slcapture_measurements", "measurement requests by outcome: 'stored', 'replayed' "
            "(an Idempotency-Key seen before) or the refusal's code", ["outcome"],
            registry=self.registry)

    def watch_queue(self, services) -> None:
        self.registry.register(_QueueCollector(services))

    def job_finished(self, kind: str, state: str, seconds: float) -> None:
        self.jobs.labels(kind, state).observe(seconds)
