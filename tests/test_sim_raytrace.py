"""The simulator's ray tracer against analytic answers (tolerances: 1e-9 m on hits)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from core.transforms import rotvec_to_matrix
from drivers.sim.raytrace import Ball, Block, InfinitePlane, Rectangle, occluded, trace

finite = st.floats(-0.5, 0.5, allow_nan=False)


def _rays(xy: np.ndarray) -> np.ndarray:
    return np.c_[xy, np.ones(len(xy))]


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(finite, finite), min_size=1, max_size=20),
       st.floats(0.3, 5.0), st.floats(-0.6, 0.6), st.floats(-0.6, 0.6))
def test_plane_hit_is_on_the_plane(xy, d, a, b):
    n = np.array([a, b, 1.0])
    n /= np.linalg.norm(n)
    plane = InfinitePlane(n, d)
    rays = _rays(np.array(xy))
    t = plane.hit(np.zeros(3), rays)
    # analytic: t = d / (n . ray)
    np.testing.assert_allclose(t, d / (rays @ n), rtol=1e-12)
    np.testing.assert_allclose((rays * t[:, None]) @ n, d, atol=1e-9)


def test_plane_behind_and_parallel_rays_miss():
    plane = InfinitePlane(np.array([0.0, 0.0, 1.0]), 1.0)
    rays = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    assert np.all(np.isinf(plane.hit(np.zeros(3), rays)))


@settings(max_examples=40, deadline=None)
@given(st.floats(0.05, 0.3), st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.floats(0.8, 3.0),
       st.floats(-0.3, 0.3), st.floats(-0.3, 0.3))
def test_sphere_hit_matches_the_quadratic(r, cx, cy, cz, px, py):
    ball = Ball(np.array([cx, cy, cz]), r)
    ray = np.array([[px, py, 1.0]])
    t = ball.hit(np.zeros(3), ray)[0]
    # distance from the centre to the ray line decides hit or miss
    u = ray[0] / np.linalg.norm(ray[0])
    c = ball.center_m
    dist = np.linalg.norm(c - (c @ u) * u)
    if dist > r * (1 + 1e-9):
        assert np.isinf(t)
    elif dist < r * (1 - 1e-6):
        s = (c @ u) - np.sqrt(r * r - dist * dist)  # near root along the unit ray
        np.testing.assert_allclose(t * np.linalg.norm(ray[0]), s, rtol=1e-9)
        p = t * ray[0]
        np.testing.assert_allclose(np.linalg.norm(p - c), r, rtol=1e-9)


def test_sphere_from_inside_hits_the_far_side():
    ball = Ball(np.array([0.0, 0.0, 0.0]), 0.5)
    t = ball.hit(np.zeros(3), np.array([[0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(t, [0.5])


def test_rectangle_bounds():
    rect = Rectangle(np.array([0.0, 0.0, 1.0]), np.eye(3), np.array([0.2, 0.1]))
    rays = np.array([[0.19, 0.0, 1.0], [0.21, 0.0, 1.0], [0.0, 0.099, 1.0], [0.0, 0.101, 1.0]])
    t = rect.hit(np.zeros(3), rays)
    np.testing.assert_allclose(t[[0, 2]], 1.0)
    assert np.isinf(t[1]) and np.isinf(t[3])


@settings(max_examples=30, deadline=None)
@given(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
       st.tuples(st.floats(0.05, 0.4), st.floats(0.05, 0.4), st.floats(0.05, 0.4)),
       st.lists(st.tuples(st.floats(-0.4, 0.4), st.floats(-0.4, 0.4)), min_size=1, max_size=10))
def test_block_hit_against_sampled_segment(rv, size, xy):
    rot = rotvec_to_matrix(np.array(rv))
    block = Block(np.array([0.0, 0.0, 1.5]), rot, np.array(size) / 2)
    rays = _rays(np.array(xy))
    t = block.hit(np.zeros(3), rays)
    # independent answer: march along each ray and find the first inside sample
    s = np.linspace(0.5, 2.5, 4001)
    for ray, ti in zip(rays, t, strict=True):
        local = (s[:, None] * ray - block.center_m) @ rot
        inside = np.all(np.abs(local) <= block.half_extents_m, axis=1)
        if not inside.any():
            assert np.isinf(ti) or np.any(np.abs((ti * ray - block.center_m) @ rot)
                                          <= block.half_extents_m + 1e-9)
            continue
        first = s[np.argmax(inside)]
        assert abs(ti - first) <= 2 * (s[1] - s[0])
        n = block.normal_at((ti * ray)[None])[0]
        assert abs(np.linalg.norm(n) - 1) < 1e-12
        assert n @ ray < 0  # the visible face faces the camera


def test_trace_takes_the_nearest_and_reports_normals_and_local_coordinates():
    shapes = [InfinitePlane(np.array([0.0, 0.0, 1.0]), 2.0), Ball(np.array([0.0, 0.0, 1.0]), 0.1)]
    rays = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0]])
    hits = trace(shapes, np.zeros(3), rays)
    np.testing.assert_array_equal(hits.index, [1, 0])
    np.testing.assert_allclose(hits.t, [0.9, 2.0])
    np.testing.assert_allclose(hits.normals[0], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(hits.normals[1], [0, 0, -1], atol=1e-12)  # faces the camera
    np.testing.assert_allclose(hits.local[0], [0, 0, -0.1], atol=1e-12)


def test_occluded_segment():
    shapes = [InfinitePlane(np.array([0.0, 0.0, 1.0]), 2.0), Ball(np.array([0.0, 0.0, 1.0]), 0.1)]
    origin = np.array([-0.075, 0.0, 0.0])
    targets = np.array([[-0.075 + 0.0, 0.0, 2.0], [0.5, 0.0, 2.0], [0.0, 0.0, 0.9]])
    # behind the ball, beside it, and on the ball's own front surface
    blocked = occluded(shapes, origin, targets)
    assert blocked.tolist() == [True, False, False]
