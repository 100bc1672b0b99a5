"""Initial estimates of planes, spheres and boxes on a floor from depth (paper §5, §7.8–7.9).

Every detector takes a depth image ``depth_m`` ``(H, W)`` (metres, NaN or 0
invalid), the ``CameraModel`` it was taken with and an optional ``mask``
``(H, W)`` bool of the pixels to consider, and returns a ``Detection``: the
primitive (camera frame, DESIGN.md's conventions), the pixels supporting it
and their count.

- ``detect_plane``: plane segmentation (``core.segment``), the segment under a
  seed pixel or the largest one with the pieces noise split off it
  (``grow_segment``), its least-squares plane; or RANSAC
  (``method="ransac"``) with local sampling and a least-squares polish.
- ``detect_sphere`` (§7.8): the dominant (background) plane removed first
  (its pieces and every pixel within three noise scales of it), the region
  of interest (given, or the largest connected group of the remaining
  pixels), RANSAC with a 2.5 mm threshold and a geometric least-squares
  polish.
- ``detect_box`` (§7.9): the top plane (the segment under a seed pixel, or the
  candidate nearest the camera among the segments parallel to and above the floor —
  by their centroids' height — and the raised regions of the height map over the
  floor too small for the cell segmentation, each covering a minimum *area* and not
  under a fifth of the largest candidate's; a segment then joined by the pieces noise
  split off it; with a mask or ROI, only candidates inside it: the mask marks the box),
  the floor by a search with its normal fixed to the top's (outside the mask), length
  and width
  from the minimum-area rectangle of the top's points in the top plane (its
  sides then placed robustly from the top's contour, see
  ``_top_rectangle``; with holes in the top's depth its outline is closed
  first, ``solid_region``), the height as the distance between the two
  planes, and the pose by Horn's closed-form absolute orientation from the
  eight corners. A box whose top touches the image border or another box's top, or
  whose top is not one rectangle, is refused (``BoxRefused``, with a reason code).

Holes and noise (laser speckle, dark or glossy spots) break planes into
several segments at the 8 × 8 cell level and notch their outlines; the
detectors rejoin the pieces (``grow_segment``) and close the box top's holes,
so speckled depth (simulator ``unit.speckle`` contrast 0.8: 15 % of the
pixels invalid) is detected about as well as clean depth
(``benchmarks/detect.py``).

Box convention (a right-handed ``Cuboid``): ``size_m = (l, w, h)`` with
``l ≥ w``; the rotation's columns are the length axis, the width axis and
the height axis, which points *up from the floor* (towards the camera's
side, ``−n`` for the floor's Hesse normal ``n``), so that
``col0 × col1 = col2``; ``center_m`` is the top rectangle's centre moved
``h/2`` down towards the floor. The sign of the length axis is chosen so
that it points to increasing image ``u`` where possible; a box's pose is
anyway only defined up to its symmetries.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from core.camera import CameraModel
from core.pointcloud import cached_ray_image, points_from_depth
from core.primitives import Cuboid, Plane, Sphere
from core.ransac import fit_sphere, fixed_normal_plane, ransac_plane, ransac_sphere
from core.render import render_virtual_view
from core.segment import PlaneSegment, Segmentation, depth_noise_m, segment_planes
from core.transforms import RigidTransform
from core.trust import Refused

__all__ = [
    "BoxRefused",
    "Detection",
    "DetectionError",
    "detect_background_plane",
    "detect_box",
    "detect_plane",
    "detect_primitive",
    "detect_sphere",
    "grow_segment",
    "horn_absolute_orientation",
    "roi_mask",
    "solid_region",
]


class DetectionError(ValueError):
    """Nothing matching the request was found in the depth image (or the request is malformed)."""


class BoxRefused(DetectionError, Refused):
    """A box was found but is not measured: what the depth shows is not one whole box.

    ``reason`` (= ``code``, a ``core.trust.Refused``) is a machine code:
    ``box_touches_border`` (the box top reaches the edge of the image's depth, so part of it
    may lie outside the view) or ``several_boxes`` (the top touches another box's top, or
    its outline is not one rectangle: boxes side by side). ``detection`` is the box as it
    would have been measured (for overlays and debugging); never report it as a measurement.
    """

    REASONS = ("box_touches_border", "several_boxes")

    def __init__(self, reason: str, message: str, detection: Detection | None = None) -> None:
        if reason not in self.REASONS:
            raise ValueError(f"reason must be one of {', '.join(self.REASONS)}, got {reason!r}")
        Refused.__init__(self, reason, message, detection)
        self.reason = reason


@dataclass(frozen=True)
class Detection:
    """A detected primitive.

    - ``primitive``: Plane, Sphere or Cuboid in the camera frame.
    - ``mask``: ``(H, W)`` bool, the pixels whose points support it.
    - ``support``: ``mask.sum()``.
    - ``rms_m``: RMS distance of the supporting points to the primitive's surface.
    - ``extra``: detector-specific results, e.g. ``{"top_plane": Plane,
      "floor_plane": Plane}`` for boxes, ``{"background_plane": Plane}`` for
      spheres, ``{"n_trials": int}`` for RANSAC.
    """

    primitive: Plane | Sphere | Cuboid
    mask: np.ndarray
    support: int
    rms_m: float
    extra: dict = field(default_factory=dict)

    @property
    def kind(self) -> str:
        return self.primitive.kind


# -- inputs -----------------------------------------------------------------------------


def roi_mask(shape: tuple[int, int], roi: tuple[int, int, int, int]) -> np.ndarray:
    """``(x, y, w, h)`` pixel rectangle → ``(H, W)`` bool mask; raises unless inside the image."""
    h_img, w_img = shape
    try:
        x, y, w, h = (int(v) for v in roi)
    except (TypeError, ValueError) as exc:
        raise DetectionError(f"roi must be four integers (x, y, w, h), got {roi!r}") from exc
    if w <= 0 or h <= 0:
        raise DetectionError(f"roi width and height must be positive, got {w}x{h}")
    if x < 0 or y < 0 or x + w > w_img or y + h > h_img:
        raise DetectionError(
            f"roi ({x}, {y}, {w}, {h}) is not inside the {w_img}x{h_img} image"
        )
    m = np.zeros(shape, dtype=bool)
    m[y: y + h, x: x + w] = True
    return m


def _region(camera: CameraModel, mask, roi) -> np.ndarray | None:
    """``mask`` ∩ ``roi`` as an ``(H, W)`` bool (checked), or None when neither is given."""
    region = None
    if mask is not None:
        region = np.asarray(mask, dtype=bool)
        if region.shape != camera.shape:
            raise DetectionError(f"mask has shape {region.shape}, expected {camera.shape}")
    if roi is not None:
        r = roi_mask(camera.shape, roi)
        region = r if region is None else region & r
    return region


def _prepare(depth_m, camera: CameraModel, mask, roi) -> tuple[np.ndarray, np.ndarray]:
    points, valid = points_from_depth(depth_m, camera)
    region = _region(camera, mask, roi)
    if region is not None:
        valid = valid & region
    if valid.sum() < 3:
        raise DetectionError("the depth image has no valid pixels in the region considered")
    return points, valid


def _check_seed(seed_pixel, camera: CameraModel) -> tuple[int, int] | None:
    if seed_pixel is None:
        return None
    try:
        u, v = (round(float(c)) for c in seed_pixel)
    except (TypeError, ValueError) as exc:
        raise DetectionError(f"seed_pixel must be (u, v), got {seed_pixel!r}") from exc
    if not (0 <= u < camera.width and 0 <= v < camera.height):
        raise DetectionError(
            f"seed pixel ({u}, {v}) is outside the {camera.width}x{camera.height} image"
        )
    return u, v


def _segment_under(seg: Segmentation, seed: tuple[int, int], radius_px: int = 6):
    """The segment at the seed pixel, or the most frequent one within ``radius_px`` of it."""
    u, v = seed
    s = seg.segment_at(u, v)
    if s is not None:
        return s
    win = seg.labels[max(0, v - radius_px): v + radius_px + 1,
                     max(0, u - radius_px): u + radius_px + 1]
    win = win[win >= 0]
    if len(win) == 0:
        raise DetectionError(f"seed pixel ({u}, {v}) is on no planar segment")
    return seg.segments[int(np.bincount(win).argmax())]


# -- planes -----------------------------------------------------------------------------


def detect_plane(
    depth_m: np.ndarray,
    camera: CameraModel,
    mask: np.ndarray | None = None,
    *,
    seed_pixel: tuple[float, float] | None = None,
    roi: tuple[int, int, int, int] | None = None,
    method: str = "segment",
    alpha: float = 0.99,
    rng: np.random.Generator | int | None = 0,
    **segment_kwargs,
) -> Detection:
    """The plane of a depth image (see the module docstring).

    ``method="segment"``: the segment containing ``seed_pixel`` (u, v), or the
    largest segment; ``segment_kwargs`` go to ``segment_planes``.
    ``method="ransac"``: RANSAC over all considered points with a threshold of
    three times the noise model at the median depth, local sampling in
    16 × 16 pixel cells and success probability ``alpha``; ``seed_pixel``
    is not used by RANSAC and is refused.
    """
    points, valid = _prepare(depth_m, camera, mask, roi)
    seed = _check_seed(seed_pixel, camera)
    if method == "segment":
        seg = segment_planes(points, valid, **segment_kwargs)
        if not seg.segments:
            raise DetectionError("no planar segment found in the depth image")
        s = seg.segments[0] if seed is None else _segment_under(seg, seed)
        m, plane = grow_segment(seg, s, points)
        if m is s.mask:
            return Detection(s.plane, s.mask, s.support, s.rms_m,
                             {"n_segments": len(seg.segments)})
        rms = float(np.sqrt(np.mean(plane.signed_distance(points[m]) ** 2)))
        return Detection(plane, m, int(m.sum()), rms,
                         {"n_segments": len(seg.segments), "n_pieces": _n_pieces(seg, m)})
    if method == "ransac":
        if seed is not None:
            raise DetectionError("seed_pixel is only used with method='segment'")
        vv, uu = np.nonzero(valid)
        pts = points[vv, uu]
        cols = (camera.width + 15) // 16
        cells = (vv // 16) * cols + uu // 16
        thr = 3.0 * float(depth_noise_m(np.median(pts[:, 2])))
        res = ransac_plane(pts, thr, alpha=alpha, cells=cells, rng=rng)
        m = np.zeros(camera.shape, dtype=bool)
        m[vv[res.inliers], uu[res.inliers]] = True
        rms = float(np.sqrt(np.mean(res.model.signed_distance(pts[res.inliers]) ** 2)))
        return Detection(res.model, m, res.support, rms, {"n_trials": res.n_trials})
    raise DetectionError(f"method must be 'segment' or 'ransac', got {method!r}")


def _n_pieces(seg: Segmentation, mask: np.ndarray) -> int:
    """How many segments of ``seg`` lie inside ``mask``."""
    return len(set(np.unique(seg.labels[mask]).tolist()) - {-1})


# -- spheres ----------------------------------------------------------------------------


def detect_sphere(
    depth_m: np.ndarray,
    camera: CameraModel,
    mask: np.ndarray | None = None,
    *,
    roi: tuple[int, int, int, int] | None = None,
    threshold_m: float = 0.0025,
    alpha: float = 0.99,
    radius_range_m: tuple[float, float] = (0.02, 0.5),
    remove_background: bool = True,
    min_points: int = 50,
    min_inlier_ratio: float = 0.3,
    rim_px: int = 4,
    rng: np.random.Generator | int | None = 0,
) -> Detection:
    """The sphere of a depth image (paper §7.8).

    The dominant plane (the largest segment of the whole considered image)
    is removed first when ``remove_background``; the region of interest is
    ``roi`` (x, y, w, h) when given, else the largest 8-connected group of
    the remaining valid pixels. RANSAC (``threshold_m``, ``alpha``,
    ``radius_range_m``) and a geometric least-squares polish of the inliers;
    a sphere carried by less than ``min_inlier_ratio`` of the region's points
    is refused. The final least-squares fit leaves out the inliers within
    ``rim_px`` pixels of the sphere's silhouette: block matching smears depth
    across a depth edge over half its window (about 4 px for a 9 px window),
    which inflates the radius; the returned ``mask`` keeps all inliers.
    """
    points, valid = _prepare(depth_m, camera, mask, None)
    extra: dict = {}
    remaining = valid.copy()
    if remove_background:
        seg = segment_planes(points, valid)
        if seg.segments:
            # the background's pieces, then every pixel within 3 noise scales of its plane:
            # with holes and speckle many of its pixels are on no segment
            bg_mask, bg_plane = grow_segment(seg, seg.segments[0], points)
            scale = _noise_scale(points, bg_mask, bg_plane)
            with np.errstate(invalid="ignore"):
                near_bg = np.abs(points @ bg_plane.normal - bg_plane.distance_m) < 3.0 * scale
            remaining &= ~(bg_mask | near_bg)
            extra["background_plane"] = bg_plane
    if roi is not None:
        remaining &= roi_mask(camera.shape, roi)
    else:
        n, lab, stats, _ = cv2.connectedComponentsWithStats(remaining.astype(np.uint8), 8)
        if n <= 1:
            raise DetectionError("no pixels left for a sphere after removing the background plane")
        biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        remaining = lab == biggest
    vv, uu = np.nonzero(remaining)
    if len(vv) < min_points:
        raise DetectionError(
            f"only {len(vv)} valid pixels in the sphere's region of interest (need {min_points})"
        )
    pts = points[vv, uu]
    try:
        res = ransac_sphere(pts, threshold_m, alpha=alpha, radius_range_m=radius_range_m, rng=rng)
    except ValueError as exc:
        raise DetectionError(f"no sphere found: {exc}") from exc
    if res.support < min_inlier_ratio * len(pts):
        raise DetectionError(
            f"no sphere found: the best sphere (radius {res.model.radius_m:.3f} m) is supported "
            f"by only {res.support} of the {len(pts)} points in the region of interest"
        )
    sphere = res.model
    m = np.zeros(camera.shape, dtype=bool)
    m[vv[res.inliers], uu[res.inliers]] = True
    if rim_px > 0:
        core_px = _away_from_silhouette(m, rim_px)[vv, uu] & res.inliers
        if core_px.sum() >= max(min_points, 4):
            sphere = fit_sphere(pts[core_px], initial=sphere)
            extra["fit_support"] = int(core_px.sum())
    r = np.linalg.norm(pts[res.inliers] - sphere.center_m, axis=1) - sphere.radius_m
    extra["n_trials"] = res.n_trials
    return Detection(sphere, m, res.support, float(np.sqrt(np.mean(r * r))), extra)


def _away_from_silhouette(mask: np.ndarray, rim_px: int) -> np.ndarray:
    """Pixels more than ``rim_px`` inside the outer contour of ``mask``'s largest region
    (holes from rejected inliers inside the region do not count as silhouette)."""
    m8 = mask.astype(np.uint8)
    contours, _ = cv2.findContours(m8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    filled = np.zeros_like(m8)
    cv2.drawContours(filled, [max(contours, key=cv2.contourArea)], -1, 1, thickness=cv2.FILLED)
    # distance (px) to the nearest pixel outside the filled region
    dist = cv2.distanceTransform(filled, cv2.DIST_L2, 3)
    return dist > rim_px


# -- boxes ------------------------------------------------------------------------------


def horn_absolute_orientation(
    source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None
) -> RigidTransform:
    """Horn's closed-form absolute orientation (unit-quaternion method, JOSA A 4 (1987) 629).

    Finds the rigid transform ``x_t = R x_s + t`` minimising
    ``Σ w_i |R s_i + t − t_i|²`` for corresponding points ``source`` and
    ``target`` ``(N, 3)``, N ≥ 3 not collinear: ``R`` from the eigenvector of
    the largest eigenvalue of Horn's symmetric 4 × 4 matrix built from the
    cross-covariance of the centred points, ``t`` from the centroids.
    """
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"source and target must both be (N, 3), got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"absolute orientation needs at least 3 point pairs, got {len(src)}")
    wts = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    if wts.shape != (len(src),) or np.any(wts < 0) or wts.sum() <= 0:
        raise ValueError("weights must be N non-negative values with a positive sum")
    wts = wts / wts.sum()
    cs, cd = wts @ src, wts @ dst
    a, b = src - cs, dst - cd
    m = (a * wts[:, None]).T @ b  # M[i, j] = Σ w a_i b_j
    sxx, sxy, sxz = m[0]
    syx, syy, syz = m[1]
    szx, szy, szz = m[2]
    n = np.array([
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ])
    evals, evecs = np.linalg.eigh(n)
    if evals[-1] - evals[-2] < 1e-12 * max(abs(evals[-1]), 1e-300):
        raise ValueError("the points are degenerate (collinear): the rotation is not unique")
    q0, qx, qy, qz = evecs[:, -1]
    r = np.array([
        [q0 * q0 + qx * qx - qy * qy - qz * qz, 2 * (qx * qy - q0 * qz), 2 * (qx * qz + q0 * qy)],
        [2 * (qy * qx + q0 * qz), q0 * q0 - qx * qx + qy * qy - qz * qz, 2 * (qy * qz - q0 * qx)],
        [2 * (qz * qx - q0 * qy), 2 * (qz * qy + q0 * qx), q0 * q0 - qx * qx - qy * qy + qz * qz],
    ])
    return RigidTransform(r, cd - r @ cs)


def _plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane ⊥ ``normal``: e1 along the camera x axis projected."""
    e1 = np.array([1.0, 0.0, 0.0]) - normal[0] * normal
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.array([0.0, 1.0, 0.0]) - normal[1] * normal
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(normal, e1)


def _box_corner_signs() -> np.ndarray:
    return np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                    dtype=np.float64)


def _footprint_m2(points: np.ndarray, normal: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Area (m²) on a plane with ``normal`` that each pixel of ``points`` ``(N, 3)`` covers:
    ``z² cos θ / (fx fy |n · p̂|)`` (θ the ray's angle off the optical axis)."""
    r = np.linalg.norm(points, axis=1)
    cos_t = points[:, 2] / r
    cos_i = np.maximum(np.abs(points @ normal) / r, 0.05)
    return np.square(points[:, 2]) * cos_t / (camera.fx * camera.fy * cos_i)


def _area_m2(points: np.ndarray, mask: np.ndarray, normal: np.ndarray,
             camera: CameraModel) -> float:
    return float(_footprint_m2(points[mask], normal, camera).sum())


@dataclass(frozen=True)
class _Candidate:
    """A box-top candidate: the segment (or raised region) and its physical area (m²)."""

    segment: PlaneSegment
    area_m2: float


def _inside(mask: np.ndarray, region: np.ndarray | None, valid: np.ndarray) -> bool:
    """Whether ``mask`` is in ``region`` (None: everywhere): most of its pixels lie there, or
    it holds most of the region's valid pixels (a rectangle inside a large top)."""
    if region is None:
        return True
    common = np.count_nonzero(mask & region)
    return common > 0.5 * min(np.count_nonzero(mask), np.count_nonzero(region & valid))


def _raised_tops(seg: Segmentation, points, valid, floor: Plane, region, taken, camera,
                 min_height_m: float, parallel_cos: float, min_support: int,
                 min_area_m2: float, first_label: int) -> list[_Candidate]:
    """Box tops too small for the cell segmentation, found on the height map over ``floor``.

    A top only a few cells across never grows in ``segment_planes``: every one of its cells
    has the floor in its 3 × 3 cell neighbourhood (a 10 cm top at 2 m is 28 px, 3.5 cells).
    Here the pixels at least ``max(min_height_m / 2, 3 σ(z))`` above the floor (``region``
    only, not in ``taken``) are grouped 8-connected; in each group the plane with the
    floor's normal that most of them lie within 3 σ of (``fixed_normal_plane``) is a top
    when it lies ``min_height_m`` above the floor, its points' own least-squares plane is
    parallel to the floor (a strip of a side face is not) and they cover ``min_area_m2``
    and ``min_support`` pixels. The plane returned has the floor's normal (a box resting on
    the floor has its top parallel to it, and the floor's normal comes from far more
    points).
    """
    n, d = floor.normal, floor.distance_m
    with np.errstate(invalid="ignore"):
        height = d - points @ n
        raised = valid & (height > np.maximum(0.5 * min_height_m,
                                              3.0 * depth_noise_m(points[..., 2])))
    raised &= ~taken
    if region is not None:
        raised &= region
    if np.count_nonzero(raised) < min_support:
        return []
    n_lab, lab, stats, _ = cv2.connectedComponentsWithStats(raised.astype(np.uint8), 8)
    out = []
    for i in range(1, n_lab):
        if stats[i, cv2.CC_STAT_AREA] < min_support:
            continue
        comp = lab == i
        pts = points[comp]
        thr = 3.0 * float(depth_noise_m(np.median(pts[:, 2])))
        try:
            res = fixed_normal_plane(pts, n, thr, max_distance_m=d - min_height_m)
        except ValueError:
            continue
        if res.support < min_support:
            continue
        top = np.zeros_like(comp)
        vv, uu = np.nonzero(comp)
        top[vv[res.inliers], uu[res.inliers]] = True
        top_pts = points[top]
        try:
            fit = Plane.fit(top_pts)
        except ValueError:  # collinear inliers (a line of pixels): no surface, no top
            continue
        rms = float(np.sqrt(np.mean(fit.signed_distance(top_pts) ** 2)))
        # a surface, not a strip (a level cut through a side face) or a lone rim
        spread_m = float(np.sqrt(max(np.linalg.eigvalsh(np.cov(top_pts.T))[1], 0.0)))
        if abs(fit.normal @ n) < parallel_cos or rms > thr or spread_m < _RAISED_MIN_SPREAD_M:
            continue
        area = _area_m2(points, top, n, camera)
        if area < min_area_m2 or not _stands_out(top, height, res.model.distance_m, d,
                                                   valid, min_height_m):
            continue
        # the level from the top's inner pixels: its rim, smeared towards the floor by the
        # matching window, pulls the consensus down (parcels at 2 m: height -9 -> -5 mm)
        d_top = res.model.distance_m
        inner = cv2.erode(top.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        if np.count_nonzero(inner) >= 20:
            s_in = points[inner] @ n
            s_in = s_in[np.abs(s_in - d_top) < thr]
            if len(s_in):
                d_top = float(s_in.mean())
        plane = Plane(n, d_top)
        segment = PlaneSegment(plane, top, int(top.sum()), rms, top_pts.mean(axis=0),
                               first_label + len(out))
        out.append(_Candidate(segment, area))
    return out


def _stands_out(top, height, d_top: float, d_floor: float, valid, min_height_m: float,
                inner_px: int = 3, outer_px: int = 8) -> bool:
    """Whether the valid pixels of a ring ``inner_px``–``outer_px`` around ``top`` lie mostly
    at least ``min_height_m / 2`` below it (a box top drops to the floor at its edges; a
    level band of a sloping surface continues at its own height)."""
    def grown(r):
        return cv2.dilate(top.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0

    ring = grown(outer_px) & ~grown(inner_px) & valid
    if not ring.any():
        return True
    drop = (d_floor - d_top) - height[ring]  # how far below the top the ring pixels are
    return bool(np.median(drop) >= 0.5 * min_height_m)


def _floor_segment(family: list[PlaneSegment], level: dict, min_height_m: float
                   ) -> PlaneSegment:
    """The floor for the height map, among the largest segment's parallel ``family`` with
    their centroids' ``level`` (by label): the largest segment when it lies at the floor's
    level (a tilted piece of the floor may have its centroid a little farther), else the
    farthest."""
    d_max = max(level.values())
    if level[family[0].label] > d_max - min_height_m:
        return family[0]
    return max(family, key=lambda s: level[s.label])


def _top_candidates(seg: Segmentation, points, valid, region, camera: CameraModel,
                    min_height_m: float, parallel_cos: float, min_support: int,
                    min_area_m2: float) -> list[_Candidate]:
    """Box-top candidates, largest first (see ``detect_box``); fragments left out."""
    n0 = seg.segments[0].plane.normal
    family = [s for s in seg.segments
              if s.plane.normal @ n0 > parallel_cos and s.support >= min_support]
    # heights along the largest segment's normal, of each segment's centroid: a fragment of
    # the floor tilted by noise has a different plane distance but its centroid on the floor
    level = {s.label: float(n0 @ s.centroid_m) for s in family}
    d_max = max(level.values())
    floor_seg = _floor_segment(family, level, min_height_m)
    above = [_Candidate(s, _area_m2(points, s.mask, s.plane.normal, camera)) for s in family
             if level[s.label] < d_max - min_height_m and _inside(s.mask, region, valid)]
    above = [c for c in above if c.area_m2 >= min_area_m2]
    taken = np.zeros(valid.shape, dtype=bool)
    for c in above:
        taken |= c.segment.mask
    if taken.any():  # the candidates' rims are theirs too
        taken = cv2.dilate(taken.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    # the floor segment's own plane: fitted to most of the floor's pixels already
    above += _raised_tops(seg, points, valid, floor_seg.plane, region, taken, camera, min_height_m,
                          parallel_cos, min_support, min_area_m2, len(seg.segments))
    if not above:
        raise DetectionError(
            "no box top found: no planar surface lies parallel to and at least "
            f"{min_height_m * 100:.0f} cm above the floor"
            + (" inside the mask" if region is not None else "")
            + " (give a seed pixel on the box top)"
        )
    # noisy depth breaks surfaces into pieces: a piece much smaller than the largest candidate
    # (by area on the surface, so that a far box is not a fragment of a near one) is a
    # fragment (of a top, a side or the floor), not a box of its own
    big = max(c.area_m2 for c in above)
    above = [c for c in above if c.area_m2 >= _MIN_TOP_SHARE * big]
    return sorted(above, key=lambda c: -c.area_m2)


# A top segment covering less than this (m², e.g. 17 x 17 cm) is measured from the raised
# region over it instead (_as_raised): on 24 parcel frames of benchmarks/detect.py --stations
# the dimension error sum went from 14.5 to 13.0 mm on average (none worse).
_SMALL_TOP_M2 = 0.03
# The top's mask is completed with the pixels on its plane connected to it
# (_plane_component), at most this share of the box's height away from the plane. On the 24
# overhead stations of benchmarks/stations.py (realistic profile) the segmentation had left
# out 1-68 % of a top's pixels (cells noisier than its noise model) and three large boxes were
# refused as several_boxes (their outlines notched); completed, all 24 are measured. Without
# the cap parcels at 2.1 m came out 25-31 mm long (the smeared edges of their 5 cm sides
# joined the top).
_COMPLETE_TOP_HEIGHT_SHARE = 0.25
# ... when the pixels it would add are more than this share of the top's: a complete top
# gains only a fringe of its smeared edge (1.5 % on the fixture box, which then came out
# 3 mm wider), an incomplete one 11-54 % (the three refused boxes 19-54 %).
_COMPLETE_TOP_MIN_SHARE = 0.1
# A candidate top lying at least this share inside the box's footprint, not above the box's
# top, is a piece of this box (its top, a band of a side face), not a box touching it.
_SAME_TOP_OVERLAP = 0.5
# A candidate box top smaller than this share of the largest candidate is a fragment.
_MIN_TOP_SHARE = 0.2
# A top whose outline falls short of its minimum-area rectangle by more than this band (px)
# is not one box's (see _outline_band_px). Measured on simulated frames: single boxes 10 x 10
# cm to 60 x 40 cm at 1.2-2.2 m 1.1-3.6 px, the 10 box poses of benchmarks/refine.py 2.9-4.5
# px clean or with speckle 0.5 and up to 7.9 px with speckle 0.8 (holes notch the outline);
# two 30 x 20 cm tops side by side at one height (offset, or turned by 15 degrees)
# 11.6-13.7 px.
_MAX_OUTLINE_BAND_PX = 9.0
# ... after closing notches of missing depth in its outline up to this radius (px)
_RECT_CLOSE_PX = 5
# A raised region is a top only when its points spread this far (standard deviation, m) in
# both directions of its plane: a box at least about 3.5 cm wide (a strip cut through a side
# face at one level is narrower).
_RAISED_MIN_SPREAD_M = 0.01


def _noise_scale(points: np.ndarray, mask: np.ndarray, plane: Plane,
                 max_points: int = 20000) -> float:
    """Noise scale (m) of the points ``points[mask]`` about ``plane``: the larger of the noise
    model at their median depth and the robust 1.4826·MAD of their distances (from an even
    subsample of at most ``max_points``, enough for a median)."""
    pts = points[mask]
    pts = pts[:: max(1, len(pts) // max_points)]
    res = np.abs(pts @ plane.normal - plane.distance_m)
    return max(1.4826 * float(np.median(res)), float(depth_noise_m(np.median(pts[:, 2]))))


def grow_segment(seg: Segmentation, start: PlaneSegment, points: np.ndarray,
                 parallel_cos: float = float(np.cos(np.deg2rad(10.0))), gap_px: int = 8,
                 factor: float = 3.0) -> tuple[np.ndarray, Plane]:
    """A plane segment with the pieces the segmentation split off it: hole-tolerant growing.

    Noisy depth (laser speckle, holes) breaks a plane into several segments at the cell
    level. Starting from the segment ``start`` of ``seg``, every other segment whose plane
    is parallel to the start's (normals' dot product above ``parallel_cos``), whose
    centroid lies within ``factor`` times the start's noise scale of the start's plane (the
    larger of the noise model at its median depth and 1.4826·MAD of its residuals) and
    whose pixels come within ``gap_px`` pixels of the grown region (across holes in the
    depth) joins it, until none does. Returns the mask ``(H, W)`` bool and the
    least-squares plane of its points (``points`` ``(H, W, 3)``, camera frame); with no
    such piece the segment's own mask and plane (the same objects).
    """
    mask, plane = start.mask, start.plane
    scale = _noise_scale(points, mask, plane)
    pieces = [s for s in seg.segments if s.label != start.label
              and s.plane.normal @ plane.normal > parallel_cos
              and abs(s.centroid_m @ plane.normal - plane.distance_m) < factor * scale]
    if not pieces:
        return mask, plane
    kernel = np.ones((2 * gap_px + 1, 2 * gap_px + 1), np.uint8)
    added = True
    while added and pieces:
        near = cv2.dilate(mask.astype(np.uint8), kernel) > 0
        joining = {s.label for s in pieces if np.any(near & s.mask)}
        added = bool(joining)
        for s in pieces:
            if s.label in joining:
                mask = mask | s.mask
        pieces = [s for s in pieces if s.label not in joining]
    if mask is start.mask:
        return mask, plane
    return mask, Plane.fit(points[mask])


def detect_box(
    depth_m: np.ndarray,
    camera: CameraModel,
    mask: np.ndarray | None = None,
    *,
    seed_pixel: tuple[float, float] | None = None,
    roi: tuple[int, int, int, int] | None = None,
    min_height_m: float = 0.02,
    floor_threshold_m: float | None = None,
    parallel_angle_rad: float = np.deg2rad(10.0),
    min_top_support: int = 100,
    min_top_area_m2: float = 0.0015,
    touch_gap_m: float = 0.02,
    max_outline_band_px: float = _MAX_OUTLINE_BAND_PX,
    border_px: int = 3,
    **segment_kwargs,
) -> Detection:
    """A box standing on a floor (paper §7.9), as a ``Cuboid`` (convention in the module docstring).

    ``mask`` and ``roi`` mark where the **box** is (its silhouette, as ``slcapture
    detect --mask-out`` writes it, or a rectangle around it): the top is sought there,
    the floor everywhere else. The whole image is segmented (``segment_planes``).
    ``seed_pixel`` (u, v) on the box top selects the top plane; without it the top is
    the candidate whose centroid is nearest the camera. Candidates: the segments of at
    least ``min_top_support`` pixels parallel (within ``parallel_angle_rad``) to the
    largest one whose centroids lie at least ``min_height_m`` above the farthest of
    theirs (along the largest one's normal), and the raised regions of the height map
    over the floor that are tops too small for the cell segmentation
    (``_raised_tops``); each covering at least ``min_top_area_m2`` of surface (an area,
    not a pixel count, so that a 10 × 10 cm top at 2 m counts like one at 1 m) and
    mostly inside the mask; those under a fifth of the largest candidate's area are
    fragments. Segments of the same plane next to the top (within 8 px, across holes)
    join it (``grow_segment``). The floor is the plane with the top's normal, at least
    ``min_height_m`` beyond it, that most points not on the top (and outside ``mask``)
    lie within ``floor_threshold_m`` of (default: three times the noise model at the
    floor's median depth). ``extra`` holds ``top_plane``, ``floor_plane``,
    ``top_support``, ``floor_support`` and ``top_outline_band_px``.

    Refusals (``BoxRefused``, a ``DetectionError``, with the box as measured):
    ``box_touches_border`` when the top comes within ``border_px`` of the edge of the
    image's depth; ``several_boxes`` when another candidate top (any height) comes
    within ``touch_gap_m`` of the box's footprint, on the floor plane, or when the top's
    outline falls short of its minimum-area rectangle by more than ``max_outline_band_px``
    on average (two tops of one height side by side merge into one segment: an L or a
    step, ``_outline_band_px``).
    """
    points, valid = points_from_depth(depth_m, camera)
    region = _region(camera, mask, roi)
    if np.count_nonzero(valid if region is None else valid & region) < 3:
        raise DetectionError("the depth image has no valid pixels in the region considered")
    seed = _check_seed(seed_pixel, camera)
    parallel_cos = float(np.cos(parallel_angle_rad))
    seg = segment_planes(points, valid, **segment_kwargs)
    if not seg.segments:
        raise DetectionError("no planar segment found in the depth image")
    try:
        candidates = _top_candidates(seg, points, valid, region, camera, min_height_m,
                                     parallel_cos, min_top_support, min_top_area_m2)
    except DetectionError:
        if seed is None:
            raise
        candidates = []
    if seed is None:
        top = _highest_touching(min((c.segment for c in candidates),
                                    key=lambda s: float(np.linalg.norm(s.centroid_m))),
                                candidates, min_height_m)
    else:
        top = _seeded_top(seg, seed, candidates)
    if top.label < len(seg.segments):
        top_mask, top_plane = grow_segment(seg, top, points, parallel_cos)
        if _area_m2(points, top_mask, top_plane.normal, camera) < _SMALL_TOP_M2:
            top, top_mask, top_plane = _as_raised(seg, top, top_mask, top_plane, points, valid,
                                                  camera, min_height_m, parallel_cos,
                                                  min_top_support, min_top_area_m2)
    else:  # a raised region is whole already (and its plane is not a segment's)
        top_mask, top_plane = top.mask, top.plane
    n = top_plane.normal
    d_top = top_plane.distance_m
    top_centroid = points[top_mask].mean(axis=0)

    # floor: normal fixed to the top's, 1-D consensus over the other points (outside the
    # box's mask: the mask marks the box, the floor is around it)
    rest = valid & ~top_mask
    if mask is not None:
        rest &= ~np.asarray(mask, dtype=bool)
    if rest.sum() < 3:
        raise DetectionError("no points outside the box top (and its mask) to find the floor in")
    pts_rest = points[rest]
    if floor_threshold_m is None:
        s = pts_rest @ n
        beyond = pts_rest[s > d_top + min_height_m]
        if len(beyond) == 0:
            raise DetectionError(
                f"no floor found: no points at least {min_height_m * 100:.0f} cm beyond the box top"
            )
        floor_threshold_m = 3.0 * float(depth_noise_m(np.median(beyond[:, 2])))
    try:
        floor_res = fixed_normal_plane(pts_rest, n, floor_threshold_m,
                                       min_distance_m=d_top + min_height_m)
    except ValueError as exc:
        raise DetectionError(f"no floor found: {exc}") from exc
    floor = floor_res.model
    height = floor.distance_m - d_top
    # the top's pixels the segmentation left out (cells noisier than its noise model), not
    # reaching further than a quarter of the height towards the floor
    top_mask = _plane_component(points, valid, top_mask, top_plane,
                                max_offset_m=_COMPLETE_TOP_HEIGHT_SHARE * height)

    # length and width: minimum-area rectangle of the top's points in the top plane
    e1, e2 = _plane_basis(n)
    origin = top_centroid - (top_centroid @ n - d_top) * n
    # the top's pixels where their rays meet the fitted top plane: the in-plane positions
    # then carry no per-pixel depth noise (the plane comes from thousands of points)
    depth_valid = np.isfinite(points[..., 2])  # before mask and ROI: where depth exists
    rays_on_top = _RaysOnPlane(cached_ray_image(camera), n, d_top)
    rect = _top_rectangle(rays_on_top, top_mask, depth_valid, camera, origin, e1, e2)
    length, width, a_len, top_centre = rect
    if a_len[0] < 0:  # point the length axis to increasing u (camera x)
        a_len = -a_len
    up = -n  # height axis: from the floor towards the camera's side
    a_wid = np.cross(up, a_len)  # right-handed: a_len × a_wid = up

    # the eight measured corners and Horn's method from the box frame
    half = np.array([length, width, height]) / 2.0
    local = _box_corner_signs() * half
    measured = np.array([
        top_centre + sx * half[0] * a_len + sy * half[1] * a_wid + (sz - 1.0) * half[2] * up
        for sx, sy, sz in _box_corner_signs()
    ])
    # bottom corners lie on the floor: project along the normal onto it
    bottom = local[:, 2] < 0
    measured[bottom] -= (measured[bottom] @ n - floor.distance_m)[:, None] * n
    pose = horn_absolute_orientation(local, measured)
    cuboid = Cuboid(pose.translation_m, pose.rotation, np.array([length, width, height]))

    support_mask, rms = _cuboid_support(cuboid, points, valid, top_mask, camera)
    foot_m = float(np.sqrt(np.mean(_footprint_m2(points[top_mask], n, camera))))
    band = _outline_band_px(top_mask, rays_on_top, origin, e1, e2, foot_m)
    extra = {"top_plane": top_plane, "floor_plane": floor, "top_support": int(top_mask.sum()),
             "floor_support": floor_res.support, "top_outline_band_px": band}
    det = Detection(cuboid, support_mask, int(support_mask.sum()), rms, extra)
    neighbours = candidates
    if region is not None:  # a box outside the mask may still touch this one
        try:
            neighbours = _top_candidates(seg, points, valid, None, camera, min_height_m,
                                         parallel_cos, min_top_support, min_top_area_m2)
        except DetectionError:
            neighbours = []
    _check_whole_box(det, top, top_mask, neighbours, points, depth_valid, camera, border_px,
                     touch_gap_m, max_outline_band_px, min_height_m)
    return det


def _as_raised(seg: Segmentation, top: PlaneSegment, top_mask, top_plane, points, valid,
               camera: CameraModel, min_height_m: float, parallel_cos: float, min_support: int,
               min_area_m2: float):
    """A small top segment replaced by the raised region (``_raised_tops``) over it, when
    there is one: a segment only a few cells across keeps to its inner cells and misses its
    rim (12 x 10 cm parcels at 1.4-1.7 m came out 1-2 cm short); ``(top, mask, plane)``."""
    n0 = seg.segments[0].plane.normal
    family = [s for s in seg.segments
              if s.plane.normal @ n0 > parallel_cos and s.support >= min_support]
    floor = _floor_segment(family, {s.label: float(n0 @ s.centroid_m) for s in family},
                           min_height_m).plane
    near = cv2.dilate(top_mask.astype(np.uint8), np.ones((17, 17), np.uint8)) > 0
    raised = _raised_tops(seg, points, valid, floor, near,
                          np.zeros_like(near), camera, min_height_m, parallel_cos, min_support,
                          min_area_m2, len(seg.segments) + 10_000 + top.label)
    raised = [c for c in raised if np.any(c.segment.mask & top_mask)]
    if not raised:
        return top, top_mask, top_plane
    s = raised[0].segment
    return s, s.mask, s.plane


def _plane_component(points, valid, mask, plane: Plane, factor: float = 3.0,
                     max_offset_m: float = np.inf) -> np.ndarray:
    """``mask`` with the pixels of ``plane`` connected to it: the valid pixels within
    ``factor`` times the mask's noise scale (``_noise_scale``) of the plane, and within
    ``max_offset_m``, in the 8-connected components of such pixels that overlap ``mask``.
    Where the depth is noisier than the segmentation's noise model (laser speckle on a top
    0.9 m away, its depth in 2.5 mm disparity steps), the cells of a top are not planar and
    up to two thirds of the top belong to no segment; its points still lie on its plane."""
    scale = _noise_scale(points, mask, plane)
    with np.errstate(invalid="ignore"):
        near = valid & (np.abs(points @ plane.normal - plane.distance_m)
                        < min(factor * scale, max_offset_m))
    near |= mask
    _, labels = cv2.connectedComponents(near.astype(np.uint8), connectivity=8)
    keep = np.unique(labels[mask])
    keep = keep[keep > 0]
    # less its outermost pixel: where a top's edge is smeared towards the floor by the
    # depth's matching window, that pixel's depth is already partly the floor's
    comp = cv2.erode(np.isin(labels, keep).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    missing = np.count_nonzero(comp & ~mask)
    return mask | comp if missing > _COMPLETE_TOP_MIN_SHARE * np.count_nonzero(mask) else mask


def _highest_touching(top: PlaneSegment, candidates: list[_Candidate], min_height_m: float,
                      gap_px: int = 8) -> PlaneSegment:
    """``top``, or the highest candidate that stands at least ``min_height_m`` above it and
    comes within ``gap_px`` of it. Seen obliquely, a level band across a box's side face can
    be a candidate nearer the camera than the box's top (10 × 10 × 16 cm parcels at 45°
    were measured 4–6 cm low); a box top has nothing of its own box above it."""
    n = top.plane.normal
    kernel = np.ones((2 * gap_px + 1, 2 * gap_px + 1), np.uint8)
    while True:
        near = cv2.dilate(top.mask.astype(np.uint8), kernel) > 0
        above = [c.segment for c in candidates
                 if c.segment.centroid_m @ n < top.centroid_m @ n - min_height_m
                 and np.any(near & c.segment.mask)]
        if not above:
            return top
        top = min(above, key=lambda s: float(s.centroid_m @ n))


def _seeded_top(seg: Segmentation, seed: tuple[int, int], candidates: list[_Candidate],
                radius_px: int = 6) -> PlaneSegment:
    """The segment under the seed pixel, else the raised-region candidate under it."""
    try:
        return _segment_under(seg, seed)
    except DetectionError:
        u, v = seed
        for c in candidates:
            m = c.segment.mask
            if m[max(0, v - radius_px): v + radius_px + 1,
                 max(0, u - radius_px): u + radius_px + 1].any():
                return c.segment
        raise


def _top_corners(mask, plane: Plane, points, depth_valid, camera: CameraModel) -> np.ndarray:
    """The four corners ``(4, 3)`` of the measured rectangle of a top ``mask`` on ``plane``."""
    n, d = plane.normal, plane.distance_m
    centroid = points[mask].mean(axis=0)
    e1, e2 = _plane_basis(n)
    origin = centroid - (centroid @ n - d) * n
    length, width, a_len, centre = _top_rectangle(
        _RaysOnPlane(cached_ray_image(camera), n, d), mask, depth_valid, camera, origin, e1, e2)
    a_wid = np.cross(n, a_len)
    return np.array([centre + sx * length / 2 * a_len + sy * width / 2 * a_wid
                     for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


def _outline_band_px(top_mask, rays_on_top, origin, e1, e2, foot_m: float) -> float:
    """How far (px, on average along its perimeter) the top's outline falls short of its
    minimum-area rectangle: (rectangle area − outline area) / rectangle perimeter, in the
    top plane, over the pixel footprint ``foot_m`` (m). A box top's outline is ragged and
    rounded by the depth's matching window, 1–5 px (up to 8 px under strong laser speckle);
    where two tops of one height meet side by side the step between them adds a large piece
    (11.6 px and more on 30 × 20 cm boxes)."""
    contour = _outer_contour(solid_region(top_mask, _RECT_CLOSE_PX))
    pts = rays_on_top[contour[:, 1], contour[:, 0]] - origin
    xy = np.stack([pts @ e1, pts @ e2], axis=1)
    xy = xy[np.all(np.isfinite(xy), axis=1)].astype(np.float32)  # OpenCV wants float32
    if len(xy) < 3:
        return float("inf")
    (_, _), (rw, rh), _ = cv2.minAreaRect(xy)
    missing = max(float(rw * rh) - float(cv2.contourArea(xy)), 0.0)
    return missing / max(2.0 * float(rw + rh), 1e-12) / foot_m


def _polygon_gap_m(a: np.ndarray, b: np.ndarray, samples: int = 64) -> float:
    """Smallest distance (m) between the outlines of two convex polygons ``(K, 2)``, zero when
    one holds a vertex of the other."""
    def outline(p):
        t = np.linspace(0.0, 1.0, samples, endpoint=False)[:, None, None]
        return (p[None] + t * (np.roll(p, -1, axis=0) - p)[None]).reshape(-1, 2)

    def contains(p, q):  # vertices q inside the convex polygon p (either orientation)
        e = np.roll(p, -1, axis=0) - p
        rel = q[:, None, :] - p[None, :, :]
        cross = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]
        return np.any(np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1))

    if contains(a, b) or contains(b, a):
        return 0.0
    oa, ob = outline(a), outline(b)
    return float(np.sqrt(np.min(np.sum((oa[:, None] - ob[None]) ** 2, axis=-1))))


def _check_whole_box(det: Detection, top: PlaneSegment, top_mask, candidates, points,
                     depth_valid, camera: CameraModel, border_px: int, touch_gap_m: float,
                     max_outline_band_px: float, min_height_m: float) -> None:
    """Raise ``BoxRefused`` unless the top is one whole box's (see ``detect_box``)."""
    # the edge of the depth: the rows and columns of the image that have any
    rows = np.flatnonzero(depth_valid.any(axis=1))
    cols = np.flatnonzero(depth_valid.any(axis=0))
    vv, uu = np.nonzero(solid_region(top_mask, 0))
    if (uu.min() <= cols[0] + border_px or uu.max() >= cols[-1] - border_px
            or vv.min() <= rows[0] + border_px or vv.max() >= rows[-1] - border_px):
        raise BoxRefused(
            "box_touches_border",
            "the box top reaches the edge of the image (pixels "
            f"u {uu.min()}–{uu.max()}, v {vv.min()}–{vv.max()} of "
            f"{camera.width}x{camera.height}): part of the box may be out of view; move it "
            "fully into view", det)
    band = det.extra["top_outline_band_px"]
    if band > max_outline_band_px:
        raise BoxRefused(
            "several_boxes",
            f"the box top's outline is not one rectangle: it falls short of its rectangle by "
            f"{band:.1f} px on average (expected at most {max_outline_band_px:.0f} px for one "
            "box); boxes side by side at one height? Separate them", det)
    floor = det.extra["floor_plane"]
    e1, e2 = _plane_basis(floor.normal)

    def on_floor(corners):
        return np.stack([corners @ e1, corners @ e2], axis=1)

    mine = None
    for c in candidates:
        s = c.segment
        if s.label == top.label or np.any(s.mask & top_mask):
            continue
        if mine is None:
            mine = on_floor(det.primitive.corners())
            mine = mine[_hull(mine)]
        theirs = on_floor(_top_corners(s.mask, s.plane, points, depth_valid, camera))
        if (_overlap_share(mine, theirs) > _SAME_TOP_OVERLAP
                and s.plane.distance_m > det.extra["top_plane"].distance_m - min_height_m):
            # under this box's top, inside its footprint: a piece of the top (noisy depth)
            # or a level band across its own side face, not another box
            continue
        gap = _polygon_gap_m(mine, theirs)
        if gap < touch_gap_m:
            raise BoxRefused(
                "several_boxes",
                f"another box top ({c.area_m2 * 1e4:.0f} cm², "
                f"{(floor.distance_m - s.plane.distance_m) * 100:.1f} cm above the floor) "
                f"lies {gap * 100:.1f} cm from this box (expected at least "
                f"{touch_gap_m * 100:.0f} cm): boxes touching each other are not measured; "
                "separate them", det)


def _overlap_share(mine: np.ndarray, theirs: np.ndarray) -> float:
    """The share of the convex polygon ``theirs`` ``(K, 2)`` that lies inside ``mine``."""
    a = mine.astype(np.float32)
    b = theirs[_hull(theirs)].astype(np.float32)
    area_b = abs(float(cv2.contourArea(b)))
    if area_b <= 0:
        return 0.0
    inter, _ = cv2.intersectConvexConvex(a, b)
    return float(inter) / area_b


def _hull(xy: np.ndarray) -> np.ndarray:
    """Indices of the convex hull of points ``(N, 2)``, in order."""
    return cv2.convexHull(xy.astype(np.float32), returnPoints=False)[:, 0]


# Where in a gap of invalid depth at the box top's edge the edge is put: the middle (0.5)
# would be right if the gap straddled the edge symmetrically, but projector shadows fall
# outside the top only; on 14 simulated box frames of 5 units 0.35 gave a dimension error
# of 6.6 mm on average (max 10.5), 0.5 gave 7.0 (14.6), 0.25 6.8 (11.3), none 8.4 (14.8).
_GAP_FRACTION = 0.35


class _RaysOnPlane:
    """``obj[v, u]``: where the rays of pixels ``(v, u)`` meet the plane ``n · x = d``."""

    def __init__(self, rays: np.ndarray, normal: np.ndarray, distance_m: float) -> None:
        self.rays, self.normal, self.distance_m = rays, normal, distance_m

    def __getitem__(self, index) -> np.ndarray:
        r = self.rays[index]
        with np.errstate(divide="ignore", invalid="ignore"):
            return r * (self.distance_m / (r @ self.normal))[..., None]


def _outer_contour(mask: np.ndarray) -> np.ndarray:
    """Pixels ``(K, 2)`` as ``(u, v)`` of the outer contour of ``mask``'s largest region."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_NONE)
    return max(contours, key=len)[:, 0, :]


def solid_region(mask: np.ndarray, close_px: int) -> np.ndarray:
    """The largest 8-connected region of ``mask`` ``(H, W)`` bool after a morphological closing
    with a ``(2 close_px + 1)``² square, with its holes filled: the outline of a surface whose
    pixels have holes (missing depth, outliers) of up to about ``2 close_px`` pixels, without
    stray pixels away from it. ``close_px = 0``: no closing. Empty mask → empty result."""
    m8 = np.asarray(mask, dtype=np.uint8)
    if close_px < 0:
        raise ValueError(f"close_px must be non-negative, got {close_px}")
    if close_px > 0:
        k = 2 * int(close_px) + 1
        # pad so that the closing does not stick to the image border
        m8 = cv2.copyMakeBorder(m8, k, k, k, k, cv2.BORDER_CONSTANT, value=0)
        m8 = cv2.morphologyEx(m8, cv2.MORPH_CLOSE, np.ones((k, k), np.uint8))[k:-k, k:-k]
    contours, _ = cv2.findContours(m8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = np.zeros_like(m8)
    if contours:
        cv2.drawContours(out, [max(contours, key=cv2.contourArea)], -1, 1, thickness=cv2.FILLED)
    return out > 0


# Holes in the depth of a box top are closed up to 2 * _TOP_CLOSE_PX + 1 pixels before its
# outline is measured (laser speckle leaves blobs of missing depth about 8-16 px wide).
_TOP_CLOSE_PX = 5
# ... when more than this share of the pixels inside its outline lack depth. Measured on the
# 10 box poses of benchmarks/refine.py: clean tops 0-0.01 % (and the fixture box 0 %),
# speckle contrast 0.5 0.02-0.73 %, 0.8 2.5-13 %. Closing a clean top moves its outline into
# the invalid strip beyond its edges that _GAP_FRACTION accounts for (fixture box: dimension
# error 10.3 -> 12.2 mm), so clean tops are left alone: 10x their largest share.
_TOP_HOLE_SHARE = 0.001


def _top_rectangle(points, top_mask, depth_valid, camera: CameraModel, origin, e1, e2,
                   gap_px: int = 12):
    """Length, width, length axis (3,) and centre (3,) of the box top.

    ``points[v, u]``: the pixels' rays meeting the top plane;
    ``depth_valid`` ``(H, W)``: where the device measured depth at all. The
    orientation is that of ``cv2.minAreaRect`` of the top's points in the plane
    coordinates ``(e1, e2)`` about ``origin``. Each side is then placed from
    the outer contour pixels of the top's mask assigned to it (medians, so
    stray points do not move it): at the contour plus half a pixel footprint
    (pixel centres lie on average half a pixel inside the region they sample)
    plus ``_GAP_FRACTION`` of the *gap*, the median number of invalid-depth
    pixels met stepping outwards from the contour pixels (at most
    ``gap_px``). Where the depth stream gave up at the edge (block-matching
    windows straddling it, the projector's shadow beyond it) the edge lies
    somewhere in that gap, more often in its inner part.
    """
    def to_plane(p):
        rel = p - origin
        return np.stack([rel @ e1, rel @ e2], axis=1)

    # holey depth (speckle, dark spots): the top's outline with its holes closed, so that
    # notches of missing depth at its edges do not pull the sides in; clean depth as it is
    filled = solid_region(top_mask, 0)
    if np.mean(~depth_valid[filled]) > _TOP_HOLE_SHARE:
        top_mask = solid_region(top_mask, _TOP_CLOSE_PX)
    top_xy = to_plane(points[np.nonzero(top_mask)])
    # cv2.minAreaRect wants float32 points (N, 2)
    (rcx, rcy), (rw, rh), angle_deg = cv2.minAreaRect(top_xy.astype(np.float32))
    ang = np.deg2rad(angle_deg)
    axes2 = (np.array([np.cos(ang), np.sin(ang)]), np.array([-np.sin(ang), np.cos(ang)]))
    centre = np.array([rcx, rcy], dtype=np.float64)
    half = np.array([max(rw, 1e-6), max(rh, 1e-6)]) / 2.0

    contour = _outer_contour(top_mask)
    xy = to_plane(points[contour[:, 1], contour[:, 0]])
    ok = np.all(np.isfinite(xy), axis=1)
    contour, xy = contour[ok], xy[ok] - centre
    coords = np.stack([xy @ axes2[0], xy @ axes2[1]], axis=1)
    along = np.where(np.abs(coords[:, 0]) / half[0] >= np.abs(coords[:, 1]) / half[1], 0, 1)

    c3 = origin + centre[0] * e1 + centre[1] * e2
    c_px = camera.project(c3)
    h_img, w_img = top_mask.shape
    steps = np.arange(1, gap_px + 1)
    eps = 1e-3
    offsets = []  # per axis: (negative side, positive side) offsets from the rect centre
    for axis in range(2):
        a3 = axes2[axis][0] * e1 + axes2[axis][1] * e2
        duv = camera.project(c3 + eps * a3) - c_px
        foot = eps / max(float(np.linalg.norm(duv)), 1e-12)  # metres per pixel along a3
        dir_px = duv / max(float(np.linalg.norm(duv)), 1e-12)
        pos_neg = []
        for sign in (1.0, -1.0):
            sel = (along == axis) & (sign * coords[:, axis] > 0)
            if sel.sum() < 3:
                pos_neg.append(half[axis])
                continue
            # invalid pixels met stepping outwards (image direction of the side's normal)
            walk = contour[sel, None, :] + sign * steps[None, :, None] * dir_px
            wu = np.clip(np.round(walk[..., 0]).astype(int), 0, w_img - 1)
            wv = np.clip(np.round(walk[..., 1]).astype(int), 0, h_img - 1)
            gap = np.cumprod(~depth_valid[wv, wu], axis=1).sum(axis=1)
            edge = float(np.median(sign * coords[sel, axis]))
            pos_neg.append(edge + foot * (0.5 + _GAP_FRACTION * float(np.median(gap))))
        offsets.append((-pos_neg[1], pos_neg[0]))
    ext = [offsets[0][1] - offsets[0][0], offsets[1][1] - offsets[1][0]]
    mid = (centre + axes2[0] * (offsets[0][0] + offsets[0][1]) / 2
           + axes2[1] * (offsets[1][0] + offsets[1][1]) / 2)
    centre3 = origin + mid[0] * e1 + mid[1] * e2
    axes3 = [v[0] * e1 + v[1] * e2 for v in axes2]
    i_len = 0 if ext[0] >= ext[1] else 1
    return float(ext[i_len]), float(ext[1 - i_len]), axes3[i_len], centre3


def detect_primitive(
    kind: str,
    depth_m: np.ndarray,
    camera: CameraModel,
    mask: np.ndarray | None = None,
    *,
    seed_pixel: tuple[float, float] | None = None,
    roi: tuple[int, int, int, int] | None = None,
    method: str = "segment",
) -> Detection:
    """Dispatch on ``kind`` ("plane", "sphere", "cuboid") to the detector above.

    ``seed_pixel`` is used by planes and cuboids, ``method`` by planes; a
    seed for a sphere is refused.
    """
    if kind == "plane":
        return detect_plane(depth_m, camera, mask, seed_pixel=seed_pixel, roi=roi, method=method)
    if kind == "sphere":
        if seed_pixel is not None:
            raise DetectionError("a sphere takes a region of interest, not a seed pixel")
        return detect_sphere(depth_m, camera, mask, roi=roi)
    if kind == "cuboid":
        return detect_box(depth_m, camera, mask, seed_pixel=seed_pixel, roi=roi)
    raise DetectionError(f"primitive must be 'plane', 'sphere' or 'cuboid', got {kind!r}")


def _to_local(cuboid: Cuboid, pts: np.ndarray) -> np.ndarray:
    # einsum's own loop: a BLAS matmul of (N, 3) by (3, 3) gains nothing and its threads
    # only contend with other processes
    return np.einsum("ni,ij->nj", pts - cuboid.center_m, cuboid.rotation)


def _cuboid_surface_distance(local: np.ndarray, half_extents: np.ndarray) -> np.ndarray:
    """Unsigned distance to the cuboid's surface of points ``(N, 3)`` in its frame."""
    q = np.abs(local) - half_extents
    outside = np.sqrt(np.einsum("ni,ni->n", np.maximum(q, 0.0), np.maximum(q, 0.0)))
    inside = np.minimum(q.max(axis=1), 0.0)
    return np.abs(outside + inside)


def _cuboid_support(cuboid: Cuboid, points, valid, top_mask, camera: CameraModel):
    """Pixels on the box's surface: the top's pixels and any within the noise of a side face."""
    # only pixels inside the image of the box (grown by a margin) can be on it
    h_img, w_img = valid.shape
    grown = Cuboid(cuboid.center_m, cuboid.rotation, cuboid.size_m + 0.04)
    corners_px = camera.project(grown.corners())
    if np.all(np.isfinite(corners_px)):
        u0, v0 = np.maximum(np.floor(corners_px.min(axis=0)).astype(int), 0)
        u1, v1 = np.minimum(np.ceil(corners_px.max(axis=0)).astype(int) + 1, [w_img, h_img])
    else:  # a corner behind the camera: search everywhere
        u0, v0, u1, v1 = 0, 0, w_img, h_img
    vv, uu = np.nonzero(valid[v0:v1, u0:u1])
    vv, uu = vv + v0, uu + u0
    pts = points[vv, uu]
    local = _to_local(cuboid, pts)
    dist = _cuboid_surface_distance(local, cuboid.half_extents)
    tol = 3.0 * depth_noise_m(pts[:, 2])
    # on a side face, not the floor around the box: above the bottom face by the noise
    near = (dist < tol) & (local[:, 2] > -cuboid.half_extents[2] + tol)
    m = np.zeros(valid.shape, dtype=bool)
    m[vv[near], uu[near]] = True
    m |= top_mask
    sel = m[vv, uu]
    rms = float(np.sqrt(np.mean(dist[sel] ** 2))) if np.any(sel) else 0.0
    return m, rms


def detect_background_plane(depth_m: np.ndarray, camera: CameraModel, calibration,
                            primitive, margin_px: int = 10) -> Plane | None:
    """The largest plane of the depth image outside ``primitive``'s silhouette grown by
    ``margin_px``: the wall behind a sphere or the floor under a box, for refining a
    primitive given without a detection. ``None`` when there is none.

    ``depth_m`` ``(H, W)`` metres (NaN invalid); ``calibration`` a ``core.sensor.Calibration``
    whose virtual view of ``primitive`` gives the silhouette.
    """
    _, seen = render_virtual_view(calibration, primitive, camera=camera)
    k = 2 * int(margin_px) + 1
    grown = cv2.dilate(seen.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    try:
        return detect_primitive("plane", depth_m, camera, ~grown).primitive
    except DetectionError:
        return None
