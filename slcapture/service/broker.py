"""The task queue on Dramatiq (Redis): API replicas submit, ``slcapture worker`` processes run.

Why Dramatiq rather than Celery: its Redis broker acknowledges a message only
after the actor returned (a worker killed mid-job leaves the message to be
delivered again once its heartbeat is older than ``heartbeat_timeout``), it has
per-message time limits and retries with exponential backoff as middleware,
and its ``StubBroker`` + ``Worker`` run the real message path in a test with
no server. Celery needs ``acks_late`` plus visibility time-outs for the same
guarantee and has no stub broker of the same kind.

A message carries only the job id. The job row is the state; the worker
claims it atomically (``TaskQueue.claim``), so a message delivered twice runs
the job once. Retries are for ``TransientError`` and lost connections to the
database or the broker, at most ``max_attempts`` runs, with backoff; a
refusal (``ApiError``) or a job's own failure is final. A job that exceeds its
kind's ``time_limit_s`` is stopped (Dramatiq's ``TimeLimit``) and failed.
"""

from __future__ import annotations

import logging
import threading
from datetime import timedelta

import dramatiq
from dramatiq.brokers.redis import RedisBroker
from dramatiq.middleware import TimeLimitExceeded

from slcapture.service.db import Database, JobRow
from slcapture.service.jobs import JobKind, TaskQueue

__all__ = ["ACTOR_NAME", "QUEUE_NAME", "DramatiqQueue", "is_transient", "make_broker",
           "serve_broker"]

log = logging.getLogger(__name__)

ACTOR_NAME = "slcapture_run_job"
QUEUE_NAME = "slcapture"
MIN_BACKOFF_MS = 500
MAX_BACKOFF_MS = 30_000

#: the queue of the workers in this process, by broker (an API replica registers none)
_WORKER_QUEUES: dict[int, DramatiqQueue] = {}
_MUTEX = threading.Lock()


def make_broker(url: str, heartbeat_s: float = 15.0) -> RedisBroker:
    """A Redis broker for ``url`` whose workers count as dead after ``heartbeat_s`` of
    silence (their unacknowledged messages are then delivered to others)."""
    # maintenance (the re-delivery of dead workers' messages) on 1 % of the broker's
    # commands, not Dramatiq's 0.1 %: an idle queue then recovers within seconds
    return RedisBroker(url=url, heartbeat_timeout=int(heartbeat_s * 1000),
                       maintenance_chance=10_000)


def is_transient(exc: BaseException) -> bool:
    """A lost connection to the database or the broker, which another attempt may not meet."""
    import redis.exceptions
    from sqlalchemy.exc import DBAPIError, OperationalError

    if isinstance(exc, OperationalError | redis.exceptions.ConnectionError
                  | redis.exceptions.TimeoutError):
        return True
    return isinstance(exc, DBAPIError) and exc.connection_invalidated


def _retry_when(retries: int, exc: BaseException) -> bool:
    from slcapture.service.jobs import TransientError

    # TaskQueue.execute re-raises only what is to be retried, and only while attempts remain
    return isinstance(exc, TransientError) or is_transient(exc)


def _actor(broker):
    """The job actor declared on ``broker`` (once per broker)."""
    with _MUTEX:
        if ACTOR_NAME in broker.actors:
            return broker.actors[ACTOR_NAME]

        def run(job_id: str) -> None:
            queue = _WORKER_QUEUES.get(id(broker))
            if queue is None:
                raise RuntimeError("no slcapture worker serves this broker in this process")
            queue.execute(job_id, transient=is_transient,
                          timed_out=lambda exc: isinstance(exc, TimeLimitExceeded))

        return dramatiq.actor(run, broker=broker, actor_name=ACTOR_NAME, queue_name=QUEUE_NAME,
                              max_retries=20, min_backoff=MIN_BACKOFF_MS,
                              max_backoff=MAX_BACKOFF_MS, retry_when=_retry_when)


class DramatiqQueue(TaskQueue):
    """Jobs sent to Dramatiq; ``serve_broker`` (``slcapture worker``) runs them."""

    remote = True

    def __init__(self, db: Database, kinds: dict[str, JobKind], broker,
                 max_attempts: int = 3, stale_after_s: float = 60.0) -> None:
        super().__init__(db, kinds, max_attempts, stale_after_s)
        self.broker = broker
        self.actor = _actor(broker)

    def _dispatch(self, row: JobRow) -> None:
        kind = self.kinds[row.kind]
        self.actor.send_with_options(args=(row.id,),
                                     time_limit=int(kind.time_limit_s * 1000))

    def recover(self) -> list[str]:
        """The leader's maintenance pass (``slcapture.service.lease``), run on every turn: a
        ``running`` job whose row has not moved for ``stale_after_s`` (its worker died; the
        worker's heartbeat keeps a live job's row moving) is queued again if resumable and
        attempts remain, else failed; a ``queued`` one as old is sent again (a message
        lost with a replica or the broker; a duplicate finds the job claimed). The ids it
        touched."""
        from sqlalchemy import select

        from slcapture.service.db import utcnow

        cutoff = utcnow() - timedelta(seconds=self.stale_after_s)
        resend, touched = [], []
        with self.db.session() as s:
            rows = s.scalars(select(JobRow).where(JobRow.state.in_(("running", "queued")),
                                                  JobRow.updated_at < cutoff))
            for row in rows:
                kind = self.kinds.get(row.kind)
                touched.append(row.id)
                row.updated_at = utcnow()
                if row.state == "queued":
                    resend.append(row)
                elif row.cancel_requested:
                    row.state, row.stage = "cancelled", "cancelled (its worker stopped)"
                elif kind is not None and kind.resumable and row.attempts < self.max_attempts:
                    row.state, row.stage, row.progress = "queued", "resumed: its worker stopped", 0
                    resend.append(row)
                else:
                    row.state = "failed"
                    row.error = "its worker stopped while running"
                    if kind is not None and kind.resumable:
                        row.error += f" (gave up after {row.attempts} attempts)"
        for row in resend:
            self._dispatch(row)
        if touched:
            log.info("recovered %d stale job(s): %s", len(touched), ", ".join(touched))
        return touched

    def broker_depth(self) -> int | None:
        """Messages waiting in the broker's queue (``None`` when the broker cannot say)."""
        client = getattr(self.broker, "client", None)
        if client is not None:  # Redis: the queue's message ids are a list
            return int(client.llen(f"{self.broker.namespace}:{QUEUE_NAME}"))
        queue = getattr(self.broker, "queues", {}).get(QUEUE_NAME)
        return None if queue is None else queue.qsize()

    def ping(self) -> None:
        """Raise when the broker cannot be reached."""
        client = getattr(self.broker, "client", None)
        if client is not None:
            client.ping()

    def serve(self) -> None:
        """Make this process's workers on this broker run jobs with this queue."""
        _WORKER_QUEUES[id(self.broker)] = self

    def unserve(self) -> None:
        _WORKER_QUEUES.pop(id(self.broker), None)


def serve_broker(queue: DramatiqQueue, threads: int = 1) -> dramatiq.Worker:
    """Start a Dramatiq worker (``threads`` worker threads) running ``queue``'s jobs; stop it
    with ``worker.stop()`` then ``queue.unserve()``."""
    queue.serve()
    with _MUTEX:
        if not getattr(queue.broker, "_slcapture_booted", False):
            # what Dramatiq's own CLI does at start: starts the TimeLimit middleware's timer
            queue.broker.emit_after("process_boot")
            queue.broker._slcapture_booted = True
    worker = dramatiq.Worker(queue.broker, queues={QUEUE_NAME}, worker_threads=threads,
                             worker_timeout=200)
    worker.start()
    return worker
