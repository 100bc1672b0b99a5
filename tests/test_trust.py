"""Refuse rather than guess (``core.trust``): every refusal code, the CLI's exit 3 and the
API's 422 with nothing stored, and the two seen cases — a checkerboard hanging before a wall
(no floor, no box) and IR with no dots in it."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_service_helpers import zip_dir

from core.detect import detect_box
from core.feedback import canonical_box
from core.primitives import Plane
from core.refine import refine
from core.trust import (
    COST_FACTOR,
    DEFAULT_COST_REFERENCE,
    MIN_DOT_DENSITY,
    REFUSAL_CODES,
    Refused,
    box_checks,
    cost_reference,
    dot_density,
    first_refusal,
    measurement_checks,
    refusal_from_detection,
)
from drivers.base import Frame
from drivers.recorder import RecordingWriter
from drivers.sim import Simulator, parse_scene
from drivers.storage import save_calibration
from slcapture.cli import main
from slcapture.service.app import create_app
from slcapture.service.devices import DeviceManager
from slcapture.service.errors import ERROR_CODES
from slcapture.service.settings import Settings

GOOD = dict(stop_reason="no_decrease", cost_initial=0.5, cost_final=0.35,
            cost_ref=DEFAULT_COST_REFERENCE, dots_per_px=0.065, height_m=0.10,
            depth_height_m=0.101, floor_distance_m=1.5, size_m=[0.32, 0.26, 0.10])


def _failed(**kw) -> list[str]:
    return [c.code for c in measurement_checks(**(GOOD | kw)) if not c.passed]


def test_codes_are_the_services_and_refused_takes_only_them():
    assert set(REFUSAL_CODES) <= set(ERROR_CODES)
    assert all(ERROR_CODES[c][0] == 422 for c in REFUSAL_CODES)
    with pytest.raises(ValueError, match="code must be one of"):
        Refused("nope", "x")
    assert _failed() == []


@pytest.mark.parametrize(("change", "code"), [
    ({"dots_per_px": MIN_DOT_DENSITY * 0.9}, "too_few_dots"),
    ({"stop_reason": "no_improvement", "cost_final": 0.5}, "refinement_worse_than_start"),
    ({"cost_final": 0.55}, "refinement_worse_than_start"),  # above its start of 0.5
    ({"stop_reason": "max_iterations"}, "not_converged"),
    ({"cost_final": 0.49, "cost_initial": 0.9, "cost_ref": 0.09}, "cost_too_high"),  # > 5 × .09
    ({"height_m": 0.14}, "implausible_height"),  # 3.9 cm from the depth's 10.1 cm
    ({"height_m": 1.3, "depth_height_m": 1.25, "floor_distance_m": 1.5}, "implausible_height"),
    ({"size_range_m": (0.15, None)}, "box_too_small"),
    ({"size_range_m": (None, 0.30)}, "box_too_large"),
    ({"floor_moved": (1.5, 0.0)}, "floor_moved_since_tare"),
    ({"floor_moved": (0.1, -0.02)}, "floor_moved_since_tare"),
])
def test_each_check_refuses_beyond_its_limit(change, code):
    assert _failed(**change) == [code]
    refusal = first_refusal(measurement_checks(**(GOOD | change)))
    assert refusal.code == code and refusal.checks


def test_limits_themselves_pass():
    assert _failed(cost_final=COST_FACTOR * DEFAULT_COST_REFERENCE, cost_initial=1.0) == []
    assert _failed(size_range_m=(0.10, 0.32), floor_moved=(0.9, 0.009)) == []
    assert _failed(stop_reason="max_iterations", cost_final=0.1) == []  # as good as the planes
    assert _failed(stop_reason="max_iterations", method="paper") == []  # the paper's 60 steps


def test_detection_failures_and_the_cost_reference():
    assert refusal_from_detection(ValueError("no floor found: x")).code == "no_floor"
    assert refusal_from_detection(ValueError("no box top found")).code == "no_box"
    assert cost_reference({"cost_mean": 0.11}) == (0.11, "calibration quality.cost_mean")
    assert cost_reference({})[0] == cost_reference(None)[0] == DEFAULT_COST_REFERENCE
    assert cost_reference({"cost_mean": float("nan")})[0] == DEFAULT_COST_REFERENCE


def test_dot_density_counts_the_dots_of_a_pattern():
    rng = np.random.default_rng(0)
    ir = np.full((120, 160), 40.0)
    ys, xs = rng.integers(2, 118, 600), rng.integers(2, 158, 600)
    ir[ys, xs] = 400.0  # 600 single-pixel dots (some coincide)
    mask = np.ones(ir.shape, bool)
    n, density = dot_density(ir, mask)
    assert 560 <= n <= 600 and density == pytest.approx(n / mask.size)
    for flat in (np.zeros_like(ir), np.full_like(ir, 1023.0)):
        assert dot_density(flat, mask)[0] == 0
    with pytest.raises(ValueError, match="mask has shape"):
        dot_density(ir, mask[:10])


# -- simulated frames: a good box, dotless IR, a checkerboard before a wall -----------------


def _station(floor_m=1.5, size=(0.324, 0.264, 0.10)):
    """A box on a floor 5° off below the camera (benchmarks/detect.py's station scene)."""
    from benchmarks.detect import station_scene

    return parse_scene(station_scene(41, 5, floor_m, [(size, 20, (0.0, 0.0))]))


def board_scene(center_m, rotvec_deg) -> dict:
    """calibration_sequence.json's checkerboard hanging before its wall (2.6 m), no floor."""
    return {
        "format": "slcapture.scene/1", "name": "board_before_wall", "sensor": "astra",
        "unit": {"seed": 5},
        "objects": [
            {"name": "wall", "type": "plane", "normal": [0, 0, 1], "distance_m": 2.6,
             "material": {"albedo": 0.6}},
            {"name": "board", "type": "board", "center_m": center_m, "size_m": [0.8, 0.6],
             "rotvec_deg": rotvec_deg,
             "material": {"albedo": 0.9, "texture": {"type": "checker", "square_m": 0.05,
                                                     "squares": [9, 7],
                                                     "dark_albedo": 0.05}}}],
    }


#: two of calibration_sequence.json's shots: the detector takes each for a box
#: (81 × 61 × 188 cm, 83 × 61 × 91 cm) on the wall; a third one it finds no box in
BOARD_POSES = (([0.03, 0.0, 0.9], [0, -10, 0]), ([0.0, 0.02, 1.7], [-4, -8, 3]),
               ([0.0, 0.0, 1.0], [4, -18, 0]))


@pytest.fixture(scope="module")
def station():
    sim = Simulator(_station(), seed=3)
    return sim.render(0), sim.true_calibration()


@pytest.fixture(scope="module")
def boards():
    return [Simulator(parse_scene(board_scene(*pose)), seed=0).render(0) for pose in BOARD_POSES]


def _with_ir(frame: Frame, ir) -> Frame:
    return replace(frame, ir=np.asarray(ir, dtype=np.uint16))


def _dotless(frame: Frame, other: Frame) -> dict[str, Frame]:
    rng = np.random.default_rng(1)
    return {"zeros": _with_ir(frame, np.zeros_like(frame.ir)),
            "saturated": _with_ir(frame, np.full_like(frame.ir, 1023)),
            "noise": _with_ir(frame, rng.uniform(0, 1023, frame.ir.shape)),
            "another scene's IR": _with_ir(frame, other.ir)}


def test_a_good_box_passes_every_check(station):
    frame, cal = station
    det = detect_box(frame.depth_m(), frame.camera)
    res = refine(frame.ir, cal, canonical_box(det.primitive), background=det.extra["floor_plane"])
    checks = box_checks(frame.ir, det, res, cost_reference(cal.quality)[0])
    assert {c.code for c in checks} >= {"too_few_dots", "refinement_worse_than_start",
                                        "not_converged", "cost_too_high", "implausible_height"}
    assert all(c.passed for c in checks), [c for c in checks if not c.passed]


def _recording(tmp_path, name, frame, cal):
    rec = tmp_path / name
    with RecordingWriter(rec, device={"vendor": "Orbbec (simulated)", "model": "Astra",
                                      "serial": "SIM-ASTRA-41"},
                         camera=cal.camera, depth_unit_m=frame.depth_unit_m) as w:
        w.add(frame)
    return rec


def test_cli_refuses_dotless_ir_with_exit_3(station, boards, tmp_path, capsys):
    """`slcapture refine` of a box on IR without its dots exited 0 with a cost far above a
    good frame's: now exit 3, the reason on stderr and in --json."""
    frame, cal = station
    cal_json = save_calibration(cal, tmp_path / "cal")
    good = _recording(tmp_path, "good", frame, cal)
    argv = ["--frame", "0", "--calibration", str(cal_json), "--primitive", "cuboid",
            "--no-progress", "--json"]
    assert main(["refine", str(good), *argv]) == 0
    out = json.loads(capsys.readouterr().out)
    assert all(c["passed"] for c in out["checks"]) and len(out["checks"]) >= 5
    for name, bad in _dotless(frame, boards[0]).items():
        rec = _recording(tmp_path, name.replace(" ", "_").replace("'", ""), bad, cal)
        assert main(["refine", str(rec), *argv]) == 3, name
        captured = capsys.readouterr()
        got = json.loads(captured.out)
        assert got["refused"]["code"] in REFUSAL_CODES and "refined" not in got, name
        assert f"box refused ({got['refused']['code']})" in captured.err
        failed = {c["code"] for c in got["checks"] if not c["passed"]}
        assert got["refused"]["code"] in failed
        if name in ("zeros", "saturated"):
            assert got["refused"]["code"] == "too_few_dots"
        else:  # dots, but not this box's: the cost gives it away
            assert "cost_too_high" in failed, (name, got)


def test_cli_detect_refuses_no_box(station, boards, tmp_path, capsys):
    frame = boards[2]
    rec = _recording(tmp_path, "board", frame, station[1])
    assert main(["detect", str(rec), "--frame", "0", "--primitive", "cuboid", "--json"]) == 3
    assert json.loads(capsys.readouterr().out)["refused"]["code"] == "no_box"


def _client(tmp_path):
    settings = Settings(data_dir=tmp_path / "data", open_devices=False)
    return TestClient(create_app(settings, devices=DeviceManager([])))


def _upload(c, tmp_path, name, frame, cal) -> str:
    rec = _recording(tmp_path, name, frame, cal)
    r = c.post("/v1/recordings", files={"file": ("r.zip", zip_dir(rec))})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_api_refuses_the_seen_cases_and_stores_nothing(station, boards, tmp_path):
    frame, cal = station
    save_calibration(cal, tmp_path / "cal")
    with _client(tmp_path) as c:
        cal_id = c.post("/v1/calibrations",
                        files={"file": ("c.zip", zip_dir(tmp_path / "cal"))}).json()["id"]
        bad = {f"board {i}": b for i, b in enumerate(boards)} | _dotless(frame, boards[0])
        for name, f in bad.items():
            rec_id = _upload(c, tmp_path, name.replace(" ", "_").replace("'", ""), f, cal)
            r = c.post("/v1/dimensioning", json={"recording_id": rec_id,
                                                 "calibration_id": cal_id,
                                                 "station_id": "st1"})
            assert r.status_code == 422, (name, r.text)
            e = r.json()["error"]
            assert e["code"] in REFUSAL_CODES, (name, e)
            assert e["details"]["attempt_id"].startswith("att_")
            if name in ("board 0", "board 1"):  # taken for a box: the checks refuse it
                assert e["details"]["checks"], e
            if name == "board 2":
                assert e["code"] == "no_box"
        assert c.get("/v1/measurements").json()["items"] == []
        attempts = c.get("/v1/attempts", params={"station_id": "st1", "limit": 100}).json()
        assert len(attempts["items"]) == len(bad)
        assert {a["code"] for a in attempts["items"]} <= set(REFUSAL_CODES)
        shown = [a for a in attempts["items"] if "overlay_url" in a]
        assert shown and c.get(shown[0]["overlay_url"]).status_code == 200
        # the good frame is measured, with every check's verdict
        rec_id = _upload(c, tmp_path, "good", frame, cal)
        r = c.post("/v1/dimensioning", json={"recording_id": rec_id, "calibration_id": cal_id,
                                             "station_id": "st1"})
        assert r.status_code == 200, r.text
        assert all(v["passed"] for v in r.json()["checks"])


def test_api_station_range_and_moved_floor(station, tmp_path):
    frame, cal = station
    save_calibration(cal, tmp_path / "cal")
    with _client(tmp_path) as c:
        cal_id = c.post("/v1/calibrations",
                        files={"file": ("c.zip", zip_dir(tmp_path / "cal"))}).json()["id"]
        rec_id = _upload(c, tmp_path, "good", frame, cal)
        body = {"recording_id": rec_id, "calibration_id": cal_id, "station_id": "st1"}
        for rng, code in (({"min_size_m": 0.12}, "box_too_small"),
                          ({"max_size_m": 0.30}, "box_too_large")):
            assert c.put("/v1/stations/st1", json=rng).status_code in (200, 201)
            r = c.post("/v1/dimensioning", json=body)
            assert r.status_code == 422 and r.json()["error"]["code"] == code, r.text
        assert c.put("/v1/stations/st1", json={"min_size_m": 0.3, "max_size_m": 0.2}
                     ).status_code == 422
        assert c.put("/v1/stations/st1", json={"min_size_m": 0.05, "max_size_m": 0.5}
                     ).status_code == 200
        # a tare 3 cm nearer than the floor is now
        from slcapture.service.db import StationRow

        floor = detect_box(frame.depth_m(), frame.camera).extra["floor_plane"]
        services = c.app.state.services
        with services.db.session() as s:
            s.get(StationRow, "st1").floor = Plane(floor.normal, floor.distance_m - 0.03
                                                   ).to_json()
        r = c.post("/v1/dimensioning", json=body)
        assert r.status_code == 422, r.text
        assert r.json()["error"]["code"] == "floor_moved_since_tare"
        with services.db.session() as s:
            s.get(StationRow, "st1").floor = floor.to_json()
        r = c.post("/v1/dimensioning", json=body)
        assert r.status_code == 200, r.text
        assert r.json()["floor_check"]["moved"] is False
        assert len(c.get("/v1/measurements").json()["items"]) == 1
        assert len(c.get("/v1/attempts").json()["items"]) == 3


def test_cli_detect_refuses_no_floor(tmp_path, capsys):
    """A box top chosen on a bare wall (a seed pixel) has no floor beyond it: ``no_floor``."""
    from test_service_helpers import SMALL_CAMERA

    frame = Frame(ir=np.full((48, 64), 300, np.uint16), depth=np.full((48, 64), 1000, np.uint16),
                  depth_unit_m=0.001, device_timestamp_s=0.0, host_monotonic_ns=0, sequence=0,
                  emitter=True, camera=SMALL_CAMERA)
    rec = tmp_path / "wall"
    with RecordingWriter(rec, device={"serial": "W"}, camera=SMALL_CAMERA,
                         depth_unit_m=0.001) as w:
        w.add(frame)
    assert main(["detect", str(rec), "--frame", "0", "--primitive", "cuboid",
                 "--seed-pixel", "32,24", "--json"]) == 3
    captured = capsys.readouterr()
    assert json.loads(captured.out)["refused"]["code"] == "no_floor", captured
    assert "box refused (no_floor)" in captured.err
