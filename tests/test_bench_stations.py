"""The issue-11 benchmarks' pieces: station scenarios stay in view and on the floor, the
committed station fixtures are what the generator makes, the figures count a box not
found against the share, the calibration cache key, the basin's perturbations and
deviation, and the sweep's flags. The benchmarks themselves take minutes; one box is
measured end to end here."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import basin, robustness, stations
from benchmarks.measure import (
    REALISTIC,
    BoxResult,
    calibration_key,
    checkerboard_camera,
    measure_box,
    summary,
)
from core.primitives import Cuboid, Plane, Sphere
from drivers.sim import Simulator, parse_scene
from tests.conftest import SCENES

CAMERA = stations.nominal_camera()


def _tilt_deg(floor: Plane) -> float:
    return float(np.degrees(np.arccos(floor.normal[2])))


@pytest.mark.parametrize("kind", ["overhead", "oblique"])
def test_station_boxes_are_in_view_on_the_floor_and_in_range(kind):
    sts = stations.generate_stations(30, kind, seed=3)
    assert len(sts) == 30
    for st in sts:
        box, floor = st.box, st.floor
        assert stations.in_view(box, CAMERA, stations.MARGIN_PX)
        uv = CAMERA.project(box.corners())
        assert np.all(uv >= stations.MARGIN_PX - 1e-9)
        assert np.all(uv[:, 0] <= CAMERA.width - 1 - stations.MARGIN_PX + 1e-9)
        # standing on the floor: the height axis is the floor's up, the bottom in the floor
        np.testing.assert_allclose(box.rotation[:, 2], -floor.normal, atol=1e-12)
        bottom = box.center_m - box.rotation[:, 2] * box.size_m[2] / 2
        assert abs(floor.signed_distance(bottom[None])[0]) < 1e-9
        assert np.min(np.linalg.norm(box.corners(), axis=1)) >= stations.MIN_TOP_M
        assert 0.2 <= st.box_albedo <= 0.9
        (l0, l1), (w0, w1), (h0, h1) = stations.SIZE_CLASSES[st.size_class]
        assert l0 <= box.size_m[0] <= l1 and w0 <= box.size_m[1] <= min(w1, box.size_m[0])
        assert h0 <= box.size_m[2] <= h1
        if kind == "overhead":
            assert 0.0 <= _tilt_deg(floor) <= 15.0 and 1.0 <= floor.distance_m <= 2.2
        else:
            assert 35.0 <= _tilt_deg(floor) <= 60.0 and 0.9 <= floor.distance_m <= 1.25
            assert 1.1 <= np.linalg.norm(box.center_m) <= 1.7
    assert {st.size_class for st in sts} == (
        set(stations.SIZE_CLASSES) if kind == "overhead" else {"small", "medium"})


def test_station_scenarios_are_reproducible_and_seeded():
    a = stations.generate_stations(5, "overhead", seed=1)
    b = stations.generate_stations(5, "overhead", seed=1)
    c = stations.generate_stations(5, "overhead", seed=2)
    assert all(np.array_equal(x.box.center_m, y.box.center_m) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0].box.center_m, c[0].box.center_m)
    with pytest.raises(ValueError, match="overhead"):
        stations.generate_stations(1, "sideways")


@pytest.mark.parametrize("name", list(stations.FIXTURES))
def test_station_fixture_scenes_are_the_generators(name):
    committed = json.loads((SCENES / f"{name}.json").read_text())
    made = json.loads(json.dumps(stations.fixture_doc(name)))
    assert committed == made
    st = stations.fixture_station(name)
    assert stations.in_view(st.box, CAMERA)


def test_summary_counts_a_box_not_found_as_a_failure():
    rs = [BoxResult((1.0, 2.0, 0.5), (0.5, 1.0, 0.2), 0.1, 0.2),
          BoxResult((6.0, 1.0, 1.0), (4.0, 1.0, 1.0), 0.1, 0.4),
          BoxResult((np.nan,) * 3, (np.nan,) * 3, 0.1, 0.0, reason="not found")]
    d, r = summary(rs, "detected"), summary(rs, "refined")
    assert (d["n"], d["found"]) == (3, 2)
    assert d["within5"] == pytest.approx(1 / 3) and r["within5"] == pytest.approx(2 / 3)
    assert d["median_mm"] == pytest.approx(4.0) and r["median_mm"] == pytest.approx(2.5)
    assert r["time_s"] == pytest.approx(0.3)
    # a detected box whose refinement was refused fails the refined share only
    rs.append(BoxResult((1.0, 1.0, 1.0), (np.nan,) * 3, 0.1, 0.1, stop_reason="refused: x"))
    d, r = summary(rs, "detected"), summary(rs, "refined")
    assert d["within5"] == pytest.approx(2 / 4) and r["within5"] == pytest.approx(2 / 4)
    assert r["found"] == 2


def test_calibration_key_leaves_out_the_temperature_effects_only():
    base = calibration_key({"seed": 5} | REALISTIC)
    assert base == calibration_key({"seed": 5, "speckle": REALISTIC["speckle"],
                                    "intrinsics_error": REALISTIC["intrinsics_error"]})
    assert base != calibration_key({"seed": 5, "intrinsics_error":
                                    REALISTIC["intrinsics_error"]})
    assert base != calibration_key({"seed": 6} | REALISTIC)
    assert base != calibration_key({"seed": 5} | REALISTIC, {"psf_sigma_px": 1.0})
    # the device's intrinsics keep the key they had; the checkerboard's have their own
    assert base == calibration_key({"seed": 5} | REALISTIC, intrinsics="device")
    assert base != calibration_key({"seed": 5} | REALISTIC, intrinsics="checkerboard")


def test_checkerboard_intrinsics_are_nearer_the_truth_than_the_device_reports():
    """Step 1 of the capture protocol on the simulator: the unit reports fx 0.3 % and its
    centre 1 px off (``intrinsics_error``); the Brown fit to 6 emitter-off board frames
    (``slcapture calibrate-camera``'s) is within 0.1 % and 1 px of the true camera."""
    unit = {"seed": 41, "intrinsics_error": REALISTIC["intrinsics_error"]}
    cam = checkerboard_camera(unit, None, "astra", 0, n_boards=6)
    doc = {"format": "slcapture.scene/1", "name": "unit", "sensor": "astra", "unit": unit,
           "objects": [{"name": "wall", "type": "plane", "normal": [0, 0, 1],
                        "distance_m": 1.0}]}
    sim = Simulator(parse_scene(doc, "unit"))
    true, reported = sim.unit.camera, sim.camera
    assert abs(reported.fx / true.fx - 1) > 0.0025
    assert abs(cam.fx / true.fx - 1) < 0.001 and abs(cam.fy / true.fy - 1) < 0.001
    assert np.hypot(cam.cx - true.cx, cam.cy - true.cy) < 1.0


@pytest.mark.parametrize("fraction", [0.25, 1.0])
def test_basin_perturbations_have_the_stated_size(fraction):
    rng = np.random.default_rng(0)
    up = np.array([0.0, -0.1, -1.0]) / np.linalg.norm([0.0, -0.1, -1.0])
    e1 = np.cross(up, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    box = Cuboid(np.array([0.0, 0.1, 1.3]), np.stack([e1, np.cross(up, e1), up], axis=1),
                 np.array([0.324, 0.264, 0.1]))
    p = basin.perturb(box, fraction, rng)
    np.testing.assert_allclose(np.abs(p.size_m - box.size_m), fraction * basin.BOX_DIM_M)
    # the bottom stays on the floor: the centre moves by Δh/2 along up, the rest in the floor
    shift = p.center_m - box.center_m - up * (p.size_m[2] - box.size_m[2]) / 2
    assert abs(shift @ up) < 1e-12
    assert np.linalg.norm(shift) == pytest.approx(fraction * basin.BOX_CENTER_M)
    assert basin._long_axis_angle(p, box) == pytest.approx(fraction * basin.BOX_YAW)
    s = basin.perturb(Sphere([0, 0, 1.0], 0.105), fraction, rng)
    assert np.linalg.norm(s.center_m - [0, 0, 1.0]) == pytest.approx(fraction * 0.010)
    assert abs(s.radius_m - 0.105) == pytest.approx(fraction * 0.003)
    pl = basin.perturb(Plane([0, 0, 1.0], 1.2), fraction, rng)
    assert np.degrees(np.arccos(pl.normal[2])) == pytest.approx(fraction * 2.0)
    assert abs(pl.distance_m - 1.2) == pytest.approx(fraction * 0.030)
    # the deviation is in units of the success thresholds (1 mm, 0.1°)
    assert basin.deviation(pl, Plane([0, 0, 1.0], 1.2)) == pytest.approx(fraction * 30.0)
    assert basin.deviation(box, box) == 0.0
    assert basin.limiting(pl, Plane([0, 0, 1.0], 1.2)) == "distance"  # 30 f against 20 f


def test_basin_table_counts_success_and_runs_that_ended_worse_beyond_noise():
    runs = {f: [(10.0, 0.5, "yaw"), (10.0, 10.4, "yaw"), (3.0, 4.0, "centre")]
            for f in basin.FRACTIONS}
    row = basin.table({"box": runs}).splitlines()[2]
    assert "| box | 3 | 33 % | 33 % | 33 % | 33 % | 4 of 12 |" in row  # 10.4 is within noise
    assert "yaw 1, centre 1" in row


def test_robustness_flags():
    row = {"box": np.array([[8.0, 6.0], [3.0, 2.0]]), "sphere": np.array([[0.5, 0.8]])}
    assert robustness.flags(row) == ["WORSE sphere", "box >5"]
    row = {"box": np.array([[12.0, 6.0], [np.nan, np.nan]]), "sphere": np.zeros((0, 2))}
    assert robustness.flags(row) == ["1 box(es) not found"]
    # spheres with their centre errors (depth alone, refined): radius better, centre worse
    row = {"box": np.zeros((0, 2)), "sphere": np.array([[0.5, 0.3, 1.0, 1.5]])}
    assert robustness.flags(row) == ["WORSE sphere centre"]
    row = {"box": np.array([[4.0, 4.5]]), "sphere": np.zeros((0, 2))}
    assert robustness.flags(row) == ["WORSE box"]
    # a refinement the refiner refused: not within 5 mm, and said so
    row = {"box": np.array([[4.0, np.nan], [3.0, 2.0]]), "sphere": np.array([[0.5, np.nan]])}
    assert robustness.flags(row) == ["box >5", "1 box refinement(s) refused",
                                     "1 sphere refinement(s) refused"]


@pytest.mark.slow
def test_one_station_box_is_measured_end_to_end():
    """The ideal overhead fixture station, detected and refined with the true calibration:
    found, and both estimates within 2 cm per dimension (a conservative bound; the
    benchmark reports the figures)."""
    doc = stations.station_doc(stations.fixture_station("station_overhead"), realistic=False)
    r = measure_box(doc)
    assert r.found, r.reason
    assert r.detected_worst_mm < 20.0 and r.refined_worst_mm < 20.0
    assert r.refine_s > 0 and r.stop_reason
