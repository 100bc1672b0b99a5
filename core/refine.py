"""Refinement of planes, spheres and cuboids against the observed IR image (paper §6).

``refine(ir, calibration, initial, mask, method)`` minimises the paper's
cost (eq. 9): the mean squared difference of the local-mean-normalised
observed image ``I'`` and virtual view ``V'(θ)`` over the primitive's mask
``erode(mask ∧ valid(θ))``. Two methods:

- ``paper``: the paper's gradient descent with central differences (two
  renders per parameter), at most 60 iterations, stopping when the cost
  changes by less than 1e-5. The paper gives no step-size rule; here each
  step is ``−α ∇e`` in scaled parameters (1 mm for lengths, 1 mrad for
  angles), ``α`` starting at twice the last accepted step (the first moves
  the steepest parameter by 1 mm) and halved until the cost decreases
  (Armijo, at most 10 halvings).
- ``fast`` (default): Levenberg–Marquardt on the residual ``I' − V'(θ)`` with
  the analytic Jacobian through the bilinear lookup and the normalisation
  (``core.render.depth_jacobian``, ``core.cost.normalize_local_mean_jacobian``),
  coarse to fine on blurred quarter-, half- and (small regions) full-size
  images (``FAST_LEVELS``: a wide basin, and no bias from the optics' blur).
  With a ``background`` plane (the wall behind a sphere, the floor under a
  box) the silhouette counts too: ``SILHOUETTE_LEVELS`` blur both images in
  image space and take the Jacobian from forward differences.

``cost_initial`` and ``cost_final`` are always the paper's cost at full
resolution (raw pattern, raw image), so that both methods compare directly.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import partial

import cv2
import numpy as np

from core._memory import keep_freed_memory
from core.camera import CameraModel
from core.cost import erode_mask, normalize_local_mean, normalize_local_mean_jacobian
from core.primitives import Cuboid, Plane, Sphere
from core.render import (
    PatternLookup,
    RayBundle,
    camera_rays,
    depth_jacobian,
    primitive_step,
    shadowed_by,
    trace_rays,
)
from core.sensor import Calibration
from core.transforms import matrix_to_rotvec

__all__ = [
    "FAST_LEVELS",
    "FULL_RES_MAX_PIXELS",
    "METHODS",
    "MIN_PIXELS",
    "SILHOUETTE_LEVELS",
    "RefineError",
    "RefineResult",
    "reference_cost",
    "refine",
]

METHODS = ("fast", "paper")
MIN_PIXELS = 100
"""Fewest pixels the cost may run over (after validity and erosion, full resolution)."""

FAST_LEVELS: tuple[tuple[float, float, int], ...] = ((0.25, 4.0, 8), (0.5, 1.0, 6), (1.0, 1.0, 3))
"""``fast`` levels: ``(image scale, blur σ in full-resolution pixels, max iterations)``.

Both images are blurred alike (the pattern by the same σ mapped into pattern
pixels): the simulator showed the raw full-resolution cost biased by the
optics' blur (its minimum a few tenths of a millimetre off on spheres) and a
σ of 1 px unbiased. The full-resolution level runs only for regions of at
most ``FULL_RES_MAX_PIXELS`` pixels (it adds little to large planes and costs
most of the time).
"""

FULL_RES_MAX_PIXELS = 100_000

SILHOUETTE_LEVELS: dict[str, tuple[tuple[float, float, float, int], ...]] = {
    "sphere": ((0.25, 4.0, 2.0, 8), (0.5, 1.0, 1.0, 8), (1.0, 1.0, 0.0, 3)),
    "cuboid": ((1.0, 1.0, 1.0, 12),),
}
"""With a ``background`` plane, per kind: ``(scale, pattern blur σ, image blur σ,
iterations)``. Levels with an image-space blur make the silhouette (primitive against
background) smooth enough for a forward-difference Jacobian — the only place a cuboid's
far faces show. Cuboids stay at full resolution: on quarter-size images their faces carry
too little texture and the silhouette pulled them away (measured on self-rendered boxes)."""


def _fd_steps(primitive: Primitive, focal_px: float) -> np.ndarray:
    """Forward-difference steps (step parameters) that move the image by about half a pixel."""
    if isinstance(primitive, Plane):
        return np.full(3, 0.5 * primitive.distance_m / focal_px)
    z = max(float(primitive.center_m[2]), 0.1)
    h = 0.5 * z / focal_px
    if isinstance(primitive, Sphere):
        return np.full(4, h)
    return np.array([h] * 3 + [h / (0.5 * float(np.max(primitive.size_m)))] * 3 + [h] * 3)


PAPER_MAX_ITERATIONS = 60
PAPER_TOLERANCE = 1e-5

_SIZE_AUTO_MARGIN_PX = 16  # without a mask: the initial silhouette grown by this much
_LM_TRIES = 6  # damped steps tried per iteration before the level gives up


class RefineError(ValueError):
    """The refinement cannot run on this input (the message says what to change)."""


Primitive = Plane | Sphere | Cuboid


@dataclass(frozen=True)
class RefineResult:
    """What a refinement did: primitives before and after, costs, iterations, time, why it stopped.

    ``cost_initial`` / ``cost_final``: the paper's cost (eq. 9) at full
    resolution; ``cost_history``: the cost after each iteration on the level
    the iteration ran on (for ``fast`` the coarse levels' costs are of blurred
    images and not comparable with the final ones); ``n_pixels``: pixels of
    the final cost.
    """

    kind: str
    initial: Primitive
    refined: Primitive
    cost_initial: float
    cost_final: float
    cost_history: tuple[float, ...]
    iterations: int
    elapsed_s: float
    method: str
    stop_reason: str
    n_pixels: int
    levels: tuple[dict, ...] = field(default=())

    def to_json(self) -> dict:
        """The ``slcapture refine --json`` object."""
        return {
            "primitive": self.kind,
            "initial": self.initial.to_json(),
            "refined": self.refined.to_json(),
            "cost": {"initial": self.cost_initial, "final": self.cost_final},
            "iterations": self.iterations,
            "elapsed_s": self.elapsed_s,
            "method": self.method,
            "stop_reason": self.stop_reason,
            "n_pixels": self.n_pixels,
        }


# -- one resolution level ---------------------------------------------------------------------


@dataclass
class _Eval:
    primitive: Primitive
    cost: float
    n: int
    normal: np.ndarray | None = None    # JᵀJ (P, P) over the cost mask
    gradient: np.ndarray | None = None  # Jᵀr (P,), r = I' − V'
    jac: np.ndarray | None = None       # J (P, pixels) of a finite-difference evaluation


class _TooFewPixels(Exception):
    pass


# small caches for repeated refinements with one camera and calibration: a full VGA ray
# bundle is ~25 MB and a pattern lookup ~5 MB, so they hold about one camera's levels
_BUNDLES: dict[tuple, RayBundle] = {}
_PATTERNS: dict[tuple, tuple[np.ndarray, np.ndarray, PatternLookup]] = {}
_CACHE_SIZES = {id(_BUNDLES): 4, id(_PATTERNS): 8}


def _remember(cache: dict, key, value) -> None:
    if len(cache) >= _CACHE_SIZES[id(cache)]:
        cache.pop(next(iter(cache)))  # the oldest entry
    cache[key] = value


def _dense_bundle(cam: CameraModel, rotation: np.ndarray, box: tuple) -> RayBundle:
    """The rays of a rectangle of the image, cached (repeated refinements of one camera)."""
    key = (cam, rotation.tobytes(), box)
    if key not in _BUNDLES:
        y0, y1, x0, x1 = box
        _remember(_BUNDLES, key,
                  RayBundle.make(camera_rays(cam)[y0:y1, x0:x1].reshape(-1, 3), rotation))
    return _BUNDLES[key]


def _blurred_pattern(pattern: np.ndarray, sigma: float) -> tuple[np.ndarray, PatternLookup]:
    """``pattern`` blurred by ``sigma`` pattern pixels and its lookup table, cached."""
    key = (id(pattern), round(sigma, 6))
    hit = _PATTERNS.get(key)
    if hit is not None and hit[0] is pattern:  # the reference keeps the id from being reused
        return hit[1], hit[2]
    blurred = cv2.GaussianBlur(pattern, (0, 0), sigma) if sigma > 0 else pattern
    lookup = PatternLookup(blurred)
    _remember(_PATTERNS, key, (pattern, blurred, lookup))
    return blurred, lookup


def _odd(x: float) -> int:
    k = max(3, round(x))
    return k if k % 2 == 1 else k + 1


class _Level:
    """Observed image, mask, rays and pattern at one scale and blur; evaluates cost and Jacobian."""

    def __init__(self, calibration: Calibration, ir: np.ndarray, region: np.ndarray,
                 scale: float, sigma_px: float, window: int, erode_px: int,
                 min_pixels: int, background: Plane | None = None,
                 image_sigma_px: float = 0.0) -> None:
        cam = calibration.camera if scale == 1.0 else calibration.camera.scaled(scale)
        self.camera: CameraModel = cam
        self.scale = scale
        self.window = window if scale == 1.0 else _odd(window * scale)
        self.erode_px = erode_px if scale == 1.0 else max(1, round(erode_px * scale))
        self.min_pixels = max(10, round(min_pixels * scale * scale))
        size = (cam.width, cam.height)
        img = ir
        reg = region.astype(np.float32)
        if scale != 1.0:
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
            reg = cv2.resize(reg, size, interpolation=cv2.INTER_AREA)
        if sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), sigma_px * scale)
        # an image-space blur of both views (on top of the pattern's): it turns the
        # silhouette's steps into slopes that finite differences can follow
        self.image_sigma = image_sigma_px * scale
        if self.image_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.image_sigma)
        region_l = reg > 0.999
        ys, xs = np.nonzero(region_l)
        if len(ys) == 0:
            raise _TooFewPixels(0)
        y0, y1 = int(ys.min()), int(ys.max()) + 1
        x0, x1 = int(xs.min()), int(xs.max()) + 1
        crop = (slice(y0, y1), slice(x0, x1))
        self.origin = (y0, x0)
        self.observed = np.ascontiguousarray(img[crop], dtype=np.float32)
        self.shape = self.observed.shape
        region_c = region_l[crop]
        self.dense = bool(region_c.all())
        self.flat_idx = None if self.dense else np.flatnonzero(region_c)
        rotation = calibration.camera_to_projector.rotation
        if self.dense:
            self.bundle = _dense_bundle(cam, rotation, (y0, y1, x0, x1))
        else:
            rays = camera_rays(cam)[crop].reshape(-1, 3)[self.flat_idx]
            self.bundle = RayBundle.make(rays, rotation)
        # the same blur in the pattern: the image blur plus the area resampling (a box of
        # 1/scale px); at full resolution without blur the paper's raw bilinear lookup
        var = sigma_px**2 + ((1.0 / scale) ** 2 / 12.0 if scale != 1.0 else 0.0)
        sigma_pattern = float(np.sqrt(var) * calibration.projector.f / calibration.camera.fx)
        pattern, self.lookup = _blurred_pattern(calibration.pattern, sigma_pattern)
        self.calibration = Calibration(cam, calibration.projector,
                                       calibration.camera_to_projector, pattern)
        # (valid, n, cost weights, normalised observation) of the last evaluation
        self._cache: tuple | None = None
        self.background = None
        if background is not None:
            # the fixed background, rendered once: value, validity and points of every ray
            bt = trace_rays(self.calibration, background, self.bundle, self.lookup, False)
            self.background = (bt.value, bt.valid, bt.points_c)

    def render(self, primitive: Primitive, gradient: bool):
        """``(trace, valid image, virtual image)`` of the primitive, over the background if any."""
        tr = trace_rays(self.calibration, primitive, self.bundle, self.lookup, gradient)
        valid, value = tr.valid, tr.value
        if self.background is not None:
            b_value, b_valid, b_points = self.background
            seen = b_valid & ~tr.hit
            idx = np.flatnonzero(seen)
            lit = ~shadowed_by(primitive, b_points[idx], self.calibration.projector_center_c)
            seen[idx[~lit]] = False
            valid = valid | seen
            value = np.where(seen, b_value, value)
        vimg = self._image(value, np.float32)
        if self.image_sigma > 0:
            vimg = cv2.GaussianBlur(vimg, (0, 0), self.image_sigma)
        return tr, self._image(valid, bool), vimg

    def _weights(self, valid: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
        if self._cache is not None and np.array_equal(self._cache[0], valid):
            return self._cache[1:]
        cmask = erode_mask(valid, self.erode_px)
        n = int(np.count_nonzero(cmask))
        if n < self.min_pixels:
            raise _TooFewPixels(n)
        w = cmask.astype(np.float32)
        obs_n = normalize_local_mean(self.observed, self.window, valid)
        self._cache = (valid, n, w, obs_n)
        return n, w, obs_n

    def evaluate_fd(self, primitive: Primitive, steps: np.ndarray) -> _Eval:
        """Cost, and ``JᵀJ``, ``Jᵀr`` from forward differences of ``V'`` (step parameters
        moved by ``steps``), all over the pixels valid at ``primitive``."""
        _, valid, vimg = self.render(primitive, False)
        n, w, obs_n = self._weights(valid)
        v_n = normalize_local_mean(vimg, self.window, valid)
        res = ((obs_n - v_n) * w).reshape(-1)
        jac = np.zeros((len(steps), res.size), dtype=np.float32)
        for k, h in enumerate(steps):
            e = np.zeros(len(steps))
            e[k] = h
            try:
                moved = primitive_step(primitive, e)
            except ValueError:
                continue
            _, _, vk = self.render(moved, False)
            jac[k] = ((normalize_local_mean(vk, self.window, valid) - v_n) * w).reshape(-1) / h
        return _Eval(primitive, float(np.dot(res, res)) / n, n,
                     (jac @ jac.T).astype(np.float64), (jac @ res).astype(np.float64), jac)

    def evaluate_chord(self, primitive: Primitive, jac: np.ndarray) -> _Eval:
        """Cost, and ``JᵀJ``, ``Jᵀr`` with a Jacobian ``J`` kept from an earlier evaluation
        (one render instead of one per parameter)."""
        _, valid, vimg = self.render(primitive, False)
        n, w, obs_n = self._weights(valid)
        res = ((obs_n - normalize_local_mean(vimg, self.window, valid)) * w).reshape(-1)
        return _Eval(primitive, float(np.dot(res, res)) / n, n,
                     (jac @ jac.T).astype(np.float64), (jac @ res).astype(np.float64), jac)

    def _image(self, values: np.ndarray, dtype) -> np.ndarray:
        """Per-ray values ``(N,)`` or ``(P, N)`` → crop images ``(H, W)`` / ``(P, H, W)``."""
        lead = values.shape[:-1]
        if self.dense:
            return values.astype(dtype, copy=False).reshape(lead + self.shape)
        out = np.zeros((*lead, self.shape[0] * self.shape[1]), dtype=dtype)
        out[..., self.flat_idx] = values
        return out.reshape(lead + self.shape)

    def evaluate(self, primitive: Primitive, jacobian: bool) -> _Eval:
        """Cost, and with ``jacobian`` ``JᵀJ`` and ``Jᵀr`` of the analytic Jacobian."""
        if jacobian and self.image_sigma > 0:
            raise ValueError("an image-blurred level has no analytic Jacobian: use evaluate_fd")
        tr, valid, vimg = self.render(primitive, jacobian)
        n, w, obs_n = self._weights(valid)
        if not jacobian:
            v_n = normalize_local_mean(vimg, self.window, valid)
            res = ((obs_n - v_n) * w).reshape(-1)
            return _Eval(primitive, float(np.dot(res, res)) / n, n)
        # background pixels do not move with θ: their rows of the Jacobian are 0
        jac = self._image(depth_jacobian(self.calibration, primitive, tr), np.float32)
        v_n, j_n = normalize_local_mean_jacobian(vimg, jac, self.window, valid)
        res = ((obs_n - v_n) * w).reshape(-1)
        jw = (j_n * w).reshape(len(jac), -1)
        normal = (jw @ jw.T).astype(np.float64)
        gradient = (jw @ res).astype(np.float64)
        return _Eval(primitive, float(np.dot(res, res)) / n, n, normal, gradient)


# -- input checks ----------------------------------------------------------------------------


def _check_inputs(ir, calibration: Calibration, initial, mask, method: str):
    if method not in METHODS:
        raise RefineError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if not isinstance(initial, Plane | Sphere | Cuboid):
        raise RefineError(
            f"initial must be a Plane, Sphere or Cuboid, got {type(initial).__name__}"
        )
    if not np.all(np.isfinite(initial.to_params())):
        raise RefineError(f"the initial {initial.kind} has non-finite parameters")
    ir = np.asarray(ir)
    if ir.ndim != 2:
        raise RefineError(f"the IR image must be 2-D (H, W), got shape {ir.shape}")
    cam = calibration.camera
    if ir.shape != cam.shape:
        raise RefineError(
            f"the IR image is {ir.shape[1]}x{ir.shape[0]} but the calibration's camera is "
            f"{cam.width}x{cam.height}"
        )
    ir = ir.astype(np.float32)
    if not np.all(np.isfinite(ir)):
        raise RefineError("the IR image has non-finite values")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != cam.shape:
            raise RefineError(
                f"the mask is {mask.shape[1] if mask.ndim > 1 else '?'}x{mask.shape[0]} "
                f"but the image is {cam.width}x{cam.height}"
            )
        mask = mask != 0
        if not mask.any():
            raise RefineError("the mask is empty: mark the primitive's pixels non-zero")
    return ir, mask


def _behind_camera(primitive: Primitive) -> bool:
    if isinstance(primitive, Plane):
        return primitive.normal[2] <= 0.0
    return primitive.center_m[2] <= 0.0


def _auto_region(calibration: Calibration, primitive: Primitive) -> np.ndarray:
    """Without a mask: the initial primitive's valid pixels, grown (planes: the whole image)."""
    cam = calibration.camera
    if isinstance(primitive, Plane):
        return np.ones(cam.shape, dtype=bool)
    tr = trace_rays(calibration, primitive, camera_rays(cam).reshape(-1, 3))
    seen = tr.valid.reshape(cam.shape).astype(np.uint8)
    k = 2 * _SIZE_AUTO_MARGIN_PX + 1
    return cv2.dilate(seen, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0


# -- the methods -------------------------------------------------------------------------------


_PRIOR_SIGMA = {
    # the prior's spread around the initial estimate, in step parameters: wide enough not to
    # pull well-observed parameters, it only holds directions the image does not constrain
    # (a cuboid's far faces, seen only where their edges leave the silhouette)
    "plane": np.full(3, 0.05),
    "sphere": np.full(4, 0.03),
    "cuboid": np.array([0.01] * 3 + [np.deg2rad(3.0)] * 3 + [0.01] * 3),
}


def _prior_residual(primitive: Primitive, initial: Primitive) -> np.ndarray:
    """``(θ − θ0) / σ`` in step parameters (rotations as the left rotation vector)."""
    sigma = _PRIOR_SIGMA[primitive.kind]
    if isinstance(primitive, Cuboid):
        rot = matrix_to_rotvec(primitive.rotation @ initial.rotation.T)
        diff = np.concatenate([primitive.size_m - initial.size_m, rot,
                               primitive.center_m - initial.center_m])
    else:
        diff = primitive.to_params() - initial.to_params()
    return diff / sigma


def _lm(evaluate, start: _Eval, max_iterations: int, history: list[float],
        initial: Primitive, rel_tol: float = 1e-4, refresh=None) -> tuple[_Eval, int, str]:
    """Levenberg–Marquardt on ``Σ r² + w |(θ − θ0)/σ|²`` (``w``: the starting per-pixel cost,
    ``θ0`` = ``initial``); ``evaluate(primitive, current)`` gives cost, ``JᵀJ`` and ``Jᵀr``.

    With ``refresh(primitive)`` (a finite-difference Jacobian), candidates are evaluated
    with the current Jacobian (a chord step) and the Jacobian is refreshed every second
    accepted step, and once more before giving up."""
    cur = start
    lam = 1e-3
    iterations = 0
    reason = "max_iterations"
    w = start.cost
    inv_sigma = 1.0 / _PRIOR_SIGMA[initial.kind]
    n0 = start.n
    stale = 0

    def objective(ev: _Eval) -> float:
        e = _prior_residual(ev.primitive, initial)
        return ev.cost + w * float(e @ e) / n0

    f_cur = objective(cur)
    while iterations < max_iterations:
        iterations += 1
        e = _prior_residual(cur.primitive, initial)
        a = cur.normal + np.diag(w * inv_sigma**2)
        g = cur.gradient - w * e * inv_sigma
        d = np.maximum(np.diag(a), 1e-12 * max(float(np.max(np.diag(a))), 1e-30))
        accepted = None
        for _try in range(_LM_TRIES):
            try:
                delta = np.linalg.solve(a + lam * np.diag(d), g)
                cand = evaluate(primitive_step(cur.primitive, delta), cur)
            except (ValueError, np.linalg.LinAlgError, _TooFewPixels):
                lam *= 10.0
                continue
            f_cand = objective(cand)
            if f_cand < f_cur:
                accepted = cand
                lam = max(lam / 3.0, 1e-7)
                break
            lam *= 4.0
        if accepted is None:
            if refresh is not None and stale:
                cur, stale = refresh(cur.primitive), 0  # the same point, a fresh Jacobian
                lam = 1e-3
                continue
            reason = "no_decrease"
            break
        decrease = (f_cur - f_cand) / max(f_cur, 1e-30)
        cur, f_cur = accepted, f_cand
        history.append(cur.cost)
        if decrease < rel_tol:
            reason = "converged"
            break
        if refresh is not None:
            stale += 1
            if stale >= 2:
                cur, stale = refresh(cur.primitive), 0
    return cur, iterations, reason


def _paper_scales(primitive: Primitive) -> np.ndarray:
    # 1 mm for lengths, 1 mrad for angles
    return np.full(primitive.n_params, 1e-3)


def _gradient_descent(level: _Level, start: _Eval, max_iterations: int, tolerance: float,
                      history: list[float]) -> tuple[_Eval, int, str]:
    cls = type(start.primitive)
    scales = _paper_scales(start.primitive)
    h = 0.5  # central-difference step in scaled units (0.5 mm / 0.5 mrad)

    def cost_at(z: np.ndarray) -> _Eval | None:
        try:
            return level.evaluate(cls.from_params(z * scales), jacobian=False)
        except (ValueError, _TooFewPixels):
            return None

    cur = start
    z = cur.primitive.to_params() / scales
    alpha = None
    reason = "max_iterations"
    iterations = 0
    for _ in range(max_iterations):
        iterations += 1
        grad = np.zeros(len(z))
        for k in range(len(z)):
            e = np.zeros(len(z))
            e[k] = h
            plus, minus = cost_at(z + e), cost_at(z - e)
            if plus is None or minus is None:
                continue
            grad[k] = (plus.cost - minus.cost) / (2 * h)
        gmax = float(np.max(np.abs(grad)))
        if gmax == 0.0:
            reason = "zero_gradient"
            break
        alpha = 1.0 / gmax if alpha is None else 2.0 * alpha
        g2 = float(grad @ grad)
        accepted = None
        for _ls in range(11):
            cand = cost_at(z - alpha * grad)
            if cand is not None and cand.cost <= cur.cost - 1e-4 * alpha * g2:
                accepted = cand
                break
            alpha *= 0.5
        if accepted is None:
            reason = "no_decrease"
            break
        change = cur.cost - accepted.cost
        z = z - alpha * grad
        cur = accepted
        history.append(cur.cost)
        if abs(change) < tolerance:
            reason = "converged"
            break
    return cur, iterations, reason


def reference_cost(ir: np.ndarray, calibration: Calibration, primitive: Primitive,
                   mask: np.ndarray | None = None, window: int = 11, erode_px: int = 3) -> float:
    """The paper's cost (eq. 9) of ``primitive`` against ``ir`` ``(H, W)`` at full resolution."""
    ir, mask = _check_inputs(ir, calibration, primitive, mask, "paper")
    region = mask if mask is not None else _auto_region(calibration, primitive)
    try:
        level = _Level(calibration, ir, region, 1.0, 0.0, window, erode_px, MIN_PIXELS)
        return level.evaluate(primitive, jacobian=False).cost
    except _TooFewPixels as exc:
        raise RefineError(f"the {primitive.kind} covers too few valid pixels") from exc


def refine(
    ir: np.ndarray,
    calibration: Calibration,
    initial: Primitive,
    mask: np.ndarray | None = None,
    method: str = "fast",
    *,
    window: int = 11,
    erode_px: int = 3,
    max_iterations: int | None = None,
    tolerance: float = PAPER_TOLERANCE,
    levels: tuple[tuple, ...] | None = None,
    background: Plane | None = None,
) -> RefineResult:
    """Refine ``initial`` so that its virtual view matches the IR image.

    ``ir`` ``(H, W)`` raw IR intensities (any real dtype) of the calibration's
    camera; ``mask`` ``(H, W)`` non-zero = the primitive's pixels (default: all
    valid pixels; for spheres and cuboids the initial silhouette grown by 16 px);
    ``method`` ``"fast"`` or ``"paper"``; ``window`` the normalisation window
    (odd, pixels); ``erode_px`` the erosion of the mask's border; for
    ``paper``, ``max_iterations`` (default 60) and ``tolerance`` (1e-5) of the
    stopping rule; for ``fast``, ``levels`` (default ``FAST_LEVELS``, without its
    full-resolution level for regions above ``FULL_RES_MAX_PIXELS``; with a
    ``background`` ``SILHOUETTE_LEVELS``). ``background``: a fixed plane seen where
    the primitive is not (the wall behind a sphere, the floor under a box), rendered
    with the primitive's projector shadow so that the silhouette counts (``fast``
    only: ``paper`` keeps the paper's cost of the primitive alone). It is used as
    given: refining it first on the pixels around the primitive made spheres and
    boxes worse (the primitive's projector shadow on it pulls the plane).

    Raises ``RefineError`` (a ``ValueError``) for an image whose size differs
    from the calibration's, an empty or tiny mask, a primitive not in view or
    behind the camera, non-finite input, or an unknown method.
    """
    started = time.perf_counter()
    keep_freed_memory()
    ir, mask = _check_inputs(ir, calibration, initial, mask, method)
    if window < 1 or window % 2 == 0:
        raise RefineError(f"window must be a positive odd number of pixels, got {window}")
    if erode_px < 0:
        raise RefineError(f"erode_px must be >= 0, got {erode_px}")
    region = mask if mask is not None else _auto_region(calibration, initial)
    if background is not None and not isinstance(background, Plane):
        raise RefineError(f"background must be a Plane, got {type(background).__name__}")
    if levels is None:
        large = int(np.count_nonzero(region)) > FULL_RES_MAX_PIXELS
        if background is not None:
            levels = SILHOUETTE_LEVELS["cuboid" if initial.kind == "cuboid" else "sphere"]
        else:
            levels = tuple((s, b, 0.0, n) for s, b, n in FAST_LEVELS
                           if not (large and s == 1.0))
    else:
        levels = tuple(tuple(lv) if len(lv) == 4 else (lv[0], lv[1], 0.0, lv[2]) if len(lv) == 3
                       else () for lv in levels)
        if not levels or any(len(lv) != 4 or not 0 < lv[0] <= 1 or lv[1] < 0 or lv[2] < 0
                             or int(lv[3]) < 1 for lv in levels):
            raise RefineError(
                "levels must be a non-empty sequence of (scale in (0, 1], blur sigma >= 0 px, "
                f"[image blur sigma >= 0 px,] iterations >= 1), got {levels!r}"
            )
    try:
        ref = _Level(calibration, ir, region, 1.0, 0.0, window, erode_px, MIN_PIXELS)
        start = ref.evaluate(initial, jacobian=method == "fast" and background is None
                             and levels[0][:3] == (1.0, 0.0, 0.0))
    except _TooFewPixels as exc:
        n = exc.args[0] if exc.args else 0
        if n == 0 and _behind_camera(initial):
            raise RefineError(
                f"the initial {initial.kind} is behind the camera: no pixel sees it"
            ) from exc
        if n == 0:
            raise RefineError(
                f"the initial {initial.kind} is not in view: no pixel of the mask sees it "
                "lit by the projector"
            ) from exc
        raise RefineError(
            f"the mask leaves only {n} valid pixels of the {initial.kind} after eroding its "
            f"border by {erode_px} px; at least {MIN_PIXELS} are needed"
        ) from exc
    history: list[float] = []
    level_log: list[dict] = []
    iterations = 0
    if method == "paper":
        final, iterations, reason = _gradient_descent(
            ref, start, PAPER_MAX_ITERATIONS if max_iterations is None else max_iterations,
            tolerance, history)
    else:
        current = start.primitive
        final, final_is_reference = start, True
        reason = "max_iterations"
        for scale, sigma, image_sigma, max_it in levels:
            try:
                if (scale, sigma, image_sigma) == (1.0, 0.0, 0.0) and background is None:
                    lev = ref
                    ev = start if current is initial else ref.evaluate(current, True)
                else:
                    lev = _Level(calibration, ir, region, scale, sigma, window, erode_px,
                                 MIN_PIXELS, background, image_sigma)
                    ev = None
                refresh = None
                if image_sigma > 0:
                    refresh = partial(lev.evaluate_fd, steps=_fd_steps(current, lev.camera.fx))

                    def evaluate(p, at, lev=lev):
                        return lev.evaluate_chord(p, at.jac)

                    ev = refresh(current)
                else:

                    def evaluate(p, at, lev=lev):
                        return lev.evaluate(p, jacobian=True)

                    ev = evaluate(current, None) if ev is None else ev
            except _TooFewPixels:
                continue  # too small at this scale: start finer
            ev, it, reason = _lm(evaluate, ev, max_it, history, current, refresh=refresh)
            level_log.append({"scale": scale, "sigma_px": sigma, "image_sigma_px": image_sigma,
                              "iterations": it, "cost": ev.cost, "stop_reason": reason})
            iterations += it
            current = ev.primitive
            final, final_is_reference = ev, lev is ref
        if final is not start and not final_is_reference:
            final = ref.evaluate(final.primitive, jacobian=False)
    refined = final.primitive
    if not np.all(np.isfinite(refined.to_params())) or not np.isfinite(final.cost):
        raise RefineError(f"the refinement of the {initial.kind} diverged")
    return RefineResult(
        kind=initial.kind,
        initial=initial,
        refined=refined,
        cost_initial=start.cost,
        cost_final=final.cost,
        cost_history=tuple(history),
        iterations=iterations,
        elapsed_s=time.perf_counter() - started,
        method=method,
        stop_reason=reason,
        n_pixels=final.n,
        levels=tuple(level_log),
    )
