"""The whole §4 pipeline on synthetic shots with a known calibration, and its error paths."""

from __future__ import annotations

import numpy as np
import pytest
from test_calib_synth import shot, true_calibration, walls

from core.calib_refine import CalibrationShot
from core.calibrate import (
    CalibrationError,
    CalibrationOptions,
    calibrate,
    check_planes,
    plane_distance_at_center,
    shot_mask,
)
from core.metrics import plane_errors
from core.primitives import Plane
from core.refine import refine
from core.transforms import rotvec_to_matrix


@pytest.fixture(scope="module")
def calibrated():
    truth = true_calibration(seed=1, scale=0.5)
    rng = np.random.default_rng(5)
    planes = walls(6, 0.7, 1.7, seed=3)
    shots, depths = [], []
    rays = truth.camera.ray_image()
    for i, p in enumerate(planes):
        t, _ = p.intersect(np.zeros(3), rays)
        z = t * rays[..., 2]
        depths.append(z + rng.normal(0, 0.002, z.shape) + 0.004)  # a factory-like offset
        # the known plane at checkerboard accuracy
        n = rotvec_to_matrix(np.radians(0.05) * rng.normal(size=3)) @ p.normal
        ref = Plane(n, p.distance_m + 0.0005 * rng.normal())
        img = shot(truth, p, rng)
        shots.append(
            CalibrationShot(img, ref, shot_mask(img, truth.camera, ref, depths[-1]), f"w{i}")
        )
    stages = []
    cal = calibrate(
        truth.camera, shots, progress=lambda s, i, n, c: stages.append(s), depths_m=depths
    )
    return truth, shots, cal, stages


def test_centre_and_quality_block(calibrated):
    truth, shots, cal, stages = calibrated
    err = np.linalg.norm(cal.projector_center_c - truth.projector_center_c)
    assert err < 1e-3  # the figure is 1 mm
    q = cal.quality
    assert q["images_used"] == len(shots) == len(q["cost_per_image"])
    assert np.allclose(q["projector_center_m"], cal.projector_center_c)
    assert 0.5 < q["pattern_coverage"] <= 1.0
    assert all(0 < c < 1 for c in q["cost_per_image"])
    assert len(q["walls"]) == len(shots)
    w = q["walls"][0]
    assert w["fd_least_squares"]["fd_mm"] == pytest.approx(
        w["fd_least_squares"]["e_pos_mm"] - w["fd_least_squares"]["e_neg_mm"]
    )
    # the depth carries 2 mm noise: FD of thousands of points spans several sigma
    assert 8 < w["fd_least_squares"]["fd_mm"] < 30
    assert any(s.startswith("coarse") for s in stages)
    assert any(s.startswith("projector centre") for s in stages)
    assert any(s.startswith("flatness") for s in stages)


def test_refined_planes_improve_with_the_calibration(calibrated):
    truth, _, cal, _ = calibrated
    rng = np.random.default_rng(9)
    gains = []
    for d in (0.85, 1.3):
        p = Plane(rotvec_to_matrix(np.radians([6.0, -9.0, 0.0])) @ [0, 0, 1.0], d)
        ir = shot(truth, p, rng)
        initial = Plane(rotvec_to_matrix(np.radians([0.8, 0.5, 0.0])) @ p.normal, d + 0.008)
        e0 = plane_errors(initial, p)
        e1 = plane_errors(refine(ir, cal, initial).refined, p)
        gains.append((e1.angle_deg / e0.angle_deg, e1.distance_m / e0.distance_m))
    assert all(a < 0.3 and b < 0.3 for a, b in gains), gains


def test_calibrate_options_paths(calibrated):
    truth, shots, _, _ = calibrated
    # the paper's alternation from the coarse centre, no dense fit
    opts = CalibrationOptions(
        center_iterations=0, alternation_iterations=1, free=("center", "rotation", "focal")
    )
    cal = calibrate(truth.camera, shots, opts)
    assert len(cal.quality["alternation"]) == 1
    assert np.isnan(cal.quality["dense_center_rms"])
    assert np.linalg.norm(cal.projector_center_c - truth.projector_center_c) < 2e-3
    with pytest.raises(CalibrationError, match="depth images"):
        calibrate(truth.camera, shots, depths_m=[None])


def test_coarse_masks_must_match():
    from core.calib_init import coarse_projector_center

    truth = true_calibration(seed=1, scale=0.25)
    img = np.zeros(truth.camera.shape)
    planes = [Plane([0, 0, 1.0], 1.0), Plane([0, 0, 1.0], 1.5)]
    with pytest.raises(ValueError, match="masks"):
        coarse_projector_center(truth.camera, [img, img], planes, masks=[None])


def test_check_planes_errors():
    truth = true_calibration(seed=1, scale=0.25)
    cam = truth.camera
    with pytest.raises(CalibrationError, match="at least 2"):
        check_planes(cam, [Plane([0, 0, 1.0], 1.0)])
    with pytest.raises(CalibrationError, match="coplanar"):
        check_planes(cam, [Plane([0, 0, 1.0], 1.0), Plane([0, 0, 1.0], 1.01)])
    with pytest.raises(CalibrationError, match="not in front"):
        check_planes(cam, [Plane([1.0, 0, 0], 1.0), Plane([0, 0, 1.0], 1.0)])
    check_planes(cam, [Plane([0, 0, 1.0], 1.0), Plane([0, 0, 1.0], 1.2)])
    assert plane_distance_at_center(cam, Plane([0, 0, 1.0], 1.5)) == pytest.approx(1.5)


def test_calibrate_errors():
    truth = true_calibration(seed=1, scale=0.25)
    cam = truth.camera
    img = np.zeros(cam.shape, np.uint16)
    same = [
        CalibrationShot(img, Plane([0, 0, 1.0], 1.0)),
        CalibrationShot(img, Plane([0, 0, 1.0], 1.0)),
    ]
    with pytest.raises(CalibrationError, match="coplanar"):
        calibrate(cam, same)
    wrong = [CalibrationShot(np.zeros((10, 10)), Plane([0, 0, 1.0], 1.0))] * 2
    with pytest.raises(CalibrationError, match="camera is"):
        calibrate(cam, wrong)
    blank = [CalibrationShot(img + 100, Plane([0, 0, 1.0], d)) for d in (0.8, 1.4)]
    with pytest.raises(CalibrationError, match="coarse projector centre"):
        calibrate(cam, blank)
    with pytest.raises(ValueError, match="pattern_scale"):
        CalibrationOptions(pattern_scale=0)
    with pytest.raises(ValueError, match="subset"):
        CalibrationOptions(free=("roll",))
    with pytest.raises(ValueError, match=">= 0"):
        CalibrationOptions(alternation_iterations=-1)
    with pytest.raises(ValueError, match="max_baseline_m"):
        CalibrationOptions(max_baseline_m=0)


def test_shot_mask_excludes_background_and_dark_squares():
    truth = true_calibration(seed=1, scale=0.25)
    cam = truth.camera
    plane = Plane([0, 0, 1.0], 1.0)
    ir = np.full(cam.shape, 400, np.uint16)
    ir[:, : cam.width // 4] = 20  # dark: a shadow
    depth = np.full(cam.shape, 1.0)
    depth[:, -cam.width // 4 :] = 2.5  # the background behind the board
    m = shot_mask(ir, cam, plane, depth)
    assert not m[:, : cam.width // 4 - 8].any()
    assert not m[:, -cam.width // 4 + 4 :].any()
    assert m[:, cam.width // 3 : cam.width // 2].all()
    with pytest.raises(ValueError, match="camera is"):
        shot_mask(np.zeros((3, 3)), cam, plane)
    with pytest.raises(ValueError, match="depth is"):
        shot_mask(ir, cam, plane, np.zeros((3, 3)))
