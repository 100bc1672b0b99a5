"""Organised point clouds: analytic depth of known primitives → points on those primitives."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.camera import CameraModel, Distortion
from core.pointcloud import cached_ray_image, depth_from_primitives, points_from_depth
from core.primitives import Plane, Sphere
from core.transforms import rotvec_to_matrix

CAM = CameraModel(160, 120, 140.0, 141.0, 79.3, 60.2,
                  Distortion("brown", (-0.12, 0.05, 0.001, -0.0005, 0.0)))


@settings(max_examples=15, deadline=None)
@given(
    rx=st.floats(-0.5, 0.5), ry=st.floats(-0.5, 0.5), d=st.floats(0.4, 4.0),
)
def test_points_of_an_analytic_plane_lie_on_it_and_reproject_to_their_pixels(rx, ry, d):
    plane = Plane(rotvec_to_matrix([rx, ry, 0.0]) @ [0.0, 0.0, 1.0], d)
    depth = depth_from_primitives(CAM, [plane])
    points, valid = points_from_depth(depth, CAM)
    assert valid.all()
    assert np.abs(plane.signed_distance(points)).max() < 1e-9 * d
    np.testing.assert_allclose(points[..., 2], depth)
    # distortion included: projecting the points gives back the pixel centres
    np.testing.assert_allclose(CAM.project(points), CAM.pixel_grid(), atol=1e-6)


def test_fisheye_camera_points_lie_on_the_plane_too():
    fisheye = CameraModel(160, 120, 90.0, 90.0, 80.1, 59.7,
                          Distortion("kannala_brandt", (0.05, -0.01, 0.002, -0.0004)))
    plane = Plane([0.1, -0.2, 1.0], 1.3)
    points, valid = points_from_depth(depth_from_primitives(fisheye, [plane]), fisheye)
    assert valid.all()
    assert np.abs(plane.signed_distance(points)).max() < 1e-9
    np.testing.assert_allclose(fisheye.project(points), fisheye.pixel_grid(), atol=1e-6)


def test_nearest_hit_wins_and_misses_are_nan():
    sphere = Sphere([0.0, 0.0, 1.0], 0.2)
    wall = Plane([0.0, 0.0, 1.0], 2.0)
    depth = depth_from_primitives(CAM, [wall, sphere])
    centre = depth[60, 79]
    assert centre == pytest.approx(0.8, abs=2e-3)  # the sphere's front, not the wall
    assert np.nanmax(depth) == pytest.approx(2.0)
    only_sphere = depth_from_primitives(CAM, [sphere])
    assert np.isnan(only_sphere[0, 0]) and np.isfinite(only_sphere[60, 79])
    points, valid = points_from_depth(only_sphere, CAM)
    assert not valid[0, 0] and np.all(np.isnan(points[0, 0]))
    r = np.linalg.norm(points[valid] - sphere.center_m, axis=1)
    np.testing.assert_allclose(r, 0.2, atol=1e-9)


def test_zero_negative_and_nan_depth_are_invalid():
    depth = np.ones(CAM.shape)
    depth[0, 0], depth[1, 1], depth[2, 2] = 0.0, np.nan, -1.0
    _, valid = points_from_depth(depth, CAM)
    assert not valid[0, 0] and not valid[1, 1] and not valid[2, 2]
    assert valid.sum() == valid.size - 3


def test_shape_errors_name_the_expected_shape():
    with pytest.raises(ValueError, match="expected shape"):
        points_from_depth(np.ones((10, 10)), CAM)
    with pytest.raises(ValueError, match="2-D"):
        points_from_depth(np.ones((120, 160, 1)), CAM)


def test_cached_rays_equal_the_camera_rays_and_are_read_only():
    rays = cached_ray_image(CAM)
    np.testing.assert_array_equal(rays, CAM.ray_image())
    assert cached_ray_image(CAM) is rays
    with pytest.raises(ValueError):
        rays[0, 0, 0] = 5.0
