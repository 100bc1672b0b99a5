"""The task queue on Dramatiq: a ``StubBroker`` and a real ``Worker`` (the real message path,
no server) — retries of transient failures only, time limits, cancellation, a message
delivered twice running its job once, and a stored measurement never measured again."""

from __future__ import annotations

import threading
import time

import pytest
from dramatiq.brokers.stub import StubBroker
from service_backends import service_client
from sqlalchemy import func, select
from test_service_flows import _upload, box_data  # noqa: F401 (a fixture)

from slcapture.service.broker import DramatiqQueue, serve_broker
from slcapture.service.db import Database, JobRow, MeasurementRow
from slcapture.service.jobs import JobFailed, JobKind, TransientError
from slcapture.service.tidy import tidy


@pytest.fixture
def stub_queue(tmp_path):
    """``make(kinds, max_attempts=3)`` → (api queue, worker queue) on one StubBroker and one
    SQLite database, a Dramatiq Worker (2 threads) running the worker side."""
    made = []

    def make(kinds, max_attempts=3):
        broker = StubBroker()
        db = Database(f"sqlite:///{tmp_path / 'q.db'}")
        db.create_all()
        api = DramatiqQueue(db, kinds, broker, max_attempts=max_attempts)
        work = DramatiqQueue(db, kinds, broker, max_attempts=max_attempts)
        worker = serve_broker(work, threads=2)
        made.append((worker, work, db))
        return api, work

    yield make
    for worker, work, db in made:
        worker.stop(timeout=5000)
        work.unserve()
        db.dispose()


def _wait(q, job_id, timeout_s=20):
    return q.wait(job_id, timeout_s)


def test_job_runs_with_progress_on_the_worker(stub_queue):
    seen = []

    def ok(ctx):
        ctx.progress(0.5, "half way")
        seen.append(ctx.job_id)
        return {"x": ctx.params["x"] * 2}

    api, _ = stub_queue({"ok": JobKind(ok)})
    job = api.submit("ok", {"x": 21})
    row = _wait(api, job.id)
    assert (row.state, row.result, row.progress, row.attempts) == ("done", {"x": 42}, 1, 1)
    assert seen == [job.id]
    assert api.depth() == {"queued": 0, "running": 0}


def test_transient_failures_are_retried_with_backoff_others_are_not(stub_queue):
    calls = {"flaky": 0, "broken": 0, "refused": 0, "hopeless": 0}
    times = []

    def flaky(ctx):
        calls["flaky"] += 1
        times.append(time.monotonic())
        if calls["flaky"] < 3:
            raise TransientError("database connection lost")
        return {"after": calls["flaky"]}

    def broken(ctx):
        calls["broken"] += 1
        raise ValueError("a bug")

    def refused(ctx):
        calls["refused"] += 1
        raise JobFailed("the shots are too few")

    def hopeless(ctx):
        calls["hopeless"] += 1
        raise TransientError("the broker is gone")

    api, _ = stub_queue({"flaky": JobKind(flaky), "broken": JobKind(broken),
                         "refused": JobKind(refused), "hopeless": JobKind(hopeless)})
    ids = {k: api.submit(k, {}).id for k in calls}
    rows = {k: _wait(api, i) for k, i in ids.items()}
    assert (rows["flaky"].state, rows["flaky"].result, rows["flaky"].attempts) == (
        "done", {"after": 3}, 3)
    # Dramatiq's first backoff is min_backoff 500 ms, half of it jitter: 250-500 ms
    assert times[1] - times[0] >= 0.24
    assert rows["broken"].state == "failed" and "ValueError: a bug" in rows["broken"].error
    assert rows["refused"].state == "failed" and rows["refused"].error == "the shots are too few"
    assert calls["broken"] == 1 and calls["refused"] == 1  # not retried
    assert rows["hopeless"].state == "failed" and calls["hopeless"] == 3
    assert "gave up after 3 attempts" in rows["hopeless"].error


def test_time_limit_stops_a_job(stub_queue):
    def endless(ctx):
        while True:
            time.sleep(0.01)

    api, _ = stub_queue({"endless": JobKind(endless, time_limit_s=0.2)})
    t0 = time.monotonic()
    row = _wait(api, api.submit("endless", {}).id)
    assert row.state == "failed" and "time limit of 0.2 s" in row.error
    assert time.monotonic() - t0 < 5


def test_cancel_queued_and_running(stub_queue):
    started, release = threading.Event(), threading.Event()

    def slow(ctx):
        started.set()
        for i in range(200):
            ctx.progress(i / 200, f"step {i}")
            release.wait(0.02)
        return {}

    api, work = stub_queue({"slow": JobKind(slow)})
    running = api.submit("slow", {})
    assert started.wait(10)
    api.cancel(running.id)
    row = _wait(api, running.id)
    assert row.state == "cancelled" and row.progress < 1
    # a job cancelled while it waits in the broker never runs
    started.clear()
    work.unserve()
    queued = api.submit("slow", {})
    assert api.cancel(queued.id).state == "cancelled"
    work.serve()
    api._dispatch(api.get(queued.id))  # its message arrives after all
    time.sleep(0.5)
    assert not started.is_set() and api.get(queued.id).state == "cancelled"


def test_a_message_delivered_twice_runs_the_job_once(stub_queue):
    runs = []
    gate = threading.Event()

    def once(ctx):
        runs.append(ctx.job_id)
        gate.wait(1.0)
        return {"n": len(runs)}

    api, _ = stub_queue({"once": JobKind(once)})
    job = api.submit("once", {})
    api._dispatch(api.get(job.id))  # the same job's message again (a redelivery)
    gate.set()
    row = _wait(api, job.id)
    time.sleep(1.0)  # the duplicate is retried while the first runs, then finds it done
    assert row.state == "done" and runs == [job.id]


def test_recover_takes_over_stale_jobs_only(tmp_path):
    """The leader's pass: a job queued long ago whose message was lost (a replica died
    between storing and sending it) is sent again; a job left running by a dead worker (its
    row stopped moving) is resumed; a running job whose row moves is left alone."""
    from datetime import timedelta

    from slcapture.service.db import utcnow

    broker = StubBroker()
    db = Database(f"sqlite:///{tmp_path / 'q.db'}")
    db.create_all()
    kinds = {"echo": JobKind(lambda ctx: {"echo": ctx.params}, resumable=True)}
    api = DramatiqQueue(db, kinds, broker, stale_after_s=30)
    job = api.submit("echo", {"a": 1})
    broker.flush_all()  # the message is lost
    old = utcnow() - timedelta(minutes=5)
    with db.session() as s:
        s.get(JobRow, job.id).updated_at = old
        s.add(JobRow(id="job_00000000000000aa", kind="echo", state="running", params={"b": 2},
                     attempts=1, updated_at=old))
        s.add(JobRow(id="job_00000000000000bb", kind="echo", state="running", params={},
                     attempts=1, updated_at=utcnow()))
    assert sorted(api.recover()) == sorted([job.id, "job_00000000000000aa"])
    assert api.recover() == []  # touched: not stale any more
    work = DramatiqQueue(db, kinds, broker)
    worker = serve_broker(work, threads=1)
    try:
        assert work.wait(job.id, 20).result == {"echo": {"a": 1}}
        assert work.wait("job_00000000000000aa", 20).result == {"echo": {"b": 2}}
        assert api.get("job_00000000000000bb").state == "running"
    finally:
        worker.stop()
        work.unserve()
        db.dispose()


def test_leader_lease_one_holder_takes_over_after_expiry(tmp_path):
    """Two replicas: one holds the lease and runs the duty; the other takes over only after
    the holder stopped renewing (ttl), and runs the duty then."""
    from slcapture.service.lease import Leader, Lease

    db = Database(f"sqlite:///{tmp_path / 'l.db'}")
    db.create_all()
    duties = []
    a = Leader(Lease(db, "recovery", "replica-a", ttl_s=0.6), lambda: duties.append("a"))
    b = Leader(Lease(db, "recovery", "replica-b", ttl_s=0.6), lambda: duties.append("b"))
    assert a.turn() and not b.turn() and a.turn()
    assert duties == ["a", "a"] and a.lease.holder_now() == "replica-a"
    time.sleep(0.3)
    assert not b.turn()  # a renewed 0.3 s ago: still a's
    time.sleep(0.7)  # a stopped renewing (died): its lease expired
    assert b.turn() and not a.turn()
    assert duties[-1] == "b" and b.terms == 1 and not a.leading
    b.stop()  # a clean stop gives the lease up at once
    assert a.lease.holder_now() is None and a.turn()
    db.dispose()


def test_stored_measurement_is_not_measured_again(tmp_path, box_data):  # noqa: F811
    """A dimension job whose measurement was stored (its worker died before acknowledging):
    delivered again, it answers with the stored measurement and measures nothing."""
    with service_client(tmp_path, "stub") as c:
        rec_id, cal_id = _upload(c, box_data)
        body = {"recording_id": rec_id, "frame": 0, "calibration_id": cal_id}
        m = c.post("/v1/dimensioning", json=body)
        assert m.status_code == 200, m.text
        services = c.app.state.services
        row = services.db.scalars(select(JobRow).where(JobRow.kind == "dimension"))[0]
        assert row.state == "done" and row.result["id"] == m.json()["id"]
        with services.db.session() as s:  # as a worker killed after storing leaves it
            r = s.get(JobRow, row.id)
            r.state, r.result = "queued", None
        from slcapture.service import compute

        def no_measuring(*a, **k):
            raise AssertionError("measured again")

        orig = compute.Compute.measure_box
        compute.Compute.measure_box = no_measuring
        try:
            services.jobs._dispatch(services.jobs.get(row.id))
            again = services.jobs.wait(row.id, 20)
        finally:
            compute.Compute.measure_box = orig
        def set_fields(d):  # the response model adds nulls for the fields not set
            return {k: v for k, v in d.items() if v is not None}

        assert again.state == "done"
        assert set_fields(tidy(again.result)) == set_fields(m.json())
        with services.db.session() as s:
            assert s.scalar(select(func.count()).select_from(MeasurementRow)) == 1


def test_a_worker_on_another_database_does_not_swallow_the_message(tmp_path):
    """A worker set up with the wrong --database finds no such job: a transient failure (the
    message is retried for the right worker), never "nothing to do" (acknowledged, lost);
    the in-process queue, which has no other worker, finds nothing to do."""
    from slcapture.service.jobs import JobQueue

    kinds = {"echo": JobKind(lambda ctx: {"ran": True})}
    right = Database(f"sqlite:///{tmp_path / 'right.db'}")
    wrong = Database(f"sqlite:///{tmp_path / 'wrong.db'}")
    for db in (right, wrong):
        db.create_all()
    broker = StubBroker()
    try:
        job = DramatiqQueue(right, kinds, broker).submit("echo", {})
        with pytest.raises(TransientError, match=r"no job .* in this worker's database"):
            DramatiqQueue(wrong, kinds, broker).execute(job.id)
        assert JobQueue(wrong, kinds).claim(job.id) is None
        assert DramatiqQueue(right, kinds, broker).execute(job.id) == "done"
    finally:
        right.dispose()
        wrong.dispose()
