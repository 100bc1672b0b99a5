"""``slcapture worker`` (and ``serve --broker``): bad input is a clear exit 2, never a
traceback; a worker on Redis runs a job end to end (integration)."""

from __future__ import annotations

import contextlib

import pytest
from service_backends import (
    REDIS_URL,
    fresh_pg_database,
    servers_or_skip,
    stop_process,
    worker_process,
)

from slcapture.cli import main


@pytest.mark.parametrize("argv, words", [
    (["worker", "--threads", "0"], "--threads must be at least 1"),
    (["worker"], "needs a broker: give --broker redis://"),
    (["worker", "--broker", "http://127.0.0.1:6379"], "invalid setting broker"),
    (["worker", "--broker", "redis://127.0.0.1:1/0"], "cannot reach the broker"),
    (["serve", "--broker", "amqp://127.0.0.1"], "is not a Redis URL"),
    (["worker", "--broker", "redis://127.0.0.1:1/0", "--log-format", "xml"], "invalid choice"),
])
def test_bad_worker_input_exits_2_naming_it(argv, words, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("SLCAPTURE_BROKER", raising=False)
    with pytest.raises(SystemExit) if "xml" in argv else contextlib.nullcontext():
        code = main([*argv, "--data-dir", str(tmp_path / "d")])
        assert code == 2
    err = capsys.readouterr().err
    assert words in err, err
    assert "Traceback" not in err


@pytest.mark.integration
def test_worker_process_runs_jobs_from_redis_and_stops_on_sigterm(tmp_path):
    """A job submitted to Redis by an API-side queue is run by a `slcapture worker` process
    (PostgreSQL as the database); SIGTERM stops the worker cleanly (exit 0)."""
    servers_or_skip()
    from slcapture.service import Settings
    from slcapture.service.app import Services

    database = fresh_pg_database()
    data = tmp_path / "data"
    data.mkdir()
    api = Services(Settings(data_dir=data, database=database, broker=REDIS_URL))
    proc = worker_process(data, database)
    try:
        job = api.jobs.submit("calibration_solve", {"session_id": "ses_0000000000000000"})
        row = api.jobs.wait(job.id, 60)
        # run by the worker: the session does not exist, and the job says so
        assert row.state == "failed" and row.attempts == 1, row.error
        assert "ses_0000000000000000" in row.error
    finally:
        stop_process(proc)
        api.close()
    assert proc.returncode == 0
