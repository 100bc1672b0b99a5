"""Synthetic structured-light shots with a known calibration, for the calibration tests.

The images are rendered with the refiner's renderer (``core.render``) from a
random blurred dot pattern through a known projector, plus shading, noise and
quantisation; the calibration under test never sees the truth.
"""

from __future__ import annotations

import cv2
import numpy as np

from core.camera import CameraModel
from core.primitives import Plane
from core.render import render_virtual_view
from core.sensor import Calibration, Projector
from core.transforms import RigidTransform, rotvec_to_matrix


def dot_pattern(width: int, height: int, rng, density: float = 0.1, sigma: float = 0.7):
    pat = (rng.random((height, width)) < density).astype(np.float32)
    pat *= rng.lognormal(0.0, 0.2, pat.shape).astype(np.float32)
    pat = cv2.GaussianBlur(pat, (0, 0), sigma)
    return (0.05 + pat / pat.max()).astype(np.float32)


def true_calibration(seed: int = 0, scale: float = 0.5) -> Calibration:
    """A half-VGA camera (by default) and a slightly rotated projector ~75 mm to the left."""
    rng = np.random.default_rng(seed)
    camera = CameraModel(640, 480, 572.0, 572.0, 319.5, 239.5).scaled(scale)
    rotation = rotvec_to_matrix([0.004, -0.006, 0.002])
    centre = np.array([-0.0752, 0.0011, 0.0006])
    proj = Projector(
        int(800 * scale),
        int(620 * scale),
        540.0 * scale,
        400 * scale - 0.5 + 2.0,
        310 * scale - 0.5 - 1.5,
    )
    pattern = dot_pattern(proj.width, proj.height, rng)
    return Calibration(camera, proj, RigidTransform(rotation, -rotation @ centre), pattern)


def wall(distance_m: float, tilt_x_deg: float = 0.0, tilt_y_deg: float = 0.0) -> Plane:
    n = rotvec_to_matrix(np.radians([tilt_x_deg, tilt_y_deg, 0.0])) @ np.array([0.0, 0.0, 1.0])
    return Plane(n, distance_m)


def shot(cal: Calibration, plane: Plane, rng, noise_dn: float = 2.0) -> np.ndarray:
    """A uint16 IR image of ``plane`` lit by the projector of ``cal`` (inverse-square falloff)."""
    img, valid = render_virtual_view(cal, plane)
    rays = cal.camera.ray_image()
    t, _ = plane.intersect(np.zeros(3), rays)
    falloff = 1.0 / np.where(np.isfinite(t), t * t * (rays**2).sum(-1), 1.0)
    ir = 400.0 * img * falloff + 8.0
    ir = cv2.GaussianBlur(ir.astype(np.float32), (0, 0), 0.5)
    ir = ir + rng.normal(0.0, noise_dn, ir.shape)
    ir[~valid] = 8.0
    return np.clip(np.round(ir), 0, 1023).astype(np.uint16)


def walls(n: int, near_m: float = 0.7, far_m: float = 1.7, seed: int = 1) -> list[Plane]:
    rng = np.random.default_rng(seed)
    ds = np.linspace(near_m, far_m, n)
    return [wall(d, *rng.uniform(-12, 12, 2)) for d in ds]


def test_synthetic_shot_is_brighter_near():
    cal = true_calibration(seed=0, scale=0.25)
    rng = np.random.default_rng(0)
    near, far = shot(cal, wall(0.7), rng), shot(cal, wall(1.4), rng)
    assert near.dtype == np.uint16 and near.shape == cal.camera.shape
    ratio = (near.mean() - 8.0) / (far.mean() - 8.0)
    assert 3.0 < ratio < 5.0  # inverse-square falloff: (1.4 / 0.7)² = 4
