"""Virtual views of primitives (paper eq. 3) and their derivatives.

For every camera pixel: cast its ray ``r`` (``z = 1``), intersect the
primitive θ at ``x_c = t r``, move the point into the projector frame
``x_p = R x_c + T``, project it with the projector pinhole to the pattern
pixel ``u_p`` and read the pattern ``S`` there with a bilinear lookup::

    V(u_c; θ) = interp(S, Π_p(R Π_c,θ⁻¹(u_c) + T))

A pixel is *valid* where its ray hits the primitive, the point lies in front
of the projector, projects inside the pattern, and the surface there faces
the projector (for the convex primitives here that is exactly "not
self-shadowed": the face a camera ray enters must also be lit).

Derivatives (for Gauss–Newton, and for calibration): the hit point moves
along its camera ray, so ``dV/dθ = (dV/dt) · dt/dθ`` with the scalar
``dV/dt = ∇S(u_p) · (du_p/dx_p) · (R r)`` per pixel and ``dt/dθ`` from the
implicit surface ``g(t r; θ) = 0``: ``dt/dθ = −(∂g/∂θ) / (∂g/∂x · r)``.
``projector_jacobian`` differentiates the same lookup with respect to the
projector's pose and focal length (what the calibration refines).

Everything here is vectorised over pixels; geometry is float64, images
float32.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from core.camera import CameraModel
from core.primitives import Cuboid, Plane, Sphere
from core.sensor import Calibration
from core.transforms import rotvec_to_matrix

__all__ = [
    "PatternLookup",
    "RayBundle",
    "Trace",
    "bilinear_with_gradient",
    "camera_rays",
    "depth_jacobian",
    "pattern_lookup",
    "primitive_step",
    "projector_jacobian",
    "render_virtual_view",
    "shadowed_by",
    "trace_rays",
]


@lru_cache(maxsize=16)
def _camera_rays_cached(camera: CameraModel) -> np.ndarray:
    rays = camera.ray_image()
    rays.setflags(write=False)
    return rays


def camera_rays(camera: CameraModel) -> np.ndarray:
    """Read-only ray image ``(H, W, 3)`` (``z = 1``, camera frame) of ``camera``; cached."""
    return _camera_rays_cached(camera)


def bilinear_with_gradient(
    image: np.ndarray, u: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear lookup of ``image`` ``(H, W)`` at ``(u, v)`` ``(N,)`` and its exact derivatives.

    Returns ``(value, dvalue/du, dvalue/dv)``, each ``(N,)`` float32. The
    derivatives are those of the bilinear interpolant (piecewise smooth; at a
    cell border the one-sided value of the cell the point falls in).
    Precondition: ``0 <= u <= W-1`` and ``0 <= v <= H-1`` (callers mask the rest).
    """
    h, w = image.shape
    flat = np.ascontiguousarray(image, dtype=np.float32).reshape(-1)
    i = u.astype(np.intp)  # u >= 0: truncation is the floor
    np.minimum(i, w - 2, out=i)
    j = v.astype(np.intp)
    np.minimum(j, h - 2, out=j)
    a = (u - i).astype(np.float32)
    b = (v - j).astype(np.float32)
    idx = j * w
    idx += i
    s00 = flat.take(idx)
    s01 = flat.take(idx + 1)
    idx += w
    s10 = flat.take(idx)
    s11 = flat.take(idx + 1)
    du0 = s01 - s00
    du1 = s11 - s10
    top = s00 + a * du0
    bottom = s10 + a * du1
    grad_v = bottom - top
    value = top + b * grad_v
    grad_u = du0 + b * (du1 - du0)
    return value, grad_u, grad_v


class PatternLookup:
    """A pattern ``(H, W)`` prepared for fast bilinear lookups with gradients.

    Each cell ``(j, i)`` stores ``S00, S01 − S00, S10 − S00, S11 − S10 − S01 + S00``
    (float32) so that one gather per point gives the value and both derivatives;
    results equal ``bilinear_with_gradient`` up to float32 rounding.
    """

    def __init__(self, pattern: np.ndarray) -> None:
        p = np.asarray(pattern, dtype=np.float32)
        if p.ndim != 2 or p.shape[0] < 2 or p.shape[1] < 2:
            raise ValueError(f"a pattern must be 2-D and at least 2x2, got shape {p.shape}")
        self.pattern = p
        self.shape = p.shape
        s00, s01, s10, s11 = p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]
        cells = np.stack([s00, s01 - s00, s10 - s00, s11 - s10 - s01 + s00], axis=-1)
        self._cells = np.ascontiguousarray(cells.reshape(-1, 4))
        self._cell_w = p.shape[1] - 1

    def sample(self, u: np.ndarray, v: np.ndarray, gradient: bool = True):
        """``(value, d/du, d/dv)`` (float32 ``(N,)``; the derivatives ``None`` without
        ``gradient``) at ``0 <= u <= W-1``, ``0 <= v <= H-1``."""
        h, w = self.shape
        i = u.astype(np.intp)  # u >= 0: truncation is the floor
        np.minimum(i, w - 2, out=i)
        j = v.astype(np.intp)
        np.minimum(j, h - 2, out=j)
        a = (u - i).astype(np.float32)
        b = (v - j).astype(np.float32)
        j *= self._cell_w
        j += i
        c = self._cells.take(j, axis=0)
        s00, du, dv, dd = c[:, 0], c[:, 1], c[:, 2], c[:, 3]
        gu = dd * b
        gu += du
        value = gu * a
        value += s00
        value += dv * b
        if not gradient:
            return value, None, None
        gv = dd * a
        gv += dv
        return value, gu, gv


_LOOKUPS: dict[int, tuple[np.ndarray, PatternLookup]] = {}


def pattern_lookup(pattern: np.ndarray | PatternLookup) -> PatternLookup:
    """A ``PatternLookup`` of ``pattern``, cached for the last few pattern arrays."""
    if isinstance(pattern, PatternLookup):
        return pattern
    hit = _LOOKUPS.get(id(pattern))
    if hit is not None and hit[0] is pattern:
        return hit[1]
    lookup = PatternLookup(pattern)
    if len(_LOOKUPS) >= 8:
        _LOOKUPS.pop(next(iter(_LOOKUPS)))
    _LOOKUPS[id(pattern)] = (pattern, lookup)  # the reference keeps the id from being reused
    return lookup


@dataclass(frozen=True)
class RayBundle:
    """Camera rays ``(N, 3)`` (camera frame, from its centre) as contiguous components,
    with their rotation into the projector frame precomputed.

    ``rx, ry, rz``: the rays; ``qx, qy, qz``: ``R @ ray`` for the calibration's
    camera→projector rotation ``R`` — a hit ``x_c = t · ray`` is at
    ``x_p = t · q + T``. Build one per image level with ``RayBundle.make``
    when rendering the same rays many times. ``unit_z``: every ``rz`` is exactly 1 (camera
    rays are; the kernels then skip the products by ``rz``, which are exact).
    """

    rays: np.ndarray
    rx: np.ndarray
    ry: np.ndarray
    rz: np.ndarray
    qx: np.ndarray
    qy: np.ndarray
    qz: np.ndarray
    norm2: np.ndarray
    rotation: np.ndarray
    unit_z: bool = False

    @classmethod
    def make(cls, rays: np.ndarray, rotation: np.ndarray) -> RayBundle:
        rays = np.ascontiguousarray(np.asarray(rays, dtype=np.float64).reshape(-1, 3))
        rotation = np.array(rotation, dtype=np.float64).reshape(3, 3)
        rx, ry, rz = (np.ascontiguousarray(rays[:, k]) for k in range(3))
        # component-wise: numpy's matmul is slow for (N, 3) @ (3, 3)
        q = [rx * rotation[k, 0] + ry * rotation[k, 1] + rz * rotation[k, 2] for k in range(3)]
        return cls(rays, rx, ry, rz, *q, rx * rx + ry * ry + rz * rz, rotation,
                   bool(np.all(rz == 1.0)))

    def dot(self, a: np.ndarray) -> np.ndarray:
        """``ray · a`` ``(N,)`` for a vector ``a`` ``(3,)``, summed in the order x, y, z."""
        s = self.rx * a[0]
        s += self.ry * a[1]
        if self.unit_z:
            s += a[2]  # rz · a_z = a_z exactly
        else:
            s += self.rz * a[2]
        return s

    def times_z(self, t: np.ndarray) -> np.ndarray:
        """``rz · t`` ``(N,)`` (``t`` itself, not a copy, when ``unit_z``: read it only)."""
        return t if self.unit_z else self.rz * t

    def __len__(self) -> int:
        return len(self.rays)


@dataclass(frozen=True)
class Trace:
    """Per-ray results of rendering a primitive (arrays ``(N,)`` over the bundle's rays).

    ``t`` depth along the ray (``x_c = t · ray``; 0 where invalid), ``xp, yp, zp``
    the hit in the projector frame, ``normals`` outward unit normals ``(N, 3)``
    (camera frame; ``None`` for planes, whose normal is the plane's), ``u, v``
    the pattern pixel (0 where invalid), ``valid`` the validity mask, ``value``
    the pattern intensity and ``grad_u, grad_v`` its derivatives with respect to
    ``(u, v)`` (float32, 0 where invalid; ``None`` when traced without gradient);
    ``bundle`` the rays; ``hit`` whether the ray meets the primitive at all (lit or not);
    ``face`` for a cuboid the face each ray meets, ``2 k + (outward normal is +R e_k)`` (int8,
    −1 on a miss; ``None`` for planes and spheres).
    """

    bundle: RayBundle
    t: np.ndarray
    xp: np.ndarray
    yp: np.ndarray
    zp: np.ndarray
    normals: np.ndarray | None
    u: np.ndarray
    v: np.ndarray
    valid: np.ndarray
    value: np.ndarray
    grad_u: np.ndarray | None
    grad_v: np.ndarray | None
    hit: np.ndarray
    face: np.ndarray | None = None

    @property
    def rays(self) -> np.ndarray:
        return self.bundle.rays

    @property
    def points_c(self) -> np.ndarray:
        """The hits in the camera frame ``(N, 3)`` (0 where invalid)."""
        return self.bundle.rays * self.t[:, None]

    @property
    def points_p(self) -> np.ndarray:
        """The hits in the projector frame ``(N, 3)``."""
        return np.stack([self.xp, self.yp, self.zp], axis=-1)

    @property
    def uv_p(self) -> np.ndarray:
        """Pattern pixels ``(N, 2)``."""
        return np.stack([self.u, self.v], axis=-1)


def _hit(primitive: Plane | Sphere | Cuboid, b: RayBundle,
         center_p: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray,
                                        np.ndarray | None]:
    """``(t, normals, hit, lit, face)``: first hit along the rays (``t`` 0 on a miss), whether
    there is one, whether the surface there faces the projector centre ``center_p``, and for a
    cuboid the face id hit (``_slabs``; −1 on a miss; ``None`` otherwise)."""
    if isinstance(primitive, Plane):
        n, d = primitive.normal, primitive.distance_m
        s = b.dot(n)
        hit = s > 1e-12
        s[~hit] = 1.0
        t = d / s
        t[~hit] = 0.0
        # the face the camera sees is −n; it is lit when the projector is on the camera's side
        lit = hit if n @ center_p < d else np.zeros_like(hit)
        return t, None, hit, lit, None
    if isinstance(primitive, Sphere):
        c, rho = primitive.center_m, primitive.radius_m
        bb = b.dot(c)
        cc = float(c @ c) - rho * rho
        disc = bb * bb - b.norm2 * cc
        hit = disc > 0.0
        disc[~hit] = 0.0
        sq = np.sqrt(disc)
        # the near hit; from inside the sphere (cc < 0) the far one
        t = (bb + sq) if cc < 0.0 else (bb - sq)
        t /= b.norm2
        hit &= t > 1e-9
        t[~hit] = 0.0
        # component-wise: x = t r, facing the projector where (x − c)·(P − x) > 0
        xs = [b.rx * t, b.ry * t, b.times_z(t)]
        xc = [xs[k] - c[k] for k in range(3)]
        facing = xc[0] * (center_p[0] - xs[0])
        for k in (1, 2):
            facing += xc[k] * (center_p[k] - xs[k])
        normals = np.empty((len(t), 3))
        for k in range(3):
            np.divide(xc[k], rho, out=normals[:, k])
        return t, normals, hit, hit & (facing > 0.0), None
    if isinstance(primitive, Cuboid):
        return _hit_cuboid(primitive, b, center_p)
    raise TypeError(f"cannot render a {type(primitive).__name__}")


def _slabs(box: Cuboid, origins_local: tuple, dirs_local: tuple, n: int):
    """Slab test in box coordinates: ``(t_enter, t_exit, face id)`` per ray.

    ``origins_local`` / ``dirs_local``: per axis a scalar or an ``(n,)`` array. The face id
    of the face a ray enters is ``2 k + (its outward normal is +R e_k)`` (0–5; a face faces
    against the ray that enters it); meaningless where the ray misses.
    """
    h = box.half_extents
    t_enter = t_exit = face = None
    for k in range(3):
        dk = np.broadcast_to(dirs_local[k], (n,))
        ok = origins_local[k]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inv = np.divide(1.0, dk)
            t1 = (-h[k] - ok) * inv
            t2 = np.multiply(h[k] - ok, inv, out=inv)
        lo = np.minimum(t1, t2)
        np.maximum(t1, t2, out=t2)
        parallel = dk == 0.0
        if parallel.any():  # a ray parallel to the slab (dk == ±0): all or nothing
            inside = np.abs(ok) <= h[k]
            lo = np.where(parallel, np.where(inside, -np.inf, np.inf), lo)
            t2 = np.where(parallel, np.where(inside, np.inf, -np.inf), t2)
        # entering through −e_k when dk > 0 (id 2k), through +e_k when dk < 0 (id 2k + 1)
        negative = np.less(dk, 0.0).view(np.int8)
        if k == 0:  # max(−inf, lo) = lo, min(inf, hi) = hi; lo > −inf or face 0 = 2·0 + 0
            t_enter, t_exit, face = lo, t2, negative
            continue
        # face = later ? 2k + negative : face, branch-free in int8 (a masked write is slow
        # on masks that change from ray to ray)
        later = np.greater(lo, t_enter).view(np.int8)
        negative += np.int8(2 * k)
        negative -= face
        negative *= later
        face += negative
        np.maximum(t_enter, lo, out=t_enter)
        np.minimum(t_exit, t2, out=t_exit)
    return t_enter, t_exit, face


def _face_normals(box: Cuboid) -> np.ndarray:
    """``(6, 3)`` outward unit normals (camera frame) of the face ids of ``_slabs``."""
    rot = box.rotation
    return np.stack([sg * rot[:, k] for k in range(3) for sg in (-1.0, 1.0)])


def _hit_cuboid(box: Cuboid, b: RayBundle,
                center_p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                               np.ndarray]:
    """Slab intersection of rays from the camera centre with a cuboid, component-wise;
    ``(t, normals, hit, lit, face id)``."""
    rot = box.rotation
    o = -(box.center_m @ rot)  # the camera centre in box coordinates
    dirs = tuple(b.dot(rot[:, k]) for k in range(3))
    t_enter, t_exit, face = _slabs(box, tuple(o), dirs, len(b))
    hit = (t_exit >= t_enter) & (t_enter > 1e-9)
    t = np.where(hit, t_enter, 0.0)
    face[~hit] = -1
    table = np.concatenate([_face_normals(box), np.zeros((1, 3))])  # id −1: no face
    normals = table.take(face, axis=0)
    # a hit x on face (k, s) has s·x_k = h_k in box coordinates, so the face is lit, n·(P − x)
    # > 0, exactly when s·P_k > h_k: one test per face instead of one per ray
    p_local = (center_p - box.center_m) @ rot
    h = box.half_extents
    lit_face = np.array([sg * p_local[k] > h[k] for k in range(3) for sg in (-1.0, 1.0)]
                        + [False])
    lit = lit_face.take(face)
    return t, normals, hit, lit, face


def trace_rays(
    calibration: Calibration,
    primitive: Plane | Sphere | Cuboid,
    rays: np.ndarray | RayBundle,
    pattern: np.ndarray | PatternLookup | None = None,
    gradient: bool = True,
) -> Trace:
    """Render ``primitive`` along camera rays ``(N, 3)`` (camera frame, from its centre).

    ``rays`` may be a ``RayBundle`` made for the calibration's rotation.
    ``pattern`` replaces the calibration's pattern (e.g. a blurred copy for a
    coarse level); it must have the projector's size. Without ``gradient`` the
    trace's ``grad_u, grad_v`` are ``None`` (and it cannot be differentiated).
    """
    pat = pattern_lookup(calibration.pattern if pattern is None else pattern)
    proj = calibration.projector
    if pat.shape != (proj.height, proj.width):
        raise ValueError(
            f"pattern is {pat.shape[1]}x{pat.shape[0]} but the projector is "
            f"{proj.width}x{proj.height}"
        )
    rot = calibration.camera_to_projector.rotation
    if isinstance(rays, RayBundle):
        if not np.array_equal(rays.rotation, rot):
            raise ValueError("the ray bundle was made for another camera-to-projector rotation")
        b = rays
    else:
        b = RayBundle.make(rays, rot)
    tx, ty, tz = calibration.camera_to_projector.translation_m
    t, normals, hit, valid, face = _hit(primitive, b, calibration.projector_center_c)
    xp = b.qx * t
    xp += tx
    yp = b.qy * t
    yp += ty
    zp = b.qz * t
    zp += tz
    valid &= zp > 1e-9
    inv_z = np.where(valid, zp, 1.0)
    np.divide(proj.f, inv_z, out=inv_z)  # f / z
    u = xp * inv_z
    u += proj.cx
    v = yp * inv_z
    v += proj.cy
    valid &= (u >= 0.0) & (u <= proj.width - 1) & (v >= 0.0) & (v <= proj.height - 1)
    invalid = ~valid
    u[invalid] = 0.0
    v[invalid] = 0.0
    t[invalid] = 0.0
    n_valid = int(np.count_nonzero(valid))
    if n_valid < _SUBSET_FRACTION * len(valid):
        # most rays invalid (a primitive in its crop): look up the valid ones only (the
        # lookup is per ray, so the values are the same bits), 0 elsewhere
        idx = np.flatnonzero(valid)
        looked = pat.sample(u[idx], v[idx], gradient)
        value, gu, gv = (None if x is None else _scatter(x, idx, len(valid)) for x in looked)
    else:
        value, gu, gv = pat.sample(u, v, gradient)
        value[invalid] = 0.0
        if gradient:
            gu[invalid] = 0.0
            gv[invalid] = 0.0
    return Trace(b, t, xp, yp, zp, normals, u, v, valid, value, gu, gv, hit, face)


_SUBSET_FRACTION = 0.7
"""Below this fraction of valid rays ``trace_rays`` samples the pattern at the valid ones only
(the gathers and the scatter cost about what the lookup of 30 % of the rays does)."""


def _scatter(values: np.ndarray, idx: np.ndarray, n: int) -> np.ndarray:
    """``(n,)`` zeros of ``values``' dtype with ``values`` at ``idx``."""
    out = np.zeros(n, dtype=values.dtype)
    out[idx] = values
    return out


def shadowed_by(primitive: Plane | Sphere | Cuboid, points_c: np.ndarray,
                center_p: np.ndarray) -> np.ndarray:
    """Whether ``primitive`` blocks the segment from each point ``(N, 3)`` to the projector
    centre ``center_p`` (camera frame): the projector shadow it casts. ``(N,)`` bool."""
    points_c = np.asarray(points_c, dtype=np.float64).reshape(-1, 3)
    if len(points_c) == 0:
        return np.zeros(0, dtype=bool)
    if isinstance(primitive, Cuboid):
        # in box coordinates, component-wise (contiguous per axis; the same sums, in the same
        # order, as an einsum over (N, 3) @ (3, 3), at half its time and without BLAS)
        rot, c = primitive.rotation, primitive.center_m
        rel = [points_c[:, j] - c[j] for j in range(3)]
        seg = [center_p[j] - points_c[:, j] for j in range(3)]
        o = tuple(rel[0] * rot[0, k] + rel[1] * rot[1, k] + rel[2] * rot[2, k]
                  for k in range(3))
        dl = tuple(seg[0] * rot[0, k] + seg[1] * rot[1, k] + seg[2] * rot[2, k]
                   for k in range(3))
        t_enter, t_exit, _ = _slabs(primitive, o, dl, len(points_c))
        # the segment (0 < t < 1) meets the box: entry before its end, exit after its start
        return (t_exit >= t_enter) & (t_enter < 1.0 - 1e-9) & (t_exit > 1e-9)
    d = center_p - points_c
    if isinstance(primitive, Sphere):
        # the segment's closest point to the centre lies inside the sphere
        c = primitive.center_m
        dd = np.einsum("ij,ij->i", d, d)
        s = np.clip(np.einsum("ij,ij->i", c - points_c, d) / np.maximum(dd, 1e-300), 0.0, 1.0)
        gap = points_c + s[:, None] * d - c
        return np.einsum("ij,ij->i", gap, gap) < primitive.radius_m**2
    t, _ = primitive.intersect(points_c, d)
    return (t > 1e-9) & (t < 1.0 - 1e-9)


def render_virtual_view(
    calibration: Calibration,
    primitive: Plane | Sphere | Cuboid,
    camera: CameraModel | None = None,
    pattern: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The virtual IR view of ``primitive`` (paper eq. 3) and its validity mask.

    ``camera`` defaults to the calibration's camera (pass ``camera.scaled(s)``
    for a smaller image); ``pattern`` defaults to the calibration's pattern.
    Returns ``(image float32 (H, W), valid bool (H, W))``; invalid pixels are 0.
    """
    cam = calibration.camera if camera is None else camera
    tr = trace_rays(calibration, primitive, camera_rays(cam).reshape(-1, 3), pattern,
                    gradient=False)
    return tr.value.reshape(cam.shape), tr.valid.reshape(cam.shape)


def _dvalue_dpoint_p(calibration: Calibration,
                     tr: Trace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``dV/dx_p`` as components ``(N,)`` each: the pattern gradient through the pinhole."""
    if tr.grad_u is None or tr.grad_v is None:
        raise ValueError("the trace was made without gradient: call trace_rays(gradient=True)")
    f = calibration.projector.f
    inv_z = np.where(tr.valid, tr.zp, 1.0)
    np.divide(f, inv_z, out=inv_z)  # f / z
    gx = tr.grad_u * inv_z
    gy = tr.grad_v * inv_z
    gz = gx * tr.xp
    gz += gy * tr.yp
    gz /= -np.where(tr.valid, tr.zp, 1.0)
    return gx, gy, gz


def depth_jacobian(calibration: Calibration, primitive: Plane | Sphere | Cuboid,
                   tr: Trace) -> np.ndarray:
    """``dV/dθ`` ``(P, N)`` (one row per parameter) with respect to the *step* parameters.

    The step parameters are those of ``primitive_step``: plane ``p = n d`` (3),
    sphere ``(c, r)`` (4), cuboid ``(size(3), δω(3), center(3))`` with the
    rotation perturbed on the left, ``R' = exp([δω]×) R`` (9). 0 where invalid.
    """
    b = tr.bundle
    gx, gy, gz = _dvalue_dpoint_p(calibration, tr)
    # scalar dV/dt per ray: the hit point moves along its ray, x_p along q = R r
    dv_dt = gx * b.qx
    dv_dt += gy * b.qy
    dv_dt += gz * b.qz
    jac = _dt_dtheta(primitive, tr)
    jac *= dv_dt
    return jac


def _dt_dtheta(primitive: Plane | Sphere | Cuboid, tr: Trace) -> np.ndarray:
    """``dt/dθ`` ``(P, N)`` from the implicit surface ``g(t r; θ) = 0``:
    ``dt/dθ = −(∂g/∂θ) / (∂g/∂x · r)``."""
    b = tr.bundle
    t = tr.t
    valid = tr.valid
    r = (b.rx, b.ry, b.rz)
    if isinstance(primitive, Plane):
        # g = p·x − |p|², ∂g/∂p = x − 2p, ∂g/∂x = p
        p = primitive.to_params()
        denom = b.dot(p)
        denom[~valid] = 1.0
        inv = 1.0 / denom
        t_inv = t * inv
        out = np.empty((3, len(t)))
        for k in range(3):
            np.multiply(r[k], t_inv, out=out[k])
            np.subtract(2.0 * p[k] * inv, out[k], out=out[k])
        return out
    if isinstance(primitive, Sphere):
        # g = |x − c|² − ρ², ∂g/∂c = −2(x − c), ∂g/∂ρ = −2ρ, ∂g/∂x = 2(x − c)
        c = primitive.center_m
        xc = [r[0] * t - c[0], r[1] * t - c[1], b.times_z(t) - c[2]]
        denom = xc[0] * r[0] + xc[1] * r[1] + (xc[2] if b.unit_z else xc[2] * r[2])
        denom[~valid | (np.abs(denom) < 1e-12)] = 1.0
        inv = 1.0 / denom
        out = np.empty((4, len(t)))
        for k in range(3):
            np.multiply(xc[k], inv, out=out[k])
        np.multiply(inv, primitive.radius_m, out=out[3])
        return out
    if isinstance(primitive, Cuboid):
        # the face hit: g = n·(x − c) − size_k / 2 with n = s R e_k; component-wise
        nrm = tr.normals
        if tr.face is not None:
            k = np.maximum(tr.face, 0) // 2
        else:
            k = np.argmax(np.abs(np.einsum("ij,jk->ik", nrm, primitive.rotation)), axis=-1)
        n = [np.ascontiguousarray(nrm[:, j]) for j in range(3)]
        c = primitive.center_m
        xc = [r[0] * t - c[0], r[1] * t - c[1], b.times_z(t) - c[2]]
        denom = n[0] * r[0] + n[1] * r[1] + (n[2] if b.unit_z else n[2] * r[2])
        denom[~valid | (np.abs(denom) < 1e-12)] = 1.0
        inv = 1.0 / denom
        out = np.empty((9, len(t)))
        half = 0.5 * inv
        for j in range(3):
            np.multiply(half, k == j, out=out[j])          # ∂g/∂size_k = −1/2
        neg_inv = -inv
        for j in range(3):  # ∂g/∂δω = n × (x − c)
            a1, a2 = (j + 1) % 3, (j + 2) % 3
            np.multiply(n[a1], xc[a2], out=out[3 + j])
            out[3 + j] -= n[a2] * xc[a1]
            out[3 + j] *= neg_inv
            np.multiply(n[j], inv, out=out[6 + j])          # ∂g/∂c = −n
        return out
    raise TypeError(f"cannot differentiate a {type(primitive).__name__}")


def primitive_step(primitive: Plane | Sphere | Cuboid,
                   delta: np.ndarray) -> Plane | Sphere | Cuboid:
    """The primitive moved by a step ``delta`` in the step parameters of ``depth_jacobian``.

    Raises ``ValueError`` when the step leaves the primitive's domain (a
    non-positive radius or size, a plane through the camera centre).
    """
    delta = np.asarray(delta, dtype=np.float64)
    if isinstance(primitive, Plane):
        return Plane.from_params(primitive.to_params() + delta)
    if isinstance(primitive, Sphere):
        return Sphere.from_params(primitive.to_params() + delta)
    if isinstance(primitive, Cuboid):
        rotation = rotvec_to_matrix(delta[3:6]) @ primitive.rotation
        return Cuboid(primitive.center_m + delta[6:9], rotation, primitive.size_m + delta[0:3])
    raise TypeError(f"cannot step a {type(primitive).__name__}")


def projector_jacobian(calibration: Calibration, tr: Trace) -> np.ndarray:
    """``dV/d(δω, T, f)`` ``(7, N)`` (one row per parameter) for the projector's parameters.

    ``δω`` perturbs the camera→projector rotation on the left
    (``R' = exp([δω]×) R``), ``T`` is its translation and ``f`` the projector
    focal length; the primitive (e.g. a calibration plane) stays fixed. 0 where invalid.
    """
    gx, gy, gz = _dvalue_dpoint_p(calibration, tr)
    tx, ty, tz = calibration.camera_to_projector.translation_m
    ax, ay, az = tr.xp - tx, tr.yp - ty, tr.zp - tz  # R x_c
    out = np.empty((7, len(tr.t)))
    # d(exp(δω) R x)/dδω = −[R x]×  ⇒  dV/dδω = (R x) × dV/dx_p
    out[0] = ay * gz - az * gy
    out[1] = az * gx - ax * gz
    out[2] = ax * gy - ay * gx
    out[3], out[4], out[5] = gx, gy, gz
    z = np.where(tr.valid, tr.zp, 1.0)
    out[6] = (tr.grad_u * tr.xp + tr.grad_v * tr.yp) / z
    out[:, ~tr.valid] = 0.0
    return out
