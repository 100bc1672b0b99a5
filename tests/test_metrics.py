"""Metrics against analytic answers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.metrics import cuboid_errors, flatness_deviation, plane_errors, sphere_errors
from core.primitives import Cuboid, Plane, Sphere
from core.transforms import rotvec_to_matrix


@settings(max_examples=30, deadline=None)
@given(angle=st.floats(1e-7, 3.0), dd=st.floats(-0.5, 0.5), axis=st.floats(0, 2 * np.pi))
def test_plane_errors_recover_a_known_rotation_and_offset(angle, dd, axis):
    n = np.array([0.1, -0.2, 1.0])
    n /= np.linalg.norm(n)
    perp = np.cross(n, [1.0, 0.0, 0.0])
    perp /= np.linalg.norm(perp)
    perp = rotvec_to_matrix(n * axis) @ perp
    truth = Plane(n, 1.5)
    est = Plane(rotvec_to_matrix(perp * angle) @ n, 1.5 + dd)
    err = plane_errors(est, truth)
    assert err.angle_deg == pytest.approx(np.degrees(angle), rel=1e-6, abs=1e-9)
    assert err.distance_m == pytest.approx(abs(dd), abs=1e-12)
    angle_deg, distance_m = err  # unpacks as the contract's (angle_deg, distance_m)
    assert angle_deg == err.angle_deg and distance_m == err.distance_m


def test_sphere_errors():
    err = sphere_errors(Sphere([0.0, 0.003, 1.004], 0.1045), Sphere([0.0, 0.0, 1.0], 0.105))
    assert err.radius_m == pytest.approx(0.0005)
    assert err.center_m == pytest.approx(0.005)


def test_cuboid_errors_sort_length_and_width_and_sum_absolute_differences():
    truth = Cuboid([0.0, 0.0, 1.0], np.eye(3), [0.324, 0.264, 0.10])
    # the same box with length and width swapped (rotated by 90° about its height)
    swapped = Cuboid([0.0, 0.0, 1.0], rotvec_to_matrix([0, 0, np.pi / 2]), [0.264, 0.324, 0.10])
    assert cuboid_errors(swapped, truth).dimension_m == pytest.approx(0.0, abs=1e-12)
    est = Cuboid([0.0, 0.004, 1.003], np.eye(3), [0.260, 0.330, 0.098])
    err = cuboid_errors(est, truth)
    np.testing.assert_allclose(err.dims_m, [0.006, 0.004, 0.002], atol=1e-12)
    assert err.dimension_m == pytest.approx(0.012)
    assert err.center_m == pytest.approx(0.005)


def test_metrics_refuse_the_wrong_primitive():
    with pytest.raises(TypeError, match="Plane"):
        plane_errors(Sphere([0, 0, 1], 0.1), Plane([0, 0, 1], 1.0))
    with pytest.raises(TypeError, match="Sphere"):
        sphere_errors(Plane([0, 0, 1], 1.0), Sphere([0, 0, 1], 0.1))
    with pytest.raises(TypeError, match="Cuboid"):
        cuboid_errors(Plane([0, 0, 1], 1.0), Plane([0, 0, 1], 1.0))


def _points_with_offsets(plane: Plane, offsets: np.ndarray, rng) -> np.ndarray:
    e1 = np.cross(plane.normal, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(plane.normal, e1)
    uv = rng.uniform(-0.5, 0.5, (len(offsets), 2))
    base = plane.normal * plane.distance_m + uv[:, :1] * e1 + uv[:, 1:] * e2
    return base + offsets[:, None] * plane.normal


def test_flatness_deviation_against_a_given_plane():
    rng = np.random.default_rng(0)
    plane = Plane([0.2, 0.1, 1.0], 1.2)
    offsets = rng.uniform(-0.002, 0.003, 500)
    offsets[:2] = [0.004, -0.0025]
    pts = _points_with_offsets(plane, offsets, rng)
    fd = flatness_deviation(pts, plane)
    assert fd.e_pos_m == pytest.approx(0.004) and fd.e_pos == fd.e_pos_m
    assert fd.e_neg_m == pytest.approx(-0.0025) and fd.e_neg == fd.e_neg_m
    assert fd.fd_m == pytest.approx(0.0065) and fd.fd == fd.fd_m
    assert fd.rms_m == pytest.approx(np.sqrt(np.mean(offsets**2)))
    assert fd.n_points == 500 and fd.percentile is None
    robust = flatness_deviation(pts, plane, percentile=95)
    assert robust.e_pos_m == pytest.approx(np.percentile(offsets, 95))
    assert robust.e_neg_m == pytest.approx(np.percentile(offsets, 5))
    assert robust.fd_m < fd.fd_m


def test_flatness_deviation_fits_the_plane_when_none_is_given_and_skips_nan():
    rng = np.random.default_rng(1)
    plane = Plane([0.0, 0.3, 1.0], 2.0)
    # each in-plane position carries +1 mm and −1 mm: the least-squares plane is the true one
    half = _points_with_offsets(plane, np.zeros(200), rng)
    pts = np.vstack([half + 0.001 * plane.normal, half - 0.001 * plane.normal])
    pts = np.vstack([pts, [[np.nan, 0.0, 1.0]]])
    fd = flatness_deviation(pts)
    assert fd.n_points == 400
    assert fd.fd_m == pytest.approx(0.002, rel=1e-6)


def test_flatness_deviation_errors():
    with pytest.raises(ValueError, match="at least 3"):
        flatness_deviation(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="percentile"):
        flatness_deviation(np.random.default_rng(0).normal(size=(10, 3)), percentile=40)
    with pytest.raises(TypeError, match="Plane"):
        flatness_deviation(np.random.default_rng(0).normal(size=(10, 3)), Sphere([0, 0, 1], 1.0))
