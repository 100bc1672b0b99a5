"""POST /v1/dimensioning: σ per dimension, several frames of one measurement, and a station
refusing a box whose σ is above its share of the division (uncertainty_too_high)."""

from __future__ import annotations

import numpy as np
import pytest
from test_service_flows import BOX_TRUTH_SIZE_M, _client, _upload, box_data  # noqa: F401


def test_sigma_frames_and_uncertainty_refusal(tmp_path, box_data, backend):  # noqa: F811
    with _client(tmp_path, backend=backend) as c:
        rec_id, cal_id = _upload(c, box_data)
        body = {"recording_id": rec_id, "frame": 0, "calibration_id": cal_id}
        one = c.post("/v1/dimensioning", json=body)
        assert one.status_code == 200, one.text
        m1 = one.json()
        s1 = np.array(m1["sigma_m"])
        assert m1["frames"] == 1 and s1.shape == (3,) and np.all(s1 > 0)
        # against the simulator's truth: each dimension within 4σ, and σ not absurd
        err = np.abs(np.array(m1["size_m"]) - BOX_TRUTH_SIZE_M)
        assert np.all(err <= 4 * s1 + 2e-4), (err, s1)
        assert np.all(s1 < 0.005)
        # both frames of the recording: one joint refinement, a σ no larger
        two = c.post("/v1/dimensioning", json=body | {"frames": 2})
        assert two.status_code == 200, two.text
        m2 = two.json()
        assert m2["frames"] == 2
        assert np.sum(m2["sigma_m"]) <= 1.05 * np.sum(s1)
        assert np.abs(np.array(m2["size_m"]) - BOX_TRUTH_SIZE_M).sum() < 0.03
        # frames beyond the recording, and too many
        r = c.post("/v1/dimensioning", json=body | {"frames": 3})
        assert r.status_code == 422 and "frames 0…2" in r.json()["error"]["message"], r.text
        r = c.post("/v1/dimensioning", json=body | {"frames": 17})
        assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_request"
        # a station whose limit the box's σ exceeds refuses it, and stores nothing
        n_before = len(c.get("/v1/measurements").json()["items"])
        assert c.put("/v1/stations/tight", json={"division_m": 0.005,
                                                 "sigma_share": 0.01}).status_code == 201
        r = c.post("/v1/dimensioning", json=body | {"station_id": "tight"})
        assert r.status_code == 422, r.text
        err = r.json()["error"]
        assert err["code"] == "uncertainty_too_high" and "0.05 mm" in err["message"]
        assert len(c.get("/v1/measurements").json()["items"]) == n_before
        # the default share (0.5 of 5 mm) lets it through
        assert c.put("/v1/stations/easy", json={}).status_code == 201
        r = c.post("/v1/dimensioning", json=body | {"station_id": "easy"})
        assert r.status_code == 200, r.text
        assert c.get("/v1/stations/tight").json()["sigma_share"] == 0.01


def test_frames_captured_from_a_device(tmp_path, box_data, backend):  # noqa: F811
    """``"frames": 2`` with a device: two captures, one after the other, one measurement."""
    from drivers.replay import ReplayCamera
    from slcapture.service.devices import DeviceManager

    cam = ReplayCamera(f"replay://{box_data['rec']}?loop=1", box_data["rec"], loop=True)
    devices = DeviceManager.from_cameras({"dev0": cam}, rate_hz=20)
    with _client(tmp_path, devices, backend) as c:
        _, cal_id = _upload(c, box_data)
        assert c.put("/v1/devices/dev0/calibration",
                     json={"calibration_id": cal_id}).status_code == 200
        r = c.post("/v1/dimensioning", json={"device_id": "dev0", "frames": 2})
        assert r.status_code == 200, r.text
        m = r.json()
        assert m["frames"] == 2 and len(m["sigma_m"]) == 3
        assert np.abs(np.array(m["size_m"]) - BOX_TRUTH_SIZE_M).sum() < 0.03
    devices.close()


# not redis-pg: the patch reaches only this process (stub's worker threads), not a worker's
@pytest.mark.parametrize("backend", ["embedded", "stub"])
def test_station_refuses_a_box_without_sigma(tmp_path, box_data, monkeypatch,  # noqa: F811
                                             backend):
    """A refinement whose σ could not be evaluated: no sigma_m, and a station refuses it."""
    from dataclasses import replace

    from slcapture.service import compute

    real = compute.refine
    monkeypatch.setattr(compute, "refine",
                        lambda *a, **k: replace(real(*a, **k), uncertainty=None))
    with _client(tmp_path, backend=backend) as c:
        rec_id, cal_id = _upload(c, box_data)
        body = {"recording_id": rec_id, "frame": 0, "calibration_id": cal_id}
        r = c.post("/v1/dimensioning", json=body)
        assert r.status_code == 200 and r.json()["sigma_m"] is None, r.text
        assert c.put("/v1/stations/s1", json={}).status_code == 201
        r = c.post("/v1/dimensioning", json=body | {"station_id": "s1"})
        assert r.status_code == 422, r.text
        assert r.json()["error"]["code"] == "uncertainty_too_high"
        assert "could not be evaluated" in r.json()["error"]["message"]
