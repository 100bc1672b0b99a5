"""§4.2–4.3: coarse projector centre, eq. 1, eq. 2 back-projection and eq. 5 median."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_calib_synth import shot, true_calibration, walls

from core.calib_init import (
    coarse_projector_center,
    crop_to_seen,
    focal_length_eq1,
    grid_points,
    intersect_lines,
    match_along_baseline,
    median_pattern,
    plane_points,
    projector_for_coverage,
    reconstruct_pattern,
)
from core.camera import CameraModel
from core.primitives import Plane
from core.sensor import Projector
from core.transforms import RigidTransform


@pytest.fixture(scope="module")
def scene():
    cal = true_calibration(seed=0)
    rng = np.random.default_rng(2)
    planes = walls(4, 0.7, 1.6)
    images = [shot(cal, p, rng) for p in planes]
    return cal, planes, images


@settings(max_examples=30, deadline=None)
@given(
    centre=st.tuples(*[st.floats(-0.3, 0.3)] * 3),
    n=st.integers(2, 30),
    seed=st.integers(0, 10_000),
)
def test_intersect_lines_exact(centre, n, seed):
    rng = np.random.default_rng(seed)
    c = np.array(centre)
    dirs = rng.normal(size=(n, 3))
    dirs[:, 2] = np.abs(dirs[:, 2]) + 0.5
    starts = c + dirs * rng.uniform(0.5, 2.0, (n, 1))
    x, inliers = intersect_lines(starts, dirs)
    assert np.allclose(x, c, atol=1e-9)
    assert inliers.all()


def test_intersect_lines_trims_outliers():
    rng = np.random.default_rng(4)
    c = np.array([-0.075, 0.0, 0.0])
    dirs = rng.normal(size=(40, 3)) * [0.3, 0.3, 0.0] + [0, 0, 1]
    starts = c + dirs * 1.2 + rng.normal(0, 1e-5, (40, 3))
    starts[:4] += [0.02, -0.01, 0.0]
    x, inliers = intersect_lines(starts, dirs)
    assert np.linalg.norm(x - c) < 5e-5
    assert not inliers[:4].any() and inliers[4:].all()


def test_intersect_lines_errors():
    with pytest.raises(ValueError, match="parallel"):
        intersect_lines(np.array([[0, 0, 0], [1, 0, 0.0]]), np.array([[0, 0, 1], [0, 0, 1.0]]))
    with pytest.raises(ValueError, match="at least 2"):
        intersect_lines(np.zeros((1, 3)), np.ones((1, 3)))
    with pytest.raises(ValueError, match="directions"):
        intersect_lines(np.zeros((2, 3)), np.ones((3, 3)))


def test_block_matching_finds_known_shift():
    rng = np.random.default_rng(0)
    a = rng.random((120, 200)).astype(np.float32)
    a = np.kron(a, np.ones((1, 1), np.float32))
    shift_x, shift_y = 17, -2
    b = np.roll(np.roll(a, shift_x, axis=1), shift_y, axis=0)
    pts = np.array([[60.0, 50.0], [100.0, 70.0], [150.0, 40.0]])
    m = match_along_baseline(a, b, pts, search_x_px=30, search_y_px=4)
    assert len(m) == 3
    assert np.allclose(m.points_b - m.points_a, [shift_x, shift_y], atol=0.05)
    # no texture: nothing to match
    flat = np.ones((120, 200), np.float32)
    assert len(match_along_baseline(flat, flat, pts, 10)) == 0


def test_block_matching_errors():
    a = np.zeros((50, 50))
    with pytest.raises(ValueError, match="odd"):
        match_along_baseline(a, a, np.zeros((1, 2)), 5, patch_px=8)
    with pytest.raises(ValueError, match="search range"):
        match_along_baseline(a, a, np.zeros((1, 2)), 0)
    with pytest.raises(ValueError, match="one shape"):
        match_along_baseline(a, np.zeros((40, 50)), np.zeros((1, 2)), 5)
    with pytest.raises(ValueError, match="2x2"):
        grid_points(CameraModel(64, 48, 50, 50, 32, 24), 1, 4)


def test_coarse_centre_close_to_truth(scene):
    cal, planes, images = scene
    coarse = coarse_projector_center(cal.camera, images, planes)
    err = np.linalg.norm(coarse.center_c - cal.projector_center_c)
    # a coarse estimate (§4.2): within a few millimetres; the refinement does the rest
    assert err < 4e-3, (coarse, cal.projector_center_c)
    assert coarse.n_rays >= 50


def test_coarse_centre_errors(scene):
    cal, planes, images = scene
    with pytest.raises(ValueError, match="at least 2"):
        coarse_projector_center(cal.camera, images[:1], planes[:1])
    with pytest.raises(ValueError, match="planes"):
        coarse_projector_center(cal.camera, images, planes[:2])
    blank = [np.full(cal.camera.shape, 100, np.uint16)] * 2
    with pytest.raises(ValueError, match="fewer than 2 correspondences"):
        coarse_projector_center(cal.camera, blank, planes[:2])


def test_focal_length_eq1_analytic():
    # a point at 30 deg off-axis maps to the edge of a W = 640 pattern
    pts = np.array([[np.tan(np.radians(30.0)), 0.1, 1.0], [0.1, 0.0, 2.0]])
    assert focal_length_eq1(pts, 640) == pytest.approx(320 / np.tan(np.radians(30.0)))
    with pytest.raises(ValueError, match="in front"):
        focal_length_eq1(np.array([[1.0, 0, -1.0]]), 640)
    with pytest.raises(ValueError, match="off the projector"):
        focal_length_eq1(np.array([[0.0, 0, 1.0]]), 640)


def test_projector_for_coverage_sees_every_pixel(scene):
    cal, planes, _ = scene
    c2p = RigidTransform(np.eye(3), -cal.projector_center_c)
    proj = projector_for_coverage(cal.camera, planes, c2p, scale=1.0)
    assert proj.f == pytest.approx(cal.camera.fx)
    assert proj.cx == (proj.width - 1) / 2 and proj.cy == (proj.height - 1) / 2
    for pl in planes:
        pts = plane_points(cal.camera, pl, cal.camera.pixel_grid().reshape(-1, 2))
        assert proj.in_pattern(proj.project(c2p.apply(pts))).all()
    with pytest.raises(ValueError, match="positive"):
        projector_for_coverage(cal.camera, planes, c2p, scale=0)
    behind = [Plane([0, 0, 1.0], 0.01)]
    with pytest.raises(ValueError, match="in front"):
        projector_for_coverage(cal.camera, behind, RigidTransform(np.eye(3), [0, 0, -1.0]))


def test_reconstruction_with_true_calibration_matches_pattern(scene):
    cal, planes, images = scene
    recs = [
        reconstruct_pattern(img, cal.camera, pl, cal.projector, cal.camera_to_projector)
        for img, pl in zip(images, planes, strict=True)
    ]
    for r in recs:
        seen = np.isfinite(r)
        assert 0.2 < seen.mean() < 1.0
        corr = np.corrcoef(r[seen], cal.pattern[seen])[0, 1]
        assert corr > 0.8
    med = median_pattern(recs)
    seen_any = np.isfinite(np.stack(recs)).any(axis=0)
    assert np.isfinite(med).all()
    assert np.corrcoef(med[seen_any], cal.pattern[seen_any])[0, 1] > 0.85
    # a wrong projector centre (8 mm) decorrelates the reconstructions from the pattern
    wrong = RigidTransform(
        cal.camera_to_projector.rotation,
        cal.camera_to_projector.translation_m + np.array([0.008, 0, 0]),
    )
    r_bad = reconstruct_pattern(images[0], cal.camera, planes[0], cal.projector, wrong)
    seen = np.isfinite(r_bad)
    assert np.corrcoef(r_bad[seen], cal.pattern[seen])[0, 1] < 0.5


def test_median_pattern_and_errors():
    a = np.array([[1.0, np.nan], [3.0, np.nan]], np.float32)
    b = np.array([[2.0, 5.0], [4.0, np.nan]], np.float32)
    c = np.array([[9.0, 7.0], [np.nan, np.nan]], np.float32)
    med = median_pattern([a, b, c], fill=-1.0)
    assert np.allclose(med, [[2.0, 6.0], [3.5, -1.0]])
    with pytest.raises(ValueError, match="at least one"):
        median_pattern([])
    cam = CameraModel(64, 48, 50, 50, 31.5, 23.5)
    with pytest.raises(ValueError, match="camera is"):
        reconstruct_pattern(
            np.zeros((10, 10)),
            cam,
            Plane([0, 0, 1.0], 1.0),
            Projector(10, 10, 10, 4.5, 4.5),
            RigidTransform(),
        )


def test_crop_to_seen_keeps_the_seen_box():
    proj = Projector(40, 30, 35.0, 19.5, 14.5)
    pattern = np.arange(1200, dtype=np.float32).reshape(30, 40)
    seen = np.zeros((30, 40), bool)
    seen[5:20, 8:33] = True
    seen[27, 2] = True  # a stray pixel: below 2 % of the fullest row/column
    cropped, pat = crop_to_seen(proj, pattern, seen, min_fraction=0.1)
    assert (cropped.width, cropped.height) == (25, 15)
    assert (cropped.cx, cropped.cy) == (19.5 - 8, 14.5 - 5)
    assert pat[0, 0] == pattern[5, 8] and pat.shape == (15, 25)
    # the same ray lands on the same pattern value before and after
    ray = proj.unproject(np.array([20.0, 10.0]))
    assert np.allclose(cropped.project(ray), [12.0, 5.0])
    with pytest.raises(ValueError, match="no pattern pixel"):
        crop_to_seen(proj, pattern, np.zeros((30, 40), bool))
    with pytest.raises(ValueError, match="must both be"):
        crop_to_seen(proj, pattern, np.zeros((3, 4), bool))
