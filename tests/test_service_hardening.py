"""The service hardened (issue 14): one server per data dir, start-up order, keys, hosts,
PNG bombs, server paths, strict requests and the error-code list."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import pytest

from slcapture.cli import main
from slcapture.service import Settings
from slcapture.service.db import Database, JobRow
from slcapture.service.lock import LOCK_NAME, holder_pid

SERVE_ENV = {"SLCAPTURE_OPEN_DEVICES": "false", "SLCAPTURE_SIM_CALIBRATION": "false",
             "SLCAPTURE_COMPUTE_WORKERS": "0"}


def _serve(data, port: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "slcapture", "serve", "--port", str(port), "--data-dir",
         str(data)], env={**os.environ, **SERVE_ENV},
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -- 1. one server per data dir; the port before jobs and cameras ----------------------------


def test_second_server_on_a_data_dir_exits_2_naming_the_holder(tmp_path):
    data = tmp_path / "d"
    first = _serve(data, _free_port())
    try:
        deadline = time.monotonic() + 60
        while holder_pid(data) != first.pid:
            assert first.poll() is None, first.communicate()
            assert time.monotonic() < deadline, "the first server did not take the lock"
            time.sleep(0.1)
        second = _serve(data, _free_port())
        try:
            _, stderr = second.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            second.kill()
            second.communicate()
            pytest.fail("a second server on the same data dir kept running")
        assert second.returncode == 2, stderr
        assert f"in use by process {first.pid}" in stderr, stderr
        assert first.poll() is None  # the first one runs on
    finally:
        first.terminate()
        first.communicate(timeout=30)
    assert (data / LOCK_NAME).is_file()


def test_port_in_use_exits_before_jobs_resume(tmp_path, monkeypatch, capsys):
    for k, v in SERVE_ENV.items():
        monkeypatch.setenv(k, v)
    data = tmp_path / "d"
    data.mkdir()
    db = Database(Settings(data_dir=data).database_url)
    db.create_all()
    with db.session() as s:
        s.add(JobRow(id="job_0123456789abcdef", kind="calibration_solve", state="running",
                     params={"session_id": "ses_0123456789abcdef"}))
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert main(["serve", "--port", str(port), "--data-dir", str(data)]) == 2
    assert "cannot listen on 127.0.0.1" in capsys.readouterr().err
    row = db.get(JobRow, "job_0123456789abcdef")
    assert (row.state, row.attempts, row.stage) == ("running", 0, "queued")  # untouched
    db.dispose()


def test_lifespan_takes_the_lock(tmp_path):
    from fastapi.testclient import TestClient

    from slcapture.service import create_app
    from slcapture.service.lock import DataDirLocked

    data = tmp_path / "d"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; from slcapture.service.lock import acquire; "
         f"acquire({str(data)!r}); print('held', flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        app = create_app(Settings(data_dir=data, open_devices=False))
        with pytest.raises(DataDirLocked, match=f"process {holder.pid}"), TestClient(app):
            pass
    finally:
        holder.stdin.close()
        holder.wait(30)
    with TestClient(create_app(Settings(data_dir=data, open_devices=False))) as c:
        assert c.get("/v1/health").status_code == 200  # free again once the holder ended
