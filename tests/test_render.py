"""Virtual views (paper eq. 3): analytic cases, validity, Jacobians against finite differences."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.camera import CameraModel
from core.primitives import Cuboid, Plane, Sphere
from core.render import (
    PatternLookup,
    RayBundle,
    bilinear_with_gradient,
    camera_rays,
    depth_jacobian,
    pattern_lookup,
    primitive_step,
    projector_jacobian,
    render_virtual_view,
    shadowed_by,
    trace_rays,
)
from core.sensor import Calibration, Projector
from core.transforms import RigidTransform, rotvec_to_matrix


def _calibration(pattern: np.ndarray, w: int = 160, h: int = 120, f_cam: float = 145.0,
                 f_proj: float = 150.0, rotvec=(0.0, 0.0, 0.0),
                 t=(-0.075, 0.0, 0.0)) -> Calibration:
    cam = CameraModel(w, h, f_cam, f_cam, (w - 1) / 2, (h - 1) / 2)
    ph, pw = pattern.shape
    proj = Projector(pw, ph, f_proj, (pw - 1) / 2, (ph - 1) / 2)
    return Calibration(cam, proj, RigidTransform.from_rotvec(rotvec, t), pattern)


def _smooth_pattern(seed: int = 0, shape=(200, 260)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    dots = (rng.random(shape) < 0.15).astype(np.float32)
    return cv2.GaussianBlur(dots, (0, 0), 1.5) + 0.05


def test_fronto_parallel_plane_matches_the_analytic_lookup():
    # a linear ramp pattern makes the bilinear lookup exact: V = a u_p + b v_p + c
    ph, pw = 200, 260
    uu, vv = np.meshgrid(np.arange(pw, dtype=np.float32), np.arange(ph, dtype=np.float32))
    a, b, c = 0.01, 0.02, 1.0
    cal = _calibration(a * uu + b * vv + c)
    z0 = 1.3
    image, valid = render_virtual_view(cal, Plane([0, 0, 1], z0))
    assert image.dtype == np.float32 and image.shape == (120, 160)
    px = cal.camera.pixel_grid()
    x = (px[..., 0] - cal.camera.cx) / cal.camera.fx * z0
    y = (px[..., 1] - cal.camera.cy) / cal.camera.fy * z0
    up = cal.projector.f * (x - 0.075) / z0 + cal.projector.cx
    vp = cal.projector.f * y / z0 + cal.projector.cy
    expected = a * up + b * vp + c
    assert valid.all()
    np.testing.assert_allclose(image, expected, rtol=1e-5)


def test_pixels_projecting_outside_the_pattern_are_invalid():
    cal = _calibration(_smooth_pattern(shape=(60, 80)), f_proj=150.0)
    tr = trace_rays(cal, Plane([0, 0, 1], 1.0), camera_rays(cal.camera).reshape(-1, 3))
    inside = cal.projector.in_pattern(cal.projector.project(tr.points_c @ np.eye(3)
                                                            + [-0.075, 0, 0]))
    np.testing.assert_array_equal(tr.valid, inside)
    assert 0 < tr.valid.mean() < 1
    assert np.all(tr.value[~tr.valid] == 0)


def test_plane_seen_from_behind_by_the_projector_is_invalid():
    cal = _calibration(_smooth_pattern())
    # a plane between the camera centre (x=0) and the projector centre (x=+0.075)
    plane = Plane([1.0, 0.0, 0.02], 0.03)
    _, valid = render_virtual_view(cal, plane)
    assert not valid.any()


def test_sphere_validity_is_the_lit_part_of_the_silhouette():
    cal = _calibration(_smooth_pattern())
    sphere = Sphere([0.0, 0.0, 0.5], 0.15)
    rays = camera_rays(cal.camera).reshape(-1, 3)
    t, normals = sphere.intersect(np.zeros(3), rays)
    hit = np.isfinite(t)
    tr = trace_rays(cal, sphere, rays)
    assert tr.valid.sum() > 0.5 * hit.sum()
    assert not np.any(tr.valid & ~hit)
    x = rays * np.where(hit, t, 0)[:, None]
    lit = np.einsum("ij,ij->i", np.nan_to_num(normals), cal.projector_center_c - x) > 0
    np.testing.assert_array_equal(tr.valid, hit & lit & cal.projector.in_pattern(tr.uv_p))
    # the rim away from the projector (x < 0 side) is shadowed
    assert np.any(hit & ~tr.valid)


def test_cuboid_faces_turned_away_from_the_projector_are_invalid():
    cal = _calibration(_smooth_pattern())
    box = Cuboid([0.0, 0.0, 0.8], rotvec_to_matrix([0.0, 0.5, 0.0]), [0.2, 0.2, 0.2])
    rays = camera_rays(cal.camera).reshape(-1, 3)
    tr = trace_rays(cal, box, rays)
    t, normals = box.intersect(np.zeros(3), rays)
    hit = np.isfinite(t)
    assert tr.valid.sum() > 0
    facing = np.einsum("ij,ij->i", np.nan_to_num(normals),
                       cal.projector_center_c - tr.rays * np.where(hit, t, 0)[:, None]) > 0
    np.testing.assert_array_equal(tr.valid, hit & facing & cal.projector.in_pattern(tr.uv_p))


@settings(max_examples=25, deadline=None)
@given(st.floats(0.5, 20.5), st.floats(0.5, 10.5), st.floats(0, 1), st.floats(0, 1))
def test_bilinear_gradient_is_the_derivative_of_the_interpolant(u, v, du, dv):
    img = _smooth_pattern(3, shape=(12, 22)).astype(np.float32)
    h = 2e-5
    # stay inside one cell so the interpolant is smooth there
    u = np.floor(u) + 0.1 + 0.8 * du
    v = np.floor(v) + 0.1 + 0.8 * dv
    val, gu, gv = bilinear_with_gradient(img, np.array([u]), np.array([v]))
    fu = (bilinear_with_gradient(img, np.array([u + h]), np.array([v]))[0]
          - bilinear_with_gradient(img, np.array([u - h]), np.array([v]))[0]) / (2 * h)
    fv = (bilinear_with_gradient(img, np.array([u]), np.array([v + h]))[0]
          - bilinear_with_gradient(img, np.array([u]), np.array([v - h]))[0]) / (2 * h)
    assert gu[0] == pytest.approx(fu[0], abs=2e-3)
    assert gv[0] == pytest.approx(fv[0], abs=2e-3)
    i, j = int(u), int(v)
    a, b = u - i, v - j
    expect = ((1 - a) * (1 - b) * img[j, i] + a * (1 - b) * img[j, i + 1]
              + (1 - a) * b * img[j + 1, i] + a * b * img[j + 1, i + 1])
    assert val[0] == pytest.approx(expect, rel=1e-5)


def _fd_agreement(analytic: np.ndarray, fd: np.ndarray, valid: np.ndarray) -> float:
    """Fraction of valid rays whose analytic derivative matches the finite difference."""
    scale = np.abs(fd[:, valid]).max(axis=1, keepdims=True) + 1e-12
    close = np.abs(analytic[:, valid] - fd[:, valid]) <= 2e-3 * scale
    return float(close.mean())


@pytest.mark.parametrize(
    "primitive",
    [
        Plane([0.1, -0.05, 1.0], 0.9),
        Sphere([0.05, -0.02, 0.7], 0.12),
        Cuboid([0.0, 0.02, 0.75], rotvec_to_matrix([0.4, 0.5, 0.1]), [0.2, 0.15, 0.1]),
    ],
    ids=["plane", "sphere", "cuboid"],
)
def test_depth_jacobian_matches_central_differences(primitive):
    cal = _calibration(_smooth_pattern(1), rotvec=(0.01, -0.02, 0.005), t=(-0.07, 0.002, 0.003))
    bundle = RayBundle.make(camera_rays(cal.camera).reshape(-1, 3),
                            cal.camera_to_projector.rotation)
    tr = trace_rays(cal, primitive, bundle)
    jac = depth_jacobian(cal, primitive, tr)
    assert jac.shape == (primitive.n_params, len(bundle))
    h = 2e-5
    fd = np.empty_like(jac)
    both = tr.valid.copy()
    for k in range(jac.shape[0]):
        e = np.zeros(jac.shape[0])
        e[k] = h
        plus = trace_rays(cal, primitive_step(primitive, e), bundle)
        minus = trace_rays(cal, primitive_step(primitive, -e), bundle)
        both &= plus.valid & minus.valid
        fd[k] = (plus.value.astype(np.float64) - minus.value) / (2 * h)
    assert both.sum() > 500
    assert np.all(jac[:, ~tr.valid] == 0)
    # float32 pattern values: agreement on all but the rays that cross a bilinear cell border
    assert _fd_agreement(jac, fd, both) > 0.97


def test_projector_jacobian_matches_central_differences():
    cal = _calibration(_smooth_pattern(2), rotvec=(0.01, -0.02, 0.005), t=(-0.07, 0.002, 0.003))
    plane = Plane([0.05, 0.1, 1.0], 1.1)
    rays = camera_rays(cal.camera).reshape(-1, 3)
    tr = trace_rays(cal, plane, rays)
    jac = projector_jacobian(cal, tr)
    assert jac.shape == (7, len(rays))
    h = 2e-5
    rot, trans, proj = cal.camera_to_projector.rotation, cal.camera_to_projector.translation_m, \
        cal.projector

    def shifted(k: int, s: float) -> Calibration:
        e = np.zeros(7)
        e[k] = s
        pose = RigidTransform(rotvec_to_matrix(e[:3]) @ rot, trans + e[3:6])
        p = Projector(proj.width, proj.height, proj.f + e[6], proj.cx, proj.cy)
        return Calibration(cal.camera, p, pose, cal.pattern)

    fd = np.empty_like(jac)
    both = tr.valid.copy()
    for k in range(7):
        scale = 1e2 if k == 6 else 1.0  # f is in pixels
        plus = trace_rays(shifted(k, h * scale), plane, rays)
        minus = trace_rays(shifted(k, -h * scale), plane, rays)
        both &= plus.valid & minus.valid
        fd[k] = (plus.value.astype(np.float64) - minus.value) / (2 * h * scale)
    assert _fd_agreement(jac, fd, both) > 0.97


def test_camera_rays_are_cached_and_read_only():
    cam = CameraModel(40, 30, 50.0, 50.0, 19.5, 14.5)
    a = camera_rays(cam)
    assert a is camera_rays(CameraModel(40, 30, 50.0, 50.0, 19.5, 14.5))
    assert not a.flags.writeable
    np.testing.assert_allclose(a[..., 2], 1.0)


def test_render_rejects_a_pattern_of_the_wrong_size():
    cal = _calibration(_smooth_pattern())
    with pytest.raises(ValueError, match="pattern is 10x10"):
        render_virtual_view(cal, Plane([0, 0, 1], 1.0), pattern=np.ones((10, 10), np.float32))


def test_trace_rejects_a_bundle_for_another_rotation():
    cal = _calibration(_smooth_pattern())
    bundle = RayBundle.make(camera_rays(cal.camera).reshape(-1, 3), rotvec_to_matrix([0, 0.1, 0]))
    with pytest.raises(ValueError, match="another camera-to-projector rotation"):
        trace_rays(cal, Plane([0, 0, 1], 1.0), bundle)


def test_step_outside_the_domain_and_unknown_types_raise():
    with pytest.raises(ValueError):
        primitive_step(Sphere([0, 0, 1], 0.1), [0, 0, 0, -0.2])
    with pytest.raises(ValueError):
        primitive_step(Cuboid([0, 0, 1], np.eye(3), [0.1, 0.1, 0.1]), [-0.2] + [0] * 8)
    with pytest.raises(TypeError, match="cannot step"):
        primitive_step("plane", [0, 0, 0])
    cal = _calibration(_smooth_pattern())
    tr = trace_rays(cal, Plane([0, 0, 1], 1.0), camera_rays(cal.camera).reshape(-1, 3))
    with pytest.raises(TypeError, match="cannot differentiate"):
        depth_jacobian(cal, "plane", tr)


def test_cuboid_step_rotates_about_the_centre_on_the_left():
    box = Cuboid([0.1, 0.0, 1.0], rotvec_to_matrix([0.1, 0.2, 0.3]), [0.3, 0.2, 0.1])
    moved = primitive_step(box, [0.01, 0, 0, 0, 0, 0.2, 0, 0, 0.05])
    np.testing.assert_allclose(moved.rotation, rotvec_to_matrix([0, 0, 0.2]) @ box.rotation)
    np.testing.assert_allclose(moved.center_m, box.center_m + np.array([0, 0, 0.05]))
    np.testing.assert_allclose(moved.size_m, box.size_m + np.array([0.01, 0, 0]))


def test_projector_shadows_of_boxes_and_spheres():
    rng = np.random.default_rng(5)
    center_p = np.array([0.075, 0.0, 0.0])
    box = Cuboid([0.0, 0.0, 0.8], rotvec_to_matrix([0.2, 0.4, 0.1]), [0.2, 0.15, 0.1])
    ball = Sphere([0.0, 0.0, 0.8], 0.1)
    points = np.column_stack([rng.uniform(-0.4, 0.4, 4000), rng.uniform(-0.4, 0.4, 4000),
                              np.full(4000, 1.3)])
    for prim in (box, ball):
        got = shadowed_by(prim, points, center_p)
        t, _ = prim.intersect(points, center_p - points)  # the reference: first hit
        np.testing.assert_array_equal(got, (t > 1e-9) & (t < 1.0))
        assert 50 < got.sum() < 3950
    # points between the box and the projector are not shadowed
    assert not shadowed_by(box, np.array([[0.07, 0.0, 0.3]]), center_p).any()
    assert shadowed_by(box, np.zeros((0, 3)), center_p).shape == (0,)


def test_lookup_and_trace_misuse_raise():
    cal = _calibration(_smooth_pattern())
    rays = camera_rays(cal.camera).reshape(-1, 3)
    with pytest.raises(TypeError, match="cannot render"):
        trace_rays(cal, "plane", rays)
    with pytest.raises(ValueError, match="at least 2x2"):
        PatternLookup(np.ones((1, 5), np.float32))
    tr = trace_rays(cal, Plane([0, 0, 1], 1.0), rays, gradient=False)
    assert tr.grad_u is None
    with pytest.raises(ValueError, match="without gradient"):
        depth_jacobian(cal, Plane([0, 0, 1], 1.0), tr)


def test_pattern_lookup_equals_the_plain_bilinear_lookup():
    img = _smooth_pattern(4, shape=(30, 40))
    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 39, 500), rng.uniform(0, 29, 500)
    a = PatternLookup(img).sample(u, v)
    b = bilinear_with_gradient(img, u, v)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    assert pattern_lookup(img) is pattern_lookup(img)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000))
def test_cuboid_trace_faces_normals_and_lighting_match_a_brute_force(seed):
    # independent truth: Cuboid.intersect (the primitive's own slab test) for depth and normal,
    # and the lit test n·(P − x) > 0 evaluated per ray at the hit point
    rng = np.random.default_rng(seed)
    cal = _calibration(_smooth_pattern(), rotvec=rng.normal(0, 0.05, 3))
    box = Cuboid(rng.uniform([-0.1, -0.1, 0.8], [0.1, 0.1, 1.4]),
                 rotvec_to_matrix(rng.normal(0, 1.0, 3)), rng.uniform(0.1, 0.4, 3))
    rays = camera_rays(cal.camera).reshape(-1, 3)
    tr = trace_rays(cal, box, rays, gradient=False)
    t_ref, n_ref = box.intersect(np.zeros((len(rays), 3)), rays)
    hit = np.isfinite(t_ref)
    assert hit.any()
    np.testing.assert_array_equal(tr.hit, hit)
    np.testing.assert_array_equal(tr.face[~hit], -1)
    np.testing.assert_allclose(tr.normals[hit], n_ref[hit], atol=1e-12)
    k, positive = tr.face[hit] // 2, tr.face[hit] % 2 == 1
    axes = box.rotation.T[k] * np.where(positive, 1.0, -1.0)[:, None]
    np.testing.assert_allclose(axes, n_ref[hit], atol=1e-12)
    x = rays[hit] * t_ref[hit, None]
    facing = np.einsum("ij,ij->i", n_ref[hit], cal.projector_center_c - x)
    clear = np.abs(facing) > 1e-9  # grazing faces: either answer is right
    uv = cal.projector.project(cal.camera_to_projector.apply(x))
    valid_ref = (facing > 0) & cal.projector.in_pattern(uv)
    assert valid_ref.any()
    np.testing.assert_array_equal(tr.valid[hit][clear], valid_ref[clear])
