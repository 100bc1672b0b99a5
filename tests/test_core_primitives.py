"""core.primitives: ray intersections against analytic answers, normals, params and JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.primitives import (
    PRIMITIVE_KINDS,
    Cuboid,
    Plane,
    Sphere,
    primitive_from_json,
    primitive_kind,
)
from core.transforms import rotvec_to_matrix

SETTINGS = settings(max_examples=40, deadline=None)
SEEDS = st.integers(0, 2**32 - 1)


def random_rays(seed: int, n: int = 300, spread: float = 0.6):
    """Origins near the camera centre and forward-looking directions (not unit length)."""
    rng = np.random.default_rng(seed)
    origins = rng.normal(scale=0.1, size=(n, 3))
    dirs = np.column_stack([rng.uniform(-spread, spread, (n, 2)), np.ones(n)])
    dirs *= rng.uniform(0.5, 2.0, (n, 1))
    return origins, dirs


# -- plane ----------------------------------------------------------------------------------


def test_plane_normalises_and_keeps_d_positive():
    p = Plane([0.0, 0.0, -2.0], -1.5)
    np.testing.assert_array_equal(p.normal, [0.0, 0.0, 1.0])
    assert p.distance_m == 1.5
    assert Plane([0, 0, 1], 0.0).distance_m == 0.0


@SETTINGS
@given(SEEDS)
def test_plane_intersection_analytic(seed):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=3) + np.array([0, 0, 3.0])
    plane = Plane(n, rng.uniform(0.5, 3.0))
    o, d = random_rays(seed)
    t, normals = plane.intersect(o, d)
    expected = (plane.distance_m - o @ plane.normal) / (d @ plane.normal)
    hit = expected > 0
    np.testing.assert_allclose(t[hit], expected[hit], rtol=1e-12)
    assert np.all(np.isinf(t[~hit])) and np.all(np.isnan(normals[~hit]))
    pts = o[hit] + t[hit, None] * d[hit]
    np.testing.assert_allclose(plane.signed_distance(pts), 0.0, atol=1e-9)
    # the normal faces the ray's origin: against the ray direction
    assert np.all(np.einsum("ij,ij->i", normals[hit], d[hit]) < 0)
    np.testing.assert_allclose(np.linalg.norm(normals[hit], axis=1), 1.0)


def test_plane_by_hand_origin_behind_parallel_and_beyond():
    plane = Plane([0, 0, 1], 2.0)
    t, nrm = plane.intersect(np.zeros(3), np.array([[0, 0, 1.0], [0, 0, 2.0], [1, 0, 0.0],
                                                    [0, 0, -1.0]]))
    np.testing.assert_allclose(t[:2], [2.0, 1.0])
    assert np.isinf(t[2]) and np.isinf(t[3])  # parallel; pointing away
    np.testing.assert_array_equal(nrm[0], [0, 0, -1.0])
    # from beyond the plane, looking back: the face seen is +n
    t, nrm = plane.intersect([0.0, 0.0, 5.0], [0.0, 0.0, -1.0])
    assert t == pytest.approx(3.0)
    np.testing.assert_array_equal(nrm, [0, 0, 1.0])
    # an origin off the camera centre, single ray, broadcast shape
    t, _ = plane.intersect([0.3, -0.2, 1.0], np.array([[[0.0, 0.0, 1.0]]]))
    assert t.shape == (1, 1) and t[0, 0] == pytest.approx(1.0)


def test_plane_fit_exact_and_signed_distance():
    truth = Plane([0.1, -0.2, 1.0], 1.3)
    rng = np.random.default_rng(0)
    u = np.cross(truth.normal, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(truth.normal, u)
    a, b = rng.normal(size=(2, 50))
    pts = truth.normal * truth.distance_m + a[:, None] * u + b[:, None] * v
    fit = Plane.fit(pts)
    np.testing.assert_allclose(fit.normal, truth.normal, atol=1e-12)
    assert fit.distance_m == pytest.approx(truth.distance_m, abs=1e-12)
    assert truth.signed_distance(truth.normal * 2.0) == pytest.approx(2.0 - 1.3)


@pytest.mark.parametrize(("pts", "pattern"), [
    (np.zeros((2, 3)), "at least 3 points, got 2"),
    (np.outer(np.arange(5.0), [1, 2, 3]), "collinear"),
])
def test_plane_fit_errors(pts, pattern):
    with pytest.raises(ValueError, match=pattern):
        Plane.fit(pts)


@pytest.mark.parametrize(("normal", "d", "pattern"), [
    ([0, 1], 1.0, "3 finite values"), ([0, np.nan, 1], 1.0, "3 finite values"),
    ([0, 0, 1], np.inf, "3 finite values"), ([0, 0, 0], 1.0, "must not be zero"),
])
def test_plane_errors(normal, d, pattern):
    with pytest.raises(ValueError, match=pattern):
        Plane(normal, d)


def test_plane_params():
    p = Plane([0.2, 0.1, 1.0], 1.7)
    np.testing.assert_allclose(p.to_params(), p.normal * 1.7)
    q = Plane.from_params(p.to_params())
    np.testing.assert_allclose(q.normal, p.normal)
    assert q.distance_m == pytest.approx(1.7)
    for bad in ([0.0, 0.0, 0.0], [np.nan, 0, 1]):
        with pytest.raises(ValueError, match="finite and non-zero"):
            Plane.from_params(bad)


# -- sphere ---------------------------------------------------------------------------------


def test_sphere_by_hand_front_inside_tangent_miss_behind():
    s = Sphere([0.0, 0.0, 2.0], 0.5)
    dirs = np.array([[0, 0, 1.0], [0.25, 0, 1.0], [1, 0, 0.0], [0, 0, -1.0]])
    t, nrm = s.intersect(np.zeros(3), dirs)
    assert t[0] == pytest.approx(1.5)
    np.testing.assert_allclose(nrm[0], [0, 0, -1.0])
    # inside the cone of the sphere: tan α = 0.25 < r / sqrt(|c|² − r²) = 0.5 / sqrt(3.75)
    assert np.isfinite(t[1])
    assert np.isinf(t[2]) and np.isinf(t[3])
    # grazing: a ray at exactly the tangent touches at one point
    tangent = np.array([0.5, 0.0, 2.0 - 0.0])  # ray x = 0.5 parallel to z from (0.5, 0, 0)
    t, nrm = s.intersect([0.5, 0.0, 0.0], [0.0, 0.0, 1.0])
    assert t == pytest.approx(2.0)
    np.testing.assert_allclose(nrm, [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose([0.5, 0, 0] + t * np.array([0, 0, 1.0]), tangent)
    # from inside: the far wall, normal pointing out (along the ray)
    t, nrm = s.intersect([0.0, 0.0, 2.0], [0.0, 0.0, 1.0])
    assert t == pytest.approx(0.5)
    np.testing.assert_allclose(nrm, [0, 0, 1.0])
    # a ray that passes beside
    t, nrm = s.intersect([0.6, 0.0, 0.0], [0.0, 0.0, 1.0])
    assert np.isinf(t) and np.all(np.isnan(nrm))


@SETTINGS
@given(SEEDS)
def test_sphere_intersection_analytic(seed):
    rng = np.random.default_rng(seed)
    s = Sphere(rng.normal(scale=0.3, size=3) + np.array([0, 0, 2.0]), rng.uniform(0.1, 0.8))
    o, d = random_rays(seed)
    t, nrm = s.intersect(o, d)
    # independent: the smaller positive root of |o + t d − c|² = r²
    oc = o - s.center_m
    a = np.einsum("ij,ij->i", d, d)
    b = 2 * np.einsum("ij,ij->i", oc, d)
    c = np.einsum("ij,ij->i", oc, oc) - s.radius_m**2
    for i in range(len(t)):
        roots = np.roots([a[i], b[i], c[i]])
        pos = [r.real for r in roots if abs(r.imag) < 1e-12 and r.real > 1e-9]
        if pos:
            assert t[i] == pytest.approx(min(pos), rel=1e-9)
            p = o[i] + t[i] * d[i]
            np.testing.assert_allclose(nrm[i], (p - s.center_m) / s.radius_m, atol=1e-9)
        else:
            assert np.isinf(t[i])


@pytest.mark.parametrize(("center", "radius", "pattern"), [
    ([0, 0], 1.0, "center_m must have 3 elements"), ([0, 0, np.nan], 1.0, "must be finite"),
    ([0, 0, 1], 0.0, "radius_m must be positive"), ([0, 0, 1], np.nan, "radius_m must be"),
])
def test_sphere_errors(center, radius, pattern):
    with pytest.raises(ValueError, match=pattern):
        Sphere(center, radius)


def test_sphere_params():
    s = Sphere([0.1, 0.2, 1.5], 0.105)
    np.testing.assert_array_equal(s.to_params(), [0.1, 0.2, 1.5, 0.105])
    back = Sphere.from_params(s.to_params())
    np.testing.assert_array_equal(back.center_m, s.center_m)
    assert back.radius_m == s.radius_m


# -- cuboid ---------------------------------------------------------------------------------


def test_cuboid_by_hand_axis_aligned():
    box = Cuboid([0.0, 0.0, 3.0], np.eye(3), [1.0, 2.0, 0.5])
    t, nrm = box.intersect(np.zeros(3), np.array([[0, 0, 1.0], [0.1, 0.2, 1.0], [1, 0, 0.0],
                                                  [0, 0, -1.0]]))
    np.testing.assert_allclose(t[:2], [2.75, 2.75])
    np.testing.assert_allclose(nrm[0], [0, 0, -1.0])
    assert np.isinf(t[2]) and np.isinf(t[3])
    # from the side, an origin off the camera centre: the face x = -0.5
    t, nrm = box.intersect([-2.0, 0.3, 3.1], [1.0, 0.0, 0.0])
    assert t == pytest.approx(1.5)
    np.testing.assert_allclose(nrm, [-1.0, 0, 0])
    # from inside: the exit face, normal pointing out
    t, nrm = box.intersect([0.0, 0.0, 3.0], [0.0, 1.0, 0.0])
    assert t == pytest.approx(1.0)
    np.testing.assert_allclose(nrm, [0, 1.0, 0])
    # parallel to a slab and outside it: a miss
    t, _ = box.intersect([0.0, 1.5, 0.0], [0.0, 0.0, 1.0])
    assert np.isinf(t)
    # grazing along the face x = +0.5: the ray lies in the box surface and touches it
    t, _ = box.intersect([0.5, 0.0, 0.0], [0.0, 0.0, 1.0])
    assert t == pytest.approx(2.75)
    # behind the origin
    t, _ = box.intersect([0.0, 0.0, 5.0], [0.0, 0.0, 1.0])
    assert np.isinf(t)


@SETTINGS
@given(SEEDS)
def test_cuboid_intersection_against_transformed_slabs(seed):
    rng = np.random.default_rng(seed)
    rot = rotvec_to_matrix(rng.normal(size=3))
    center = rng.normal(scale=0.2, size=3) + np.array([0, 0, 2.5])
    box = Cuboid(center, rot, rng.uniform(0.1, 0.8, 3))
    o, d = random_rays(seed)
    t, nrm = box.intersect(o, d)
    # independent check in the box frame, ray by ray, with the textbook slab method
    ol, dl = box.to_local(o), d @ box.rotation
    h = box.half_extents
    for i in range(len(t)):
        lo, hi = -np.inf, np.inf
        for k in range(3):
            if abs(dl[i, k]) < 1e-300:
                if abs(ol[i, k]) > h[k]:
                    lo, hi = np.inf, -np.inf
                continue
            a, b = sorted(((-h[k] - ol[i, k]) / dl[i, k], (h[k] - ol[i, k]) / dl[i, k]))
            lo, hi = max(lo, a), min(hi, b)
        if hi >= max(lo, 1e-9):
            want = lo if lo > 1e-9 else hi
            assert t[i] == pytest.approx(want, rel=1e-9)
            p_local = box.to_local(o[i] + t[i] * d[i])
            face = np.argmax(np.abs(p_local) / h)
            assert abs(p_local[face]) == pytest.approx(h[face], rel=1e-9)
            expected_n = np.zeros(3)
            expected_n[face] = np.sign(p_local[face])
            np.testing.assert_allclose(nrm[i], box.rotation @ expected_n, atol=1e-9)
        else:
            assert np.isinf(t[i]) and np.all(np.isnan(nrm[i]))


def test_cuboid_corners_local_and_params():
    rot = rotvec_to_matrix([0.1, -0.3, 0.7])
    box = Cuboid([0.1, 0.0, 2.0], rot, [0.324, 0.264, 0.1])
    corners = box.corners()
    assert corners.shape == (8, 3)
    np.testing.assert_allclose(np.abs(box.to_local(corners)), np.tile(box.half_extents, (8, 1)))
    np.testing.assert_allclose(box.to_local(corners[0]), -box.half_extents)
    np.testing.assert_allclose(corners.mean(axis=0), box.center_m)
    p = box.to_params()
    assert p.shape == (9,)
    np.testing.assert_allclose(p[:3], [0.324, 0.264, 0.1])
    back = Cuboid.from_params(p)
    np.testing.assert_allclose(back.rotation, rot, atol=1e-12)
    np.testing.assert_allclose(back.center_m, box.center_m)


def test_cuboid_rotation_is_reorthonormalised():
    rot = rotvec_to_matrix([0.2, 0.1, 0.0]) + 1e-7
    box = Cuboid([0, 0, 1], rot, [1, 1, 1])
    np.testing.assert_allclose(box.rotation.T @ box.rotation, np.eye(3), atol=1e-14)


@pytest.mark.parametrize(("kwargs", "pattern"), [
    ({"size_m": [1, 0, 1]}, "size_m must be positive"),
    ({"size_m": [1, 1]}, "size_m must have 3 elements"),
    ({"rotation": np.diag([1.0, 1.0, -1.0])}, "rotation must be a 3x3 rotation"),
    ({"rotation": np.eye(3) * 2}, "rotation must be a 3x3 rotation"),
    ({"center_m": [0, np.inf, 1]}, "center_m must be finite"),
])
def test_cuboid_errors(kwargs, pattern):
    args = {"center_m": [0, 0, 1], "rotation": np.eye(3), "size_m": [1, 1, 1], **kwargs}
    with pytest.raises(ValueError, match=pattern):
        Cuboid(**args)


# -- JSON -----------------------------------------------------------------------------------


def test_json_keys_exactly_as_design():
    plane = Plane([0, 0, 1], 1.0)
    sphere = Sphere([0, 0, 1], 0.1)
    box = Cuboid([0, 0, 1], np.eye(3), [0.3, 0.2, 0.1])
    assert set(plane.to_json()) == {"normal", "distance_m"}
    assert set(sphere.to_json()) == {"center_m", "radius_m"}
    assert set(box.to_json()) == {"center_m", "rotation", "size_m"}
    for prim in (plane, sphere, box):
        text = json.dumps(prim.to_json())
        back = primitive_from_json(json.loads(text))
        assert type(back) is type(prim) and primitive_kind(back) == prim.kind
        assert PRIMITIVE_KINDS[prim.kind] is type(prim)
        np.testing.assert_allclose(back.to_params(), prim.to_params())
        assert primitive_from_json(prim.to_json(), kind=prim.kind).kind == prim.kind


@pytest.mark.parametrize(("data", "kind", "pattern"), [
    ([1, 2], None, "must be a JSON object, got list"),
    ({"center_m": [0, 0, 1]}, None, "cannot tell the primitive"),
    ({"normal": [0, 0, 1], "distance_m": 1}, "sphere",
     "expected a sphere but the JSON describes a plane"),
    ({"normal": [0, 0, 1]}, None, "plane JSON is missing the field 'distance_m'"),
    ({"radius_m": 1.0}, None, "sphere JSON is missing the field 'center_m'"),
    ({"center_m": [0, 0, 1], "size_m": [1, 1, 1]}, None, "missing the field 'rotation'"),
    ({"center_m": [0, 0, 1], "radius_m": -1}, None, "invalid sphere: .*radius_m must be positive"),
    ({"center_m": [0, 0, 1], "rotation": "x", "size_m": [1, 1, 1]}, None, "invalid cuboid"),
    ({"normal": [0, 0, 0], "distance_m": 1}, None, "invalid plane"),
])
def test_json_errors(data, kind, pattern):
    with pytest.raises(ValueError, match=pattern):
        primitive_from_json(data, kind=kind)
