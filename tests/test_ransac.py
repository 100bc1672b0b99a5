"""RANSAC for planes and spheres, the fixed-normal search and the sphere fit, on analytic data."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.metrics import plane_errors, sphere_errors
from core.primitives import Plane, Sphere
from core.ransac import (
    fit_sphere,
    fixed_normal_plane,
    ransac_plane,
    ransac_sphere,
    ransac_trials,
)


def _plane_points(plane: Plane, n: int, rng, half_m=0.5, noise_m=0.0) -> np.ndarray:
    e1 = np.cross(plane.normal, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(plane.normal, e1)
    uv = rng.uniform(-half_m, half_m, (n, 2))
    pts = plane.normal * plane.distance_m + uv[:, :1] * e1 + uv[:, 1:] * e2
    return pts + rng.normal(0.0, noise_m, (n, 1)) * plane.normal if noise_m else pts


def _sphere_cap(sphere: Sphere, n: int, rng, noise_m=0.0) -> np.ndarray:
    """Points on the camera-facing half of the sphere (the camera at the origin)."""
    towards = -sphere.center_m / np.linalg.norm(sphere.center_m)
    v = rng.normal(size=(4 * n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v = v[v @ towards > 0.3][:n]
    return sphere.center_m + v * (sphere.radius_m + rng.normal(0.0, noise_m, (len(v), 1)))


def test_trial_count_is_the_classical_formula():
    assert ransac_trials(0.99, 0.5, 3) == math.ceil(math.log(0.01) / math.log(1 - 0.125))
    assert ransac_trials(0.95, 0.2, 3) == math.ceil(math.log(0.05) / math.log(1 - 0.008))
    assert ransac_trials(0.9, 1.0) == 1
    assert ransac_trials(0.99, 1e-9, 3, max_trials=777) == 777
    assert ransac_trials(0.99, 0.3) > ransac_trials(0.90, 0.3)


@settings(max_examples=50, deadline=None)
@given(alpha=st.floats(0.9, 0.99), w=st.floats(0.05, 0.95), s=st.integers(1, 4))
def test_trial_count_is_the_smallest_reaching_the_success_probability(alpha, w, s):
    n = ransac_trials(alpha, w, s, max_trials=10**12)
    assert 1.0 - (1.0 - w**s) ** n >= alpha - 1e-12
    assert n == 1 or 1.0 - (1.0 - w**s) ** (n - 1) < alpha + 1e-12


@pytest.mark.parametrize("kwargs, match", [
    ({"alpha": 1.0, "inlier_ratio": 0.5}, "alpha"),
    ({"alpha": 0.9, "inlier_ratio": 0.0}, "inlier_ratio"),
    ({"alpha": 0.9, "inlier_ratio": 0.5, "sample_size": 0}, "sample_size"),
])
def test_trial_count_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ransac_trials(**kwargs)


def test_plane_ransac_finds_the_plane_among_outliers_with_the_planned_trials():
    rng = np.random.default_rng(3)
    truth = Plane([0.1, -0.3, 1.0], 1.4)
    inl = _plane_points(truth, 3000, rng, noise_m=0.001)
    out = rng.uniform([-1, -1, 0.5], [1, 1, 2.5], (3000, 3))
    pts = np.vstack([inl, out])
    res = ransac_plane(pts, 0.004, expected_support=3000, alpha=0.99, rng=1)
    assert res.n_trials == ransac_trials(0.99, 0.5, 3)
    ang, dist = plane_errors(res.model, truth)
    assert ang < 0.2 and dist < 0.0005
    assert res.inliers[:3000].mean() > 0.99
    assert res.support == int(res.inliers.sum())
    # outliers that happen to lie within the threshold are few
    assert res.inliers[3000:].mean() < 0.02


def test_adaptive_trials_stop_early_on_clean_data():
    rng = np.random.default_rng(4)
    pts = _plane_points(Plane([0, 0, 1], 1.0), 2000, rng, noise_m=0.0005)
    res = ransac_plane(pts, 0.003, rng=0)
    assert res.n_trials <= 64  # one batch suffices for w ≈ 1
    assert res.support > 1990


def test_local_sampling_finds_a_small_plane_that_global_sampling_misses():
    rng = np.random.default_rng(5)
    small = Plane([0.0, 0.0, 1.0], 1.0)
    pts_small = _plane_points(small, 300, rng, half_m=0.05)
    clutter = rng.uniform([-1, -1, 0.5], [1, 1, 2.5], (20000, 3))
    pts = np.vstack([pts_small, clutter])
    # cells: the small plane is one cell, the clutter spread over many
    cells = np.concatenate([np.zeros(300, int), 1 + rng.integers(0, 2000, 20000)])
    local = ransac_plane(pts, 0.002, expected_support=300, alpha=0.9, cells=cells,
                         rng=0, max_trials=300)
    assert plane_errors(local.model, small).angle_deg < 0.5
    assert local.inliers[:300].all()
    glob = ransac_plane(pts, 0.002, expected_support=300, alpha=0.9, rng=0, max_trials=300)
    assert glob.inliers[:300].sum() < 300 or plane_errors(glob.model, small).angle_deg > 0.5


@pytest.mark.parametrize("args, kwargs, match", [
    ((np.zeros((10, 2)), 0.01), {}, r"\(N, 3\)"),
    ((np.full((10, 3), np.nan), 0.01), {}, "finite"),
    ((np.zeros((2, 3)), 0.01), {}, "at least 3"),
    ((np.zeros((10, 3)), 0.0), {}, "threshold_m"),
    ((np.zeros((10, 3)), 0.01), {"alpha": 1.5}, "alpha"),
    ((np.zeros((10, 3)), 0.01), {"expected_support": 2}, "expected_support"),
    ((np.zeros((10, 3)), 0.01), {"cells": np.zeros(3, int)}, "one id per point"),
])
def test_plane_ransac_input_errors(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        ransac_plane(*args, **kwargs)


def test_plane_ransac_on_collinear_points_finds_nothing():
    pts = np.outer(np.linspace(0, 1, 50), [1.0, 2.0, 3.0]) + np.array([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="no plane"):
        ransac_plane(pts, 0.01, max_trials=100)


def test_fixed_normal_search_picks_the_most_supported_parallel_plane():
    rng = np.random.default_rng(6)
    n = np.array([0.0, 0.6, 0.8])
    top = _plane_points(Plane(n, 0.9), 500, rng, half_m=0.15, noise_m=0.001)
    floor = _plane_points(Plane(n, 1.0), 3000, rng, noise_m=0.002)
    pts = np.vstack([top, floor])
    res = fixed_normal_plane(pts, n, 0.006)
    assert res.model.distance_m == pytest.approx(1.0, abs=3e-4)
    np.testing.assert_allclose(res.model.normal, n)
    assert res.inliers[500:].mean() > 0.99 and not res.inliers[:500].any()
    only_top = fixed_normal_plane(pts, n, 0.006, max_distance_m=0.95)
    assert only_top.model.distance_m == pytest.approx(0.9, abs=3e-4)
    # a normal given pointing towards the camera is flipped to the d > 0 convention
    flipped = fixed_normal_plane(pts, -n, 0.006, max_distance_m=-0.95)
    np.testing.assert_allclose(flipped.model.normal, n)
    assert flipped.model.distance_m == pytest.approx(1.0, abs=3e-4)


def test_fixed_normal_search_errors():
    pts = np.array([[0.0, 0.0, 1.0], [0.0, 0.1, 1.0]])
    with pytest.raises(ValueError, match="normal"):
        fixed_normal_plane(pts, [0.0, 0.0, 0.0], 0.01)
    with pytest.raises(ValueError, match="threshold_m"):
        fixed_normal_plane(pts, [0.0, 0.0, 1.0], -1.0)
    with pytest.raises(ValueError, match="no points in the allowed"):
        fixed_normal_plane(pts, [0.0, 0.0, 1.0], 0.01, min_distance_m=2.0)


def test_sphere_fit_is_exact_on_exact_points_and_close_on_noisy_ones():
    rng = np.random.default_rng(7)
    truth = Sphere([0.05, -0.02, 1.1], 0.105)
    exact = fit_sphere(_sphere_cap(truth, 400, rng))
    assert sphere_errors(exact, truth).radius_m < 1e-9
    assert sphere_errors(exact, truth).center_m < 1e-9
    noisy = fit_sphere(_sphere_cap(truth, 3000, rng, noise_m=0.001),
                       initial=Sphere([0.0, 0.0, 1.0], 0.2))
    assert sphere_errors(noisy, truth).radius_m < 3e-4


def test_sphere_fit_errors():
    with pytest.raises(ValueError, match="at least 4"):
        fit_sphere(np.zeros((3, 3)))
    coplanar = np.c_[np.random.default_rng(0).normal(size=(20, 2)), np.ones(20)]
    with pytest.raises(ValueError, match="coplanar"):
        fit_sphere(coplanar)


def test_sphere_ransac_with_background_outliers():
    rng = np.random.default_rng(8)
    truth = Sphere([0.0, 0.05, 1.2], 0.105)
    cap = _sphere_cap(truth, 2000, rng, noise_m=0.0008)
    wall = _plane_points(Plane([0, 0, 1], 1.6), 1500, rng, half_m=0.3)
    pts = np.vstack([cap, wall])
    res = ransac_sphere(pts, 0.0025, rng=0)
    err = sphere_errors(res.model, truth)
    assert err.radius_m < 5e-4 and err.center_m < 1e-3
    assert res.inliers[:2000].mean() > 0.98 and res.inliers[2000:].mean() < 0.02


def test_sphere_ransac_errors():
    rng = np.random.default_rng(9)
    flat = _plane_points(Plane([0, 0, 1], 1.0), 500, rng)
    with pytest.raises(ValueError, match="no admissible sphere"):
        ransac_sphere(flat, 0.0025, radius_range_m=(0.01, 0.3), max_trials=200)
    with pytest.raises(ValueError, match="radius_range_m"):
        ransac_sphere(flat, 0.0025, radius_range_m=(0.3, 0.1))
    with pytest.raises(ValueError, match="at least 4"):
        ransac_sphere(flat[:3], 0.0025)
    with pytest.raises(ValueError, match="alpha"):
        ransac_sphere(flat, 0.0025, alpha=0.0)


def test_sphere_ransac_refuses_a_polished_sphere_outside_the_radius_range():
    rng = np.random.default_rng(10)
    truth = Sphere([0.0, 0.0, 1.5], 0.30)
    cap = _sphere_cap(truth, 2000, rng, noise_m=0.001)
    # noisy samples give admissible hypotheses just below 0.3 m; the polish lands on 0.3 m
    with pytest.raises(ValueError, match="outside"):
        ransac_sphere(cap, 0.0025, radius_range_m=(0.01, 0.299), rng=0)
