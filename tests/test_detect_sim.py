"""Detection on simulated frames against the simulator's ground truth.

The fixture recordings (``fixtures/recordings/{wall,sphere,box}``, one
simulated Astra unit, see fixtures/regenerate.py) carry ``sim_truth`` per
frame. Tolerances are the issue's figures (planes about 1° and 1 cm,
spheres about 1 mm in radius, boxes about 1 cm in dimensions) with a
margin: the depth stream has the simulated unit's factory-calibration error,
which detection cannot remove (refinement does).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from core.detect import detect_background_plane, detect_box, detect_plane, detect_sphere
from core.metrics import cuboid_errors, plane_errors, sphere_errors
from core.primitives import Plane, primitive_from_json
from drivers.storage import load_calibration, load_recording
from slcapture.cli import main

RECORDINGS = Path(__file__).resolve().parent.parent / "fixtures" / "recordings"


def _truth(frame, kind):
    return next(primitive_from_json(t["primitive"]) for t in frame.extra["sim_truth"]
                if t["kind"] == kind)


def _frames(name):
    rec = load_recording(RECORDINGS / name)
    return [rec.load_frame(i) for i in range(len(rec))]


@pytest.mark.parametrize("method", ["segment", "ransac"])
def test_wall_plane_within_a_degree_and_a_centimetre(method):
    for f in _frames("wall"):
        det = detect_plane(f.depth_m(), f.camera, method=method)
        ang, dist = plane_errors(det.primitive, _truth(f, "plane"))
        assert ang < 1.2 and dist < 0.012
        assert det.support > 0.9 * np.isfinite(f.depth_m()).sum()


def test_sphere_radius_within_about_a_millimetre():
    for f in _frames("sphere"):
        det = detect_sphere(f.depth_m(), f.camera)
        err = sphere_errors(det.primitive, _truth(f, "sphere"))
        assert err.radius_m < 0.002 and err.center_m < 0.012
        wall = next(primitive_from_json(t["primitive"]) for t in f.extra["sim_truth"]
                    if t["kind"] == "plane")
        assert plane_errors(det.extra["background_plane"], wall).angle_deg < 2.0


def test_box_dimensions_within_about_a_centimetre():
    for f in _frames("box"):
        det = detect_box(f.depth_m(), f.camera)
        truth = _truth(f, "cuboid")
        err = cuboid_errors(det.primitive, truth)
        assert err.dimension_m < 0.012 and err.center_m < 0.015
        # height axis up from the floor, towards the camera
        floor = _truth(f, "plane")
        assert det.primitive.rotation[:, 2] @ -floor.normal > np.cos(np.deg2rad(2.0))


def test_box_with_a_seed_pixel_on_its_top_from_a_fresh_simulation(simulate):
    frames, _, sim = simulate("box_on_floor", 1, 3)
    f = frames[0]
    box = _truth(f, "cuboid")
    top_centre = box.center_m + box.rotation[:, 2] * box.size_m[2] / 2  # size[2]: the height
    u, v = np.round(f.camera.project(top_centre)).astype(int)
    assert sim.object_mask(0, "box")[v, u]
    det = detect_box(f.depth_m(), f.camera, seed_pixel=(u, v))
    # one frame of another unit: single frames reach about 1.4 cm (the mean is about 6 mm,
    # see benchmarks/detect.py), the depth edges being uncertain by half a matching window
    assert cuboid_errors(det.primitive, _truth(f, "cuboid")).dimension_m < 0.016


def test_cli_detect_on_the_fixture_box(capsys, tmp_path):
    mask = tmp_path / "box_mask.png"
    assert main(["detect", str(RECORDINGS / "box"), "--frame", "1", "--primitive", "cuboid",
                 "--mask-out", str(mask), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    f = _frames("box")[1]
    err = cuboid_errors(primitive_from_json(out["detected"], "cuboid"), _truth(f, "cuboid"))
    assert err.dimension_m < 0.012 and mask.is_file()


def test_background_plane_behind_a_given_sphere_is_the_wall():
    """With a sphere given (not detected), the wall behind it is found outside its silhouette;
    with no depth outside the silhouette there is none."""
    frame = _frames("sphere")[0]
    cal = load_calibration(RECORDINGS / "true_calibration" / "calibration.json")
    sphere, wall = _truth(frame, "sphere"), _truth(frame, "plane")
    depth_m = frame.depth_m()
    found = detect_background_plane(depth_m, frame.camera, cal, sphere)
    assert isinstance(found, Plane)
    angle_deg, dist_m = plane_errors(found, wall)
    assert angle_deg < 2.0 and abs(dist_m) < 0.03
    # depth only inside the silhouette: nothing to find
    inside = np.full_like(depth_m, np.nan)
    inside[240, 320] = depth_m[240, 320]
    assert detect_background_plane(inside, frame.camera, cal, sphere) is None
