"""A persisted job queue with one worker thread, progress, cancellation and restart recovery.

A job is a row (``jobs`` table): ``kind``, JSON ``params``, ``state``
(``queued → running → done | failed | cancelled``), ``progress`` 0..1, a
``stage`` text, the JSON ``result`` or an ``error``. The worker runs one job
at a time with a ``JobContext``; a job reports progress with
``ctx.progress(fraction, stage)``, which is also where a cancellation
requested by ``DELETE /v1/jobs/{id}`` takes effect (between stages).

Restart recovery (``recover()``, called at start-up): a job left ``running``
is queued again if its kind is resumable (it is re-run from its params, at
most ``max_attempts`` times), otherwise it is marked ``failed`` with
"server restarted while running". Nothing is lost.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

from sqlalchemy import select, update

from slcapture.service.db import Database, JobRow, new_id, utcnow

__all__ = ["FINISHED_STATES", "JobCancelled", "JobContext", "JobFailed", "JobKind", "JobQueue"]

log = logging.getLogger(__name__)
FINISHED_STATES = ("done", "failed", "cancelled")


class JobCancelled(Exception):
    """Raised inside a job by ``JobContext`` when a cancellation was requested."""


class JobFailed(Exception):
    """A job's own way to fail with a message a person can act on."""


@dataclass(frozen=True)
class JobKind:
    """What a job of one kind runs: ``run(ctx) -> result dict``; ``resumable`` if re-runnable."""

    run: Callable[[JobContext], dict]
    resumable: bool = False


class JobContext:
    """Handed to a running job: its id, params, progress reporting and the cancel check."""

    def __init__(self, queue: JobQueue, job_id: str, params: dict) -> None:
        self._queue = queue
        self.job_id = job_id
        self.params = params

    def check_cancelled(self) -> None:
        row = self._queue.db.get(JobRow, self.job_id)
        if row is not None and row.cancel_requested:
            raise JobCancelled(self.job_id)

    def progress(self, fraction: float, stage: str) -> None:
        """Record progress (clipped to 0..1) and the stage; raise ``JobCancelled`` if asked to."""
        fraction = min(1.0, max(0.0, float(fraction)))
        with self._queue.db.session() as s:
            row = s.get(JobRow, self.job_id)
            row.progress = fraction
            row.stage = stage
            row.updated_at = utcnow()
            cancel = row.cancel_requested
        if cancel:
            raise JobCancelled(self.job_id)


class JobQueue:
    """Jobs in the database and a worker thread that runs them in submission order."""

    def __init__(self, db: Database, kinds: dict[str, JobKind], max_attempts: int = 3) -> None:
        self.db = db
        self.kinds = dict(kinds)
        self.max_attempts = max_attempts
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- API ---------------------------------------------------------------------------
    def submit(self, kind: str, params: dict) -> JobRow:
        if kind not in self.kinds:
            raise ValueError(f"unknown job kind {kind!r}; known: {', '.join(sorted(self.kinds))}")
        row = JobRow(id=new_id("job"), kind=kind, state="queued", progress=0.0, stage="queued",
                     params=params)
        with self.db.session() as s:
            s.add(row)
        self._wake.set()
        return row

    def get(self, job_id: str) -> JobRow | None:
        return self.db.get(JobRow, job_id)

    def cancel(self, job_id: str) -> JobRow | None:
        """Cancel a queued job at once, ask a running one to stop; finished jobs are unchanged."""
        with self.db.session() as s:
            row = s.get(JobRow, job_id)
            if row is None:
                return None
            if row.state == "queued":
                row.state, row.stage = "cancelled", "cancelled before start"
                row.updated_at = utcnow()
            elif row.state == "running":
                row.cancel_requested = True
                row.updated_at = utcnow()
            return row

    def recover(self) -> list[str]:
        """Deal with jobs a previous server left ``running``; returns the ids it touched."""
        touched = []
        with self.db.session() as s:
            for row in s.scalars(select(JobRow).where(JobRow.state == "running")):
                kind = self.kinds.get(row.kind)
                touched.append(row.id)
                row.updated_at = utcnow()
                if row.cancel_requested:
                    row.state, row.stage = "cancelled", "cancelled (server restarted)"
                elif kind is not None and kind.resumable and row.attempts < self.max_attempts:
                    row.state, row.stage, row.progress = "queued", "resumed after restart", 0.0
                else:
                    row.state = "failed"
                    row.error = "server restarted while running"
                    if kind is not None and kind.resumable:
                        row.error += f" (gave up after {row.attempts} attempts)"
        if touched:
            log.info("recovered %d job(s) left running: %s", len(touched), ", ".join(touched))
            self._wake.set()
        return touched

    # -- the worker --------------------------------------------------------------------
    def _claim(self) -> JobRow | None:
        with self.db.session() as s:
            row = s.scalars(
                select(JobRow).where(JobRow.state == "queued").order_by(JobRow.created_at).limit(1)
            ).first()
            if row is None:
                return None
            claimed = s.execute(
                update(JobRow).where(JobRow.id == row.id, JobRow.state == "queued")
                .values(state="running", stage="starting", attempts=JobRow.attempts + 1,
                        updated_at=utcnow())
            ).rowcount
            if claimed != 1:
                return None
        return self.db.get(JobRow, row.id)

    def _finish(self, job_id: str, **values) -> None:
        with self.db.session() as s:
            row = s.get(JobRow, job_id)
            for k, v in values.items():
                setattr(row, k, v)
            row.updated_at = utcnow()

    def run_one(self) -> str | None:
        """Run the oldest queued job to its end in this thread; its id, or ``None`` if none."""
        row = self._claim()
        if row is None:
            return None
        ctx = JobContext(self, row.id, dict(row.params or {}))
        try:
            result = self.kinds[row.kind].run(ctx)
        except JobCancelled:
            self._finish(row.id, state="cancelled", stage="cancelled")
        except JobFailed as exc:
            self._finish(row.id, state="failed", error=str(exc))
        except Exception as exc:  # a job's failure must not kill the worker; it is recorded
            log.exception("job %s (%s) failed", row.id, row.kind)
            self._finish(row.id, state="failed", error=f"{type(exc).__name__}: {exc}")
        else:
            self._finish(row.id, state="done", progress=1.0, stage="done", result=result)
        return row.id

    def _loop(self) -> None:
        while not self._stop.is_set():
            if self.run_one() is None:
                self._wake.wait(0.5)
                self._wake.clear()

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="slcapture-jobs", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 10.0) -> bool:
        """Stop the worker after its current job; ``True`` if it ended within ``timeout_s``."""
        if self._thread is None:
            return True
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout_s)
        ended = not self._thread.is_alive()
        self._thread = None
        return ended
