"""Outlines of primitives drawn on an 8-bit view of the IR image (as the paper's Fig. 12/13).

Pure drawing on arrays: ``ir_to_bgr8`` stretches a raw IR image to 8 bits,
``primitive_outline`` gives a primitive's outline as pixel polylines (plane:
a 10 cm grid on the plane clipped to a mask, sphere: its silhouette circle,
cuboid: the edges of its faces that face the camera) and ``draw_overlay``
draws several primitives in colour (blue the initial, green the refined one
by default). Lens distortion is honoured: outlines are sampled in 3-D and
projected with the camera model.
"""

from __future__ import annotations

import cv2
import numpy as np

from core.camera import CameraModel
from core.primitives import Cuboid, Plane, Sphere

__all__ = ["BLUE", "GREEN", "draw_overlay", "ir_to_bgr8", "label_box", "primitive_outline"]

BLUE = (255, 64, 0)   # BGR, the initial estimate
GREEN = (0, 220, 0)   # BGR, the refined estimate

_EDGE_SAMPLES = 24
_GRID_STEP_M = 0.1


def ir_to_bgr8(ir: np.ndarray, low_pct: float = 1.0, high_pct: float = 99.5) -> np.ndarray:
    """Raw IR ``(H, W)`` (any real dtype) → BGR ``(H, W, 3)`` uint8, stretched to percentiles."""
    img = np.asarray(ir, dtype=np.float32)
    if img.ndim != 2:
        raise ValueError(f"the IR image must be 2-D (H, W), got shape {img.shape}")
    finite = img[np.isfinite(img)]
    lo, hi = (np.percentile(finite, [low_pct, high_pct]) if finite.size else (0.0, 1.0))
    scale = 255.0 / max(float(hi - lo), 1e-6)
    gray = np.clip((np.nan_to_num(img, nan=lo) - lo) * scale, 0, 255).astype(np.uint8)
    return cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)


def _project_polyline(camera: CameraModel, points_c: np.ndarray) -> list[np.ndarray]:
    """3-D points ``(K, 3)`` → pixel polylines, split where points are behind the camera."""
    front = points_c[:, 2] > 1e-6
    px = camera.project(points_c)
    lines, cur = [], []
    for ok, p in zip(front, px, strict=True):
        if ok and np.all(np.isfinite(p)):
            cur.append(p)
        elif cur:
            lines.append(np.array(cur))
            cur = []
    if cur:
        lines.append(np.array(cur))
    return [line for line in lines if len(line) >= 2]


def _sphere_outline(camera: CameraModel, sphere: Sphere, n: int = 180) -> list[np.ndarray]:
    c = sphere.center_m
    dist = float(np.linalg.norm(c))
    r = sphere.radius_m
    if dist <= r:
        return []  # the camera is inside
    # the tangent circle of the viewing cone: centre c (1 − r²/|c|²), radius r √(|c|² − r²)/|c|
    axis = c / dist
    center = c * (1.0 - r * r / (dist * dist))
    radius = r * np.sqrt(dist * dist - r * r) / dist
    e1 = np.cross(axis, [0.0, 1.0, 0.0] if abs(axis[1]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    a = np.linspace(0.0, 2.0 * np.pi, n + 1)
    pts = center + radius * (np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2)
    return _project_polyline(camera, pts)


def _cuboid_outline(camera: CameraModel, box: Cuboid) -> list[np.ndarray]:
    h = box.half_extents
    lines = []
    # a face is seen when its outward normal points towards the camera centre
    seen = {}
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = sign * box.rotation[:, axis]
            face_center = box.center_m + n * h[axis]
            seen[(axis, sign)] = float(n @ face_center) < 0.0
    t = np.linspace(-1.0, 1.0, _EDGE_SAMPLES)
    for axis in range(3):  # edges parallel to `axis`
        o1, o2 = [k for k in range(3) if k != axis]
        for s1 in (-1.0, 1.0):
            for s2 in (-1.0, 1.0):
                if not (seen[(o1, s1)] or seen[(o2, s2)]):
                    continue
                local = np.zeros((_EDGE_SAMPLES, 3))
                local[:, axis] = t * h[axis]
                local[:, o1] = s1 * h[o1]
                local[:, o2] = s2 * h[o2]
                lines += _project_polyline(camera, local @ box.rotation.T + box.center_m)
    return lines


def _plane_outline(camera: CameraModel, plane: Plane, mask: np.ndarray | None) -> list[np.ndarray]:
    """A 10 cm grid on the plane, around the plane's point seen at the mask's centre."""
    region = np.ones(camera.shape, bool) if mask is None else np.asarray(mask) != 0
    ys, xs = np.nonzero(region)
    if len(ys) == 0:
        return []
    ray = camera.unproject(np.array([xs.mean(), ys.mean()]))
    denom = float(ray @ plane.normal)
    if denom <= 1e-9:
        return []
    anchor = ray * (plane.distance_m / denom)
    n = plane.normal
    e1 = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    reach = 2.0 * float(anchor[2])  # enough to cross the field of view
    k = int(np.ceil(reach / _GRID_STEP_M))
    s = np.linspace(-reach, reach, 8 * k + 1)
    lines = []
    for i in range(-k, k + 1):
        for a, b in ((e1, e2), (e2, e1)):
            pts = anchor + i * _GRID_STEP_M * a + s[:, None] * b
            for line in _project_polyline(camera, pts):
                lines += _clip_to_region(line, region)
    return lines


def _clip_to_region(line: np.ndarray, region: np.ndarray) -> list[np.ndarray]:
    h, w = region.shape
    u = np.rint(line[:, 0]).astype(int)
    v = np.rint(line[:, 1]).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    inside[inside] = region[v[inside], u[inside]]
    out, cur = [], []
    for ok, p in zip(inside, line, strict=True):
        if ok:
            cur.append(p)
        elif cur:
            out.append(np.array(cur))
            cur = []
    if cur:
        out.append(np.array(cur))
    return [o for o in out if len(o) >= 2]


def primitive_outline(camera: CameraModel, primitive: Plane | Sphere | Cuboid,
                      mask: np.ndarray | None = None) -> list[np.ndarray]:
    """The outline of ``primitive`` as pixel polylines ``[(K, 2), ...]`` (camera frame).

    ``mask`` ``(H, W)`` clips a plane's grid to the plane's pixels (ignored otherwise).
    """
    if isinstance(primitive, Sphere):
        return _sphere_outline(camera, primitive)
    if isinstance(primitive, Cuboid):
        return _cuboid_outline(camera, primitive)
    if isinstance(primitive, Plane):
        return _plane_outline(camera, primitive, mask)
    raise TypeError(f"cannot outline a {type(primitive).__name__}")


def draw_overlay(
    ir: np.ndarray,
    camera: CameraModel,
    primitives: list[tuple[Plane | Sphere | Cuboid, tuple[int, int, int]]],
    mask: np.ndarray | None = None,
    thickness: int = 1,
) -> np.ndarray:
    """The IR image ``(H, W)`` as BGR uint8 with each ``(primitive, bgr colour)`` outlined.

    ``mask`` (the primitive's pixels) clips plane grids and is drawn as a thin
    grey contour.
    """
    ir = np.asarray(ir)
    if ir.shape != camera.shape:
        raise ValueError(
            f"the IR image is {ir.shape[-1]}x{ir.shape[0]} but the camera is "
            f"{camera.width}x{camera.height}"
        )
    canvas = ir_to_bgr8(ir)
    if mask is not None:
        m = (np.asarray(mask) != 0).astype(np.uint8)
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(canvas, contours, -1, (160, 160, 160), 1, cv2.LINE_AA)
    for primitive, colour in primitives:
        lines = primitive_outline(camera, primitive, mask)
        # cv2.polylines wants int32 points; 4 fractional bits keep sub-pixel positions
        pts = [np.rint(line * 16).astype(np.int32).reshape(-1, 1, 2) for line in lines]
        if pts:
            cv2.polylines(canvas, pts, False, tuple(int(c) for c in colour), thickness,
                          cv2.LINE_AA, shift=4)
    return canvas


def label_box(canvas: np.ndarray, size_m, sigma_m=None) -> np.ndarray:
    """Write a box's ``size_m`` ``(l, w, h)`` (and its σ per dimension, when given) in mm in
    the top-left corner of ``canvas`` (BGR uint8, drawn in place; returned)."""
    size = [1e3 * float(v) for v in size_m]
    text = " x ".join(f"{v:.0f}" for v in size) + " mm"
    if sigma_m is not None:
        text += "  sigma " + " / ".join(f"{1e3 * float(v):.1f}" for v in sigma_m) + " mm"
    for colour, width in (((0, 0, 0), 3), ((0, 255, 0), 1)):
        cv2.putText(canvas, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, width,
                    cv2.LINE_AA)
    return canvas
