"""Calibrations belong to a camera: the serial (and intrinsics) a calibration was solved from,
refusals of another camera's calibration (CLI exit 2, API 409) unless forced, activations
keyed by serial with a history."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
from fastapi.testclient import TestClient
from test_service import small_calibration
from test_service_helpers import SMALL_CAMERA, FakeCamera, zip_dir

from core.formats import FormatError, calibration_from_dict, calibration_to_dict
from core.trust import FOCAL_TOLERANCE_REL, PRINCIPAL_TOLERANCE_PX, calibration_problem
from drivers.base import DeviceInfo
from drivers.storage import load_calibration, load_recording, save_calibration
from slcapture.cli import main
from slcapture.service.app import create_app
from slcapture.service.devices import DeviceManager
from slcapture.service.settings import Settings


def test_the_device_round_trips_and_old_files_load():
    cal = replace(small_calibration(), device={"vendor": "V", "model": "M", "serial": "S1"})
    d = calibration_to_dict(cal)
    assert d["device"] == {"vendor": "V", "model": "M", "serial": "S1"}
    assert calibration_from_dict(d, cal.pattern).device == cal.device
    old = {k: v for k, v in d.items() if k != "device"}  # a file from before
    assert calibration_from_dict(old, cal.pattern).device == {}
    assert "device" not in calibration_to_dict(small_calibration())
    with pytest.raises(FormatError, match=r"device\.serial: expected a string"):
        calibration_from_dict({**d, "device": {"serial": 7}}, cal.pattern)


def test_calibration_problem():
    cam = SMALL_CAMERA
    assert calibration_problem({"serial": "A"}, cam, {"serial": "A"}, cam) is None
    assert "serial 'A'" in calibration_problem({"serial": "A"}, cam, {"serial": "B"}, cam)
    assert calibration_problem({}, cam, {"serial": "B"}, cam) is None  # an old file
    fx = replace(cam, fx=cam.fx * (1 + 1.5 * FOCAL_TOLERANCE_REL))
    assert "fx" in calibration_problem({}, fx, {"serial": "B"}, cam)
    ok = replace(cam, fx=cam.fx * (1 + 0.5 * FOCAL_TOLERANCE_REL),
                 cy=cam.cy + 0.5 * PRINCIPAL_TOLERANCE_PX)
    assert calibration_problem({}, ok, {}, cam) is None
    cx = replace(cam, cx=cam.cx + 1.5 * PRINCIPAL_TOLERANCE_PX)
    assert "cx" in calibration_problem({"serial": "A"}, cx, {"serial": "A"}, cam)


@pytest.fixture(scope="module")
def two_units(tmp_path_factory):
    """Two simulated Astra units (seeds 1 and 2) before a wall: recording + calibration each."""
    root = tmp_path_factory.mktemp("units")
    out = {}
    from conftest import SCENES

    doc = json.loads((SCENES / "white_wall_1.2m.json").read_text())
    for seed in (1, 2):
        doc["unit"] = {**doc.get("unit", {}), "seed": seed}
        scene = root / f"wall{seed}.json"
        scene.write_text(json.dumps(doc))
        rec, cal = root / f"rec{seed}", root / f"cal{seed}"
        assert main(["simulate", str(scene), "--out", str(rec), "--frames", "1",
                     "--export-calibration", str(cal)]) == 0
        out[seed] = (rec, cal / "calibration.json")
    return out


def test_simulate_binds_the_calibration_to_the_recordings_serial(two_units):
    rec, cal = two_units[1]
    serial = load_recording(rec).device["serial"]
    assert serial == "SIM-ASTRA-1" and load_calibration(cal).device["serial"] == serial


def _refine(rec, cal, *extra):
    return main(["refine", str(rec), "--frame", "0", "--calibration", str(cal), "--primitive",
                 "plane", "--no-progress", "--json", *extra])


def test_cli_refuses_another_units_calibration_unless_forced(two_units, tmp_path, capsys):
    rec1, cal1 = two_units[1]
    _, cal2 = two_units[2]
    assert _refine(rec1, cal1) == 0
    assert "calibration_forced" not in json.loads(capsys.readouterr().out)
    assert _refine(rec1, cal2) == 2
    err = capsys.readouterr().err
    assert "serial 'SIM-ASTRA-2'" in err and "--force-calibration" in err
    # forced, the other unit's calibration is used — and its result refused by the checks:
    # the IR does not match what that calibration renders (a wall 1.2 m away)
    assert _refine(rec1, cal2, "--force-calibration") == 3
    out = json.loads(capsys.readouterr().out)
    assert out["refused"]["code"] == "cost_too_high" and "SIM-ASTRA-2" in out[
        "calibration_forced"]
    # the same serial, other intrinsics (0.5 % in fx): refused the same way; forced, measured
    cal = load_calibration(cal1)
    save_calibration(replace(cal, camera=replace(cal.camera, fx=cal.camera.fx * 1.005)),
                     tmp_path / "fx")
    assert _refine(rec1, tmp_path / "fx" / "calibration.json") == 2
    assert "fx" in capsys.readouterr().err
    assert _refine(rec1, tmp_path / "fx" / "calibration.json", "--force-calibration") == 0
    assert "fx" in json.loads(capsys.readouterr().out)["calibration_forced"]
    # a calibration file from before calibrations had a device: still used
    save_calibration(replace(cal, device={}), tmp_path / "old")
    assert _refine(rec1, tmp_path / "old" / "calibration.json") == 0


class SerialCamera(FakeCamera):
    def __init__(self, serial: str) -> None:
        super().__init__(f"fake://{serial}")
        self._serial = serial

    @property
    def info(self) -> DeviceInfo:
        return DeviceInfo(uri=self.uri, backend="fake", vendor="Test", model="Fake",
                          serial=self._serial)


def _app(tmp_path, order):
    devices = DeviceManager.from_cameras({f"dev{i}": SerialCamera(s)
                                          for i, s in enumerate(order)})
    return TestClient(create_app(Settings(data_dir=tmp_path / "data", open_devices=False),
                                 devices=devices)), devices


def test_api_binds_activations_to_the_serial(tmp_path):
    ids = {}
    for serial in ("A", "B"):
        save_calibration(replace(small_calibration(), device={"vendor": "Test",
                                                               "model": "Fake",
                                                               "serial": serial}),
                         tmp_path / serial)
    c, devices = _app(tmp_path, ["A", "B"])
    with c:
        for serial in ("A", "B"):
            ids[serial] = c.post("/v1/calibrations", files={
                "file": ("c.zip", zip_dir(tmp_path / serial))}).json()["id"]
        r = c.put("/v1/devices/dev0/calibration", json={"calibration_id": ids["B"]})
        assert r.status_code == 409 and r.json()["error"]["code"] == "calibration_other_device"
        assert "'B'" in r.json()["error"]["message"]
        assert c.put("/v1/devices/dev0/calibration",
                     json={"calibration_id": ids["A"]}).json()["forced"] is None
        assert c.put("/v1/devices/dev1/calibration",
                     json={"calibration_id": ids["B"]}).status_code == 200
        forced = c.put("/v1/devices/dev1/calibration",
                       json={"calibration_id": ids["A"], "force": True}).json()
        assert "'A'" in forced["forced"]
        assert c.put("/v1/devices/dev1/calibration",
                     json={"calibration_id": ids["B"]}).status_code == 200
        history = c.get("/v1/devices/dev1/calibrations").json()["items"]
        assert [h["calibration_id"] for h in history] == [ids["B"], ids["A"], ids["B"]]
        assert [h["forced"] is not None for h in history] == [False, True, False]
        assert {h["device_serial"] for h in history} == {"B"}
        # a capture-now measurement with dev1's active calibration is not refused as foreign;
        # a named calibration of another camera is a 409 (the calibration is checked first)
        r = c.post("/v1/dimensioning", json={"device_id": "dev1", "calibration_id": ids["A"]})
        assert r.status_code == 409 and r.json()["error"]["code"] == "calibration_other_device"
    devices.close()
    # the same database with the --device flags swapped: the calibrations follow the serials
    c, devices = _app(tmp_path, ["B", "A"])
    with c:
        active = {d["id"]: d["calibration_id"] for d in c.get("/v1/devices").json()}
        assert active == {"dev0": ids["B"], "dev1": ids["A"]}
        assert len(c.get("/v1/devices/dev0/calibrations").json()["items"]) == 3
    devices.close()
