"""Verification against a reference box (``core.verify``, ``slcapture verify``,
``POST /v1/stations/{id}/verify``): the rule on synthetic sizes, and the division a simulated
station meets, from its own measured errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_service_helpers import zip_dir
from test_trust import _station

from core.verify import DIVISIONS_M, verify_reference
from drivers.recorder import RecordingWriter
from drivers.sim import Simulator
from drivers.storage import save_calibration
from slcapture.cli import main
from slcapture.service.app import create_app
from slcapture.service.devices import DeviceManager
from slcapture.service.settings import Settings

REF = (0.300, 0.200, 0.100)


def _sizes(errors_mm):
    return [[r + e / 1e3 for r, e in zip(REF, err, strict=True)] for err in errors_mm]


@pytest.mark.parametrize(("errors_mm", "division_mm"), [
    ([(0.8, -0.6, 0.4), (0.2, 0.3, -0.9), (-0.4, 0.1, 0.0)], 2),
    # 303.4 mm shows as 304 at d = 2 (4 mm off), as 305 at d = 5 (5 mm: within 1 d)
    ([(3.4, 0.0, 0.0), (0.0, 0.0, 0.0)], 5),
    ([(0.0, 0.0, 12.0), (0.0, 0.0, 0.0)], 10),  # 112 → 110 at d = 10, 120 at d = 20
    ([(0.0, 0.0, 31.0)], None),
])
def test_the_rule(errors_mm, division_mm):
    v = verify_reference(_sizes(errors_mm), REF)
    assert v.division_m == (None if division_mm is None else division_mm / 1e3)
    err = np.array(errors_mm) / 1e3
    assert np.allclose(v.error_m, err.mean(axis=0)) and np.allclose(v.max_error_m,
                                                                    np.abs(err).max(axis=0))
    if len(err) > 1:
        assert np.allclose(v.repeatability_m, err.std(axis=0, ddof=1))
    json.dumps(v.to_json())


def test_repeatability_refusals_and_bad_input():
    # each within ±1 d of the reference at d = 2 mm but spread over 2 divisions (298 and 302)
    assert verify_reference(_sizes([(-1.9, 0, 0), (1.9, 0, 0)]), REF).division_m == 0.005
    assert verify_reference(_sizes([(0, 0, 0)]), REF, refused=1).division_m is None
    assert verify_reference(_sizes([(0, 0, 0)]), (0.2, 0.3, 0.1)).division_m == 0.002
    none = verify_reference([], REF, refused=2).to_json()
    assert none["division_m"] is None and none["error_m"] == [None] * 3
    with pytest.raises(ValueError, match="reference_m"):
        verify_reference(_sizes([(0, 0, 0)]), (0.3, -0.2, 0.1))
    with pytest.raises(ValueError, match="no measurement"):
        verify_reference([], REF)


def _independent_division(sizes, reference):
    """The rule written out again: indications rounded to d within ±d, spread ≤ d."""
    s = np.array(sizes)
    s[:, :2] = np.sort(s[:, :2], axis=1)[:, ::-1]
    ref = np.array([max(reference[:2]), min(reference[:2]), reference[2]])
    for d in sorted(DIVISIONS_M):
        shown = np.round(s / d) * d
        if (np.abs(shown - ref).max() <= d + 1e-9 and np.ptp(shown, axis=0).max()
                <= d + 1e-9):
            return d
    return None


@pytest.fixture(scope="module")
def reference_station(tmp_path_factory):
    """Four frames of a simulated station (unit 41, the floor 1.5 m below) with a reference
    box of 324 × 264 × 100 mm, and the unit's calibration."""
    root = tmp_path_factory.mktemp("verify")
    sim = Simulator(_station(), seed=7)
    cal = sim.true_calibration()
    rec = root / "ref"
    with RecordingWriter(rec, device=sim.device_info(), camera=cal.camera,
                         depth_unit_m=0.001) as w:
        for i in range(4):
            w.add(sim.render(i))
    save_calibration(cal, root / "cal")
    return rec, root / "cal"


def test_verify_on_a_simulated_station(reference_station, tmp_path, capsys):
    rec, cal_dir = reference_station
    truth = (0.324, 0.264, 0.10)
    argv = ["verify", str(rec), "--calibration", str(cal_dir / "calibration.json"),
            "--reference", ",".join(str(v) for v in truth)]
    assert main([*argv, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n"] == out["measured"] == 4 and out["refused"] == 0
    sizes = np.array(out["sizes_m"])
    # real measurements of the box: within 5 mm of the simulator's truth, not all equal
    assert np.abs(sizes - np.array(truth)).max() < 0.005 and np.ptp(sizes, axis=0).max() > 0
    assert np.allclose(out["max_error_m"], np.abs(sizes - truth).max(axis=0))
    assert out["division_m"] is not None
    assert out["division_m"] == _independent_division(out["sizes_m"], truth)
    # a reference 8 mm longer than the box: the same errors + 8 mm, a coarser division
    longer = (truth[0] + 0.008, truth[1], truth[2])
    argv[-1] = ",".join(str(v) for v in longer)
    assert main([*argv, "--json"]) == 0
    off = json.loads(capsys.readouterr().out)
    assert off["division_m"] == _independent_division(off["sizes_m"], longer)
    assert off["division_m"] is None or off["division_m"] > out["division_m"]
    assert main([*argv[:-1], "0.3,0.2"]) == 2
    assert "--reference expects three lengths" in capsys.readouterr().err
    assert main(argv) == 0  # the text report
    assert "division met:" in capsys.readouterr().out

    # the API: the same figures, stored and listed per station
    settings = Settings(data_dir=tmp_path / "data", open_devices=False)
    with TestClient(create_app(settings, devices=DeviceManager([]))) as c:
        cal_id = c.post("/v1/calibrations",
                        files={"file": ("c.zip", zip_dir(cal_dir))}).json()["id"]
        rec_id = c.post("/v1/recordings", files={"file": ("r.zip", zip_dir(rec))}).json()["id"]
        body = {"reference_m": list(truth), "recording_id": rec_id, "calibration_id": cal_id}
        assert c.post("/v1/stations/st1/verify", json=body).status_code == 404
        assert c.put("/v1/stations/st1", json={}).status_code == 201
        r = c.post("/v1/stations/st1/verify", json=body)
        assert r.status_code == 200, r.text
        v = r.json()
        assert np.allclose(v["sizes_m"], out["sizes_m"], atol=1e-9)
        assert v["division_m"] == out["division_m"]
        assert v["provenance"]["recording_id"] == rec_id
        assert c.post("/v1/stations/st1/verify",
                      json=body | {"reference_m": [0.3, 0.2, -1]}).status_code == 422
        listed = c.get("/v1/stations/st1/verifications").json()["items"]
        assert [x["id"] for x in listed] == [v["id"]]
