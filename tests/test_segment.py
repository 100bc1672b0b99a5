"""Plane segmentation against analytic scenes with structured-light depth noise."""

from __future__ import annotations

import numpy as np
import pytest
from test_detect_synth import VGA, box_scene, sl_depth, sphere_scene, wall_scene

from core.metrics import plane_errors
from core.pointcloud import depth_from_primitives, points_from_depth
from core.primitives import Plane
from core.segment import depth_noise_m, segment_planes


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_a_wall_is_one_segment_with_the_true_plane():
    depth, wall = wall_scene(seed=1)
    points, valid = points_from_depth(depth, VGA)
    seg = segment_planes(points, valid)
    assert len(seg.segments) == 1
    s = seg.segments[0]
    ang, dist = plane_errors(s.plane, wall)
    assert ang < 0.1 and dist < 0.001
    assert s.support > 0.99 * valid.sum()
    assert s.rms_m < depth_noise_m(1.6)
    assert seg.segment_at(320, 240) is s and s.label == 0
    np.testing.assert_array_equal(seg.labels == 0, s.mask)


def test_floor_and_box_top_are_separate_segments_with_their_pixels():
    depth, floor, box = box_scene(seed=2)
    points, valid = points_from_depth(depth, VGA)
    seg = segment_planes(points, valid)
    big = [s for s in seg.segments if s.support > 2000]
    assert len(big) >= 2
    floor_seg, top_seg = big[0], big[1]
    assert plane_errors(floor_seg.plane, floor).angle_deg < 0.1
    top_truth = Plane(floor.normal, floor.distance_m - 0.10)
    ang, dist = plane_errors(top_seg.plane, top_truth)
    assert ang < 0.5 and dist < 0.001
    # the top's true pixels: rays hitting the box's top face
    exact_top = depth_from_primitives(VGA, [Plane(top_truth.normal, top_truth.distance_m)])
    exact_box = depth_from_primitives(VGA, [box])
    on_top = np.isfinite(exact_box) & (np.abs(exact_box - exact_top) < 1e-9)
    assert _iou(top_seg.mask, on_top) > 0.95
    # every segment is planar within the noise model
    for s in seg.segments:
        assert s.rms_m < 2.0 * depth_noise_m(s.centroid_m[2])


def test_a_sphere_is_not_grown_into_one_plane():
    depth, wall, sphere = sphere_scene(seed=3)
    points, valid = points_from_depth(depth, VGA)
    seg = segment_planes(points, valid)
    assert plane_errors(seg.segments[0].plane, wall).angle_deg < 0.1
    on_sphere = np.abs(np.linalg.norm(points - sphere.center_m, axis=-1) - sphere.radius_m) < 0.01
    for s in seg.segments[1:]:
        # no planar segment takes more than a small patch of the sphere
        assert (s.mask & on_sphere).sum() < 0.2 * on_sphere.sum()
    assert not (seg.segments[0].mask & on_sphere).any()


def test_no_valid_pixels_give_no_segments():
    points, valid = points_from_depth(np.full(VGA.shape, np.nan), VGA)
    seg = segment_planes(points, valid)
    assert seg.segments == [] and (seg.labels == -1).all()
    assert seg.segment_at(10, 10) is None


def test_noise_model():
    assert depth_noise_m(2.0) == pytest.approx(0.0005 + 0.0015 * 4)
    assert depth_noise_m(1.0, 0.001, 0.0) == pytest.approx(0.001)


def test_small_images_with_margins_are_segmented_to_the_edges():
    cam = VGA.scaled(0.25)  # 160 x 120
    wall = Plane([0.0, 0.0, 1.0], 1.0)
    depth = sl_depth(depth_from_primitives(cam, [wall]))[:, :]
    points, valid = points_from_depth(depth, cam)
    seg = segment_planes(points, valid, cell_px=7)  # 160 and 120 are not multiples of 7
    assert seg.segments[0].mask.all()


@pytest.mark.parametrize("points, valid, kwargs, match", [
    (np.zeros((10, 10)), np.ones((10, 10), bool), {}, r"\(H, W, 3\)"),
    (np.zeros((10, 10, 3)), np.ones((9, 10), bool), {}, "valid must have shape"),
    (np.zeros((10, 10, 3)), np.ones((10, 10), bool), {"cell_px": 1}, "cell_px"),
    (np.zeros((4, 4, 3)), np.ones((4, 4), bool), {}, "smaller than one"),
])
def test_input_errors(points, valid, kwargs, match):
    with pytest.raises(ValueError, match=match):
        segment_planes(points, valid, **kwargs)
