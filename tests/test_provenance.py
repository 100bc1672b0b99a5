"""Provenance: a measurement stores the camera's serial, the calibration, the recording and
frame(s) (a capture-now frame kept, with a retention), the key that asked, the software
version, σ when the refiner gives one and the checks' verdicts; the overlay shows the box."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_service_helpers import zip_dir
from test_trust import _recording, _station

from drivers.replay import ReplayCamera
from drivers.sim import Simulator
from drivers.storage import save_calibration
from slcapture import __version__
from slcapture.service import compute, workflows
from slcapture.service.app import create_app
from slcapture.service.db import Database
from slcapture.service.devices import DeviceManager
from slcapture.service.security import create_key
from slcapture.service.settings import Settings


@pytest.fixture(scope="module")
def station_rec(tmp_path_factory):
    root = tmp_path_factory.mktemp("prov")
    sim = Simulator(_station(), seed=3)
    frame, cal = sim.render(0), sim.true_calibration()
    rec = _recording(root, "station", frame, cal)
    save_calibration(cal, root / "cal")
    return rec, root / "cal"


def _app(tmp_path, rec, **settings):
    """A keyed server with a replayed station camera; ``(client, devices, key row, header)``."""
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    db = Database(url)
    db.create_all()
    row, key = create_key(db, "operator")
    db.dispose()
    devices = DeviceManager.from_cameras(
        {"cam": ReplayCamera(f"replay://{rec}?loop=1", rec, loop=True)}, rate_hz=10)
    app = create_app(Settings(data_dir=tmp_path / "data", database=url, open_devices=False,
                              require_keys=True, **settings), devices=devices)
    return TestClient(app), devices, row, {"Authorization": f"Bearer {key}"}


def _green_label(png: bytes) -> int:
    """Pure-green pixels of the label's corner (the outlines are (0, 220, 0))."""
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[:30, :400]
    return int(np.count_nonzero((img[..., 1] > 240) & (img[..., 0] < 60) & (img[..., 2] < 60)))


def test_a_measurement_carries_its_provenance(station_rec, tmp_path, monkeypatch):
    rec, cal_dir = station_rec
    c, devices, row, h = _app(tmp_path, rec)
    with c:
        cal_id = c.post("/v1/calibrations", headers=h,
                        files={"file": ("c.zip", zip_dir(cal_dir))}).json()["id"]
        assert c.put("/v1/devices/cam/calibration", headers=h,
                     json={"calibration_id": cal_id}).status_code == 200
        rec_id = c.post("/v1/recordings", headers=h,
                        files={"file": ("r.zip", zip_dir(rec))}).json()["id"]
        # from a stored recording
        m = c.post("/v1/dimensioning", headers=h,
                   json={"recording_id": rec_id, "calibration_id": cal_id}).json()
        got = c.get(f"/v1/measurements/{m['id']}", headers=h).json()
        p = got["provenance"]
        assert p["device"] == {"id": None, "vendor": "Orbbec (simulated)", "model": "Astra",
                               "serial": "SIM-ASTRA-41"}
        assert (p["calibration_id"], p["recording_id"], p["frames"]) == (cal_id, rec_id, [0])
        assert p["key_id"] == row.id and p["software_version"] == __version__
        assert p["checks"] and all(v["passed"] for v in p["checks"])
        # the refiner's σ, kept with the measurement (sizes in the box's own order)
        assert p["sigma"] == got["sigma"] and set(got["sigma"]) == {"size_m", "center_m"}
        assert len(got["sigma_m"]) == 3 and all(0 < v < 0.01 for v in got["sigma_m"])
        png = c.get(got["overlay_url"], headers=h).content
        assert _green_label(png) > 50  # "324 x 264 x 100 mm" written on it
        # capture now: the frame is kept as a recording of the device's serial
        m = c.post("/v1/dimensioning", headers=h, json={"device_id": "cam"}).json()
        p = c.get(f"/v1/measurements/{m['id']}", headers=h).json()["provenance"]
        assert p["device"]["id"] == "cam" and p["device"]["serial"] == "SIM-ASTRA-41"
        kept = c.get(f"/v1/recordings/{p['recording_id']}", headers=h)
        assert kept.status_code == 200 and kept.json()["source"] == "measurement"
        assert p["frames"] == [0]
        # past its retention the frame goes; the measurement and its provenance stay
        assert workflows.prune_measurement_frames(c.app.state.services, 0.0) == 1
        assert c.get(f"/v1/recordings/{p['recording_id']}", headers=h).status_code == 404
        assert c.get(f"/v1/measurements/{m['id']}", headers=h).json()["provenance"] == p

        # σ, when the refinement has one, is stored and drawn: the label with "± σ" holds
        # more text than the same measurement's label without a σ
        real = compute.refine

        def refine_with(sigma):
            def refine(*args, **kw):
                res = real(*args, **kw)
                return SimpleNamespace(**{f: getattr(res, f) for f in res.__dataclass_fields__}
                                       | {"sigma": sigma})
            return refine

        labels = {}
        for name, sigma in (("without", None), ("with", {"size_m": [0.0011, 0.0012, 0.0009]})):
            monkeypatch.setattr(compute, "refine", refine_with(sigma))
            m = c.post("/v1/dimensioning", headers=h,
                       json={"recording_id": rec_id, "calibration_id": cal_id}).json()
            got = c.get(f"/v1/measurements/{m['id']}", headers=h).json()
            labels[name] = _green_label(c.get(got["overlay_url"], headers=h).content)
        assert got["sigma"] == got["provenance"]["sigma"] == {"size_m": [0.0011, 0.0012,
                                                                         0.0009]}
        assert labels["with"] > labels["without"] + 50, labels
    devices.close()


def test_capture_frames_are_not_kept_with_no_retention(station_rec, tmp_path):
    rec, cal_dir = station_rec
    c, devices, _, h = _app(tmp_path, rec, measurement_frames_days=0)
    with c:
        cal_id = c.post("/v1/calibrations", headers=h,
                        files={"file": ("c.zip", zip_dir(cal_dir))}).json()["id"]
        m = c.post("/v1/dimensioning", headers=h,
                   json={"device_id": "cam", "calibration_id": cal_id}).json()
        p = m["provenance"]
        assert p["recording_id"] is None and p["frames"] == []
        assert c.get("/v1/recordings", headers=h,
                     params={"source": "measurement"}).json()["items"] == []
    devices.close()
