"""The simulator's own ray tracer (independent of ``core.primitives.intersect``).

Shapes, all in the camera frame (metres, float64):

- :class:`InfinitePlane` ``n · x = d`` (walls, floors), in-plane texture axes ``e1, e2``.
- :class:`Rectangle` a bounded flat board: centre, rotation (columns = board x, y and
  normal), half sizes along x and y.
- :class:`Ball` centre and radius.
- :class:`Block` an oriented box: centre, rotation (columns = box axes), half extents.
- :class:`RoundedBlock` a cardboard box: a :class:`Block` whose four vertical and four top
  edges are rounded (radius ``edge_radius_m``) and whose top face bulges up by
  ``top_bulge_m`` at its centre; traced by sphere tracing of its signed distance.

Every shape has ``hit(origins, directions) -> t`` (``(N,)``, ``inf`` on a miss,
only ``t > eps``), ``normal(points) -> (N, 3)`` unit outward normals and
``local(points) -> (N, 3)`` object coordinates for solid textures.
``trace`` finds the nearest hit over a list of shapes, ``occluded`` whether
anything lies on a segment (the projector shadow test).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Ball", "Block", "Hits", "InfinitePlane", "Rectangle", "RoundedBlock", "occluded",
           "rows_times", "trace"]

_EPS_T = 1e-9


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", a, b)


def rows_times(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``points (N, 3) @ m (3, 3)``, computed as ``(m.T @ points.T).T`` (much faster in numpy
    than the row-major product for tall arrays)."""
    return (m.T @ np.asarray(points).T).T


def _plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two in-plane unit axes: e1 ≈ camera x projected into the plane, e2 = n × e1."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = ref - normal * (ref @ normal)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(normal, e1)


@dataclass(frozen=True)
class InfinitePlane:
    normal: np.ndarray
    distance_m: float

    def hit(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        denom = d @ self.normal
        num = self.distance_m - o @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / denom
        return np.where(np.isfinite(t) & (t > _EPS_T), t, np.inf)

    def normal_at(self, p: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.normal, p.shape)

    def local(self, p: np.ndarray) -> np.ndarray:
        e1, e2 = _plane_basis(self.normal)
        q = p - self.normal * self.distance_m
        return np.stack([q @ e1, q @ e2, q @ self.normal], axis=-1)


@dataclass(frozen=True)
class Rectangle:
    center_m: np.ndarray
    rotation: np.ndarray
    half_size_m: np.ndarray  # (2,)

    def hit(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        n = self.rotation[:, 2]
        denom = d @ n
        num = (self.center_m - o) @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / denom
        ok = np.isfinite(t) & (t > _EPS_T)
        t = np.where(ok, t, np.inf)
        p = o + np.where(ok, t, 0.0)[:, None] * d
        q = rows_times(p - self.center_m, self.rotation)[:, :2]
        inside = (np.abs(q[:, 0]) <= self.half_size_m[0]) & (np.abs(q[:, 1]) <= self.half_size_m[1])
        return np.where(inside, t, np.inf)

    def normal_at(self, p: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.rotation[:, 2], p.shape)

    def local(self, p: np.ndarray) -> np.ndarray:
        return rows_times(p - self.center_m, self.rotation)


@dataclass(frozen=True)
class Ball:
    center_m: np.ndarray
    radius_m: float

    def hit(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        # |o + t d - c|^2 = r^2  →  a t^2 + 2 b t + c = 0
        oc = o - self.center_m
        a = _dot(d, d)
        if oc.ndim == 1:  # one origin: matrix-vector products, c is a scalar
            b = d @ oc
            c = np.full(len(d), float(oc @ oc) - self.radius_m**2)
        else:
            b = _dot(oc, d)
            c = _dot(oc, oc) - self.radius_m**2
        disc = b * b - a * c
        out = np.full(len(d), np.inf)
        m = disc >= 0
        if not np.any(m):
            return out
        root = np.sqrt(disc[m])
        am, bm = a[m], b[m]
        t1 = (-bm - root) / am
        t2 = (-bm + root) / am
        out[m] = np.where(t1 > _EPS_T, t1, np.where(t2 > _EPS_T, t2, np.inf))
        return out

    def normal_at(self, p: np.ndarray) -> np.ndarray:
        return (p - self.center_m) / self.radius_m

    def local(self, p: np.ndarray) -> np.ndarray:
        return p - self.center_m


@dataclass(frozen=True)
class Block:
    center_m: np.ndarray
    rotation: np.ndarray
    half_extents_m: np.ndarray  # (3,)

    def hit(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        # cull with the bounding sphere first: the slab test then runs on few rays
        out = np.full(d.shape[0], np.inf)
        cand = np.isfinite(Ball(self.center_m, float(np.linalg.norm(self.half_extents_m)))
                           .hit(o, d))
        if o.ndim == 1:
            inside = bool(np.all(np.abs((o - self.center_m) @ self.rotation)
                                 <= self.half_extents_m))
            if inside:
                cand[:] = True
        if not np.any(cand):
            return out
        sub = self._slabs(o if o.ndim == 1 else o[cand], d[cand])
        out[cand] = sub
        return out

    def _slabs(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        ol = (o - self.center_m) @ self.rotation
        dl = rows_times(d, self.rotation)
        h = self.half_extents_m
        t_near = np.full(dl.shape[0], -np.inf)
        t_far = np.full(dl.shape[0], np.inf)
        for k in range(3):
            dk = dl[:, k]
            ok = np.broadcast_to(ol[..., k], dk.shape)
            with np.errstate(divide="ignore", invalid="ignore"):
                a = (-h[k] - ok) / dk
                b = (h[k] - ok) / dk
            lo = np.minimum(a, b)
            hi = np.maximum(a, b)
            parallel = dk == 0.0
            inside = np.abs(ok) <= h[k]
            lo = np.where(parallel, np.where(inside, -np.inf, np.inf), lo)
            hi = np.where(parallel, np.where(inside, np.inf, -np.inf), hi)
            t_near = np.maximum(t_near, lo)
            t_far = np.minimum(t_far, hi)
        t = np.where(t_near > _EPS_T, t_near, t_far)
        return np.where((t_far >= t_near) & (t > _EPS_T), t, np.inf)

    def normal_at(self, p: np.ndarray) -> np.ndarray:
        q = rows_times(p - self.center_m, self.rotation)
        rel = np.abs(q) / self.half_extents_m
        axis = np.argmax(rel, axis=-1)
        n_local = np.zeros_like(q)
        n_local[np.arange(len(q)), axis] = np.sign(q[np.arange(len(q)), axis])
        return rows_times(n_local, self.rotation.T)

    def local(self, p: np.ndarray) -> np.ndarray:
        return rows_times(p - self.center_m, self.rotation)


@dataclass(frozen=True)
class RoundedBlock:
    """A box standing on its bottom face (box axis 3 negative side), in box coordinates
    ``q = R^T (p - c)`` with half extents ``h``:

    - the four vertical and the four top edges rounded to ``edge_radius_m`` ``r``
      (quarter cylinders; the top corners are spherical), the bottom edges sharp;
    - the top face raised by ``top_bulge_m · cos(π q_x / 2 h_x) · cos(π q_y / 2 h_y)``
      (``b`` at the centre, 0 at the edges); the rise fades linearly to 0 at the bottom.

    ``hit`` sphere-traces the signed distance (:meth:`sdf`, a bound divided by its
    Lipschitz constant where the bulge deforms it) inside the bounding slab interval.
    """

    center_m: np.ndarray
    rotation: np.ndarray
    half_extents_m: np.ndarray  # (3,)
    edge_radius_m: float = 0.0
    top_bulge_m: float = 0.0

    _TOL_M = 1e-8
    _MAX_STEPS = 400

    def sdf(self, q: np.ndarray) -> np.ndarray:
        """Signed distance bound ``(N,)`` at box coordinates ``q (N, 3)`` (< 0 inside)."""
        h = np.asarray(self.half_extents_m, dtype=np.float64)
        r = float(self.edge_radius_m)
        z = q[:, 2]
        if self.top_bulge_m > 0:
            z = z - self.top_bulge_m * self._bulge(q) * np.clip((z + h[2]) / (2 * h[2]), 0, 1)
        # a box rounded on all edges, reaching r below the real bottom, cut by the bottom plane
        ext = np.array([h[0], h[1], h[2] + 0.5 * r])
        rel = np.abs(np.stack([q[:, 0], q[:, 1], z + 0.5 * r], axis=-1)) - (ext - r)
        d = (np.sqrt(np.einsum("ij,ij->i", np.maximum(rel, 0.0), np.maximum(rel, 0.0)))
             + np.minimum(np.max(rel, axis=-1), 0.0) - r)
        return np.maximum(d, -h[2] - q[:, 2])

    def _bulge(self, q: np.ndarray) -> np.ndarray:
        h = self.half_extents_m
        return (np.cos(0.5 * np.pi * np.clip(q[:, 0] / h[0], -1, 1))
                * np.cos(0.5 * np.pi * np.clip(q[:, 1] / h[1], -1, 1)))

    def _lipschitz(self) -> float:
        b, h = float(self.top_bulge_m), self.half_extents_m
        return 1.0 + b / (2 * h[2]) + b * 0.5 * np.pi * (1 / h[0] + 1 / h[1])

    def _outer(self) -> Block:
        """The bounding block (the sharp box with the bulge's height on top)."""
        up = np.array([0.0, 0.0, 0.5 * self.top_bulge_m])
        return Block(self.center_m + self.rotation @ up, self.rotation,
                     self.half_extents_m + up)

    def hit(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        out = np.full(d.shape[0], np.inf)
        outer = self._outer()
        t_in = outer.hit(o, d)  # the entry into the bounding block (or the exit from inside)
        cand = np.flatnonzero(np.isfinite(t_in))
        if not len(cand):
            return out
        dc = d[cand]
        oc = o if o.ndim == 1 else o[cand]
        length = np.sqrt(np.einsum("ij,ij->i", dc, dc))
        ql0 = (oc - self.center_m) @ self.rotation
        qd = rows_times(dc / length[:, None], self.rotation)  # unit directions, box coordinates
        inside0 = bool(o.ndim == 1 and self.sdf(ql0[None, :])[0] < 0)
        # march from the bounding block's entry (from the origin when it starts inside it)
        start_inside = np.all(np.abs((oc - outer.center_m) @ self.rotation)
                              <= outer.half_extents_m, axis=-1)
        t = np.where(start_inside, 0.0, t_in[cand] * length)
        far = np.linalg.norm(2 * outer.half_extents_m) + t
        lip = self._lipschitz()
        active = np.ones(len(cand), dtype=bool)
        found = np.zeros(len(cand), dtype=bool)
        for _ in range(self._MAX_STEPS):
            idx = np.flatnonzero(active)
            if not len(idx):
                break
            q0 = ql0 if ql0.ndim == 1 else ql0[idx]
            dist = self.sdf(q0 + t[idx, None] * qd[idx])
            if inside0:
                dist = -dist
            done = dist < self._TOL_M
            found[idx[done]] = True
            active[idx[done]] = False
            t[idx[~done]] += dist[~done] / lip
            gone = idx[~done][t[idx[~done]] > far[idx[~done]]]
            active[gone] = False
        t_hit = np.where(found, t / length, np.inf)
        out[cand] = np.where(t_hit > _EPS_T, t_hit, np.inf)
        return out

    def normal_at(self, p: np.ndarray) -> np.ndarray:
        q = rows_times(p - self.center_m, self.rotation)
        eps = 1e-6
        g = np.zeros_like(q)
        for k in range(3):
            dq = np.zeros(3)
            dq[k] = eps
            g[:, k] = self.sdf(q + dq) - self.sdf(q - dq)
        g /= np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-300)
        return rows_times(g, self.rotation.T)

    def local(self, p: np.ndarray) -> np.ndarray:
        return rows_times(p - self.center_m, self.rotation)


Shape = InfinitePlane | Rectangle | Ball | Block | RoundedBlock


@dataclass(frozen=True)
class Hits:
    """Nearest hits of N rays: ``t`` (N,) (inf on a miss), ``index`` (N,) shape index or -1,
    ``points`` (N, 3), ``normals`` (N, 3) unit, facing the ray origin (NaN on a miss),
    ``local`` (N, 3) object coordinates (NaN on a miss)."""

    t: np.ndarray
    index: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    local: np.ndarray


def trace(shapes: list[Shape], origin: np.ndarray, directions: np.ndarray,
          need_local: list[bool] | None = None) -> Hits:
    """Nearest hit of rays ``origin (3,) + t * directions (N, 3)`` over ``shapes``.

    ``need_local[k]`` False skips the object coordinates of shape ``k`` (left NaN).
    """
    d = np.asarray(directions, dtype=np.float64)
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    n = d.shape[0]
    t_best = np.full(n, np.inf)
    index = np.full(n, -1, dtype=np.int64)
    for k, shape in enumerate(shapes):
        t = shape.hit(o, d)
        index[t < t_best] = k
        np.minimum(t_best, t, out=t_best)
    hit = index >= 0
    points = np.where(hit, t_best, 0.0)[:, None] * d
    if np.any(o != 0.0):
        points += o
    normals = np.full((n, 3), np.nan)
    local = np.full((n, 3), np.nan)
    for k, shape in enumerate(shapes):
        sel = np.flatnonzero(index == k)
        if not len(sel):
            continue
        p_k, d_k = points[sel], d[sel]
        # face the ray origin (a wall seen from either side, the inside of nothing)
        if isinstance(shape, InfinitePlane | Rectangle):  # one normal: a matrix-vector product
            n0 = shape.normal_at(p_k[:1])[0]
            nk = np.where((d_k @ n0 > 0)[:, None], -n0, n0)
        else:
            nk = np.array(shape.normal_at(p_k), dtype=np.float64)
            flip = _dot(nk, d_k) > 0
            nk[flip] = -nk[flip]
        normals[sel] = nk
        if need_local is None or need_local[k]:
            local[sel] = shape.local(p_k)
    return Hits(t=t_best, index=index, points=points, normals=normals, local=local)


def occluded(shapes: list[Shape], origin: np.ndarray, targets: np.ndarray,
             tolerance_m: float = 1e-5) -> np.ndarray:
    """Whether something lies between ``origin (3,)`` and each of ``targets (N, 3)``.

    A target on a surface is not occluded by that surface itself: hits within
    ``tolerance_m`` of the target are ignored.
    """
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    d = np.asarray(targets, dtype=np.float64) - o
    length = np.sqrt(_dot(d, d))
    limit = 1.0 - tolerance_m / np.maximum(length, 1e-12)
    blocked = np.zeros(d.shape[0], dtype=bool)
    for shape in shapes:
        blocked |= shape.hit(o, d) < limit
    return blocked
