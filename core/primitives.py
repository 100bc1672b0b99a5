"""Geometric primitives: planes, spheres and cuboids.

Each primitive is a small frozen dataclass with

- ``intersect(origins, directions) -> (t, normals)``: vectorised ray casting.
  ``origins`` is ``(3,)`` or broadcastable to ``directions`` ``(..., 3)``;
  directions need not be unit length (``t`` is in units of their length).
  ``t`` is the first hit with ``t > 0`` and ``inf`` where the ray misses;
  ``normals`` are the outward unit surface normals at the hits (NaN on a miss).
- ``to_params() / from_params()``: the parameter vector optimisers work on.
- ``to_json() / primitive_from_json()``: DESIGN.md's primitive JSON.

Conventions (DESIGN.md): plane ``n · x = d`` with ``|n| = 1`` and ``d > 0``;
sphere ``center``, ``radius``; cuboid ``center``, ``rotation`` (columns are
the box axes in the camera frame) and ``size`` (full extents along them,
``size[2]`` the height for a box on a floor).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from core.plausible import is_finite_number
from core.transforms import is_rotation, matrix_to_rotvec, rotvec_to_matrix

__all__ = [
    "PRIMITIVE_KINDS",
    "Cuboid",
    "Plane",
    "Primitive",
    "PrimitiveFieldError",
    "Sphere",
    "primitive_from_json",
    "primitive_kind",
]

_EPS_T = 1e-9


def _as_vec3(value, name: str) -> np.ndarray:
    v = np.array(value, dtype=np.float64).reshape(-1)
    if v.shape != (3,):
        raise ValueError(f"{name} must have 3 elements, got {v.size}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be finite, got {v.tolist()}")
    v.setflags(write=False)
    return v


def _prepare_rays(origins, directions) -> tuple[np.ndarray, np.ndarray]:
    d = np.asarray(directions, dtype=np.float64)
    o = np.asarray(origins, dtype=np.float64)
    return np.broadcast_to(o, d.shape), d


@dataclass(frozen=True)
class Plane:
    """The plane ``normal · x = distance_m`` (``|normal| = 1``, ``distance_m > 0``).

    Parameter vector: ``p = normal * distance_m`` (3 values; the plane's
    closest point to the camera centre). It has no singularity for ``d > 0``.
    """

    normal: np.ndarray
    distance_m: float
    kind: ClassVar[str] = "plane"
    n_params: ClassVar[int] = 3

    def __post_init__(self) -> None:
        n = np.array(self.normal, dtype=np.float64).reshape(-1)
        d = float(self.distance_m)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or not np.isfinite(d):
            raise ValueError(
                f"plane normal must be 3 finite values and distance finite, got {n}, {d}"
            )
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            raise ValueError("plane normal must not be zero")
        n = n / norm
        if d < 0:  # keep d >= 0: the normal points away from the camera
            n, d = -n, -d
        n.setflags(write=False)
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "distance_m", d)

    @classmethod
    def fit(cls, points: np.ndarray) -> Plane:
        """Least-squares (total) plane through ``points`` ``(N, 3)``, N ≥ 3, via SVD."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(pts) < 3:
            raise ValueError(f"a plane fit needs at least 3 points, got {len(pts)}")
        centroid = pts.mean(axis=0)
        _, s, vt = np.linalg.svd(pts - centroid, full_matrices=False)
        if s[1] < 1e-12 * max(s[0], 1e-300):
            raise ValueError("the points are collinear: no unique plane")
        n = vt[2]
        return cls(n, float(n @ centroid))

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """``n · x − d`` for points ``(..., 3)``; positive beyond the plane (away from the camera).
        """
        return np.asarray(points, dtype=np.float64) @ self.normal - self.distance_m

    def intersect(self, origins, directions) -> tuple[np.ndarray, np.ndarray]:
        o, d = _prepare_rays(origins, directions)
        denom = d @ self.normal
        num = self.distance_m - o @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / denom
        hit = np.isfinite(t) & (t > _EPS_T)
        t = np.where(hit, t, np.inf)
        # the normal facing the ray's origin side
        side = np.where(num > 0, -1.0, 1.0)  # origin in front of the plane: face is -n
        normals = side[..., None] * self.normal
        normals = np.where(hit[..., None], normals, np.nan)
        return t, normals

    def to_params(self) -> np.ndarray:
        return self.normal * self.distance_m

    @classmethod
    def from_params(cls, params: np.ndarray) -> Plane:
        p = np.asarray(params, dtype=np.float64).reshape(3)
        d = float(np.linalg.norm(p))
        if not np.isfinite(d) or d < 1e-9:
            raise ValueError("plane parameters must be finite and non-zero")
        return cls(p / d, d)

    def to_json(self) -> dict:
        return {"normal": self.normal.tolist(), "distance_m": self.distance_m}


@dataclass(frozen=True)
class Sphere:
    """A sphere; parameter vector ``(cx, cy, cz, r)``."""

    center_m: np.ndarray
    radius_m: float
    kind: ClassVar[str] = "sphere"
    n_params: ClassVar[int] = 4

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_m", _as_vec3(self.center_m, "sphere center_m"))
        r = float(self.radius_m)
        if not np.isfinite(r) or r <= 0:
            raise ValueError(f"sphere radius_m must be positive and finite, got {r}")
        object.__setattr__(self, "radius_m", r)

    def intersect(self, origins, directions) -> tuple[np.ndarray, np.ndarray]:
        o, d = _prepare_rays(origins, directions)
        oc = o - self.center_m
        a = np.einsum("...i,...i->...", d, d)
        b = np.einsum("...i,...i->...", oc, d)
        c = np.einsum("...i,...i->...", oc, oc) - self.radius_m**2
        disc = b * b - a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
            t_near = (-b - sq) / a
            t_far = (-b + sq) / a
        t = np.where(t_near > _EPS_T, t_near, np.where(t_far > _EPS_T, t_far, np.inf))
        t = np.where(np.isfinite(t), t, np.inf)
        hit = np.isfinite(t)
        points = o + np.where(hit, t, 0.0)[..., None] * d
        normals = (points - self.center_m) / self.radius_m
        normals = np.where(hit[..., None], normals, np.nan)
        return t, normals

    def to_params(self) -> np.ndarray:
        return np.array([*self.center_m, self.radius_m])

    @classmethod
    def from_params(cls, params: np.ndarray) -> Sphere:
        p = np.asarray(params, dtype=np.float64).reshape(4)
        return cls(p[:3], float(p[3]))

    def to_json(self) -> dict:
        return {"center_m": self.center_m.tolist(), "radius_m": self.radius_m}


@dataclass(frozen=True)
class Cuboid:
    """An oriented box; parameter vector ``(l, w, h, rotvec(3), center(3))`` — 9 values."""

    center_m: np.ndarray
    rotation: np.ndarray
    size_m: np.ndarray
    kind: ClassVar[str] = "cuboid"
    n_params: ClassVar[int] = 9

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_m", _as_vec3(self.center_m, "cuboid center_m"))
        size = _as_vec3(self.size_m, "cuboid size_m")
        if np.any(size <= 0):
            raise ValueError(f"cuboid size_m must be positive, got {size.tolist()}")
        object.__setattr__(self, "size_m", size)
        r = np.array(self.rotation, dtype=np.float64)
        if not is_rotation(r, tol=1e-5):
            raise ValueError("cuboid rotation must be a 3x3 rotation matrix (orthonormal, det +1)")
        # re-orthonormalise so that repeated round trips do not drift
        u, _, vt = np.linalg.svd(r)
        r = u @ vt
        r.setflags(write=False)
        object.__setattr__(self, "rotation", r)

    @property
    def half_extents(self) -> np.ndarray:
        return self.size_m / 2.0

    def corners(self) -> np.ndarray:
        """The eight corners ``(8, 3)`` in the camera frame, ordered by the sign pattern of
        (x, y, z)."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                         dtype=np.float64)
        return (signs * self.half_extents) @ self.rotation.T + self.center_m

    def to_local(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=np.float64) - self.center_m) @ self.rotation

    def intersect(self, origins, directions) -> tuple[np.ndarray, np.ndarray]:
        o, d = _prepare_rays(origins, directions)
        ol = (o - self.center_m) @ self.rotation
        dl = d @ self.rotation
        h = self.half_extents
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dl
            t1 = (-h - ol) * inv
            t2 = (h - ol) * inv
        # rays parallel to a slab: inside → (-inf, inf), outside → empty
        parallel = dl == 0
        inside = np.abs(ol) <= h
        tmin_ax = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
        tmax_ax = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
        t_enter = tmin_ax.max(axis=-1)
        t_exit = tmax_ax.min(axis=-1)
        hit_box = t_exit >= np.maximum(t_enter, _EPS_T)
        t = np.where(t_enter > _EPS_T, t_enter, t_exit)
        t = np.where(hit_box, t, np.inf)
        hit = np.isfinite(t)
        # the face normal: the axis whose slab bound equals t
        entering = t_enter > _EPS_T
        axis = np.where(entering, np.argmax(tmin_ax, axis=-1), np.argmin(tmax_ax, axis=-1))
        pl = ol + np.where(hit, t, 0.0)[..., None] * dl
        n_local = np.zeros(d.shape)
        sel = np.take_along_axis(pl, axis[..., None], axis=-1)[..., 0]
        np.put_along_axis(n_local, axis[..., None], np.sign(sel)[..., None], axis=-1)
        normals = n_local @ self.rotation.T
        normals = np.where(hit[..., None], normals, np.nan)
        return t, normals

    def to_params(self) -> np.ndarray:
        return np.concatenate([self.size_m, matrix_to_rotvec(self.rotation), self.center_m])

    @classmethod
    def from_params(cls, params: np.ndarray) -> Cuboid:
        p = np.asarray(params, dtype=np.float64).reshape(9)
        return cls(center_m=p[6:9], rotation=rotvec_to_matrix(p[3:6]), size_m=p[0:3])

    def to_json(self) -> dict:
        return {
            "center_m": self.center_m.tolist(),
            "rotation": self.rotation.tolist(),
            "size_m": self.size_m.tolist(),
        }


Primitive = Plane | Sphere | Cuboid
PRIMITIVE_KINDS = {"plane": Plane, "sphere": Sphere, "cuboid": Cuboid}


def primitive_kind(primitive: Primitive) -> str:
    return primitive.kind


class PrimitiveFieldError(ValueError):
    """A field of a primitive's JSON is malformed: ``field`` its key, ``what`` was expected."""

    def __init__(self, kind: str, field: str, what: str) -> None:
        super().__init__(f"invalid {kind}: field '{field}': {what}")
        self.field = field
        self.what = what


def _check_json_numbers(value, key: str, n: int, kind: str) -> None:
    """``value`` is a number (``n == 1``), a list of ``n`` numbers, or 3 lists of 3 (``n == 9``);
    ``ValueError`` naming ``key`` otherwise."""
    finite = is_finite_number
    if n == 1:
        ok = finite(value)
        want = "a finite number"
    elif n == 9:
        ok = (isinstance(value, list) and len(value) == 3
              and all(isinstance(r, list) and len(r) == 3 and all(map(finite, r)) for r in value))
        want = "3 lists of 3 finite numbers"
    else:
        ok = isinstance(value, list) and len(value) == n and all(map(finite, value))
        want = f"a list of {n} finite numbers"
    if not ok:
        shown = repr(value)
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        raise PrimitiveFieldError(kind, key, f"expected {want}, got {shown}")


def primitive_from_json(data: dict, kind: str | None = None) -> Primitive:
    """Parse DESIGN.md's primitive JSON; the kind is told by the keys (or checked against ``kind``).

    Raises ``ValueError`` naming the missing or malformed field.
    """
    if not isinstance(data, dict):
        raise ValueError(f"a primitive must be a JSON object, got {type(data).__name__}")
    if "normal" in data or "distance_m" in data:
        found = "plane"
    elif "radius_m" in data:
        found = "sphere"
    elif "size_m" in data or "rotation" in data:
        found = "cuboid"
    else:
        raise ValueError(
            "cannot tell the primitive from its keys: expected 'normal'+'distance_m' (plane), "
            "'center_m'+'radius_m' (sphere) or 'center_m'+'rotation'+'size_m' (cuboid)"
        )
    if kind is not None and kind != found:
        raise ValueError(f"expected a {kind} but the JSON describes a {found}")
    required = {"plane": ("normal", "distance_m"), "sphere": ("center_m", "radius_m"),
                "cuboid": ("center_m", "rotation", "size_m")}[found]
    for key in required:
        if key not in data:
            raise ValueError(f"{found} JSON is missing the field '{key}'")
        _check_json_numbers(data[key], key, {"normal": 3, "center_m": 3, "size_m": 3,
                                             "rotation": 9}.get(key, 1), found)
    try:
        if found == "plane":
            return Plane(data["normal"], data["distance_m"])
        if found == "sphere":
            return Sphere(data["center_m"], data["radius_m"])
        return Cuboid(data["center_m"], data["rotation"], data["size_m"])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"invalid {found}: {exc}") from exc
