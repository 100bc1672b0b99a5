"""Feedback for people at a workbench or a dimensioning station (pure helpers, no I/O).

- ``plane_figures(plane)``: where a calibration board is — its distance along
  the optical axis and its tilt against the image plane.
- ``shot_coverage(distances_m, tilts_rad, ...)``: how a set of calibration
  shots covers the working range (distance bins, tilted views) and what to
  do next. The paper calibrates with planes across 0.65–1.75 m and reports
  > 40 % gains with 5 images and ≈ 50 % with 25: the defaults ask for at
  least 5 shots spread over the range, two of them tilted.
- ``canonical_box(cuboid)``: a box in the dimensioning convention
  (``size_m = (l, w, h)`` with ``l ≥ w``, the third axis the height).
- ``floor_change(tared, now)``: how far a floor plane moved since the tare.
- ``plane_depth_disagreement(plane, depth_m, camera, pixels)``: how far a
  plane (e.g. a board's, from its corners) lies from the measured depth at
  some pixels — a check against a wrong board pose.

Frames: camera frame (DESIGN.md); planes ``n · x = d`` with ``d > 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.camera import CameraModel
from core.primitives import Cuboid, Plane

__all__ = [
    "DEFAULT_RANGE_M",
    "Coverage",
    "canonical_box",
    "floor_change",
    "plane_depth_disagreement",
    "plane_figures",
    "shot_coverage",
]

#: the working range of the paper's calibration and evaluation planes, rounded outwards
DEFAULT_RANGE_M = (0.6, 1.8)


def plane_figures(plane: Plane) -> tuple[float, float]:
    """``(distance_m, tilt_rad)`` of a plane seen by the camera.

    ``distance_m``: where the optical axis meets the plane (``d / n_z``; inf
    when the plane is parallel to the axis). ``tilt_rad``: the angle between
    the plane's normal and the optical axis (0 = facing the camera).
    """
    nz = abs(float(plane.normal[2]))
    distance = float(plane.distance_m / nz) if nz > 1e-12 else float("inf")
    return distance, float(np.arccos(min(1.0, nz)))


@dataclass(frozen=True)
class Coverage:
    """How shots cover the range: per-bin counts, tilted count, readiness and advice."""

    bin_edges_m: tuple[float, ...]
    bin_counts: tuple[int, ...]
    n_shots: int
    n_tilted: int
    n_outside: int
    ready: bool
    advice: str

    def to_json(self) -> dict:
        return {
            "bins": [{"from_m": a, "to_m": b, "shots": n} for a, b, n in
                     zip(self.bin_edges_m[:-1], self.bin_edges_m[1:], self.bin_counts,
                         strict=True)],
            "shots": self.n_shots, "tilted": self.n_tilted, "outside_range": self.n_outside,
            "ready": self.ready, "advice": self.advice,
        }


def shot_coverage(distances_m, tilts_rad, *, range_m: tuple[float, float] = DEFAULT_RANGE_M,
                  n_bins: int = 4, min_shots: int = 5, min_tilted: int = 2,
                  tilt_threshold_rad: float = np.deg2rad(10.0)) -> Coverage:
    """Coverage of ``range_m`` by shots at ``distances_m`` with ``tilts_rad`` (equal lengths).

    Ready when there are ``min_shots`` shots, every one of the ``n_bins``
    equal distance bins holds one, and ``min_tilted`` are tilted by more than
    ``tilt_threshold_rad``. The advice names the first thing missing.
    """
    d = np.asarray(distances_m, dtype=np.float64).reshape(-1)
    t = np.asarray(tilts_rad, dtype=np.float64).reshape(-1)
    if d.shape != t.shape:
        raise ValueError(f"distances_m and tilts_rad differ in length ({d.size} vs {t.size})")
    lo, hi = float(range_m[0]), float(range_m[1])
    if not (0 < lo < hi and np.isfinite(hi)):
        raise ValueError(f"range_m must be increasing positive distances, got {range_m}")
    if n_bins < 1 or min_shots < 1 or min_tilted < 0:
        raise ValueError("n_bins and min_shots must be >= 1 and min_tilted >= 0")
    edges = np.linspace(lo, hi, n_bins + 1)
    inside = (d >= lo) & (d <= hi)
    counts = np.histogram(d[inside], bins=edges)[0] if d.size else np.zeros(n_bins, int)
    n_tilted = int(np.sum(t > tilt_threshold_rad))
    empty = [i for i in range(n_bins) if counts[i] == 0]
    if d.size == 0:
        advice = (f"take the first shot: the board facing the camera at about "
                  f"{(edges[0] + edges[1]) / 2:.2f} m")
    elif empty:
        i = empty[0]
        advice = (f"move the board to {edges[i]:.2f}–{edges[i + 1]:.2f} m "
                  f"(about {(edges[i] + edges[i + 1]) / 2:.2f} m) for the next shot")
    elif n_tilted < min_tilted:
        advice = (f"tilt the board by 15–30° for the next shot "
                  f"({n_tilted} of {min_tilted} tilted shots so far)")
    elif d.size < min_shots:
        advice = f"take {min_shots - d.size} more shot(s) anywhere in the range"
    else:
        advice = ("the shots cover the range: solve now (more shots, up to about 25, "
                  "still improve the calibration)")
    ready = bool(d.size >= min_shots and not empty and n_tilted >= min_tilted)
    return Coverage(tuple(float(e) for e in edges), tuple(int(c) for c in counts), int(d.size),
                    n_tilted, int(np.sum(~inside)), ready, advice)


def canonical_box(cuboid: Cuboid) -> Cuboid:
    """The same box with ``size_m[0] >= size_m[1]`` (length before width), height axis kept.

    Swapping the first two axes would flip the frame's handedness, so the new
    width axis is the old length axis negated: the box (its corner set) is
    unchanged.
    """
    l, w, h = cuboid.size_m
    if l >= w:
        return cuboid
    r = cuboid.rotation
    rotation = np.column_stack([r[:, 1], -r[:, 0], r[:, 2]])
    return Cuboid(cuboid.center_m, rotation, np.array([w, l, h]))


def floor_change(tared: Plane, now: Plane) -> tuple[float, float]:
    """``(angle_rad, distance_m)`` between a tared floor and the floor seen now.

    ``distance_m`` is the signed change along the optical axis where it meets
    the planes (positive: the floor is now farther away).
    """
    angle = float(np.arccos(np.clip(abs(float(tared.normal @ now.normal)), 0.0, 1.0)))
    d_tared, _ = plane_figures(tared)
    d_now, _ = plane_figures(now)
    return angle, d_now - d_tared


def plane_depth_disagreement(plane: Plane, depth_m: np.ndarray, camera: CameraModel,
                             pixels: np.ndarray, quantile: float = 0.9) -> float:
    """The ``quantile`` of ``|z_depth − z_plane|`` (metres) over ``pixels`` ``(N, 2)``.

    ``z_plane`` is the depth (camera z) where each pixel's ray meets the plane;
    ``depth_m`` ``(H, W)`` is metres with NaN or 0 invalid; pixels are rounded
    to the nearest. NaN when no pixel has both a valid depth and a hit.
    """
    px = np.rint(np.asarray(pixels, dtype=np.float64).reshape(-1, 2)).astype(int)
    h, w = camera.shape
    inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    px = px[inside]
    if len(px) == 0:
        return float("nan")
    rays = camera.unproject(px.astype(np.float64))
    t, _ = plane.intersect(np.zeros(3), rays)
    z_plane = t * rays[:, 2]
    z = np.asarray(depth_m, dtype=np.float64)[px[:, 1], px[:, 0]]
    ok = np.isfinite(z) & (z > 0) & np.isfinite(z_plane)
    if not ok.any():
        return float("nan")
    return float(np.quantile(np.abs(z[ok] - z_plane[ok]), quantile))
