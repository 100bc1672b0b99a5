"""The task queue: persisted jobs behind one interface, run in-process or on a broker.

A job is a row (``jobs`` table): ``kind``, JSON ``params``, ``state``
(``queued → running → done | failed | cancelled``), ``progress`` 0..1, a
``stage`` text, the JSON ``result`` or an ``error``. The row is the truth a
client reads (``GET /v1/jobs/{id}``) whatever runs the job; a job reports
progress with ``ctx.progress(fraction, stage)``, which is also where a
cancellation requested by ``DELETE /v1/jobs/{id}`` takes effect (between stages).

``TaskQueue`` is the interface (``submit``, ``get``, ``cancel``, ``wait``,
``depth``, ``recover``, ``start``, ``stop``) and holds what every
implementation shares: the rows, the claim of a job (``queued → running``,
atomically, so a job runs once even when its message is delivered twice) and
``execute(job_id)``, which runs one claimed job to its end and records how it
ended. Two implementations:

- ``JobQueue`` (the embedded default of ``slcapture serve``): one worker
  thread in the server process runs the jobs in submission order.
- ``slcapture.service.broker.DramatiqQueue``: ``submit`` sends a message to
  Dramatiq on Redis; ``slcapture worker`` processes on any machine that
  shares the database and the data store execute the jobs, with time limits
  and retries with backoff for transient failures (``TransientError``).

Restart recovery (``recover()``, run once at start-up): a job left ``running``
is queued again if its kind is resumable (it is re-run from its params, at
most ``max_attempts`` times), otherwise it is marked ``failed`` with
"server restarted while running". Nothing is lost.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta

from sqlalchemy import func, select, update

from slcapture.service.db import Database, JobRow, new_id, utcnow

__all__ = [
    "FINISHED_STATES",
    "JobCancelled",
    "JobContext",
    "JobFailed",
    "JobKind",
    "JobQueue",
    "TaskQueue",
    "TransientError",
]

log = logging.getLogger(__name__)
FINISHED_STATES = ("done", "failed", "cancelled")


class JobCancelled(Exception):
    """Raised inside a job by ``JobContext`` when a cancellation was requested."""


class JobFailed(Exception):
    """A job's own way to fail with a message a person can act on."""


class TransientError(Exception):
    """A failure that may pass (a database or broker connection lost, a job held by a worker
    that may have died): a broker queue retries the job with backoff; nothing else is
    retried."""


@dataclass(frozen=True)
class JobKind:
    """What a job of one kind runs: ``run(ctx) -> result dict``; ``resumable`` if re-runnable
    after a restart; ``time_limit_s``: a broker worker stops it after this long."""

    run: Callable[[JobContext], dict]
    resumable: bool = False
    time_limit_s: float = 600.0


class JobContext:
    """Handed to a running job: its id, params, progress reporting and the cancel check."""

    def __init__(self, queue: TaskQueue, job_id: str, params: dict) -> None:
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


class TaskQueue:
    """Jobs in the database; subclasses say how a submitted job reaches a worker
    (``_dispatch``) and run the workers."""

    #: whether jobs run in other processes (the API then waits for CPU-heavy requests' jobs)
    remote = False

    def __init__(self, db: Database, kinds: dict[str, JobKind], max_attempts: int = 3,
                 stale_after_s: float = 60.0) -> None:
        self.db = db
        self.kinds = dict(kinds)
        self.max_attempts = max_attempts
        #: a ``running`` job whose row has not moved for this long may be taken over
        #: (its worker died and the broker delivered the job again)
        self.stale_after_s = stale_after_s
        #: ``(kind, final state, seconds)`` of each job this process ran (metrics)
        self.on_finished: Callable[[str, str, float], None] | None = None

    # -- the interface -----------------------------------------------------------------
    def submit(self, kind: str, params: dict) -> JobRow:
        """Store a queued job and hand it to the workers."""
        if kind not in self.kinds:
            raise ValueError(f"unknown job kind {kind!r}; known: {', '.join(sorted(self.kinds))}")
        from slcapture.service.observe import REQUEST_ID

        rid = REQUEST_ID.get()  # the submitting request's id, for the job's log lines
        row = JobRow(id=new_id("job"), kind=kind, state="queued", progress=0.0, stage="queued",
                     params=params if rid is None else {**params, "_request_id": rid})
        with self.db.session() as s:
            s.add(row)
        self._dispatch(row)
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

    def wait(self, job_id: str, timeout_s: float, poll_s: float = 0.02) -> JobRow:
        """The job's row once it has finished; ``TimeoutError`` after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            row = self.get(job_id)
            if row is not None and row.state in FINISHED_STATES:
                return row
            if time.monotonic() >= deadline:
                raise TimeoutError(f"job {job_id} did not finish within {timeout_s:g} s")
            time.sleep(poll_s)
            poll_s = min(poll_s * 1.5, 0.2)

    def depth(self) -> dict[str, int]:
        """How many jobs are ``queued`` and ``running`` now."""
        with self.db.session() as s:
            rows = s.execute(select(JobRow.state, func.count()).where(
                JobRow.state.in_(("queued", "running"))).group_by(JobRow.state)).all()
        out = {"queued": 0, "running": 0}
        out.update({state: n for state, n in rows})
        return out

    def recover(self) -> list[str]:
        """Deal with jobs a previous server left ``running``; returns the ids it touched."""
        touched = []
        requeued = []
        with self.db.session() as s:
            for row in s.scalars(select(JobRow).where(JobRow.state == "running")):
                kind = self.kinds.get(row.kind)
                touched.append(row.id)
                row.updated_at = utcnow()
                if row.cancel_requested:
                    row.state, row.stage = "cancelled", "cancelled (server restarted)"
                elif kind is not None and kind.resumable and row.attempts < self.max_attempts:
                    row.state, row.stage, row.progress = "queued", "resumed after restart", 0.0
                    requeued.append(row)
                else:
                    row.state = "failed"
                    row.error = "server restarted while running"
                    if kind is not None and kind.resumable:
                        row.error += f" (gave up after {row.attempts} attempts)"
        if touched:
            log.info("recovered %d job(s) left running: %s", len(touched), ", ".join(touched))
        for row in requeued:
            self._dispatch(row)
        return touched

    def start(self) -> None:
        """Start this process's workers (none for a broker queue's API side)."""

    def stop(self, timeout_s: float = 10.0) -> bool:
        """Stop this process's workers; ``True`` if they ended within ``timeout_s``."""
        return True

    # -- shared by the implementations ------------------------------------------------
    def _dispatch(self, row: JobRow) -> None:
        raise NotImplementedError  # each implementation says how a job reaches its workers

    def claim(self, job_id: str) -> JobRow | None:
        """Take ``job_id`` to run it: ``queued → running`` (attempts + 1), atomically; or take
        over a ``running`` one whose row has not moved for ``stale_after_s``. ``None`` when it
        is finished; ``TransientError`` when another worker seems to run it, or (a broker
        queue) when this database has no such job."""
        row = self.get(job_id)
        if row is None and self.remote:
            # jobs are never deleted: the message is of another database (a worker set up
            # with the wrong --database); retried, so that the right worker gets it
            raise TransientError(f"no job {job_id} in this worker's database")
        if row is None or row.state in FINISHED_STATES:
            return None
        cond = [JobRow.id == job_id, JobRow.state == row.state]
        if row.state == "running":
            if utcnow() - row.updated_at < timedelta(seconds=self.stale_after_s):
                raise TransientError(f"job {job_id} is running on another worker")
            cond.append(JobRow.updated_at == row.updated_at)
        with self.db.session() as s:
            claimed = s.execute(
                update(JobRow).where(*cond)
                .values(state="running", stage="starting", attempts=JobRow.attempts + 1,
                        updated_at=utcnow())
            ).rowcount
        if claimed != 1:  # another worker claimed it first
            raise TransientError(f"job {job_id} was claimed by another worker")
        return self.get(job_id)

    def finish(self, job_id: str, **values) -> None:
        with self.db.session() as s:
            row = s.get(JobRow, job_id)
            for k, v in values.items():
                setattr(row, k, v)
            row.updated_at = utcnow()

    def execute(self, job_id: str, *, transient: Callable[[BaseException], bool] | None = None,
                timed_out: Callable[[BaseException], bool] | None = None) -> str | None:
        """Claim and run ``job_id`` to its end in this thread, recording the outcome; the
        final state, or ``None`` when there was nothing to run. With ``transient``: an
        exception it accepts puts the job back to ``queued`` and is raised again (for the
        broker to retry), unless ``max_attempts`` are used up (then ``failed``). The job's
        log lines carry its id and the id of the request that submitted it; ``on_finished``
        (if set) hears ``(kind, state, seconds)``."""
        from slcapture.service.observe import JOB_ID, REQUEST_ID

        row = self.claim(job_id)
        if row is None:
            return None
        params = dict(row.params or {})
        tokens = (JOB_ID.set(job_id), REQUEST_ID.set(params.pop("_request_id", None)))
        started = time.perf_counter()
        state = "retried"
        try:
            state = self._run(row, params, transient, timed_out)
            return state
        finally:
            JOB_ID.reset(tokens[0])
            REQUEST_ID.reset(tokens[1])
            if self.on_finished is not None:
                self.on_finished(row.kind, state, time.perf_counter() - started)

    def _run(self, row: JobRow, params: dict, transient, timed_out) -> str:
        from slcapture.service.errors import ApiError

        job_id = row.id
        kind = self.kinds.get(row.kind)
        if kind is None:
            self.finish(job_id, state="failed", error=f"no job kind {row.kind!r} in this worker")
            return "failed"
        ctx = JobContext(self, row.id, params)
        beat = self._heartbeat(job_id) if self.remote else None
        try:
            if row.cancel_requested:
                raise JobCancelled(job_id)
            result = kind.run(ctx)
        except JobCancelled:
            self.finish(job_id, state="cancelled", stage="cancelled")
            return "cancelled"
        except JobFailed as exc:
            self.finish(job_id, state="failed", error=str(exc))
            return "failed"
        except ApiError as exc:  # a refusal (422 no_box …): the waiting request answers it
            self.finish(job_id, state="failed", error=exc.message,
                        result={"api_error": [exc.status, exc.code, exc.message,
                                                  exc.details]})
            return "failed"
        except BaseException as exc:
            if timed_out is not None and timed_out(exc):
                self.finish(job_id, state="failed",
                            error=f"stopped after its time limit of {kind.time_limit_s:g} s")
                return "failed"
            if transient is not None and (isinstance(exc, TransientError) or transient(exc)):
                if row.attempts < self.max_attempts:
                    log.warning("job %s (%s): transient failure, retried: %s", job_id, row.kind,
                                exc)
                    self.finish(job_id, state="queued",
                                stage=f"retry after attempt {row.attempts}: {exc}"[:200])
                    raise
                self.finish(job_id, state="failed",
                            error=f"gave up after {row.attempts} attempts: "
                                  f"{type(exc).__name__}: {exc}")
                return "failed"
            if not isinstance(exc, Exception):
                raise
            # a job's failure must not kill the worker; it is recorded
            log.exception("job %s (%s) failed", job_id, row.kind)
            self.finish(job_id, state="failed", error=f"{type(exc).__name__}: {exc}")
            return "failed"
        finally:
            if beat is not None:
                beat.set()
        self.finish(job_id, state="done", progress=1.0, stage="done", result=result)
        return "done"

    def _heartbeat(self, job_id: str) -> threading.Event:
        """Touch the running job's ``updated_at`` every ``stale_after_s / 4`` until the returned
        event is set: a live job's row never looks stale (``recover`` takes stale ones over)."""
        done = threading.Event()

        def beat() -> None:
            while not done.wait(self.stale_after_s / 4):
                try:
                    with self.db.session() as s:
                        s.execute(update(JobRow).where(JobRow.id == job_id,
                                                       JobRow.state == "running")
                                  .values(updated_at=utcnow()))
                except Exception as exc:  # the next beat tries again
                    log.warning("job %s: heartbeat not written: %s", job_id, exc)

        threading.Thread(target=beat, daemon=True, name=f"slcapture-beat-{job_id}").start()
        return done


class JobQueue(TaskQueue):
    """The embedded queue: one worker thread in this process runs jobs in submission order."""

    def __init__(self, db: Database, kinds: dict[str, JobKind], max_attempts: int = 3) -> None:
        super().__init__(db, kinds, max_attempts)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _dispatch(self, row: JobRow) -> None:
        self._wake.set()

    def _oldest_queued(self) -> str | None:
        with self.db.session() as s:
            return s.scalars(select(JobRow.id).where(JobRow.state == "queued")
                             .order_by(JobRow.created_at).limit(1)).first()

    def run_one(self) -> str | None:
        """Run the oldest queued job to its end in this thread; its id, or ``None`` if none."""
        job_id = self._oldest_queued()
        if job_id is None:
            return None
        try:
            self.execute(job_id)
        except TransientError:  # claimed by someone else meanwhile: nothing to do here
            return None
        return job_id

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
