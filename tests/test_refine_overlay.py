"""Overlays: projected outlines against analytic answers, drawing and its errors."""

from __future__ import annotations

import numpy as np
import pytest

from core.camera import CameraModel
from core.overlay import BLUE, GREEN, draw_overlay, ir_to_bgr8, primitive_outline
from core.primitives import Cuboid, Plane, Sphere

CAM = CameraModel(320, 240, 300.0, 300.0, 159.5, 119.5)


def test_sphere_outline_is_the_projected_silhouette_circle():
    z, r = 1.0, 0.1
    (line,) = primitive_outline(CAM, Sphere([0, 0, z], r))
    radius_px = np.hypot(line[:, 0] - CAM.cx, line[:, 1] - CAM.cy)
    # the viewing cone's half angle: sin a = r / z
    np.testing.assert_allclose(radius_px, CAM.fx * r / np.sqrt(z * z - r * r), rtol=1e-9)
    assert primitive_outline(CAM, Sphere([0, 0, 0.05], 0.1)) == []  # camera inside


def test_cuboid_outline_draws_the_edges_of_faces_towards_the_camera():
    box = Cuboid([0, 0, 1.0], np.eye(3), [0.2, 0.2, 0.2])
    lines = primitive_outline(CAM, box)
    assert len(lines) == 4  # only the front face (z = 0.9) is seen head-on
    pts = np.concatenate(lines)
    half_px = CAM.fx * 0.1 / 0.9
    assert np.max(np.abs(pts[:, 0] - CAM.cx)) == pytest.approx(half_px)
    tilted = Cuboid([0.3, 0.2, 1.0], np.eye(3), [0.2, 0.2, 0.2])
    assert len(primitive_outline(CAM, tilted)) == 9  # three faces seen: 9 edges


def test_plane_grid_is_clipped_to_the_mask_and_lies_on_the_plane():
    mask = np.zeros(CAM.shape, bool)
    mask[60:180, 80:240] = True
    lines = primitive_outline(CAM, Plane([0, 0, 1], 1.5), mask)
    pts = np.concatenate(lines)
    u, v = np.rint(pts[:, 0]).astype(int), np.rint(pts[:, 1]).astype(int)
    assert mask[v, u].all()
    # on z = 1.5 a 10 cm grid is 20 px apart, anchored at the mask's centre (the principal
    # point here): every point lies on a line u = cx + 20 k or v = cy + 20 k
    def off_grid(x):
        m = np.mod(x, 20.0)
        return np.minimum(m, 20.0 - m)

    du, dv = off_grid(pts[:, 0] - CAM.cx), off_grid(pts[:, 1] - CAM.cy)
    assert np.all(np.minimum(du, dv) < 1e-6)
    assert primitive_outline(CAM, Plane([0, 0, 1], 1.5), np.zeros(CAM.shape, bool)) == []


def test_draw_overlay_colours_and_errors():
    rng = np.random.default_rng(0)
    ir = rng.integers(0, 1000, CAM.shape).astype(np.uint16)
    img = draw_overlay(ir, CAM, [(Sphere([0, 0, 1.0], 0.1), BLUE),
                                 (Sphere([0.02, 0, 1.0], 0.1), GREEN)])
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    b, g, r = (img[..., k].astype(int) for k in range(3))
    assert np.any((b > 200) & (g < 120) & (r < 60))   # blue drawn (anti-aliased)
    assert np.any((g > 180) & (b < 80) & (r < 80))    # green drawn
    with pytest.raises(ValueError, match="camera is 320x240"):
        draw_overlay(ir[:100], CAM, [])
    with pytest.raises(ValueError, match="2-D"):
        ir_to_bgr8(np.zeros((2, 2, 2)))
    with pytest.raises(TypeError, match="cannot outline"):
        primitive_outline(CAM, "sphere")
    flat = ir_to_bgr8(np.full(CAM.shape, 7.0))
    assert flat.shape == (240, 320, 3)
