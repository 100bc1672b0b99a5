"""Error measures between estimated and true primitives, and the flatness deviation.

One module for tests, benchmarks and the service, so that every figure the
project prints is computed the same way.

- Planes (paper §7.2): the angle between the unit normals and the absolute
  difference of the Hesse distances.
- Spheres (paper §7.8): absolute radius difference and centre distance.
- Cuboids (paper §7.9): the sum of the absolute differences of the three
  dimensions (length and width compared in sorted order, ``l ≥ w``, since a
  box's length/width labelling is arbitrary; the height is ``size[2]``), and
  the centre distance.
- Flatness deviation (second seed, §3): signed point-to-plane distances
  ``e_i``; ``FD = |e⁺max| + |e⁻max|``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from core.primitives import Cuboid, Plane, Sphere

__all__ = [
    "CuboidErrors",
    "FlatnessDeviation",
    "PlaneErrors",
    "SphereErrors",
    "cuboid_errors",
    "flatness_deviation",
    "plane_errors",
    "sphere_errors",
]


class PlaneErrors(NamedTuple):
    """``angle_deg``: angle between the normals; ``distance_m``: ``|d_est − d_true|``."""

    angle_deg: float
    distance_m: float


class SphereErrors(NamedTuple):
    """``radius_m``: ``|r_est − r_true|``; ``center_m``: distance between the centres."""

    radius_m: float
    center_m: float


class CuboidErrors(NamedTuple):
    """``dimension_m``: ``|Δl| + |Δw| + |Δh|`` (sorted l ≥ w); ``center_m``: centre distance;
    ``dims_m``: the three absolute differences ``(|Δl|, |Δw|, |Δh|)``."""

    dimension_m: float
    center_m: float
    dims_m: tuple[float, float, float]


def _check(value, cls, name: str) -> None:
    if not isinstance(value, cls):
        raise TypeError(f"{name} must be a {cls.__name__}, got {type(value).__name__}")


def plane_errors(estimate: Plane, truth: Plane) -> PlaneErrors:
    """Normal angle (degrees, in ``[0, 180]``) and distance error (metres) of ``estimate``.

    Both planes are in Hesse form with ``d ≥ 0`` (normals pointing away from the
    camera), so the normals are compared as oriented vectors.
    """
    _check(estimate, Plane, "estimate")
    _check(truth, Plane, "truth")
    cos = float(np.clip(estimate.normal @ truth.normal, -1.0, 1.0))
    # arctan2 of |n1 × n2| and n1·n2 keeps precision for tiny angles
    sin = float(np.linalg.norm(np.cross(estimate.normal, truth.normal)))
    angle = float(np.degrees(np.arctan2(sin, cos)))
    return PlaneErrors(angle, abs(estimate.distance_m - truth.distance_m))


def sphere_errors(estimate: Sphere, truth: Sphere) -> SphereErrors:
    """Absolute radius error and centre distance (metres)."""
    _check(estimate, Sphere, "estimate")
    _check(truth, Sphere, "truth")
    return SphereErrors(
        abs(estimate.radius_m - truth.radius_m),
        float(np.linalg.norm(estimate.center_m - truth.center_m)),
    )


def _sorted_dims(size: np.ndarray) -> np.ndarray:
    l, w = sorted((float(size[0]), float(size[1])), reverse=True)
    return np.array([l, w, float(size[2])])


def cuboid_errors(estimate: Cuboid, truth: Cuboid) -> CuboidErrors:
    """Dimension error (sum of absolute differences, l ≥ w sorted) and centre distance (metres)."""
    _check(estimate, Cuboid, "estimate")
    _check(truth, Cuboid, "truth")
    diff = np.abs(_sorted_dims(estimate.size_m) - _sorted_dims(truth.size_m))
    return CuboidErrors(
        float(diff.sum()),
        float(np.linalg.norm(estimate.center_m - truth.center_m)),
        (float(diff[0]), float(diff[1]), float(diff[2])),
    )


@dataclass(frozen=True)
class FlatnessDeviation:
    """Flatness of a point set against a plane (metres).

    ``e_pos_m`` = e⁺max ≥ 0 (largest distance beyond the plane, away from the
    camera), ``e_neg_m`` = e⁻max ≤ 0 (largest distance in front of it),
    ``fd_m = |e_pos_m| + |e_neg_m|``; ``rms_m`` the root mean square distance;
    ``percentile`` is None for the extremes of the second seed, or the
    percentile ``p`` of a robust variant (then ``e_pos_m`` is the p-th and
    ``e_neg_m`` the (100 − p)-th percentile of the signed distances).
    """

    fd_m: float
    e_pos_m: float
    e_neg_m: float
    rms_m: float
    n_points: int
    percentile: float | None = None

    # the names of the second seed
    @property
    def fd(self) -> float:
        return self.fd_m

    @property
    def e_pos(self) -> float:
        return self.e_pos_m

    @property
    def e_neg(self) -> float:
        return self.e_neg_m


def flatness_deviation(
    points: np.ndarray, plane: Plane | None = None, percentile: float | None = None
) -> FlatnessDeviation:
    """Flatness deviation of ``points`` ``(..., 3)`` (camera frame) against ``plane``.

    ``plane=None`` fits the least-squares plane to the points first (the
    second seed's procedure). NaN points are ignored. ``percentile`` in
    ``(50, 100]`` gives the robust variant (see ``FlatnessDeviation``).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) < 3:
        raise ValueError(f"flatness deviation needs at least 3 finite points, got {len(pts)}")
    if percentile is not None and not 50.0 < float(percentile) <= 100.0:
        raise ValueError(f"percentile must be in (50, 100], got {percentile}")
    if plane is None:
        plane = Plane.fit(pts)
    _check(plane, Plane, "plane")
    e = plane.signed_distance(pts)
    if percentile is None:
        e_pos, e_neg = float(e.max()), float(e.min())
    else:
        e_pos = float(np.percentile(e, float(percentile)))
        e_neg = float(np.percentile(e, 100.0 - float(percentile)))
    e_pos, e_neg = max(e_pos, 0.0), min(e_neg, 0.0)
    return FlatnessDeviation(
        fd_m=abs(e_pos) + abs(e_neg),
        e_pos_m=e_pos,
        e_neg_m=e_neg,
        rms_m=float(np.sqrt(np.mean(e * e))),
        n_points=len(pts),
        percentile=None if percentile is None else float(percentile),
    )
