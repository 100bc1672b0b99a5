"""core.camera and core.sensor: projection against OpenCV, round trips, undistortion, errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.camera import CameraModel, Distortion
from core.sensor import Calibration, Projector
from core.transforms import RigidTransform

# Coefficient ranges where each model is invertible over the sampled field of view
# (the radial map stays monotonic), so a round trip has one right answer.
BROWN = st.tuples(
    st.floats(-0.2, 0.2), st.floats(-0.05, 0.05), st.floats(-0.01, 0.01),
    st.floats(-0.01, 0.01), st.floats(-0.02, 0.02),
)
KB = st.tuples(st.floats(-0.05, 0.05), st.floats(-0.01, 0.01), st.floats(-0.005, 0.005),
               st.floats(-0.001, 0.001))
SETTINGS = settings(max_examples=40, deadline=None)


def camera(dist: Distortion | None = None) -> CameraModel:
    return CameraModel(640, 480, 570.3, 571.9, 319.2, 241.7, dist or Distortion())


def distortion_for(model: str, coeffs) -> Distortion:
    if model == "brown4":
        return Distortion("brown", coeffs[:4])
    if model == "brown5":
        return Distortion("brown", coeffs)
    return Distortion(model, coeffs)


def sample_points(seed: int, n: int = 200, half: float = 0.5) -> np.ndarray:
    """Camera-frame points with normalised coordinates in [-half, half]² at depths 0.5–4 m."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-half, half, (n, 2))
    z = rng.uniform(0.5, 4.0, n)
    return np.column_stack([xy * z[:, None], z])


# -- against OpenCV ----------------------------------------------------------------------------


@SETTINGS
@given(BROWN, st.integers(0, 2**32 - 1), st.sampled_from(["brown4", "brown5"]))
def test_brown_projection_matches_opencv(coeffs, seed, which):
    cam = camera(distortion_for(which, coeffs))
    pts = sample_points(seed)
    ours = cam.project(pts)
    ref, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K,
                               cam.distortion.opencv_coeffs())
    np.testing.assert_allclose(ours, ref.reshape(-1, 2), atol=1e-8)


@SETTINGS
@given(KB, st.integers(0, 2**32 - 1))
def test_kannala_brandt_projection_matches_opencv_fisheye(coeffs, seed):
    cam = camera(Distortion("kannala_brandt", coeffs))
    pts = sample_points(seed, half=1.2)  # up to ~60° off axis
    ours = cam.project(pts)
    # cv2.fisheye wants float64 points of shape (N, 1, 3) and D of shape (4,)
    ref, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K,
                                       cam.distortion.opencv_coeffs())
    np.testing.assert_allclose(ours, ref.reshape(-1, 2), atol=1e-8)


def test_undistort_agrees_with_opencv():
    cam = camera(Distortion("brown", (-0.15, 0.04, 0.002, -0.003, 0.01)))
    pix = cam.project(sample_points(3))
    ours = cam.unproject(pix)[:, :2]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    ref = cv2.undistortPoints(pix.reshape(-1, 1, 2), cam.K, cam.distortion.opencv_coeffs(),
                              None, None, None, crit).reshape(-1, 2)
    np.testing.assert_allclose(ours, ref, atol=1e-9)


# -- round trips ----------------------------------------------------------------------------


@SETTINGS
@given(st.sampled_from(["none", "brown4", "brown5", "kannala_brandt"]), BROWN, KB,
       st.integers(0, 2**32 - 1))
def test_project_unproject_round_trip(model, brown, kb, seed):
    coeffs = kb if model == "kannala_brandt" else brown
    cam = camera(Distortion() if model == "none" else distortion_for(model, coeffs))
    pts = sample_points(seed)
    pix = cam.project(pts)
    rays = cam.unproject(pix)
    assert rays.shape == pts.shape
    np.testing.assert_allclose(rays[:, 2], 1.0)
    np.testing.assert_allclose(rays * pts[:, 2:3], pts, atol=1e-9)
    np.testing.assert_allclose(cam.project(rays), pix, atol=1e-7)


@SETTINGS
@given(BROWN, KB, st.integers(0, 2**32 - 1))
def test_undistort_converges(brown, kb, seed):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.5, 0.5, (500, 2))
    for dist in (Distortion("brown", brown), Distortion("kannala_brandt", kb)):
        back = dist.distort(dist.undistort(xy))
        np.testing.assert_allclose(back, xy, atol=1e-12)


def test_vectorised_over_leading_axes():
    cam = camera(Distortion("brown", (0.1, 0.01, 0.0, 0.0)))
    pts = sample_points(1, n=24).reshape(2, 3, 4, 3)
    pix = cam.project(pts)
    assert pix.shape == (2, 3, 4, 2)
    np.testing.assert_allclose(pix.reshape(-1, 2), cam.project(pts.reshape(-1, 3)))
    assert cam.unproject(pix).shape == (2, 3, 4, 3)
    assert cam.project(np.array([0.0, 0.0, 1.0])).shape == (2,)


def test_points_behind_the_camera_are_nan():
    cam = camera()
    pix = cam.project(np.array([[0.1, 0.2, -1.0], [0.1, 0.2, 0.0], [0.0, 0.0, 2.0]]))
    assert np.all(np.isnan(pix[:2])) and np.allclose(pix[2], [cam.cx, cam.cy])


def test_kannala_brandt_with_zero_coefficients_is_equidistant_not_pinhole():
    dist = Distortion("kannala_brandt", (0.0, 0.0, 0.0, 0.0))
    assert not dist.is_identity
    xy = np.array([[1.0, 0.0], [0.3, -0.4]])
    r = np.hypot(xy[:, 0], xy[:, 1])
    np.testing.assert_allclose(dist.distort(xy), xy * (np.arctan(r) / r)[:, None])
    np.testing.assert_allclose(dist.undistort(dist.distort(xy)), xy, atol=1e-12)


def test_kannala_brandt_centre_and_undistort_clip():
    dist = Distortion("kannala_brandt", (0.01, 0.0, 0.0, 0.0))
    np.testing.assert_array_equal(dist.distort(np.zeros((1, 2))), np.zeros((1, 2)))
    np.testing.assert_array_equal(dist.undistort(np.zeros((1, 2))), np.zeros((1, 2)))
    # a distorted radius beyond θd(π/2) maps to the edge of the model's field of view
    far = dist.undistort(np.array([[10.0, 0.0]]))
    assert np.isfinite(far).all() and far[0, 0] > 1e6


def test_pinhole_by_hand():
    cam = CameraModel(4, 3, 2.0, 3.0, 1.5, 1.0)
    np.testing.assert_allclose(cam.project([1.0, -1.0, 2.0]), [2.5, -0.5])
    np.testing.assert_allclose(cam.unproject([2.5, -0.5]), [0.5, -0.5, 1.0])
    np.testing.assert_array_equal(cam.K, [[2, 0, 1.5], [0, 3, 1.0], [0, 0, 1]])
    assert cam.shape == (3, 4)
    grid = cam.pixel_grid()
    assert grid.shape == (3, 4, 2) and tuple(grid[2, 3]) == (3.0, 2.0)
    rays = cam.ray_image()
    assert rays.shape == (3, 4, 3)
    np.testing.assert_allclose(cam.project(rays), grid, atol=1e-12)


def test_scaled_keeps_pixel_centres():
    cam = camera(Distortion("brown", (0.1, 0.0, 0.0, 0.0)))
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (320, 240)
    pts = sample_points(5)
    # a point at pixel u in the full image is at (u + 0.5) * 0.5 - 0.5 in the half image
    np.testing.assert_allclose(half.project(pts), (cam.project(pts) + 0.5) * 0.5 - 0.5, atol=1e-9)
    assert half.distortion == cam.distortion
    assert CameraModel(1, 1, 1.0, 1.0, 0.0, 0.0).scaled(0.1).shape == (1, 1)


def test_to_dict_and_coefficients():
    cam = camera(Distortion("brown", (0.1, 0.2, 0.3, 0.4)))
    d = cam.to_dict()
    assert d == {"width": 640, "height": 480, "fx": 570.3, "fy": 571.9, "cx": 319.2, "cy": 241.7,
                 "distortion": {"model": "brown", "coeffs": [0.1, 0.2, 0.3, 0.4]}}
    np.testing.assert_array_equal(cam.distortion.opencv_coeffs(), [0.1, 0.2, 0.3, 0.4, 0.0])
    np.testing.assert_array_equal(Distortion("brown", (1, 2, 3, 4, 5)).opencv_coeffs(),
                                  [1, 2, 3, 4, 5])
    assert Distortion("none", (0.0, 0.0)).coeffs == ()
    assert Distortion("brown", (0, 0, 0, 0)).is_identity
    assert not Distortion("kannala_brandt", (0.1, 0, 0, 0)).is_identity
    assert Distortion().opencv_coeffs().shape == (0,)


@pytest.mark.parametrize(("model", "coeffs", "pattern"), [
    ("fisheye", (), "is not one of"),
    ("none", (0.1,), "takes no coefficients"),
    ("brown", (0.1, 0.2), "takes 4 or 5 coefficients, got 2"),
    ("kannala_brandt", (0.1, 0.2, 0.3, 0.4, 0.5), "takes 4 coefficients, got 5"),
    ("brown", (0.1, np.nan, 0, 0), "finite"),
])
def test_distortion_errors(model, coeffs, pattern):
    with pytest.raises(ValueError, match=pattern):
        Distortion(model, coeffs)


@pytest.mark.parametrize(("args", "pattern"), [
    ((0, 480, 500, 500, 320, 240), "size must be positive"),
    ((640, -1, 500, 500, 320, 240), "size must be positive"),
    ((640, 480, np.inf, 500, 320, 240), "fx must be finite"),
    ((640, 480, 500, 500, np.nan, 240), "cx must be finite"),
    ((640, 480, 500, 0.0, 320, 240), "focal lengths must be positive"),
])
def test_camera_errors(args, pattern):
    with pytest.raises(ValueError, match=pattern):
        CameraModel(*args)


# -- projector and calibration (core.sensor) ------------------------------------------------


def test_projector_round_trip_and_pattern_bounds():
    proj = Projector(633, 495, 580.0, 316.0, 247.0)
    pts = sample_points(9)
    pix = proj.project(pts)
    np.testing.assert_allclose(proj.unproject(pix) * pts[:, 2:3], pts, atol=1e-12)
    np.testing.assert_allclose(proj.project([0.0, 0.0, 1.0]), [316.0, 247.0])
    assert np.all(np.isnan(proj.project([0.0, 0.0, -1.0])))
    inside = proj.in_pattern(np.array([[0, 0], [632, 494], [632.5, 10], [-0.1, 3], [np.nan, 3]]))
    assert inside.tolist() == [True, True, False, False, False]
    assert proj.in_pattern(np.array([[1.0, 1.0]]), margin=2.0).tolist() == [False]
    assert proj.to_dict() == {"width": 633, "height": 495, "f": 580.0, "cx": 316.0, "cy": 247.0}


@pytest.mark.parametrize(("args", "pattern"), [
    ((0, 10, 5, 1, 1), "size must be positive"),
    ((10, 10, np.nan, 1, 1), "f must be finite"),
    ((10, 10, -5, 1, 1), "focal length must be positive"),
])
def test_projector_errors(args, pattern):
    with pytest.raises(ValueError, match=pattern):
        Projector(*args)


def test_calibration_geometry_and_pattern_shape():
    t = RigidTransform(np.eye(3), [-0.075, 0.0, 0.0])
    proj = Projector(8, 6, 10.0, 3.5, 2.5)
    cal = Calibration(camera(), proj, t, np.ones((6, 8)))
    assert cal.pattern.dtype == np.float32
    np.testing.assert_allclose(cal.projector_center_c, [0.075, 0.0, 0.0])
    assert cal.baseline_m == pytest.approx(0.075)
    with pytest.raises(ValueError, match="pattern is 6x8 but the projector is 8x6"):
        Calibration(camera(), proj, t, np.ones((8, 6)))
