"""Organised point clouds: depth images and intrinsics → one 3-D point per pixel.

Depth is the z coordinate along the optical axis (what structured-light
cameras deliver), so the point seen at pixel ``(u, v)`` is the camera's ray
through that pixel centre scaled to ``z = 1`` (lens distortion included, see
``CameraModel.ray_image``) times the depth. The cloud keeps the image layout
``(H, W, 3)``, which the segmentation and the local RANSAC sampling use for
neighbourhoods.

All points are in the camera frame (x right, y down, z forward, metres).
"""

from __future__ import annotations

from collections.abc import Iterable
from functools import lru_cache

import numpy as np

from core.camera import CameraModel
from core.primitives import Primitive

__all__ = ["cached_ray_image", "depth_from_primitives", "points_from_depth"]


@lru_cache(maxsize=8)
def _ray_image(camera: CameraModel) -> np.ndarray:
    rays = camera.ray_image()
    rays.setflags(write=False)
    return rays


def cached_ray_image(camera: CameraModel) -> np.ndarray:
    """``camera.ray_image()`` ``(H, W, 3)`` (z = 1), cached per camera model (read-only array).

    Undistorting every pixel of a VGA image costs tens of milliseconds; a
    recording uses one camera model for all its frames.
    """
    return _ray_image(camera)


def points_from_depth(
    depth_m: np.ndarray, camera: CameraModel
) -> tuple[np.ndarray, np.ndarray]:
    """Depth ``(H, W)`` (metres) → organised cloud ``(H, W, 3)`` float64, validity ``(H, W)`` bool.

    A pixel is valid where its depth is finite and positive (NaN or 0 mark
    missing depth). Invalid pixels hold NaN points. ``(H, W)`` must equal
    ``camera.shape``.
    """
    depth = np.asarray(depth_m, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth_m must be a 2-D image, got shape {depth.shape}")
    if depth.shape != camera.shape:
        raise ValueError(
            f"depth_m has shape {depth.shape} but the camera model is "
            f"{camera.width}x{camera.height} (expected shape {camera.shape})"
        )
    valid = np.isfinite(depth) & (depth > 0)
    rays = cached_ray_image(camera)
    z = np.where(valid, depth, np.nan)
    points = rays * z[..., None]
    return points, valid


def depth_from_primitives(camera: CameraModel, primitives: Iterable[Primitive]) -> np.ndarray:
    """Analytic depth image ``(H, W)`` (metres, z along the optical axis) of a scene of primitives.

    Casts every pixel's ray from the camera centre, keeps the nearest hit over
    all primitives and returns its z; NaN where every ray misses. The exact
    counterpart of ``points_from_depth`` (a ground truth for tests and
    benchmarks, before any sensor noise).
    """
    rays = cached_ray_image(camera)
    best_t = np.full(camera.shape, np.inf)
    for prim in primitives:
        t, _ = prim.intersect(np.zeros(3), rays)
        best_t = np.minimum(best_t, t)
    # rays have z = 1, so the ray parameter is the depth
    return np.where(np.isfinite(best_t), best_t, np.nan)
