"""The workbench solve: typed-in planes of the fixture poses, the solve job (core.calibrate),
the calibration it names against the unit's true calibration, activation and a restart."""

from __future__ import annotations

import time

import numpy as np
import pytest
from service_backends import BACKENDS
from test_service_flows import _client
from test_service_helpers import ShotCamera

from drivers.storage import load_calibration, load_recording
from slcapture.service.devices import DeviceManager


def _bench(fixtures_dir):
    """A workbench device showing the fixture calibration recording's poses (``cam.pose``)."""
    rec = load_recording(fixtures_dir / "recordings" / "calibration")
    cam = ShotCamera([rec.load_frame(i) for i in range(8)])
    return DeviceManager.from_cameras({"bench": cam}), cam


def _four_shots(c, cam):
    """A calibration session on the bench with a shot of each of the four poses, its plane
    typed in: ``(session id, the last shot's response)``."""
    sid = c.post("/v1/calibration-sessions", json={"device_id": "bench"}).json()["id"]
    for pose in range(4):
        cam.pose = pose
        plane = cam._frames[2 * pose + 1].reference_plane.to_json()  # the lit shot
        r = c.post(f"/v1/calibration-sessions/{sid}/shots", json={"reference_plane": plane})
        assert r.status_code == 201, r.text
    return sid, r


@pytest.mark.parametrize("backend", BACKENDS)
def test_workbench_solve_activate_and_restart(tmp_path, fixtures_dir, backend):
    """Typed-in planes for the four fixture poses → solve job → calibration near the truth."""
    true = load_calibration(fixtures_dir / "recordings" / "true_calibration")
    devices, cam = _bench(fixtures_dir)
    with _client(tmp_path, devices, backend) as c:
        sid, r = _four_shots(c, cam)
        cov = r.json()["feedback"]["coverage"]
        assert cov["shots"] == 4 and sum(b["shots"] for b in cov["bins"]) == 4
        bad = c.post(f"/v1/calibration-sessions/{sid}/solve", json={"free": []})
        assert bad.status_code == 422
        job = c.post(f"/v1/calibration-sessions/{sid}/solve",
                     json={"center_iterations": 3, "alternation_iterations": 0,
                           "blur_levels_px": [2.0], "stride_px": 4})
        assert job.status_code == 202, job.text
        job_id = job.json()["id"]
        deadline = time.monotonic() + 90
        states = set()
        while time.monotonic() < deadline:
            j = c.get(f"/v1/jobs/{job_id}").json()
            states.add(j["state"])
            if j["state"] in ("done", "failed", "cancelled"):
                break
            time.sleep(0.1)
        assert j["state"] == "done", j
        assert j["progress"] == 1 and j["result"]["shots"] == 4
        cal_id = j["result"]["calibration_id"]
        got = c.get(f"/v1/calibrations/{cal_id}").json()
        assert got["source"] == "session" and got["session_id"] == sid
        centre = np.array(got["quality"]["projector_center_m"])
        assert np.linalg.norm(centre - true.projector_center_c) < 0.002  # 2 mm of the truth
        assert c.put("/v1/devices/bench/calibration",
                     json={"calibration_id": cal_id}).status_code == 200
    with _client(tmp_path, devices, backend) as c:  # finished jobs, calibrations survive a restart
        j2 = c.get(f"/v1/jobs/{job_id}").json()
        assert j2["state"] == "done" and j2["result"] == j["result"]
        assert c.get("/v1/devices").json()[0]["calibration_id"] == cal_id
        # a solve the server was killed in the middle of …
        from slcapture.service.db import JobRow

        with c.app.state.services.db.session() as s:
            row = s.get(JobRow, job_id)
            row.state, row.result, row.progress, row.stage = "running", None, 0.4, "dense"
    with _client(tmp_path, devices, backend) as c:  # … is resumed at the next start and finishes
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            j3 = c.get(f"/v1/jobs/{job_id}").json()
            if j3["state"] in ("done", "failed"):
                break
            time.sleep(0.1)
        assert j3["state"] == "done", j3
        assert j3["result"]["calibration_id"] != cal_id  # a new calibration from the same shots
    devices.close()


def test_solve_cancelled_through_the_api(tmp_path, fixtures_dir, backend):
    """``DELETE /v1/jobs/{id}`` right after the solve was submitted: queued, it is cancelled
    at once; running, at its next progress report; either way nothing is stored."""
    devices, cam = _bench(fixtures_dir)
    with _client(tmp_path, devices, backend) as c:
        sid, _ = _four_shots(c, cam)
        job_id = c.post(f"/v1/calibration-sessions/{sid}/solve",
                        json={"center_iterations": 3, "alternation_iterations": 0,
                              "blur_levels_px": [2.0], "stride_px": 4}).json()["id"]
        r = c.delete(f"/v1/jobs/{job_id}")
        assert r.status_code == 200 and r.json()["state"] in ("queued", "running",
                                                              "cancelled"), r.text
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            j = c.get(f"/v1/jobs/{job_id}").json()
            if j["state"] in ("done", "failed", "cancelled"):
                break
            time.sleep(0.05)
        assert j["state"] == "cancelled", j
        assert j["result"] is None
        assert c.get("/v1/calibrations", params={"source": "session"}).json()["items"] == []
        again = c.delete(f"/v1/jobs/{job_id}")  # a finished job is unchanged
        assert again.status_code == 200 and again.json()["state"] == "cancelled"
    devices.close()
