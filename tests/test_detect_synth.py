"""Analytic structured-light depth for the detection tests (and tests of that noise model).

``sl_depth`` turns exact depth into what a structured-light camera reports:
disparity ``fb / z`` with Gaussian matching noise, quantised to 1/8 pixel,
converted back. ``box_scene`` / ``sphere_scene`` / ``wall_scene`` build the
three scene types of the issue from core primitives, with their truth.
Imported by test_segment.py, test_detect.py and test_detect_cli.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.camera import CameraModel
from core.pointcloud import depth_from_primitives
from core.primitives import Cuboid, Plane, Sphere
from core.transforms import rotvec_to_matrix

VGA = CameraModel(640, 480, 570.0, 570.0, 319.5, 239.5)
FB_M_PX = 570.0 * 0.075  # focal length × baseline


def sl_depth(depth_m: np.ndarray, seed: int = 0, sigma_px: float = 0.05) -> np.ndarray:
    """Exact depth → quantised noisy structured-light depth (NaN stays NaN)."""
    rng = np.random.default_rng(seed)
    disp = FB_M_PX / depth_m + rng.normal(0.0, sigma_px, depth_m.shape)
    disp = np.round(disp * 8.0) / 8.0
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(disp > 0, FB_M_PX / disp, np.nan)


def floor_plane(tilt_deg: float = 50.0, height_m: float = 1.0) -> Plane:
    """A floor seen by a camera pitched down by ``tilt_deg`` at ``height_m`` above it."""
    t = np.deg2rad(tilt_deg)
    return Plane([0.0, np.cos(t), np.sin(t)], height_m)


def box_on(floor: Plane, size_m=(0.324, 0.264, 0.10), yaw_rad: float = 0.4,
           offset_m=(0.0, 0.0)) -> Cuboid:
    """A box standing on ``floor`` where the optical axis meets it (plus an in-floor offset)."""
    up = -floor.normal
    a1 = np.cross(up, [1.0, 0.0, 0.0])
    a1 /= np.linalg.norm(a1)
    a2 = np.cross(up, a1)
    l1 = np.cos(yaw_rad) * a1 + np.sin(yaw_rad) * a2
    l2 = np.cross(up, l1)
    on_axis = np.array([0.0, 0.0, floor.distance_m / floor.normal[2]])
    base = on_axis + offset_m[0] * a1 + offset_m[1] * a2
    return Cuboid(base + up * size_m[2] / 2, np.stack([l1, l2, up], axis=1), size_m)


def box_scene(seed=0, camera=VGA, **box_kwargs):
    floor = floor_plane()
    box = box_on(floor, **box_kwargs)
    return sl_depth(depth_from_primitives(camera, [floor, box]), seed), floor, box


def sphere_scene(seed=0, camera=VGA, center=(0.05, 0.02, 1.1), radius=0.105):
    wall = Plane([0.1, 0.0, 1.0], 1.6)
    sphere = Sphere(center, radius)
    return sl_depth(depth_from_primitives(camera, [wall, sphere]), seed), wall, sphere


def wall_scene(seed=0, camera=VGA, rotvec=(0.2, -0.3, 0.0), distance_m=1.5):
    wall = Plane(rotvec_to_matrix(rotvec) @ [0.0, 0.0, 1.0], distance_m)
    return sl_depth(depth_from_primitives(camera, [wall]), seed), wall


def test_sl_depth_is_quantised_in_disparity_and_keeps_nan():
    exact = np.full((40, 40), 1.5)
    exact[0, 0] = np.nan
    d = sl_depth(exact, sigma_px=0.0)
    assert np.isnan(d[0, 0])
    disp = FB_M_PX / d[1:, 1:]
    np.testing.assert_allclose(disp * 8, np.round(disp * 8), atol=1e-9)
    noisy = sl_depth(exact, seed=1)
    step = 1.5**2 / FB_M_PX / 8  # depth step of 1/8 px at 1.5 m
    assert np.nanmax(np.abs(noisy - 1.5)) < 4 * step


def test_box_on_the_floor_touches_it():
    floor = floor_plane()
    box = box_on(floor)
    bottom = box.corners()[::2]  # z sign −1: the four bottom corners
    np.testing.assert_allclose(floor.signed_distance(bottom), 0.0, atol=1e-12)
    assert np.all(floor.signed_distance(box.corners()[1::2]) == pytest.approx(-0.10))
