"""Detectors against analytic scenes (structured-light depth noise) and Horn's method."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_detect_synth import VGA, box_scene, floor_plane, sl_depth, sphere_scene, wall_scene

from core.detect import (
    DetectionError,
    detect_box,
    detect_plane,
    detect_primitive,
    detect_sphere,
    horn_absolute_orientation,
    roi_mask,
)
from core.metrics import cuboid_errors, plane_errors, sphere_errors
from core.pointcloud import depth_from_primitives
from core.primitives import Cuboid, Plane
from core.transforms import is_rotation, rotvec_to_matrix

# -- Horn's method --------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(rv=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
       t=st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3), seed=st.integers(0, 1000))
def test_horn_recovers_an_exact_rigid_transform(rv, t, seed):
    r = rotvec_to_matrix(rv)
    src = np.random.default_rng(seed).normal(size=(8, 3))
    dst = src @ r.T + t
    est = horn_absolute_orientation(src, dst)
    np.testing.assert_allclose(est.rotation, r, atol=1e-8)
    np.testing.assert_allclose(est.translation_m, t, atol=1e-8)


def test_horn_is_the_weighted_least_squares_solution():
    rng = np.random.default_rng(1)
    r = rotvec_to_matrix([0.3, -0.2, 0.5])
    src = rng.normal(size=(50, 3))
    dst = src @ r.T + [0.1, 0.2, 1.0] + rng.normal(0, 0.01, (50, 3))
    w = rng.uniform(0.5, 2.0, 50)
    est = horn_absolute_orientation(src, dst, w)

    def cost(rot, tr):
        return float(w @ np.sum((src @ rot.T + tr - dst) ** 2, axis=1))

    best = cost(est.rotation, est.translation_m)
    for _ in range(20):  # no nearby rigid transform does better
        dr = rotvec_to_matrix(rng.normal(0, 1e-3, 3))
        assert cost(dr @ est.rotation, est.translation_m + rng.normal(0, 1e-3, 3)) >= best
    # a gross outlier with zero weight changes nothing
    dst2 = dst.copy()
    dst2[0] += 5.0
    w2 = w.copy()
    w2[0] = 0.0
    est2 = horn_absolute_orientation(src, dst2, w2)
    est3 = horn_absolute_orientation(src[1:], dst[1:], w[1:])
    np.testing.assert_allclose(est2.rotation, est3.rotation, atol=1e-12)


def test_horn_errors():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        horn_absolute_orientation(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="at least 3"):
        horn_absolute_orientation(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="weights"):
        horn_absolute_orientation(np.eye(3), np.eye(3), [1.0, -1.0, 1.0])
    line = np.outer(np.arange(5.0), [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="collinear"):
        horn_absolute_orientation(line, line)


# -- planes -----------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["segment", "ransac"])
def test_detect_plane_on_a_wall(method):
    depth, wall = wall_scene(seed=4)
    det = detect_plane(depth, VGA, method=method)
    ang, dist = plane_errors(det.primitive, wall)
    assert ang < 0.2 and dist < 0.002
    assert det.support == det.mask.sum() > 0.95 * VGA.width * VGA.height
    assert det.kind == "plane" and det.rms_m < 0.005


def test_seed_pixel_selects_the_box_top_and_mask_and_roi_restrict():
    depth, floor, box = box_scene(seed=5)
    top = Plane(floor.normal, floor.distance_m - 0.10)
    centre_px = np.round(VGA.project(box.center_m - 0.05 * floor.normal)).astype(int)
    det = detect_plane(depth, VGA, seed_pixel=tuple(centre_px))
    assert plane_errors(det.primitive, top).distance_m < 0.002
    assert det.mask[centre_px[1], centre_px[0]]
    floor_det = detect_plane(depth, VGA)
    assert plane_errors(floor_det.primitive, floor).distance_m < 0.002
    # a mask (or ROI) around the top alone: the top is the largest plane there
    x, y = centre_px - 15
    roi = (int(x), int(y), 30, 30)
    in_roi = detect_plane(depth, VGA, roi=roi, min_support=50)
    # a 30 x 30 px patch: its normal is less certain, so is the Hesse distance
    assert plane_errors(in_roi.primitive, top).angle_deg < 1.0
    assert abs(top.signed_distance(in_roi.primitive.normal * in_roi.primitive.distance_m)) < 0.01
    centre_pt = VGA.unproject(centre_px.astype(float)) * depth[centre_px[1], centre_px[0]]
    assert abs(in_roi.primitive.signed_distance(centre_pt)) < 0.003
    assert not (in_roi.mask & ~roi_mask(VGA.shape, roi)).any()
    by_mask = detect_plane(depth, VGA, mask=roi_mask(VGA.shape, roi), min_support=50)
    np.testing.assert_array_equal(by_mask.mask, in_roi.mask)


def test_detect_plane_errors():
    depth, _ = wall_scene(seed=6)
    with pytest.raises(DetectionError, match="outside"):
        detect_plane(depth, VGA, seed_pixel=(700, 10))
    with pytest.raises(DetectionError, match=r"seed_pixel must be \(u, v\)"):
        detect_plane(depth, VGA, seed_pixel=("a", 1))
    holed = depth.copy()
    holed[100:160, 100:160] = np.nan
    with pytest.raises(DetectionError, match="on no planar segment"):
        detect_plane(holed, VGA, seed_pixel=(130, 130))
    with pytest.raises(DetectionError, match="only used with method='segment'"):
        detect_plane(depth, VGA, method="ransac", seed_pixel=(10, 10))
    with pytest.raises(DetectionError, match="method must be"):
        detect_plane(depth, VGA, method="hough")
    with pytest.raises(DetectionError, match="not inside"):
        detect_plane(depth, VGA, roi=(600, 0, 100, 10))
    with pytest.raises(DetectionError, match="positive"):
        detect_plane(depth, VGA, roi=(0, 0, 0, 10))
    with pytest.raises(DetectionError, match="four integers"):
        detect_plane(depth, VGA, roi=(0, 0, 10))
    with pytest.raises(DetectionError, match="mask has shape"):
        detect_plane(depth, VGA, mask=np.ones((10, 10), bool))
    with pytest.raises(DetectionError, match="no valid pixels"):
        detect_plane(np.full(VGA.shape, np.nan), VGA)
    noise = np.random.default_rng(0).uniform(0.5, 3.0, VGA.shape)
    with pytest.raises(DetectionError, match="no planar segment found"):
        detect_plane(noise, VGA)


# -- spheres ----------------------------------------------------------------------------


def test_detect_sphere_before_a_wall():
    depth, wall, sphere = sphere_scene(seed=7)
    det = detect_sphere(depth, VGA)
    err = sphere_errors(det.primitive, sphere)
    assert err.radius_m < 0.001 and err.center_m < 0.002
    assert plane_errors(det.extra["background_plane"], wall).angle_deg < 0.2
    assert det.support == det.mask.sum() > 1000
    # with a region of interest around the sphere's image
    c = np.round(VGA.project(sphere.center_m)).astype(int)
    det_roi = detect_sphere(depth, VGA, roi=(int(c[0]) - 40, int(c[1]) - 40, 80, 80))
    assert sphere_errors(det_roi.primitive, sphere).radius_m < 0.001
    assert det_roi.support < det.support


def test_detect_sphere_errors():
    depth, wall, _ = sphere_scene(seed=8)
    exact_wall = depth_from_primitives(VGA, [wall])  # every pixel joins the wall's segment
    with pytest.raises(DetectionError, match="no pixels left"):
        detect_sphere(exact_wall, VGA)
    with pytest.raises(DetectionError, match="only 0 valid pixels"):
        detect_sphere(exact_wall, VGA, roi=(0, 0, 50, 50))
    only_wall = sl_depth(exact_wall)
    with pytest.raises(DetectionError, match="no sphere found"):
        detect_sphere(only_wall, VGA, roi=(100, 100, 200, 200), remove_background=False,
                      radius_range_m=(0.02, 0.2))
    # the sphere's silhouette pixels (mixed depths) are outliers: not 99 % inliers
    with pytest.raises(DetectionError, match="supported by only"):
        detect_sphere(depth, VGA, min_inlier_ratio=0.99)


# -- boxes ------------------------------------------------------------------------------


@pytest.mark.parametrize("yaw, offset", [(0.4, (0.0, 0.0)), (-0.9, (0.1, -0.05)),
                                         (1.3, (-0.1, 0.05))])
def test_detect_box_on_a_floor(yaw, offset):
    depth, floor, box = box_scene(seed=9, yaw_rad=yaw, offset_m=offset)
    det = detect_box(depth, VGA)
    est = det.primitive
    assert isinstance(est, Cuboid) and det.kind == "cuboid"
    err = cuboid_errors(est, box)
    assert max(err.dims_m) < 0.004 and err.dimension_m < 0.008
    assert err.center_m < 0.004
    assert est.size_m[0] >= est.size_m[1]
    # the convention: right-handed, height axis up from the floor (towards the camera)
    assert is_rotation(est.rotation)
    assert est.rotation[:, 2] @ -floor.normal > np.cos(np.deg2rad(0.5))
    # the length axis agrees with the true one up to the box's symmetry
    true_len = box.rotation[:, int(np.argmax(box.size_m[:2]))]
    assert abs(est.rotation[:, 0] @ true_len) > np.cos(np.deg2rad(2.0))
    assert plane_errors(det.extra["floor_plane"], floor).distance_m < 0.002
    assert det.support == det.mask.sum() >= det.extra["top_support"]


def test_detect_box_with_a_seed_on_the_top_of_one_of_two_boxes():
    floor = floor_plane()
    from test_detect_synth import box_on
    near = box_on(floor, yaw_rad=0.2, offset_m=(-0.25, 0.05), size_m=(0.2, 0.15, 0.15))
    far = box_on(floor, yaw_rad=-0.3, offset_m=(0.22, -0.05))
    depth = sl_depth(depth_from_primitives(VGA, [floor, near, far]), seed=10)
    seed = np.round(VGA.project(far.center_m - 0.05 * floor.normal)).astype(int)
    det = detect_box(depth, VGA, seed_pixel=tuple(seed))
    assert cuboid_errors(det.primitive, far).dimension_m < 0.01
    auto = detect_box(depth, VGA)  # without a seed: the top nearest the camera
    assert cuboid_errors(auto.primitive, near).dimension_m < 0.01


def test_without_a_seed_the_nearest_top_wins_over_a_higher_one_farther_away():
    floor = floor_plane()
    from test_detect_synth import box_on
    # offsets along the floor's first axis move away from the camera
    near = box_on(floor, yaw_rad=0.3, offset_m=(-0.2, 0.0), size_m=(0.2, 0.15, 0.08))
    tall_far = box_on(floor, yaw_rad=-0.2, offset_m=(0.45, 0.1), size_m=(0.25, 0.2, 0.3))
    depth = sl_depth(depth_from_primitives(VGA, [floor, near, tall_far]), seed=16)
    det = detect_box(depth, VGA)
    assert cuboid_errors(det.primitive, near).dimension_m < 0.01


def test_detect_box_errors():
    floor = floor_plane()
    only_floor = sl_depth(depth_from_primitives(VGA, [floor]))
    with pytest.raises(DetectionError, match="no box top found"):
        detect_box(only_floor, VGA)
    depth, floor, box = box_scene(seed=11)
    seed = np.round(VGA.project(box.center_m - 0.05 * floor.normal)).astype(int)
    # a mask marks the box, the floor is sought outside it: a mask of the whole image
    # leaves nothing to find the floor in
    with pytest.raises(DetectionError, match=r"no points outside the box top \(and its mask\)"):
        detect_box(depth, VGA, seed_pixel=tuple(seed), mask=np.ones(VGA.shape, bool))
    # a roi holding only part of the top and no floor marks where the box is: the top is
    # found there, the floor in the rest of the image
    u, v = seed
    in_roi = detect_box(depth, VGA, roi=(int(u) - 20, int(v) - 20, 40, 40))
    assert cuboid_errors(in_roi.primitive, box).dimension_m < 0.008
    # a roi on the floor alone holds no top
    with pytest.raises(DetectionError, match=r"no box top found.*inside the mask"):
        detect_box(depth, VGA, roi=(0, 400, 120, 80))
    # the seeded plane has only a nearer parallel plane beside it, nothing beyond it
    far = sl_depth(depth_from_primitives(VGA, [Plane(floor.normal, 0.9)]), seed=12)
    near = sl_depth(depth_from_primitives(VGA, [Plane(floor.normal, 0.8)]), seed=13)
    two = np.where(np.arange(480)[:, None] < 240, far, near)
    with pytest.raises(DetectionError, match="no points at least 2 cm beyond"):
        detect_box(two, VGA, seed_pixel=(320, 100))
    with pytest.raises(DetectionError, match="no floor found"):
        detect_box(two, VGA, seed_pixel=(320, 100), floor_threshold_m=0.01)
    with pytest.raises(DetectionError, match="no planar segment found"):
        detect_box(np.random.default_rng(0).uniform(0.5, 3.0, VGA.shape), VGA)


def test_detect_primitive_dispatches_and_refuses_bad_requests():
    depth, _ = wall_scene(seed=13)
    assert detect_primitive("plane", depth, VGA).kind == "plane"
    with pytest.raises(DetectionError, match="seed pixel"):
        detect_primitive("sphere", depth, VGA, seed_pixel=(1, 1))
    with pytest.raises(DetectionError, match="primitive must be"):
        detect_primitive("cone", depth, VGA)
    sdepth, _, _ = sphere_scene(seed=14)
    assert detect_primitive("sphere", sdepth, VGA).kind == "sphere"
    bdepth, _, _ = box_scene(seed=15)
    assert detect_primitive("cuboid", bdepth, VGA).kind == "cuboid"
