"""Refinement of planes, spheres and cuboids against the observed IR image (paper §6).

``refine(ir, calibration, initial, mask, method)`` minimises the paper's
cost (eq. 9): the mean squared difference of the local-mean-normalised
observed image ``I'`` and virtual view ``V'(θ)`` over the primitive's mask
``erode(mask ∧ valid(θ))``. Two methods:

- ``paper``: the paper's gradient descent with central differences (two
  renders per parameter, one more at the updated parameters: the paper's "nine
  virtual images" per iteration for four parameters), at most 60 iterations,
  stopping when the cost changes by less than 1e-5. The paper gives no step
  size; here each step is ``−η ∇e`` in scaled parameters (1 mm for lengths,
  1 mrad for angles) with ``η`` fixed so that the first step moves the
  steepest parameter by 1 mm. ``paper_line_search=True`` replaces the fixed
  ``η`` by an Armijo search (a stronger baseline of ours, measured beside it in
  ``benchmarks/refine.py``).
- ``fast`` (default): Levenberg–Marquardt on the residual ``I' − V'(θ)`` with
  the analytic Jacobian through the bilinear lookup and the normalisation
  (``core.render.depth_jacobian``, ``core.cost.normalize_local_mean_jacobian``),
  coarse to fine on blurred quarter-, half- and (small regions) full-size
  images (``FAST_LEVELS``: a wide basin, and no bias from the optics' blur).
  With a ``background`` plane (the wall behind a sphere, the floor under a
  box) the silhouette counts too: ``SILHOUETTE_LEVELS`` blur both images in
  image space and take the Jacobian from forward differences. A cuboid standing
  on its background (a box on a floor) is refined standing on it: the floor is
  refined first as a plane on a ring around the box and its shadow, then the
  box's six on-floor parameters on its faces (analytic Jacobian, each face
  normalised apart), then its footprint on the *scene cost* (``ON_FLOOR_LEVELS``):
  a fixed band of pixels around the starting silhouette's border, on which the
  box, the floor and the box's projector shadow are rendered together, scaled per
  region by the observed brightness, blurred in image space by the level's blur and
  the calibration's PSF (``Calibration.psf_sigma_px``) and normalised over the one
  fixed support — so that the edges count on both sides and a shrinking box cannot
  lower the cost. A sphere before its background runs ``SPHERE_SCENE_LEVELS``: the
  sphere, the wall and the sphere's projector shadow over the initial silhouette grown
  by 16 px, with an anti-aliased limb and shadow edge (``_sphere_coverage``,
  ``_sphere_shadow``), Lambertian shading, soft per-region gains and the whole blur in
  image space, a wide level across the line of sight and a sharp one with searches along
  it (``_SphereAcross``, ``_SphereCone``, ``_along_sight``). A fast refinement that
  cannot lower its last level's cost from the start returns the start (``stop_reason``
  ``no_improvement``); a sphere that moves farther than ``SPHERE_MAX_MOVE_M`` does too
  (``moved_too_far``).

``cost_initial`` and ``cost_final`` are always the paper's cost at full
resolution (raw pattern, raw image), so that both methods compare directly.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial

import cv2
import numpy as np

from core._memory import keep_freed_memory
from core.camera import CameraModel
from core.cost import (
    erode_mask,
    label_boxes,
    normalize_local_mean,
    normalize_local_mean_jacobian,
    normalize_local_mean_labels,
    normalize_local_mean_labels_jacobian,
)
from core.plausible import DISTANCE_M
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
from core.transforms import matrix_to_rotvec, rotvec_to_matrix
from core.uncertainty import (
    NOISE_FACTOR,
    Uncertainty,
    match_axes,
    model_floor,
    named_sigma,
    sandwich_covariance,
)

__all__ = [
    "FAST_LEVELS",
    "FULL_RES_MAX_PIXELS",
    "METHODS",
    "MIN_PIXELS",
    "PAPER_MAX_ITERATIONS",
    "SILHOUETTE_LEVELS",
    "RefineError",
    "RefineResult",
    "prepare",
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
_LM_SAME_STEP = 0.02
"""A damped step within this fraction of the step just rejected is not evaluated (a small
damping barely changes a Gauss–Newton step: its render would be wasted)."""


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
    projector_f: float | None = None  # the refined projector focal length (refine_projector_f)
    uncertainty: Uncertainty | None = None  # None when it could not be evaluated

    @property
    def sigma(self) -> dict | None:
        """The named σ of the refined primitive (``core.uncertainty.named_sigma``), or None."""
        return None if self.uncertainty is None else self.uncertainty.sigma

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
        } | ({} if self.projector_f is None else {"projector_f": self.projector_f}) | (
            {} if self.uncertainty is None else {"sigma": self.uncertainty.sigma})


# -- one resolution level ---------------------------------------------------------------------


@dataclass
class _Eval:
    primitive: Primitive
    cost: float
    n: int
    normal: np.ndarray | None = None    # JᵀJ (P, P) over the cost mask
    gradient: np.ndarray | None = None  # Jᵀr (P,), r = I' − V'
    jac: np.ndarray | None = None       # J (P, pixels) over the level's crop, 0 off the mask
    residual: np.ndarray | None = None  # r (pixels,) of an evaluation with a Jacobian


class _TooFewPixels(Exception):
    """Fewer pixels than a level needs (``args[0]``: how many there were)."""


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


def _pattern_sigma(calibration: Calibration, scale: float, sigma_px: float) -> float:
    """The pattern blur (pattern pixels) of a level: its image blur plus the area resampling
    (a box of ``1 / scale`` px) mapped into the pattern; 0 at full resolution without blur."""
    var = sigma_px**2 + ((1.0 / scale) ** 2 / 12.0 if scale != 1.0 else 0.0)
    return float(np.sqrt(var) * calibration.projector.f / calibration.camera.fx)


def prepare(calibration: Calibration, kind: str = "plane", background: bool = False) -> None:
    """Build what a first refinement of a ``kind`` (``plane``, ``sphere``, ``cuboid``; with
    a ``background``: the levels that render one) with this calibration would build: the
    camera's ray images at the levels' scales, the blurred patterns and their lookup tables,
    and for planes the whole image's ray bundles. They are kept in this process's caches
    (keyed by the calibration's camera and pattern object), so that the refinement itself
    then runs as fast as a later one. For planes it also evaluates a plane's cost once at
    full resolution, so that the memory a first evaluation touches is this thread's already:
    run it in the thread that will refine (``slcapture refine`` searches the depth for the
    initial estimate in another thread meanwhile)."""
    cam = calibration.camera
    if kind == "plane":  # the whole image: its full-resolution level only when small
        large = cam.width * cam.height > FULL_RES_MAX_PIXELS
        levels = [(s, b) for s, b, _ in FAST_LEVELS if not (large and s == 1.0)]
    elif kind == "cuboid" and background:
        levels = [(s, b) for s, b, _, _ in ON_FLOOR_LEVELS] + [(s, b) for s, b, _ in
                                                                FLOOR_LEVELS]
    elif background and SPHERE_SCENE and kind == "sphere":
        levels = [(s, 0.0) for s, _, _, _ in SPHERE_SCENE_LEVELS]  # blurred in image space
    elif background:
        levels = [(s, b) for s, b, _, _ in SILHOUETTE_LEVELS["sphere"]]
    else:
        levels = [(s, b) for s, b, _ in FAST_LEVELS]
    levels.append((1.0, 0.0))  # the full-resolution reference cost
    rotation = calibration.camera_to_projector.rotation
    for scale, sigma in dict.fromkeys(levels):
        cam = calibration.camera if scale == 1.0 else calibration.camera.scaled(scale)
        camera_rays(cam)
        _blurred_pattern(calibration.pattern, _pattern_sigma(calibration, scale, sigma))
        if kind == "plane":
            _dense_bundle(cam, rotation, (0, cam.height, 0, cam.width))
    if kind == "plane":
        # one full-resolution evaluation with its Jacobian of a plane in view: the memory it
        # touches stays with this thread's allocator (``core._memory``), and a refinement in
        # the same thread then reuses it instead of faulting fresh pages in
        keep_freed_memory()
        d = max(0.5, 1.2 * calibration.baseline_m / 0.075)
        try:
            lev = _Level(calibration, np.ones(cam.shape, np.float32),
                         np.ones(cam.shape, dtype=bool), 1.0, 0.0, 11, 3, MIN_PIXELS)
            lev.evaluate(Plane([0.0, 0.0, 1.0], d), jacobian=True)
        except _TooFewPixels:
            pass  # a plane the projector does not light here: nothing to warm


def _odd(x: float) -> int:
    k = max(3, round(x))
    return k if k % 2 == 1 else k + 1


def _region_sums(observed: np.ndarray, virtual: np.ndarray, region: np.ndarray,
                 window: int) -> tuple[np.ndarray, np.ndarray]:
    """``(B(I m), B(V m))`` float32: the ``window`` box sums of the observed and virtual
    images inside the bool ``region`` (zero outside the image)."""
    m = region.astype(np.float32)
    num = cv2.boxFilter(observed * m, -1, (window, window), normalize=False,
                        borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(virtual * m, -1, (window, window), normalize=False,
                        borderType=cv2.BORDER_CONSTANT)
    return num, den


def _label_gains(observed: np.ndarray, virtual: np.ndarray, labels: np.ndarray,
                 window: int, boxes: list) -> np.ndarray:
    """``(H, W)`` float32: per region of ``labels`` (0 = none) the local ratio of the observed
    to the virtual brightness, ``B(I m_k) / B(V m_k)`` over a ``window`` box (1 where
    undefined); ``boxes`` ``core.cost.label_boxes(labels)``."""
    gains = np.ones(observed.shape, dtype=np.float32)
    for k, box in boxes:
        # within the region's bounding box: every pixel of the region is there (exact sums)
        region = labels[box] == k
        num, den = _region_sums(observed[box], virtual[box], region, window)
        ok = region & (den > 1e-6)
        gains[box][ok] = num[ok] / den[ok]
    return gains


def _label_gain_fields(observed: np.ndarray, virtual: np.ndarray, labels: np.ndarray,
                       window: int, boxes: list) -> list:
    """``_label_gains`` as fields that other label images can use: per region ``k`` of
    ``labels`` ``(k, slices, field, fallback)``, the gain ``B(I m_k) / B(V m_k)`` on the
    region's bounding box grown by the window's reach (0 where no pixel of the region is
    near) and the region's median gain for pixels beyond."""
    h, w = labels.shape
    r = window // 2
    out = []
    for k, (ys, xs) in boxes:
        y0, y1 = max(0, ys.start - r), min(h, ys.stop + r)
        x0, x1 = max(0, xs.start - r), min(w, xs.stop + r)
        box = (slice(y0, y1), slice(x0, x1))
        region = labels[box] == k
        num, den = _region_sums(observed[box], virtual[box], region, window)
        ok = den > 1e-6
        field = np.zeros(den.shape, dtype=np.float32)
        np.divide(num, den, out=field, where=ok)
        inside = field[region & ok]
        out.append((k, box, field, float(np.median(inside)) if inside.size else 1.0))
    return out


def _apply_gain_fields(labels: np.ndarray, fields: list) -> np.ndarray:
    """``(H, W)`` float32 gains of ``labels`` from ``_label_gain_fields`` (1 for a label
    that has no field)."""
    gains = np.ones(labels.shape, dtype=np.float32)
    for k, box, gain, fallback in fields:
        sel = labels == k
        if not sel.any():
            continue
        gains[sel] = fallback
        sub = sel[box]
        g = gain[sub]
        gains[box][sub] = np.where(g > 0, g, fallback)
    return gains


def _bounding_corners(primitive: Sphere | Cuboid) -> np.ndarray:
    """``(8, 3)`` corners of a box holding the primitive (camera frame): a cuboid's own, a
    sphere's axis-aligned cube."""
    if isinstance(primitive, Cuboid):
        return primitive.corners()
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)])
    return primitive.center_m + primitive.radius_m * signs


# Products over the pixels without BLAS: on a loaded 2-core machine OpenBLAS's threads made
# a box refinement 2.5x slower in wall time (884 vs 330 ms with OPENBLAS_NUM_THREADS=1)
def _gram(j: np.ndarray) -> np.ndarray:
    """``J Jᵀ`` ``(P, P)`` float64 of ``J`` ``(P, N)``."""
    return np.einsum("ij,kj->ik", j, j).astype(np.float64)


def _matvec(j: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``J r`` ``(P,)`` float64 of ``J`` ``(P, N)``, ``r`` ``(N,)``."""
    return np.einsum("ij,j->i", j, r).astype(np.float64)


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.einsum("i,i->", a, b))


def _pattern_box(calibration: Calibration, primitive: Primitive):
    """``(u0, u1, v0, v1)``: a pattern-pixel rectangle holding the projector's view of a sphere
    or cuboid (that of its bounding corners, 1 px wider), or None when a corner is not in
    front of the projector (or for a plane). A point whose pattern pixel lies outside it
    cannot be in the primitive's projector shadow."""
    if isinstance(primitive, Plane):
        return None
    pts = calibration.camera_to_projector.apply(_bounding_corners(primitive))
    if np.any(pts[:, 2] <= 1e-9):
        return None
    uv = calibration.projector.project(pts)
    lo, hi = uv.min(axis=0) - 1.0, uv.max(axis=0) + 1.0
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


class _Level:
    """Observed image, mask, rays and pattern at one scale and blur; evaluates cost and Jacobian."""

    def __init__(self, calibration: Calibration, ir: np.ndarray, region: np.ndarray,
                 scale: float, sigma_px: float, window: int, erode_px: int,
                 min_pixels: int, background: Plane | None = None,
                 image_sigma_px: float = 0.0, per_face: bool = False,
                 gain_window: int = 0, scene: bool = False, psf_sigma_px: float = 0.0,
                 supersample: int | None = None) -> None:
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
        # normalise each face of a cuboid and the background separately (``render`` then
        # gives labels instead of a validity image): their albedo and shading differ
        self.per_face = per_face
        # with per_face and an image blur: each region's virtual view scaled by its local
        # brightness in the observed image (window of gain_window px), so that the blur mixes
        # a bright box and a darker floor at the silhouette as the optics do
        self.gain_window = gain_window
        self._observed_sharp = None
        sharp = img
        if self.image_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.image_sigma)
        region_l = reg > 0.999
        rows, cols = np.flatnonzero(region_l.any(axis=1)), np.flatnonzero(region_l.any(axis=0))
        if len(rows) == 0:
            raise _TooFewPixels(0)
        y0, y1 = int(rows[0]), int(rows[-1]) + 1
        x0, x1 = int(cols[0]), int(cols[-1]) + 1
        crop = (slice(y0, y1), slice(x0, x1))
        self.origin = (y0, x0)
        self.observed = np.ascontiguousarray(img[crop], dtype=np.float32)
        self._observed_sharp = np.ascontiguousarray(sharp[crop], dtype=np.float32)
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
        pattern, self.lookup = _blurred_pattern(calibration.pattern,
                                                _pattern_sigma(calibration, scale, sigma_px))
        self.calibration = Calibration(cam, calibration.projector,
                                       calibration.camera_to_projector, pattern)
        # (valid, n, cost weights, normalised observation) of the last evaluation
        self._cache: tuple | None = None
        self._last_boxes: tuple | None = None
        self._last_view: tuple | None = None
        self._kept: tuple | None = None  # (primitive, trace, valid, image) of evaluate(keep=True)
        self._fixed: np.ndarray | None = None  # the cost mask's bound (fix_support)
        self.background = None
        self._background_plane = background
        self._region_img = region_c
        self._ray_field = None  # the crop's rays and their derivatives (``_antialias``)
        self._supersample_k = supersample  # None: SCENE_SUPERSAMPLE (``_supersample``)
        # [k, slot per crop pixel (-1: none yet), (float64 fields (12, slots, rays), value
        # (slots, rays), valid and hit (2, slots, rays)), slots used] (``_sub_rays``)
        self._sub_cache = None
        self._last_pattern_box = None  # (primitive, _pattern_box) of the last shadow test
        if background is not None:
            # the fixed background, rendered once: value, validity and points of every ray
            bt = trace_rays(self.calibration, background, self.bundle, self.lookup, False)
            self.background = (bt.value, bt.valid, bt.points_c, bt.u, bt.v, bt.hit)
        # the scene cost (``SCENE_COST``): a fixed support, one normalisation over it
        self.scene = scene
        self.support = None
        self._frozen_gains = None  # per-region gain fields held during a Jacobian
        self._scene_raw = None     # (primitive, gain fields) of the last scene render (a
        # sphere's: its three gains)
        self._wall_images = None   # a sphere's scene: the background's images
        if scene:
            if background is None or self.image_sigma <= 0:
                raise ValueError("a scene level needs a background plane and an image blur")
            self.per_face = True
            self.gain_window = gain_window or GAIN_WINDOW
            # the virtual view is blurred by the camera's PSF on top of the level's blur
            self.virtual_sigma = float(np.hypot(self.image_sigma, psf_sigma_px * scale))
            seen = self._image(self.background[5], bool)  # rays that meet the background
            support = region_c & seen
            n = int(np.count_nonzero(support))
            if n < self.min_pixels:
                raise _TooFewPixels(n)
            self.support = support
            self._scene_weights = (n, support.astype(np.float32),
                                   normalize_local_mean(self.observed, self.window, support))

    def _scene(self, primitive) -> tuple[Calibration, Primitive]:
        """The calibration and primitive to render: with a ``_WithFocal``, the level's
        calibration with that projector focal length."""
        if not isinstance(primitive, _WithFocal):
            return self.calibration, primitive
        cal = self.calibration
        return (Calibration(cal.camera, replace(cal.projector, f=primitive.f),
                            cal.camera_to_projector, cal.pattern), primitive.primitive)

    def render(self, primitive: Primitive, gradient: bool):
        """``(trace, valid image, virtual image)`` of the primitive, over the background if any.

        With ``per_face`` the second item is a label image instead (0 invalid, 1 the
        background, 2 + face index on a cuboid's faces: ``_normalize`` takes either)."""
        cal, primitive = self._scene(primitive)
        tr = trace_rays(cal, primitive, self.bundle, self.lookup, gradient)
        valid, value = tr.valid, tr.value
        labels = None
        if self.per_face:
            labels = np.where(valid, 2, 0).astype(np.int8)
            if tr.face is not None:  # a cuboid: 2 + its face id (2 k + outward along +R e_k)
                np.add(tr.face, 2, out=labels, where=valid, casting="unsafe")
        if self.scene:
            return self._render_scene(primitive, tr)
        if self.background is not None:
            b_value, b_valid = self.background[:2]
            seen = self._lit_background(primitive, b_valid & ~tr.hit)
            valid = valid | seen
            value = np.where(seen, b_value, value)
            if labels is not None:
                labels[seen] = 1
        vimg = self._image(value, np.float32)
        if labels is not None:
            labels = self._image(labels, np.int8)
            if self.gain_window and self.image_sigma > 0:
                vimg = vimg * _label_gains(self._observed_sharp, vimg, labels, self.gain_window,
                                           self._boxes(labels))
        if self.image_sigma > 0:
            vimg = cv2.GaussianBlur(vimg, (0, 0), self.image_sigma)
        if labels is not None:
            return tr, labels, vimg
        return tr, self._image(valid, bool), vimg

    def _lit_background(self, primitive: Primitive, seen: np.ndarray,
                        background: tuple | None = None) -> np.ndarray:
        """``seen`` (bool per ray: background points in view, overwritten) less the points in
        the primitive's projector shadow. Only points whose pattern pixel lies inside the
        primitive's pattern box can be shaded, so only those are tested. ``background``: the
        background's per-ray trace (default the level's own rays, ``self.background``)."""
        _, _, b_points, b_u, b_v, _ = self.background if background is None else background
        idx = np.flatnonzero(seen)
        if self._last_pattern_box is None or self._last_pattern_box[0] is not primitive:
            self._last_pattern_box = (primitive, _pattern_box(self.calibration, primitive))
        box = self._last_pattern_box[1]
        if box is not None:
            u0, u1, v0, v1 = box
            bu, bv = b_u[idx], b_v[idx]
            idx = idx[(bu >= u0) & (bu <= u1) & (bv >= v0) & (bv <= v1)]
        dark = shadowed_by(primitive, b_points[idx], self.calibration.projector_center_c)
        seen[idx[dark]] = False
        return seen

    def _render_scene(self, primitive: Primitive, tr) -> tuple:
        """``(trace, labels, virtual image)`` of the scene: the primitive and the background
        with the primitive's projector shadow, each lit region scaled by its local brightness
        in the observed image (``_label_gain_fields``), shadow at the observed local brightness
        of the shadow (no dots); the pixels that a region border crosses are rendered with
        ``SCENE_SUPERSAMPLE``² rays each (``_antialias``); then the view is blurred in image
        space like the camera (the level's blur and the PSF) — so that a pixel at an edge
        mixes both sides as the optics do.

        Labels: 0 nothing, 1 the lit background, 2 + face (a sphere: 2) the lit primitive,
        ``SHADOW_LABEL`` every surface the projector does not light."""
        if isinstance(primitive, Sphere):
            return self._render_sphere_scene(primitive, tr)
        labels, value = self._scene_values(primitive, tr, self.background)
        labels = self._image(labels, np.int8)
        raw = self._image(value, np.float32)
        if self._frozen_gains is not None:
            fields = self._frozen_gains
        else:
            fields = _label_gain_fields(self._observed_sharp, raw, labels, self.gain_window,
                                        self._boxes(labels))
            self._scene_raw = (primitive, fields)
        gains = _apply_gain_fields(labels, fields)
        view = raw * gains
        k = self._supersample()
        if k > 1 and isinstance(primitive, Cuboid):
            self._antialias(primitive, labels, raw, gains, fields, view, k)
        vimg = cv2.GaussianBlur(view, (0, 0), self.virtual_sigma)
        return tr, labels, vimg

    def _scene_values(self, primitive: Primitive, tr, background: tuple
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Per ray of ``tr`` (the primitive's trace) and ``background`` (the background
        plane's ``(value, valid, points, u, v, hit)`` along the same rays): the scene's label
        (``_render_scene``) and pattern value (1 on unlit surfaces)."""
        b_value, b_valid, b_hit = background[0], background[1], background[5]
        labels = np.zeros(len(tr.valid), dtype=np.int8)
        labels[tr.valid] = 2
        if tr.face is not None:
            np.add(tr.face, 2, out=labels, where=tr.valid, casting="unsafe")
        value = np.where(tr.valid, tr.value, 0.0).astype(np.float32)
        dark = tr.hit & ~tr.valid          # the primitive's own unlit parts
        behind = b_hit & ~tr.hit           # the background where the primitive is not
        lit = self._lit_background(primitive, behind & b_valid, background)
        dark |= behind & ~lit
        labels[lit] = 1
        value[lit] = b_value[lit]
        labels[dark] = SHADOW_LABEL
        value[dark] = 1.0  # a flat "pattern": its gain is the shadow's observed brightness
        return labels, value

    def _edge_pixels(self, labels: np.ndarray) -> np.ndarray:
        """Pixels of the level's region whose 3 × 3 neighbourhood (within the region) holds
        more than one label: those a region border may cross."""
        hi = labels.astype(np.uint8) + 1
        lo = hi.copy()
        hi[~self._region_img] = 0
        lo[~self._region_img] = 255
        kernel = np.ones((3, 3), np.uint8)
        return self._region_img & (cv2.dilate(hi, kernel) != cv2.erode(lo, kernel))

    def _supersample(self) -> int:
        """``k``: the level's edge pixels are rendered with k × k rays each (its own k, never
        more than ``SCENE_SUPERSAMPLE``)."""
        if self._supersample_k is None:
            return SCENE_SUPERSAMPLE
        return min(self._supersample_k, SCENE_SUPERSAMPLE)

    def _antialias(self, primitive: Primitive, labels: np.ndarray, raw: np.ndarray,
                   gains: np.ndarray, fields: list, view: np.ndarray, k: int) -> None:
        """Overwrite ``view``'s edge pixels (``_edge_pixels``) with the mean of
        ``k``² rays spread over each pixel, every ray's value scaled by the
        gain of its own region at that pixel: the pixel then holds each region in proportion
        to the share of it that the region covers, and the cost moves smoothly as an edge
        moves within a pixel (one ray per pixel made it a staircase). ``labels``, ``raw``:
        the render's labels and ungained values (an odd k's middle ray is the pixel's own,
        so it is not traced again)."""
        ys, xs = np.nonzero(self._edge_pixels(labels))
        if len(ys) == 0:
            return
        n, k2 = len(ys), k * k
        bundle, background = self._sub_rays(ys, xs, k)
        tr = trace_rays(self.calibration, primitive, bundle, self.lookup, False)
        traced_labels, traced_values = self._scene_values(primitive, tr, background)
        if k % 2:
            mid = k2 // 2
            sub_labels = np.empty((n, k2), dtype=np.int8)
            sub_values = np.empty((n, k2), dtype=np.float32)
            for sub, traced, own in ((sub_labels, traced_labels, labels),
                                     (sub_values, traced_values, raw)):
                traced = traced.reshape(n, k2 - 1)
                sub[:, :mid] = traced[:, :mid]
                sub[:, mid] = own[ys, xs]
                sub[:, mid + 1:] = traced[:, mid:]
        else:
            sub_labels = traced_labels.reshape(n, k2)
            sub_values = traced_values.reshape(n, k2)
        # each ray's gain: its region's field at the pixel (a region that no pixel centre
        # holds has no field: the pixel's own gain), looked up in a table of every label's
        # gain per pixel
        table = np.repeat(gains[ys, xs][:, None], SHADOW_LABEL + 1, axis=1)
        for lab, box, gain_field, fallback in fields:
            fy, fx = ys - box[0].start, xs - box[1].start
            inside = (fy >= 0) & (fy < gain_field.shape[0]) & (fx >= 0) & (fx < gain_field.shape[1])
            g = np.full(len(ys), fallback, dtype=np.float32)
            gv = gain_field[fy[inside], fx[inside]]
            g[inside] = np.where(gv > 0, gv, fallback)
            table[:, lab] = g
        sub_gains = np.take_along_axis(table, sub_labels.astype(np.intp), axis=1)
        view[ys, xs] = (sub_values * sub_gains).mean(axis=1)

    def _sub_rays(self, ys: np.ndarray, xs: np.ndarray, k: int) -> tuple[RayBundle, tuple]:
        """The ``k``² rays spread over each crop pixel ``(ys, xs)`` ``(M,)`` but an odd k's
        middle one (the pixel's own ray; pixel by pixel, ``M (k² - k mod 2)`` rays) and the
        background plane's trace along them (its
        ``(value, valid, points, u, v, hit)``, as ``self.background``). Neither depends on
        the primitive, so each pixel's are computed the first time it is an edge pixel and
        kept (the edge pixels change little from one render to the next)."""
        h, w = self.shape
        if self._sub_cache is None or self._sub_cache[0] != k:
            self._sub_cache = [k, np.full(h * w, -1, dtype=np.intp), None, 0]
        _, slots, _, _ = self._sub_cache
        flat = ys * w + xs
        new = flat[slots[flat] < 0]
        if len(new):
            self._add_sub_rays(new, k)
        f64, value, flags = (block.take(slots[flat], axis=-2) for block in self._sub_cache[2])
        n = value.size
        rx, ry, rz, qx, qy, qz, norm2, _, _, _, u, v = f64.reshape(12, n)
        # the (N, 3) views are strided: the primitive's trace does not read its rays, the
        # shadow test reads the points by row
        bundle = RayBundle(f64[:3].reshape(3, n).T, rx, ry, rz, qx, qy, qz, norm2,
                           self.calibration.camera_to_projector.rotation, True)
        valid, hit = flags.reshape(2, n)
        return bundle, (value.reshape(n), valid, f64[7:10].reshape(3, n).T, u, v, hit)

    def _add_sub_rays(self, flat: np.ndarray, k: int) -> None:
        """Compute ``_sub_rays``' rays and background trace of the crop pixels ``flat``
        (flat indices not seen before) and keep them in the next free slots."""
        h, w = self.shape
        if self._ray_field is None:
            # the crop's ray image and its derivatives along x and y: within a pixel the ray
            # is linear in the offset (the lens's distortion is smooth) to far below a µrad
            # (the pixel centres' rays, a border of one pixel around the crop, clamped to the
            # image)
            y0, x0 = self.origin
            img = camera_rays(self.camera)
            rows = np.clip(np.arange(y0 - 1, y0 + h + 1), 0, img.shape[0] - 1)
            cols = np.clip(np.arange(x0 - 1, x0 + w + 1), 0, img.shape[1] - 1)
            rays = img[np.ix_(rows, cols)][..., :2]
            self._ray_field = (np.ascontiguousarray(rays[1:-1, 1:-1]),
                               0.5 * (rays[1:-1, 2:] - rays[1:-1, :-2]),
                               0.5 * (rays[2:, 1:-1] - rays[:-2, 1:-1]))
        ys, xs = np.divmod(flat, w)
        off = (np.arange(k) + 0.5) / k - 0.5
        oy, ox = (g.reshape(-1) for g in np.meshgrid(off, off, indexing="ij"))
        r = k * k - k % 2
        if k % 2:  # not the middle ray (the pixel's own)
            oy, ox = np.delete(oy, k * k // 2), np.delete(ox, k * k // 2)
        base, d_x, d_y = (f[ys, xs] for f in self._ray_field)
        m = len(flat)
        sub = np.empty((m, r, 3))
        sub[..., :2] = (base[:, None] + ox[None, :, None] * d_x[:, None]
                        + oy[None, :, None] * d_y[:, None])
        sub[..., 2] = 1.0
        cal = self.calibration
        bundle = RayBundle.make(sub.reshape(-1, 3), cal.camera_to_projector.rotation)
        bt = trace_rays(cal, self._background_plane, bundle, self.lookup, False)
        points = bt.points_c
        rows = (np.stack([bundle.rx, bundle.ry, bundle.rz, bundle.qx, bundle.qy, bundle.qz,
                          bundle.norm2, points[:, 0], points[:, 1], points[:, 2], bt.u, bt.v]),
                bt.value, np.stack([bt.valid, bt.hit]))
        _, slots, store, used = self._sub_cache
        cap = 0 if store is None else store[1].shape[0]
        if used + m > cap:  # grow by doubling: a copy of the store now and then, not per render
            cap = max(2 * cap, used + m, 256)
            grown = tuple(np.empty((*arr.shape[:-1], cap, r), dtype=arr.dtype) for arr in rows)
            if store is not None:
                for old, big in zip(store, grown, strict=True):
                    big[..., :used, :] = old[..., :used, :]
            store = self._sub_cache[2] = grown
        for arr, block in zip(rows, store, strict=True):
            block[..., used:used + m, :] = arr.reshape((*arr.shape[:-1], m, r))
        slots[flat] = np.arange(used, used + m)
        self._sub_cache[3] = used + m

    def _render_sphere_scene(self, sphere: Sphere, tr) -> tuple:
        """``_render_scene`` of a sphere, anti-aliased: ``(trace, labels, virtual image)``.

        Every pixel mixes the sphere and what lies behind it by the sphere's *coverage*, a
        ramp of one pixel across its projected outline from the signed angular distance of
        the pixel's ray to the limb cone (``_sphere_coverage``); behind it the wall mixes its
        lit dots and the sphere's projector shadow by the shadow's coverage, from the same
        cone seen from the projector (``_sphere_shadow``). A rim pixel whose ray misses the
        sphere takes the pattern at the sphere's point nearest to the ray (the limb point: the
        same value its neighbour inside tends to). So the view, and the cost, change
        smoothly under sub-pixel motion of the limb and of the shadow's edge, where a
        point-sampled view is a staircase that stops forward differences early. Each region
        (lit sphere, lit wall, shadow) is scaled by its local brightness in the observed
        image (``_soft_gain`` of its share of each pixel), the sphere's dots shaded by the
        cosine of the projector's incidence (``SPHERE_SHADING``), then the whole view is
        blurred by the level's blur and the PSF. Labels as ``_render_scene``'s (by the
        larger share)."""
        b = self.bundle
        c, rho = sphere.center_m, sphere.radius_m
        cov = _sphere_coverage(b, c, rho, self.camera.fx)
        n = len(cov)
        # the sphere's value on every ray it (partly) covers
        s_val = np.where(tr.valid, tr.value, 0.0).astype(np.float32)
        s_lit = tr.valid.copy()
        o = self.calibration.projector_center_c
        if SPHERE_SHADING:
            # Lambertian: the projector's irradiance falls with the cosine of its incidence,
            # to 0 at the sphere's terminator near the limb
            idx = np.flatnonzero(s_lit)
            x = b.rays[idx] * tr.t[idx, None]
            to_p = o - x
            cos_i = (np.einsum("ij,ij->i", tr.normals[idx], to_p)
                     / np.sqrt(np.einsum("ij,ij->i", to_p, to_p)))
            s_val[idx] *= np.maximum(cos_i, 0.0).astype(np.float32)
        rim = np.flatnonzero((cov > 0.0) & ~tr.hit)
        if rim.size:
            val, lit = self._limb_values(sphere, b.rays[rim])
            s_val[rim] = val
            s_lit[rim] = lit
        b_value, b_valid, b_points, b_u, b_v, b_hit = self.background
        shadow = np.zeros(n, dtype=np.float32)
        idx = np.flatnonzero(b_hit)
        box = _pattern_box(self.calibration, sphere)
        if box is not None:
            u0, u1, v0, v1 = box
            bu, bv = b_u[idx], b_v[idx]
            # 2 pattern pixels more: the shadow's anti-aliased edge reaches beyond its box
            idx = idx[(bu >= u0 - 2) & (bu <= u1 + 2) & (bv >= v0 - 2) & (bv <= v1 + 2)]
        shadow[idx] = _sphere_shadow(b_points[idx], c, rho,
                                     self.calibration.projector_center_c, self.camera.fx)
        if self._wall_images is None:  # the fixed background's images, made once per level
            self._wall_images = (self._image(b_valid, np.float32),
                                 self._image(b_value.astype(np.float32), np.float32),
                                 self._image(b_hit, np.float32))
        wall_valid, v_wall, wall_hit = self._wall_images
        # each region's share of every pixel: lit sphere, lit wall, the unlit rest
        cov_i = self._image(cov, np.float32)
        w_sph = cov_i * self._image(s_lit, np.float32)
        lit_wall = wall_valid * (1.0 - self._image(shadow, np.float32))
        w_wall = (1.0 - cov_i) * lit_wall
        w_dark = (1.0 - cov_i) * (wall_hit - lit_wall) + cov_i - w_sph
        # hard labels (the larger share): what ``render`` reports
        labels = np.where(cov_i >= 0.5, np.where(w_sph > 0, 2, SHADOW_LABEL),
                          np.where(wall_hit > 0, np.where(w_wall >= 0.5 * (1.0 - cov_i), 1,
                                                          SHADOW_LABEL), 0)).astype(np.int8)
        v_sph = self._image(s_val, np.float32)
        if self._frozen_gains is not None:
            g_sph, g_wall, g_dark = self._frozen_gains
        else:
            g_sph, g_wall, g_dark = (
                _soft_gain(self._observed_sharp, v, wk, self.gain_window)
                for v, wk in ((v_sph, w_sph), (v_wall, w_wall), (None, w_dark)))
            # the gains at this sphere, held while a Jacobian is taken (``evaluate_fd``)
            self._scene_raw = (sphere, (g_sph, g_wall, g_dark))
        view = w_sph * g_sph * v_sph + w_wall * g_wall * v_wall + w_dark * g_dark
        vimg = cv2.GaussianBlur(view, (0, 0), self.virtual_sigma)
        return tr, labels, vimg

    def _limb_values(self, sphere: Sphere, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(pattern value float32 (M,), lit bool (M,))`` at the points of ``sphere``
        nearest to ``rays`` ``(M, 3)`` (rays that just miss it: their rim pixels are partly
        covered)."""
        c, rho = sphere.center_m, sphere.radius_m
        d = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        closest = d * (d @ c)[:, None]
        off = closest - c
        off /= np.maximum(np.linalg.norm(off, axis=1, keepdims=True), 1e-12)
        q = c + rho * off
        cal = self.calibration
        o = cal.projector_center_c
        lit = np.einsum("ij,ij->i", q - c, o - q) > 0.0
        xp = cal.camera_to_projector.apply(q)
        proj = cal.projector
        z = np.where(xp[:, 2] > 1e-9, xp[:, 2], 1.0)
        u = proj.f * xp[:, 0] / z + proj.cx
        v = proj.f * xp[:, 1] / z + proj.cy
        lit &= ((xp[:, 2] > 1e-9) & (u >= 0) & (u <= proj.width - 1) & (v >= 0)
                & (v <= proj.height - 1))
        val = np.zeros(len(q), dtype=np.float32)
        if lit.any():
            val[lit] = self.lookup.sample(u[lit], v[lit], False)[0]
        if SPHERE_SHADING:
            to_p = o - q
            val *= np.maximum(np.einsum("ij,ij->i", off, to_p) / np.linalg.norm(to_p, axis=1),
                              0.0).astype(np.float32)
        return val, lit

    def _normalize(self, img: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """``img`` normalised over ``valid`` (bool), or per region of a label image (a scene
        level: over its fixed support, whatever the labels)."""
        if self.scene:
            return normalize_local_mean(img, self.window, self.support)
        if valid.dtype == bool:
            return normalize_local_mean(img, self.window, valid)
        return normalize_local_mean_labels(img, valid, self.window, boxes=self._boxes(valid))

    def _boxes(self, labels: np.ndarray) -> list:
        """``core.cost.label_boxes(labels)``, kept for the label image last asked about (one
        render's labels serve its gains, its normalisation and the observation's)."""
        if self._last_boxes is None or self._last_boxes[0] is not labels:
            self._last_boxes = (labels, label_boxes(labels))
        return self._last_boxes[1]

    def fix_support(self, primitive: Primitive, margin_px: int) -> None:
        """Compare, from now on, only pixels of the cost mask at ``primitive`` eroded by a
        further ``margin_px`` (each face apart): a fixed set, so that the cost cannot be
        lowered by moving its worst pixels out of it (a far box's faces-only cost, its mask
        eroded at the current estimate, had its minimum 10 mm below the true height)."""
        self._fixed = None
        _, valid, _ = self.render(primitive, False)
        cmask = self._cost_mask(valid, self.erode_px + margin_px)
        if np.count_nonzero(cmask) >= self.min_pixels:
            self._fixed = cmask
        self._cache = None

    def _cost_mask(self, valid: np.ndarray, erode_px: int) -> np.ndarray:
        if valid.dtype == bool or self.image_sigma > 0:
            return erode_mask(valid != 0, erode_px)
        # faces only (no silhouette in the analytic Jacobian): each region eroded apart
        cmask = np.zeros(valid.shape, dtype=bool)
        for k, box in self._boxes(valid):
            cmask[box] |= erode_mask(valid[box] == k, erode_px)
        return cmask

    def _weights(self, valid: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
        if self.scene:  # the support is fixed by the data, not by the estimate
            return self._scene_weights
        if self._cache is not None and np.array_equal(self._cache[0], valid):
            return self._cache[1:]
        cmask = self._cost_mask(valid, self.erode_px)
        if self._fixed is not None:
            cmask &= self._fixed
        n = int(np.count_nonzero(cmask))
        if n < self.min_pixels:
            raise _TooFewPixels(n)
        w = cmask.astype(np.float32)
        obs_n = self._normalize(self.observed, valid)
        self._cache = (valid, n, w, obs_n)
        return n, w, obs_n

    def evaluate_fd(self, primitive: Primitive, steps: np.ndarray, step=primitive_step) -> _Eval:
        """Cost, and ``JᵀJ``, ``Jᵀr`` from forward differences of ``V'`` (step parameters
        of ``step(primitive, delta)`` moved by ``steps``), all over the pixels valid at
        ``primitive``."""
        valid, vimg = self._render_view(primitive)
        n, w, obs_n = self._weights(valid)
        v_n = self._normalize(vimg, valid)
        res = ((obs_n - v_n) * w).reshape(-1)
        jac = np.zeros((len(steps), res.size), dtype=np.float32)
        if self.scene:
            # the moved views take the brightness of each region at ``primitive`` (the
            # gains are nuisance parameters, held while the Jacobian is taken)
            if self._scene_raw is None or self._scene_raw[0] is not _unwrap(primitive):
                self._last_view = None
                valid, vimg = self._render_view(primitive)
            self._frozen_gains = self._scene_raw[1]
        try:
            for k, h in enumerate(steps):
                e = np.zeros(len(steps))
                e[k] = h
                try:
                    moved = step(primitive, e)
                except ValueError:
                    continue
                _, _, vk = self.render(moved, False)
                jac[k] = ((self._normalize(vk, valid) - v_n) * w).reshape(-1) / h
        finally:
            self._frozen_gains = None
        return _Eval(primitive, _dot(res, res) / n, n, _gram(jac), _matvec(jac, res), jac, res)

    def evaluate_chord(self, primitive: Primitive, jac: np.ndarray) -> _Eval:
        """Cost, and ``JᵀJ``, ``Jᵀr`` with a Jacobian ``J`` kept from an earlier evaluation
        (one render instead of one per parameter)."""
        valid, vimg = self._render_view(primitive)
        n, w, obs_n = self._weights(valid)
        res = ((obs_n - self._normalize(vimg, valid)) * w).reshape(-1)
        return _Eval(primitive, _dot(res, res) / n, n, _gram(jac), _matvec(jac, res), jac)

    def _render_view(self, primitive: Primitive) -> tuple[np.ndarray, np.ndarray]:
        """``(valid or labels, virtual image)`` of ``render(primitive, False)``, kept for the
        last primitive asked about: a finite-difference refresh starts where the chord step
        just accepted was rendered."""
        if self._last_view is None or self._last_view[0] is not primitive:
            _, valid, vimg = self.render(primitive, False)
            self._last_view = (primitive, valid, vimg)
        return self._last_view[1], self._last_view[2]

    def _image(self, values: np.ndarray, dtype) -> np.ndarray:
        """Per-ray values ``(N,)`` or ``(P, N)`` → crop images ``(H, W)`` / ``(P, H, W)``."""
        lead = values.shape[:-1]
        if self.dense:
            return values.astype(dtype, copy=False).reshape(lead + self.shape)
        out = np.zeros((*lead, self.shape[0] * self.shape[1]), dtype=dtype)
        out[..., self.flat_idx] = values
        return out.reshape(lead + self.shape)

    def evaluate(self, primitive: Primitive, jacobian: bool,
                 param: _Parametrisation | None = None, keep: bool = False) -> _Eval:
        """Cost, and with ``jacobian`` ``JᵀJ`` and ``Jᵀr`` of the analytic Jacobian (in the
        step parameters of ``param``, default the primitive's own). With ``keep`` the render
        is made with the pattern's gradient and kept, so that asking for the Jacobian at the
        same primitive next does not render it again (LM candidates, of which the accepted
        one gets its Jacobian)."""
        if jacobian and self.image_sigma > 0:
            raise ValueError("an image-blurred level has no analytic Jacobian: use evaluate_fd")
        kept = self._kept
        if jacobian and kept is not None and kept[0] is primitive:
            tr, valid, vimg = kept[1:]
        else:
            tr, valid, vimg = self.render(primitive, jacobian or keep)
        self._kept = (primitive, tr, valid, vimg) if keep else None
        n, w, obs_n = self._weights(valid)
        if not jacobian:
            v_n = self._normalize(vimg, valid)
            res = ((obs_n - v_n) * w).reshape(-1)
            return _Eval(primitive, _dot(res, res) / n, n)
        # background pixels do not move with θ: their rows of the Jacobian are 0 (and a
        # silhouette's motion is not in it: the analytic Jacobian sees the faces only)
        cal, prim = self._scene(primitive)
        jac = depth_jacobian(cal, prim, tr)
        if isinstance(primitive, _WithFocal):
            jac = np.vstack([jac, _focal_jacobian(tr)[None]])
        if param is not None and param.free_map(primitive) is not None:
            jac = np.einsum("ji,jk->ik", param.free_map(primitive), jac)
        jac = self._image(jac, np.float32)
        if valid.dtype == bool:
            v_n, j_n = normalize_local_mean_jacobian(vimg, jac, self.window, valid)
        else:
            v_n, j_n = normalize_local_mean_labels_jacobian(vimg, jac, valid, self.window,
                                                            boxes=self._boxes(valid))
        res = ((obs_n - v_n) * w).reshape(-1)
        jw = (j_n * w).reshape(len(jac), -1)
        return _Eval(primitive, _dot(res, res) / n, n, _gram(jw), _matvec(jw, res), jw, res)


def _soft_gain(observed: np.ndarray, virtual: np.ndarray | None, weight: np.ndarray,
               window: int) -> np.ndarray:
    """``(H, W)`` float32: a region's local brightness gain for soft region weights ``weight``
    (its share of each pixel): ``(B(I w) + a G) / (B(V w) + a)`` over a ``window`` box, ``G``
    the region's ratio over the whole crop and ``a`` two pixels' worth of its mean virtual
    value — so that the gain changes smoothly as pixels enter or leave the region and stays
    bounded where the region has few pixels near. ``virtual`` None: a flat region (1)."""
    v = np.ones_like(weight) if virtual is None else virtual
    vw = v * weight
    tot_w, tot_vw = float(weight.sum()), float(vw.sum())
    if tot_w <= 1e-6 or tot_vw <= 1e-9:
        return np.zeros_like(weight)
    big = float((observed * weight).sum()) / tot_vw
    a = 2.0 * tot_vw / tot_w
    num = cv2.boxFilter(observed * weight, -1, (window, window), normalize=False,
                        borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(vw, -1, (window, window), normalize=False,
                        borderType=cv2.BORDER_CONSTANT)
    return ((num + a * big) / (den + a)).astype(np.float32)


def _sphere_coverage(bundle: RayBundle, center_m: np.ndarray, radius_m: float,
                     focal_px: float) -> np.ndarray:
    """``(N,)`` float32 in [0, 1]: the share of each ray's pixel covered by the sphere's
    image, a one-pixel ramp ``½ + s`` of the signed distance ``s`` (pixels, > 0 inside) of
    the ray to the sphere's limb cone: ``(asin(r/|c|) − ∠(ray, c)) · focal_px``. A ray
    meets the sphere exactly where ``s > 0`` (coverage above ½)."""
    cn = float(np.linalg.norm(center_m))
    if cn <= radius_m:  # the camera inside the sphere: every ray meets it
        return np.ones(len(bundle), dtype=np.float32)
    cos_t = bundle.dot(center_m) / (np.sqrt(bundle.norm2) * cn)
    s = (np.arcsin(radius_m / cn) - np.arccos(np.clip(cos_t, -1.0, 1.0))) * focal_px
    return np.clip(0.5 + s, 0.0, 1.0).astype(np.float32)


def _sphere_shadow(points_c: np.ndarray, center_m: np.ndarray, radius_m: float,
                   projector_c: np.ndarray, focal_px: float) -> np.ndarray:
    """``(M,)`` float32 in [0, 1]: how much of each background point's pixel (points
    ``(M, 3)``, camera frame) lies in the sphere's projector shadow — the ramp of
    ``_sphere_coverage`` for the cone from the projector centre ``projector_c`` around the
    sphere, its angular distance turned into metres at the point and into camera pixels
    (``focal_px / z``). 0 for points nearer the projector than the sphere's centre."""
    if len(points_c) == 0:
        return np.zeros(0, dtype=np.float32)
    cc = center_m - projector_c
    ccn = float(np.linalg.norm(cc))
    if ccn <= radius_m:
        return np.ones(len(points_c), dtype=np.float32)
    q = points_c - projector_c
    qn = np.maximum(np.sqrt(np.einsum("ij,ij->i", q, q)), 1e-12)
    cos_t = np.einsum("ij,j->i", q, cc) / (qn * ccn)
    ang = np.arcsin(radius_m / ccn) - np.arccos(np.clip(cos_t, -1.0, 1.0))
    s = ang * qn * focal_px / np.maximum(points_c[:, 2], 1e-9)
    out = np.clip(0.5 + s, 0.0, 1.0)
    out[qn <= ccn] = 0.0
    return out.astype(np.float32)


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
    far_m = float(initial.distance_m if isinstance(initial, Plane)
                  else np.linalg.norm(initial.center_m))
    if far_m > DISTANCE_M[1]:
        what = "distance_m" if isinstance(initial, Plane) else "center_m"
        raise RefineError(
            f"the initial {initial.kind} is not in view: its {what} is {far_m:g} m from the "
            f"camera, beyond the {DISTANCE_M[1]:g} m a structured-light camera can see"
        )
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
    if isinstance(initial, Sphere) and np.linalg.norm(initial.center_m) <= initial.radius_m:
        raise RefineError("the initial sphere contains the camera (its centre is "
                          f"{np.linalg.norm(initial.center_m):g} m away, its radius "
                          f"{initial.radius_m:g} m): expected a sphere in front of the camera")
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
    # only the rectangle of the image that can see it
    y0, y1, x0, x1 = _image_rect(cam, primitive, _SIZE_AUTO_MARGIN_PX + 2)
    seen = np.zeros(cam.shape, dtype=np.uint8)
    if x1 > x0 and y1 > y0:
        tr = trace_rays(calibration, primitive, camera_rays(cam)[y0:y1, x0:x1].reshape(-1, 3),
                        gradient=False)
        seen[y0:y1, x0:x1] = tr.valid.reshape(y1 - y0, x1 - x0)
    return _dilate_disc(seen, (y0, y1, x0, x1), _SIZE_AUTO_MARGIN_PX)


def _edge_band(calibration: Calibration, primitive: Sphere | Cuboid, width_px: int
               ) -> np.ndarray:
    """``(H, W)`` bool: the pixels within ``width_px`` of the border of ``primitive``'s
    silhouette (its hit pixels), inside and outside."""
    cam = calibration.camera
    y0, y1, x0, x1 = _image_rect(cam, primitive, width_px + 2)
    band = np.zeros(cam.shape, dtype=bool)
    if y1 <= y0 or x1 <= x0:
        return band
    rays = camera_rays(cam)[y0:y1, x0:x1].reshape(-1, 3)
    hit = trace_rays(calibration, primitive, rays, gradient=False).hit.reshape(y1 - y0, x1 - x0)
    k = 2 * width_px + 1
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    sil = np.zeros((y1 - y0 + 2 * k, x1 - x0 + 2 * k), dtype=np.uint8)
    sil[k:-k, k:-k] = hit
    grown = cv2.dilate(sil, disc)
    shrunk = cv2.erode(sil, disc, borderValue=0)
    ring = (grown > 0) & ~(shrunk > 0)
    # back into the image (the padding holds the part outside the rectangle: none is hit)
    ys, xs = np.nonzero(ring)
    ys, xs = ys - k + y0, xs - k + x0
    keep = (ys >= 0) & (ys < cam.height) & (xs >= 0) & (xs < cam.width)
    band[ys[keep], xs[keep]] = True
    return band


def _image_rect(cam: CameraModel, primitive: Sphere | Cuboid, margin_px: int):
    """``(y0, y1, x0, x1)``: the image rectangle holding the primitive's projection (its
    bounding corners'), grown by ``margin_px`` and clipped (the whole image when a corner is
    not in front of the camera)."""
    corners = _bounding_corners(primitive)
    if not np.all(corners[:, 2] > 1e-6):
        return 0, cam.height, 0, cam.width
    uv = cam.project(corners)
    x0 = min(max(0, int(np.floor(uv[:, 0].min())) - margin_px), cam.width)
    y0 = min(max(0, int(np.floor(uv[:, 1].min())) - margin_px), cam.height)
    x1 = max(min(cam.width, int(np.ceil(uv[:, 0].max())) + margin_px + 1), x0)
    y1 = max(min(cam.height, int(np.ceil(uv[:, 1].max())) + margin_px + 1), y0)
    return y0, y1, x0, x1


def _dilate_disc(image: np.ndarray, rect: tuple[int, int, int, int], radius_px: int) -> np.ndarray:
    """``(H, W)`` bool: ``image`` (uint8, zero outside ``rect = (y0, y1, x0, x1)``) dilated
    by a disc of ``radius_px``, computed on ``rect`` grown by the radius only (the same as
    dilating the whole image: nothing outside reaches further)."""
    h, w = image.shape
    y0, y1, x0, x1 = rect
    out = np.zeros((h, w), dtype=bool)
    if y1 <= y0 or x1 <= x0:
        return out
    y0, x0 = max(0, y0 - radius_px), max(0, x0 - radius_px)
    y1, x1 = min(h, y1 + radius_px), min(w, x1 + radius_px)
    k = 2 * radius_px + 1
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    # outside the image the default border value never wins a dilation (as for the full image)
    out[y0:y1, x0:x1] = cv2.dilate(np.ascontiguousarray(image[y0:y1, x0:x1]), disc) > 0
    return out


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


class _Free:
    """A primitive's own step parameters (``core.render.primitive_step``) and prior."""

    def __init__(self, kind: str) -> None:
        self.sigma = _PRIOR_SIGMA[kind]

    @staticmethod
    def step(primitive: Primitive, delta: np.ndarray) -> Primitive:
        return primitive_step(primitive, delta)

    @staticmethod
    def prior_residual(primitive: Primitive, initial: Primitive) -> np.ndarray:
        return _prior_residual(primitive, initial)

    @staticmethod
    def fd_steps(primitive: Primitive, focal_px: float) -> np.ndarray:
        return _fd_steps(primitive, focal_px)

    @staticmethod
    def free_map(primitive: Primitive) -> None:
        return None  # the primitive's own step parameters


SPHERE_FD_STEP_PX = 0.125
"""Forward-difference steps of a sphere's scene levels, in pixels of image motion: a
one-sided difference puts the Gauss–Newton model's minimum about half a step on its side
where the cost curves at that scale; with half-pixel steps (the boxes') spheres ended
+0.3 mm in radius and +0.7 mm deep, with these −0.02 / +0.08 mm (7 rows of the sweep). The
anti-aliased view is smooth enough for them."""


class _SphereCone:
    """A sphere's step parameters in its scene levels: the centre's move ``δ[:3]`` with the
    radius scaled along (``r' = (r + δ[3]) |c'| / |c|``), so that moving the centre along the
    line of sight keeps the silhouette: the scene cost's long valley (centre depth against
    radius, which only the dots separate) lies along one parameter's axis instead of across
    two, where Levenberg–Marquardt's diagonal damping stalled. The prior as ``_Free``'s."""

    sigma = _PRIOR_SIGMA["sphere"]

    @staticmethod
    def step(sphere: Sphere, delta: np.ndarray) -> Sphere:
        c = sphere.center_m + np.asarray(delta[:3], dtype=np.float64)
        return Sphere(c, (sphere.radius_m + float(delta[3])) * float(np.linalg.norm(c))
                      / float(np.linalg.norm(sphere.center_m)))

    @staticmethod
    def prior_residual(sphere: Sphere, initial: Sphere) -> np.ndarray:
        return _prior_residual(sphere, initial)

    @staticmethod
    def fd_steps(sphere: Sphere, focal_px: float) -> np.ndarray:
        return _fd_steps(sphere, focal_px) * (SPHERE_FD_STEP_PX / 0.5)

    @staticmethod
    def free_map(sphere: Sphere) -> np.ndarray:
        """``(4, 4)`` ∂(centre, radius)/∂δ at δ = 0."""
        c = sphere.center_m
        m = np.eye(4)
        m[3, :3] = sphere.radius_m * c / float(c @ c)
        return m


class _SphereAcross:
    """``_SphereCone`` without its move along the line of sight: the centre moved across it
    (two directions ``e1, e2`` perpendicular to the line of sight at the level's start) and
    the radius (3 step parameters). For a coarse level whose blur leaves only the silhouette
    and the shadow, which say nothing about the centre's depth along the valley (a quarter-
    size level free in all four drove a sphere 28 mm deep)."""

    def __init__(self, start: Sphere) -> None:
        u = start.center_m / float(np.linalg.norm(start.center_m))
        e1 = np.cross(u, [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        self.basis = np.stack([e1, np.cross(u, e1)], axis=1)  # (3, 2)
        self.sigma = _PRIOR_SIGMA["sphere"][1:]

    def _full(self, delta: np.ndarray) -> np.ndarray:
        return np.r_[self.basis @ np.asarray(delta[:2], dtype=np.float64), delta[2]]

    def step(self, sphere: Sphere, delta: np.ndarray) -> Sphere:
        return _SphereCone.step(sphere, self._full(delta))

    def prior_residual(self, sphere: Sphere, initial: Sphere) -> np.ndarray:
        e = _prior_residual(sphere, initial)
        return np.r_[self.basis.T @ e[:3], e[3]]

    @staticmethod
    def fd_steps(sphere: Sphere, focal_px: float) -> np.ndarray:
        return _SphereCone.fd_steps(sphere, focal_px)[:3]

    def free_map(self, sphere: Sphere) -> np.ndarray:
        """``(4, 3)`` ∂(centre, radius)/∂δ at δ = 0."""
        full = np.zeros((4, 3))
        full[:3, :2] = self.basis
        full[3, 2] = 1.0
        return _SphereCone.free_map(sphere) @ full


SPHERE_SIGHT_STEP_M = 0.004
"""The first step (m) of a sphere scene level's search along the line of sight
(``_along_sight``): the detector's spheres start up to 5–6 mm deep."""


def _along_sight(lev: _Level, sphere: Sphere, cost: float | None = None,
                 step_m: float = SPHERE_SIGHT_STEP_M, max_evals: int = 8) -> tuple[Sphere, float]:
    """``(sphere, cost)``: ``sphere`` moved along its line of sight with its radius scaled
    (``_SphereCone``'s valley: the silhouette kept, only the dots and the shadow change) to
    the lowest cost of ``lev`` found by a 1-D search: a bracket ``0, ±step`` walked downhill,
    then the vertex of the parabola through the lowest three, then once more with the step
    halved — at most ``max_evals`` renders. Levenberg–Marquardt stalls along this valley
    (its cost changes by ~1e-3 per millimetre, its finite differences by less than the
    cost's roughness); a search on the cost itself does not."""
    unit = sphere.center_m / float(np.linalg.norm(sphere.center_m))
    seen: dict[float, float] = {}

    def cost_at(s: float) -> float:
        if s not in seen:
            try:
                seen[s] = lev.evaluate(_SphereCone.step(sphere, np.r_[s * unit, 0.0]),
                                       jacobian=False).cost
            except (_TooFewPixels, ValueError):
                seen[s] = np.inf
        return seen[s]

    if cost is not None:
        seen[0.0] = cost
    best = 0.0
    h = step_m
    for _round in range(2):
        while len(seen) < max_evals:
            fm, f0, fp = cost_at(best - h), cost_at(best), cost_at(best + h)
            if f0 <= fm and f0 <= fp:
                curv = fm - 2.0 * f0 + fp
                if curv > 0:
                    v = best + 0.5 * h * (fm - fp) / curv
                    if cost_at(v) < f0:
                        best = v
                break
            best = best - h if fm < fp else best + h  # walk downhill
        h *= 0.5
        if len(seen) >= max_evals:
            break
    best = min(seen, key=seen.get)
    if best == 0.0:
        return sphere, cost_at(0.0)
    return _SphereCone.step(sphere, np.r_[best * unit, 0.0]), seen[best]


SPHERE_SCENE_REL_TOL = 1e-4
"""A sphere's scene level stops when an accepted step lowers its cost by less than this
(relative; below the boxes' ``SCENE_REL_TOL``: the sphere's cost has more pixels of dots that
its parameters do not move). 1e-5 gave the same results on the basin and 7 sweep rows but
ended most sharp levels at their iteration limit (``max_iterations``, which
``core.trust.result_checks`` refuses above the calibration's reference cost)."""
SPHERE_MAX_MOVE_M = 0.015
"""A sphere refined before its background whose centre ends farther than this from its start
is returned as it started, with ``stop_reason`` ``moved_too_far``: 1.5 × the realistic error
of a start from depth (issue 11: centre ±10 mm; the detector's are 4–6 mm). On the sweep's
row with the camera intrinsics 0.3 % / 1 px off the projector calibration, the sharp level's
search along the line of sight went 16–29 mm deep (the dots' disparity under a wrong
calibration), a radius 2.3 mm and a centre 22 mm off."""
SPHERE_ACROSS_BLUR_PX = 3.0
"""A sphere's scene level whose blur (``hypot`` of its two) is at least this moves the sphere
across its line of sight only (``_SphereAcross``): the dots are blurred away there."""

FOCAL_PRIOR_REL = 0.01
"""With ``refine_projector_f``: the prior's spread of the projector focal length, relative
(1 %, against wavelength drifts of about 3e-4 per K: it only keeps the step finite)."""


@dataclass(frozen=True)
class _WithFocal:
    """A plane refined together with the projector's focal length ``f`` (pattern pixels)."""

    primitive: Plane
    f: float
    kind = "plane"


def _unwrap(primitive) -> Primitive:
    return primitive.primitive if isinstance(primitive, _WithFocal) else primitive


class _FreeFocal:
    """A plane's step parameters (``p = n d``) and the projector focal length (pixels)."""

    def __init__(self, f0: float) -> None:
        self.sigma = np.append(_PRIOR_SIGMA["plane"], FOCAL_PRIOR_REL * f0)

    @staticmethod
    def step(p: _WithFocal, delta: np.ndarray) -> _WithFocal:
        return _WithFocal(primitive_step(p.primitive, delta[:3]), p.f + float(delta[3]))

    def prior_residual(self, p: _WithFocal, initial: _WithFocal) -> np.ndarray:
        return np.append(_prior_residual(p.primitive, initial.primitive),
                         (p.f - initial.f) / self.sigma[3])

    @staticmethod
    def fd_steps(p: _WithFocal, focal_px: float) -> np.ndarray:
        # a dot half a focal length from the principal point moves by about half a pixel
        return np.append(_fd_steps(p.primitive, focal_px), p.f / focal_px)

    @staticmethod
    def free_map(p: _WithFocal) -> None:
        return None


def _focal_jacobian(tr) -> np.ndarray:
    """``dV/df`` ``(N,)`` of the projector focal length (the last row of
    ``core.render.projector_jacobian``), 0 where invalid."""
    z = np.where(tr.valid, tr.zp, 1.0)
    return np.where(tr.valid, (tr.grad_u * tr.xp + tr.grad_v * tr.yp) / z, 0.0)


class _OnFloor:
    """A cuboid standing on a plane (the floor): its height axis is the floor's normal
    towards the camera (``up = −n``) and its bottom face lies in the floor.

    Step parameters (6): ``(δl, δw, δh, δψ, δa, δb)`` — the sizes, the yaw about ``up``
    (radians, on the left) and the foot's move along the floor's in-plane basis ``e1, e2``;
    a change of height keeps the bottom on the floor (the centre moves by ``δh / 2`` up).
    The top plane then fixes the height against the floor, which the free 9-parameter
    cuboid could trade against its centre.
    """

    sigma = np.array([0.01] * 3 + [np.deg2rad(3.0)] + [0.01] * 2)

    def __init__(self, floor: Plane) -> None:
        self.floor = floor
        self.up = -floor.normal
        helper = np.array([1.0, 0.0, 0.0]) if abs(self.up[0]) < 0.9 else np.array([0, 1.0, 0])
        e1 = helper - (helper @ self.up) * self.up
        self.e1 = e1 / np.linalg.norm(e1)
        self.e2 = np.cross(self.up, self.e1)

    def canonical(self, box: Cuboid) -> Cuboid:
        """``box`` stood on the floor: the axis nearest the floor's normal becomes the height
        (third column, ``up``), the first remaining axis is projected into the floor, the
        top face stays where it was and the bottom moves into the floor."""
        rot = box.rotation
        k = int(np.argmax(np.abs(self.up @ rot)))
        others = [j for j in range(3) if j != k]
        a1 = rot[:, others[0]] - (rot[:, others[0]] @ self.up) * self.up
        a1 /= np.linalg.norm(a1)
        a2 = np.cross(self.up, a1)
        top = float(self.up @ box.center_m) + 0.5 * float(box.size_m[k])  # height of the top
        floor_up = -self.floor.distance_m  # up·x on the floor (n·x = d)
        height = top - floor_up
        if height <= 0:
            raise RefineError("the initial cuboid's top is not above the floor plane")
        foot = box.center_m - (float(self.up @ box.center_m) - floor_up) * self.up
        size = [box.size_m[others[0]], box.size_m[others[1]], height]
        return Cuboid(foot + 0.5 * height * self.up, np.stack([a1, a2, self.up], axis=1), size)

    def step(self, box: Cuboid, delta: np.ndarray) -> Cuboid:
        delta = np.asarray(delta, dtype=np.float64)
        rotation = rotvec_to_matrix(delta[3] * self.up) @ box.rotation
        center = (box.center_m + delta[4] * self.e1 + delta[5] * self.e2
                  + 0.5 * delta[2] * self.up)
        return Cuboid(center, rotation, box.size_m + delta[0:3])

    @staticmethod
    def fd_steps(box: Cuboid, focal_px: float) -> np.ndarray:
        """Forward-difference steps that move the box's edges by about half a pixel."""
        h = 0.5 * max(float(box.center_m[2]), 0.1) / focal_px
        return np.array([h, h, h, h / (0.5 * float(np.max(box.size_m[:2]))), h, h])

    def prior_residual(self, box: Cuboid, initial: Cuboid) -> np.ndarray:
        yaw = float(matrix_to_rotvec(box.rotation @ initial.rotation.T) @ self.up)
        dc = box.center_m - initial.center_m
        diff = np.array([*(box.size_m - initial.size_m), yaw, dc @ self.e1, dc @ self.e2])
        return diff / self.sigma

    def free_map(self, box: Cuboid) -> np.ndarray:
        """``(9, 6)``: these step parameters in those of ``primitive_step`` (to first order)."""
        m = np.zeros((9, 6))
        m[0:3, 0:3] = np.eye(3)
        m[3:6, 3] = self.up
        m[6:9, 2] = 0.5 * self.up
        m[6:9, 4] = self.e1
        m[6:9, 5] = self.e2
        return m


class _OnFloorSubset:
    """Some of ``_OnFloor``'s step parameters (``_KEEP``), the others held."""

    _KEEP: np.ndarray

    def __init__(self, on_floor: _OnFloor) -> None:
        self.on_floor = on_floor
        self.sigma = on_floor.sigma[self._KEEP]

    def _full(self, delta: np.ndarray) -> np.ndarray:
        full = np.zeros(6)
        full[self._KEEP] = delta
        return full

    def step(self, box: Cuboid, delta: np.ndarray) -> Cuboid:
        return self.on_floor.step(box, self._full(np.asarray(delta, dtype=np.float64)))

    def prior_residual(self, box: Cuboid, initial: Cuboid) -> np.ndarray:
        return self.on_floor.prior_residual(box, initial)[self._KEEP]

    def fd_steps(self, box: Cuboid, focal_px: float) -> np.ndarray:
        return self.on_floor.fd_steps(box, focal_px)[self._KEEP]

    def free_map(self, box: Cuboid) -> np.ndarray:
        """``(9, k)``: these step parameters in those of ``primitive_step``."""
        return self.on_floor.free_map(box)[:, self._KEEP]


class _Footprint(_OnFloorSubset):
    """A standing box's footprint on its floor: ``_OnFloor``'s step parameters without the
    height (``(δl, δw, δψ, δa, δb)``). A scene level moves the edges; the height stays where
    the faces' dots put it (on an oblique box the scene cost traded it against the side
    faces' shading: 0.1 → 2.1 mm on the fixture box)."""

    _KEEP = np.array([0, 1, 3, 4, 5])


class _Height(_OnFloorSubset):
    """A standing box's height alone (``(δh,)``): a face level after the scene levels
    measures it again from the faces' dots on the footprint they found (the first face
    level measured it on the starting footprint: a start 20 mm off in its extent left the
    height 2–4 mm off, on pixels that were not the faces)."""

    _KEEP = np.array([2])


_Parametrisation = _Free | _OnFloor | _FreeFocal | _Footprint | _Height


class _Trace:
    """The cost after each accepted step (``costs``) and the caller's ``on_iterate`` hook."""

    def __init__(self, on_iterate: Callable[[Primitive, float], None] | None = None) -> None:
        self.costs: list[float] = []
        self._hook = on_iterate

    def record(self, ev: _Eval) -> None:
        self.costs.append(ev.cost)
        if self._hook is not None:
            self._hook(_unwrap(ev.primitive), ev.cost)


def _lm(evaluate, start: _Eval, max_iterations: int, history: _Trace,
        initial: Primitive, rel_tol: float = 1e-4, refresh=None,
        param: _Parametrisation | None = None, complete=None) -> tuple[_Eval, int, str]:
    """Levenberg–Marquardt on ``Σ r² + w |(θ − θ0)/σ|²`` (``w``: the starting per-pixel cost,
    ``θ0`` = ``initial``); ``evaluate(primitive, current)`` gives cost, ``JᵀJ`` and ``Jᵀr``.

    With ``refresh(primitive)`` (a finite-difference Jacobian), candidates are evaluated
    with the current Jacobian (a chord step) and the Jacobian is refreshed every second
    accepted step, and once more before giving up. ``param`` replaces the primitive's own
    step parameters and prior (default ``_Free``). With ``complete(ev)`` candidates are
    evaluated without Jacobian and ``complete`` adds it to the accepted one."""
    param = _Free(initial.kind) if param is None else param
    cur = start
    lam = 1e-3
    iterations = 0
    reason = "max_iterations"
    w = start.cost
    inv_sigma = 1.0 / param.sigma
    n0 = start.n
    stale = 0

    def objective(ev: _Eval) -> float:
        e = param.prior_residual(ev.primitive, initial)
        return ev.cost + w * float(e @ e) / n0

    f_cur = objective(cur)
    while iterations < max_iterations:
        iterations += 1
        e = param.prior_residual(cur.primitive, initial)
        a = cur.normal + np.diag(w * inv_sigma**2)
        g = cur.gradient - w * e * inv_sigma
        d = np.maximum(np.diag(a), 1e-12 * max(float(np.max(np.diag(a))), 1e-30))
        accepted = None
        rejected = None  # the last step that did not decrease the objective
        for _try in range(_LM_TRIES):
            try:
                delta = np.linalg.solve(a + lam * np.diag(d), g)
                if rejected is not None and (np.linalg.norm(delta - rejected)
                                             <= _LM_SAME_STEP * np.linalg.norm(delta)):
                    lam *= 4.0  # (nearly) the step just rejected: damp more without a render
                    continue
                cand = evaluate(param.step(cur.primitive, delta), cur)
            except (ValueError, np.linalg.LinAlgError, _TooFewPixels):
                lam *= 10.0
                continue
            f_cand = objective(cand)
            if f_cand < f_cur:
                accepted = cand
                lam = max(lam / 3.0, 1e-7)
                break
            rejected = delta
            lam *= 4.0
        if accepted is None:
            if refresh is not None and stale:
                cur, stale = refresh(cur.primitive), 0  # the same point, a fresh Jacobian
                lam = 1e-3
                continue
            reason = "no_decrease"
            break
        decrease = (f_cur - f_cand) / max(f_cur, 1e-30)
        if complete is not None and decrease >= rel_tol and iterations < max_iterations:
            accepted = complete(accepted)  # the Jacobian only where the next step starts
        cur, f_cur = accepted, f_cand
        history.record(cur)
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
                      history: _Trace, line_search: bool = False) -> tuple[_Eval, int, str]:
    """The paper's gradient descent on ``level``'s cost, in scaled parameters (1 mm, 1 mrad).

    Each iteration renders two views per parameter (central differences, ±0.5 scaled
    units) and one at the updated parameters — the paper's nine views per iteration for
    four parameters — and stops when the cost changes by less than ``tolerance``. The step
    is ``−η ∇e`` with ``η`` fixed at the first iteration so that the first step moves the
    steepest parameter by 1 mm (1 mrad): the paper states no step size, and its one view
    per update leaves no room for a search. Every step is taken, as in plain gradient
    descent. ``line_search``: instead, ``η`` starts at twice the last accepted value and is
    halved until the Armijo condition holds (at most 10 halvings; stop when none does) — a
    stronger baseline of ours, not the paper's."""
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
        if not line_search:
            alpha = 1.0 / gmax if alpha is None else alpha
            accepted = cost_at(z - alpha * grad)
            if accepted is None:
                reason = "left_view"  # the step took the primitive out of the image
                break
        else:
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
        history.record(cur)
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


ON_FLOOR_LEVELS: tuple[tuple[float, float, float, int], ...] = ((1.0, 1.0, 0.0, 8),
                                                                (0.5, 1.0, 2.0, 8),
                                                                (1.0, 1.0, 1.0, 8),
                                                                (1.0, 0.5, 0.5, 12),
                                                                (1.0, 1.0, 0.0, 8))
"""A cuboid standing on its ``background`` plane (the floor): ``(scale, pattern blur σ, image
blur σ, iterations)`` of its levels — the faces with the analytic Jacobian (the box's six
on-floor parameters, each face normalised and eroded apart: pose and height from the dots on
the faces), then the scene cost (the box, the floor and the box's projector shadow rendered
and blurred together over a fixed band around the box's edges, forward differences): the
edges, where the extent is measured, count on both sides. The scene cost runs coarse (half
size, 2 px: a detection 2 cm off is still in its basin), wide (1 px on both images), then
sharp (0.5 px; the PSF on top in the virtual view): with 1 px the dots near an edge are
blurred away and the cost's minimum along a box's length lay 3 mm short of the truth, its
depth a quarter of that at 0.5 px (an overhead 32.4 cm box, simulator); the sharp level
alone has a narrow basin when the calibration carries no PSF (a self-rendered box stopped
7 mm long). A coarser level first (quarter size, 4 px) widened the basin benchmark's
(success at half the realistic start error 38 → 62 %) but shrank a tall station box by
20 mm that the finer levels did not give back: not used. Last, a face level again for the
height alone (``_Height``) on the footprint found: the first one measured it on the
starting footprint."""
ON_FLOOR_REL_TOL = 3e-3
FACE_MARGIN_PX = 3
"""The faces level of a box on its floor compares the faces' pixels at its start eroded by
this much more than ``erode_px`` (``_Level.fix_support``), a set that does not follow the
estimate: eroded at the current estimate, a 35 × 24 × 15 cm box at 2.1 m had the cost's
minimum 10 mm below its true height, and the refinement stopped there."""
SCENE_REL_TOL = 3e-4
"""A scene level stops when an accepted step lowers its cost by less than this (relative):
its cost is mostly the frame's noise, so an edge still moving 0.3 mm a step lowers it by
only a few 1e-3."""
GAIN_WINDOW = 21
"""Window (px) of the per-region brightness gains of a scene level's virtual view."""
SHADOW_LABEL = 8
"""A scene level's label of the surfaces the projector does not light (faces are 2…7)."""
SPHERE_SCENE = True
"""Spheres with a background are refined by ``SPHERE_SCENE_LEVELS`` (their image-blurred
levels on the anti-aliased scene cost, ``_Level._render_sphere_scene``); False: the
silhouette levels of the second session (``SILHOUETTE_LEVELS["sphere"]``)."""
SPHERE_SHADING = True
"""The sphere's view in its scene levels carries Lambertian shading (the cosine of the
projector's incidence): without it the limb, where the simulator's irradiance falls to 0,
looked darker than the model and the sphere came out small and close (README, *Decisions*)."""
SPHERE_SCENE_LEVELS: tuple[tuple[float, float, float, int], ...] = ((0.5, 3.0, 2.0, 6),
                                                                    (1.0, 0.5, 0.5, 10))
"""A sphere before its background: ``(scale, blur σ, image blur σ, iterations)``, both blurs
applied in image space (``hypot`` of the two, on the observed image and on the rendered
view; the pattern keeps only the resampling's blur), the view blurred by the PSF on top.
Both levels compare the scene (sphere, wall, the sphere's projector shadow, anti-aliased
limb and shadow edge, Lambertian shading, per-region gains) over the fixed region (the
initial silhouette grown by 16 px). Wide (half size, 3.6 px): the dots are blurred away
and the silhouette and shadow move the centre across the line of sight and the radius
(``_SphereAcross``: with the dots gone nothing fixes the depth along the valley); sharp
(full size, 0.7 px): all four (``_SphereCone``), after and before a search along the line
of sight (``_along_sight``). Measured on 7 rows of the robustness sweep and the basin's
sphere frames (README, the refiner's *Decisions*)."""
SCENE_SUPERSAMPLE = 3
"""A scene level renders each pixel that a region border crosses (the primitive's outline,
its shadow's, a face's) with k × k rays and averages them (``_Level._antialias``): the
pixel holds each side in proportion to its area, as a camera pixel does. With one ray per
pixel the cost was a staircase in the edges' positions — along a box's length at 0.05 mm
steps it jumped by up to 0.5 % — and the footprint's steps stopped a millimetre short.
Cuboids only: a sphere's scene levels take the limb's and the shadow edge's coverage
of each pixel analytically (``_Level._render_sphere_scene``). An odd k's middle ray is the
pixel's own; the others and the floor's trace along them are kept per pixel for the level
(``_Level._sub_rays``). Measured and not taken (README, scene levels): the edge pixels by
their 4-neighbours (the sharp level's cost rougher: largest jump 0.28 % instead of 0.15 %),
k = 2 on every level (0.34 %, as many local minima as one ray per pixel) or on the coarse
level (the basin benchmark's box success at a quarter of the start error 92 → 50 %)."""
SCENE_SUPERSAMPLE_WIDE = 2
"""The k of the box's wide scene level (full size, an image blur of 1 px or more; at most
``SCENE_SUPERSAMPLE``): 2 × 2 rays per edge pixel. Its 1 px blur hides the coarser coverage
steps, and the sharp level after it (k = 3) takes the edges to the minimum. With 2 instead
of 3: the basin benchmark's box success 92/50/0/0 % (yaw aside 100/67/8/0) instead of
92/50/0/0 (92/67/8/0); at 24 runs per size 92/58/12/0 (100/71/12/0) instead of 92/62/4/0
(92/75/8/0) — within its noise; 10 station boxes (6 overhead, 4 oblique) no worse (worst
dimension medians 2.5 / 1.0 mm instead of 2.5 / 1.6); a box refinement 0.88× the CPU (same
process, 6 station boxes, 8 % fewer renders). The price: the wide level's cost along a
box's length is rougher (largest jump between 0.05 mm steps 0.25 % instead of 0.16 %; one
ray per pixel 0.53 %)."""
SCENE_BAND_PX = 16
"""A box's scene level compares the pixels within this of its starting silhouette's border
(inside and out): the edges, where its extent is measured (the faces' insides gave the
pose and height on the level before)."""
_STANDS_ON_ANGLE = np.deg2rad(10.0)
"""A cuboid stands on its background plane when an axis is within this of the plane's normal…"""
_STANDS_ON_GAP = 0.25
"""…and its bottom face is within this fraction of its height (plus 1 cm) of the plane."""
_FLOOR_RING_PX = (12, 80)
"""The floor is refined on the pixels from 12 to 80 px around the initial cuboid's silhouette
and its projector shadow (clear of the box's edges, near enough to be the box's floor)."""
_FLOOR_MIN_PIXELS = 2000
FLOOR_LEVELS = ((0.25, 4.0, 8), (0.5, 1.0, 6))
"""The floor's levels (``FAST_LEVELS`` without the full-resolution one)."""


def _stands_on(box: Cuboid, plane: Plane) -> bool:
    """Whether ``box`` stands on ``plane``: an axis along its normal, the bottom in it."""
    cosines = np.abs(plane.normal @ box.rotation)
    k = int(np.argmax(cosines))
    if cosines[k] < np.cos(_STANDS_ON_ANGLE):
        return False
    half = 0.5 * float(box.size_m[k]) * cosines[k]
    gap = plane.distance_m - (float(plane.normal @ box.center_m) + half)
    return abs(gap) <= _STANDS_ON_GAP * float(box.size_m[k]) + 0.01


def _floor_ring(calibration: Calibration, box: Cuboid, floor: Plane) -> np.ndarray:
    """``(H, W)`` bool: floor pixels around ``box`` clear of it and of its projector shadow.

    The box and its shadow lie inside the convex hull of the box's corners and of their
    shadows on the floor (the points where the projector's rays through the corners meet
    it), projected into the image; the ring is the pixels from ``_FLOOR_RING_PX[0]`` to
    ``[1]`` away from that hull, where the floor is seen lit."""
    cam = calibration.camera
    near, far = _FLOOR_RING_PX
    corners = box.corners()
    p = calibration.projector_center_c
    toward = corners - p
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (floor.distance_m - floor.normal @ p) / (toward @ floor.normal)
    if np.any(corners[:, 2] <= 1e-6) or not np.all(np.isfinite(s) & (s > 0)):
        return np.zeros(cam.shape, dtype=bool)  # the hull is not a bounded image polygon
    pts = np.concatenate([corners, p + s[:, None] * toward])
    if np.any(pts[:, 2] <= 1e-6):
        return np.zeros(cam.shape, dtype=bool)
    uv = cam.project(pts)
    covered = np.zeros(cam.shape, dtype=np.uint8)
    hull = cv2.convexHull(np.round(uv).astype(np.int32))
    cv2.fillConvexPoly(covered, hull, 1)
    dist = cv2.distanceTransform(1 - covered, cv2.DIST_L2, 3)
    ring = (dist > near) & (dist <= far)
    idx = np.flatnonzero(ring)
    if len(idx) == 0:
        return ring
    rays = camera_rays(cam).reshape(-1, 3)[idx]  # the ring's pixels only
    ring.reshape(-1)[idx] = trace_rays(calibration, floor, rays, gradient=False).valid
    return ring


def _refine_floor(ir: np.ndarray, calibration: Calibration, box: Cuboid, floor: Plane,
                  window: int, erode_px: int, free_focal: bool = False) -> Plane | _WithFocal:
    """The floor under ``box`` refined as a plane on the ring of ``_floor_ring`` (``floor``
    as given when the ring is too small); with ``free_focal`` together with the projector
    focal length (a ``_WithFocal``)."""
    ring = _floor_ring(calibration, box, floor)
    if int(np.count_nonzero(ring)) < _FLOOR_MIN_PIXELS:
        return floor
    start = _WithFocal(floor, calibration.projector.f) if free_focal else floor
    try:
        return _plane_levels(ir, calibration, start, ring, FLOOR_LEVELS, window, erode_px)
    except RefineError:
        return floor


def _plane_levels(ir: np.ndarray, calibration: Calibration, plane: Plane | _WithFocal,
                  region: np.ndarray, levels: tuple, window: int, erode_px: int
                  ) -> Plane | _WithFocal:
    """``refine(ir, calibration, plane, region, "fast", levels=levels, ...).refined`` without
    the full-resolution reference costs it reports (the floor under a box needs only the
    plane): the same levels and LM steps, so the same plane. ``ir`` float32 ``(H, W)``,
    ``levels`` ``(scale, blur σ px, iterations)``; a ``_WithFocal`` plane is refined with the
    projector focal length. Raises ``RefineError`` when it diverges."""
    current = plane
    param = _FreeFocal(plane.f) if isinstance(plane, _WithFocal) else None
    history = _Trace()  # the floor's steps are not the caller's primitive's: no hook
    for scale, sigma, max_it in levels:
        try:
            lev = _Level(calibration, ir, region, scale, sigma, window, erode_px, MIN_PIXELS)

            def evaluate(p, at, lev=lev):
                return lev.evaluate(p, jacobian=False, keep=True)

            def complete(e, lev=lev):
                return lev.evaluate(e.primitive, jacobian=True)

            ev = complete(_Eval(current, 0.0, 0))
        except _TooFewPixels:
            continue  # too small at this scale: start finer
        ev, _, _ = _lm(evaluate, ev, max_it, history, current, complete=complete, rel_tol=1e-4,
                       param=param)
        current = ev.primitive
    if not np.all(np.isfinite(_unwrap(current).to_params())):
        raise RefineError("the refinement of the plane diverged")
    return current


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
    on_iterate: Callable[[Primitive, float], None] | None = None,
    paper_line_search: bool = False,
    refine_projector_f: bool = False,
) -> RefineResult:
    """Refine ``initial`` so that its virtual view matches the IR image.

    ``ir`` ``(H, W)`` raw IR intensities (any real dtype) of the calibration's
    camera; ``mask`` ``(H, W)`` non-zero = the primitive's pixels (default: all
    valid pixels; for spheres and cuboids the initial silhouette grown by 16 px);
    ``method`` ``"fast"`` or ``"paper"``; ``window`` the normalisation window
    (odd, pixels); ``erode_px`` the erosion of the mask's border; for
    ``paper``, ``max_iterations`` (default 60) and ``tolerance`` (1e-5) of the
    stopping rule, and ``paper_line_search`` (an Armijo step search instead of the
    paper's fixed step); for ``fast``, ``levels`` (default ``FAST_LEVELS``, without its
    full-resolution level for regions above ``FULL_RES_MAX_PIXELS``; with a
    ``background`` ``SILHOUETTE_LEVELS``). ``background``: a fixed plane seen where
    the primitive is not (the wall behind a sphere, the floor under a box), rendered
    with the primitive's projector shadow so that the silhouette counts (``fast``
    only: ``paper`` keeps the paper's cost of the primitive alone). It is used as
    given (refining it first on the pixels around the primitive made spheres and
    boxes worse: the primitive's projector shadow on it pulls the plane) — except
    under a cuboid standing on it (an axis within 10° of its normal, the bottom in
    it): then it is refined on a ring clear of the box and its shadow, and the box is
    refined standing on it (``ON_FLOOR_LEVELS``, 6 parameters; the refined rotation's
    third column is the height axis, ``−normal``).

    ``refine_projector_f`` (``fast``; planes without a background, or cuboids standing on
    their background): refine the projector's focal length too — a laser whose wavelength
    drifted since the calibration projects a pattern scaled by ``1 + dλ/λ``, which looks
    like a tilt of a plane; the scale is identifiable from the dots' vertical motion. A
    plane is refined jointly with it; under a box it is refined with the floor (on its
    ring) and the box is then refined with it. The result's ``projector_f`` is the refined
    value, and ``cost_final`` is computed with it.

    ``on_iterate(primitive, cost)``, if given, is called after every accepted step with
    the new estimate and its cost on the current level (levels differ in scale and blur,
    so their costs do not compare; ``cost_final`` is the full-resolution one): for
    progress reports, and for measuring how the accuracy grows with time
    (``benchmarks/refine.py``). It should return quickly: its time counts in
    ``elapsed_s``.

    The result carries its uncertainty (``RefineResult.uncertainty``, ``.sigma``): the
    covariance at the result from the last level's Jacobian and residual
    (``core.uncertainty``; a standing box's height from its face level), one Jacobian more.

    Raises ``RefineError`` (a ``ValueError``) for an image whose size differs
    from the calibration's, an empty or tiny mask, a primitive not in view or
    behind the camera, non-finite input, or an unknown method.
    """
    started = time.perf_counter()
    keep_freed_memory()
    ir, mask = _check_inputs(ir, calibration, initial, mask, method)
    if mask is not None and (n := int(np.count_nonzero(mask))) < MIN_PIXELS:
        raise RefineError(f"the mask leaves only {n} valid pixels of the {initial.kind} (it "
                          f"has {n} pixels); at least {MIN_PIXELS} are needed")
    if window < 1 or window % 2 == 0:
        raise RefineError(f"window must be a positive odd number of pixels, got {window}")
    if erode_px < 0:
        raise RefineError(f"erode_px must be >= 0, got {erode_px}")
    region = mask if mask is not None else _auto_region(calibration, initial)
    if background is not None and not isinstance(background, Plane):
        raise RefineError(f"background must be a Plane, got {type(background).__name__}")
    if refine_projector_f and not (
            method == "fast" and ((isinstance(initial, Plane) and background is None)
                                  or (isinstance(initial, Cuboid) and background is not None
                                      and isinstance(background, Plane)
                                      and _stands_on(initial, background)))):
        raise RefineError("refine_projector_f is for planes refined with method 'fast' and "
                          "no background, or cuboids standing on their background plane")
    levels_default = levels is None
    if levels is None:
        large = int(np.count_nonzero(region)) > FULL_RES_MAX_PIXELS
        if background is not None:
            levels = (SPHERE_SCENE_LEVELS if SPHERE_SCENE and isinstance(initial, Sphere)
                      else SILHOUETTE_LEVELS["cuboid" if initial.kind == "cuboid" else "sphere"])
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
    history = _Trace(on_iterate)
    level_log: list[dict] = []
    iterations = 0
    projector_f = None  # refined with refine_projector_f: on the plane, or under a box
    if method == "paper":
        final, iterations, reason = _gradient_descent(
            ref, start, PAPER_MAX_ITERATIONS if max_iterations is None else max_iterations,
            tolerance, history, line_search=paper_line_search)
        level_log.append({"scale": 1.0, "sigma_px": 0.0, "image_sigma_px": 0.0,
                          "iterations": iterations, "cost": final.cost, "stop_reason": reason,
                          "step": "armijo" if paper_line_search else "fixed"})
    else:
        current = start.primitive
        final, final_is_reference = start, True
        reason = "max_iterations"
        param: _Parametrisation | None = None
        if refine_projector_f and isinstance(initial, Plane):
            param = _FreeFocal(calibration.projector.f)
            current = _WithFocal(initial, calibration.projector.f)
        if isinstance(initial, Cuboid) and background is not None and _stands_on(initial,
                                                                                 background):
            background = _refine_floor(ir, calibration, initial, background, window, erode_px,
                                       free_focal=refine_projector_f)
            if isinstance(background, _WithFocal):
                # the focal length found on the floor serves the box, and the final cost
                projector_f, background = background.f, background.primitive
                calibration = replace(calibration,
                                      projector=replace(calibration.projector, f=projector_f))
                ref = _Level(calibration, ir, region, 1.0, 0.0, window, erode_px, MIN_PIXELS)
            param = _OnFloor(background)
            current = param.canonical(initial)
            levels = ON_FLOOR_LEVELS if levels_default else levels
        # the start as the levels see it; the last level that moved more than the height
        first, last_level = current, None
        ran: list = []  # (level, parametrisation) of every level run: for the uncertainty
        for scale, sigma, image_sigma, max_it in levels:
            scene = on_floor = False
            try:
                if (scale, sigma, image_sigma) == (1.0, 0.0, 0.0) and background is None:
                    lev = ref
                    ev = start if current is initial else ref.evaluate(current, True)
                else:
                    lev_background = background
                    on_floor = isinstance(param, _OnFloor)
                    if on_floor and image_sigma == 0:
                        # faces only, each normalised and eroded apart: the floor (fixed, its
                        # own region) adds nothing
                        lev_background = None
                    # a box on its floor with an image blur: the scene cost over the fixed
                    # region (edges and silhouette count, on both sides). Spheres and free
                    # cuboids keep the silhouette cost of the valid pixels: on spheres the
                    # scene cost was not yet better (README, refiner's known gaps)
                    scene = image_sigma > 0 and (on_floor or (
                        SPHERE_SCENE and isinstance(initial, Sphere)
                        and lev_background is not None))
                    lev_region = region
                    if scene and on_floor:  # the edges' band: where the extent is measured
                        lev_region = region & _edge_band(calibration, current, SCENE_BAND_PX)
                    lev_sigma, lev_image_sigma = sigma, image_sigma
                    if scene and not on_floor:
                        # a sphere: the level's whole blur in image space (its edges blurred
                        # as much as its dots; the pattern keeps only the resampling's)
                        lev_sigma, lev_image_sigma = 0.0, float(np.hypot(sigma, image_sigma))
                    lev = _Level(calibration, ir, lev_region, scale, lev_sigma, window, erode_px,
                                 MIN_PIXELS, lev_background, lev_image_sigma,
                                 per_face=on_floor,
                                 gain_window=GAIN_WINDOW if on_floor else 0, scene=scene,
                                 psf_sigma_px=calibration.psf_sigma_px,
                                 supersample=SCENE_SUPERSAMPLE_WIDE if (
                                     scene and on_floor and scale == 1.0
                                     and image_sigma >= 1.0) else None)
                    if on_floor and not scene:  # the faces' pixels fixed at the level's start
                        lev.fix_support(current, FACE_MARGIN_PX)
                    ev = None
                refresh = complete = None
                if on_floor:
                    lparam = (_Footprint(param) if scene else _Height(param) if any(
                        isinstance(p, _Footprint) for _, p in ran) else param)
                elif scene and isinstance(current, Sphere):
                    lparam = (_SphereAcross(current)
                              if np.hypot(sigma, image_sigma) >= SPHERE_ACROSS_BLUR_PX
                              else _SphereCone())
                else:
                    lparam = param
                if isinstance(lparam, _SphereCone):  # first along the valley LM stalls in
                    current, _ = _along_sight(lev, current, step_m=SPHERE_SIGHT_STEP_M * scale**2)
                if image_sigma > 0:
                    prm = _Free(current.kind) if lparam is None else lparam
                    refresh = partial(lev.evaluate_fd, steps=prm.fd_steps(current, lev.camera.fx),
                                      step=prm.step)

                    def evaluate(p, at, lev=lev):
                        return lev.evaluate_chord(p, at.jac)

                    ev = refresh(current)
                else:

                    def evaluate(p, at, lev=lev):
                        return lev.evaluate(p, jacobian=False, keep=True)

                    def complete(e, lev=lev, lparam=lparam):
                        return lev.evaluate(e.primitive, jacobian=True, param=lparam)

                    ev = complete(_Eval(current, 0.0, 0)) if ev is None else ev
            except _TooFewPixels:
                continue  # too small at this scale: start finer
            ev, it, reason = _lm(evaluate, ev, max_it, history, current, refresh=refresh,
                                 param=lparam, complete=None if refresh else complete,
                                 rel_tol=(SPHERE_SCENE_REL_TOL
                                          if isinstance(lparam, _SphereCone | _SphereAcross)
                                          else SCENE_REL_TOL) if lev.scene
                                 else ON_FLOOR_REL_TOL if isinstance(param, _OnFloor)
                                 else 1e-4)
            if isinstance(lparam, _SphereCone) and scale == 1.0:  # once more where LM stopped
                moved, cost = _along_sight(lev, ev.primitive, ev.cost, SPHERE_SIGHT_STEP_M / 8,
                                           max_evals=5)
                if moved is not ev.primitive:
                    ev = _Eval(moved, cost, ev.n)
            level_log.append({"scale": scale, "sigma_px": sigma, "image_sigma_px": image_sigma,
                              "iterations": it, "cost": ev.cost, "stop_reason": reason})
            iterations += it
            ran.append((lev, lparam))
            current = ev.primitive
            final, final_is_reference = ev, lev is ref
            if not isinstance(lparam, _Height):  # the height alone does not judge the move
                last_level = lev
        if last_level is not None and final is not start:
            # the start on the last level's own cost: a refinement that cannot lower it
            # returns the start (and says so) instead of a move the data does not support
            try:
                at_start = last_level.evaluate(first, jacobian=False).cost
            except (ValueError, _TooFewPixels):
                at_start = np.inf
            if at_start <= level_log[-1]["cost"]:
                final, final_is_reference, reason = start, True, "no_improvement"
                projector_f = None
            elif (isinstance(first, Sphere) and background is not None and SPHERE_SCENE
                  and np.linalg.norm(_unwrap(final.primitive).center_m - first.center_m)
                  > SPHERE_MAX_MOVE_M):
                # far beyond any start's error: the model disagrees with the data (a wrong
                # calibration); the start, and say so, rather than a confident wrong sphere
                final, final_is_reference, reason = start, True, "moved_too_far"
        if final is not start and not final_is_reference:
            final = ref.evaluate(final.primitive, jacobian=False)
    refined = _unwrap(final.primitive)
    if isinstance(final.primitive, _WithFocal):
        projector_f = final.primitive.f
    if not np.all(np.isfinite(refined.to_params())) or not np.isfinite(final.cost):
        raise RefineError(f"the refinement of the {initial.kind} diverged")
    at = first if method == "fast" and final is start and isinstance(param, _OnFloor) else None
    uncertainty = _uncertainty(ran if method == "fast" else [(ref, None)],
                               final.primitive if at is None else at, refined)
    return RefineResult(
        kind=initial.kind,
        initial=initial,
        refined=refined,
        cost_initial=start.cost,
        cost_final=final.cost,
        cost_history=tuple(history.costs),
        iterations=iterations,
        elapsed_s=time.perf_counter() - started,
        method=method,
        stop_reason=reason,
        n_pixels=final.n,
        levels=tuple(level_log),
        projector_f=projector_f,
        uncertainty=uncertainty,
    )


def _level_covariance(lev: _Level, primitive, param) -> tuple[np.ndarray, float, int]:
    """``core.uncertainty.sandwich_covariance`` of ``primitive`` on level ``lev`` in the step
    parameters of ``param`` (default the primitive's own), with the level's own Jacobian
    (forward differences on an image-blurred level), and the pixels it ran over."""
    if lev.image_sigma > 0:
        prm = _Free(primitive.kind) if param is None else param
        ev = lev.evaluate_fd(primitive, steps=prm.fd_steps(primitive, lev.camera.fx),
                             step=prm.step)
    else:
        ev = lev.evaluate(primitive, jacobian=True, param=param)
    cov, ratio = sandwich_covariance(ev.jac, ev.residual, lev.shape)
    return cov, ratio, ev.n


def _uncertainty(ran: list, primitive, refined: Primitive) -> Uncertainty | None:
    """The covariance of the result (``core.uncertainty``) from the last level that ran, at
    ``primitive`` (as the levels see it: a ``_WithFocal``, an on-floor box); a box's height,
    frozen by its scene levels, from the last face level (``_OnFloor`` or ``_Height``) that
    estimated it.
    None when there is no level or the evaluation fails."""
    if not ran:
        return None
    lev, lparam = next(((lv, p) for lv, p in reversed(ran) if not isinstance(p, _Height)),
                       ran[-1])
    try:
        cov, ratio, n = _level_covariance(lev, primitive, lparam)
        if isinstance(lparam, _Footprint):
            faces = [(lv, p) for lv, p in ran if isinstance(p, _OnFloor | _Height)]
            if not faces:
                return None
            full, _, _ = _level_covariance(faces[-1][0], primitive, faces[-1][1])
            keep = _Footprint._KEEP
            at = 0 if isinstance(faces[-1][1], _Height) else 2
            height = full[at, at] * NOISE_FACTOR["faces"] ** 2
            full = np.zeros((6, 6))
            full[np.ix_(keep, keep)] = cov * NOISE_FACTOR["scene"] ** 2
            full[2, 2] = height
            cov, lparam = full, lparam.on_floor
        else:
            source = ("faces" if isinstance(lparam, _OnFloor) else
                      refined.kind if isinstance(refined, Plane | Sphere) else "cuboid")
            cov = cov * NOISE_FACTOR[source] ** 2
        if isinstance(lparam, _OnFloor | _SphereCone | _SphereAcross):
            m = lparam.free_map(primitive)
            cov = m @ cov @ m.T
    except (ValueError, _TooFewPixels, np.linalg.LinAlgError):
        return None
    p = refined.n_params
    cov = cov[:p, :p]  # a _WithFocal plane: the plane's block (the focal length marginalised)
    if not np.all(np.isfinite(cov)):
        return None
    base = _unwrap(primitive)
    if isinstance(refined, Cuboid) and base is not refined:
        # taken at the start stood on the floor: its sizes in ``refined``'s axis order
        idx = np.r_[match_axes(refined, base), 3:9]
        cov = cov[np.ix_(idx, idx)]
    return Uncertainty(cov, named_sigma(refined, cov), model_floor(refined), ratio, n)
