"""Coarse calibration of the projector and the initial dot pattern (paper §4.2–4.3).

- ``match_along_baseline``: correspondences between the dot images of two
  known planes by block matching (normalised cross-correlation) along the
  baseline, i.e. along image rows, with a small vertical tolerance.
- ``intersect_lines``: the least-squares intersection of 3-D lines — the
  projector centre is where the rays through corresponding plane points meet
  (Fig. 3), robustly with iterative trimming.
- ``coarse_projector_center``: both of the above over pairs of shots, with
  the correspondences spread over the image (a grid covering all quadrants).
- ``focal_length_eq1`` and ``projector_for_coverage``: the projector pinhole
  (principal point at the pattern centre, eq. 1).
- ``reconstruct_pattern`` (eq. 2): back-project one image into the projector
  — for each pattern pixel, its ray from the projector centre meets the
  known plane, the point projects into the camera, and the (locally
  normalised) image is read there bilinearly. ``median_pattern`` (eq. 5):
  the pixel-wise median of such reconstructions.

Frames: camera frame (DESIGN.md); camera → projector ``x_p = R (x_c − c)``
with ``c`` the projector centre in the camera frame (``t = −R c``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from core.camera import CameraModel
from core.cost import normalize_local_mean
from core.primitives import Plane
from core.sensor import Projector
from core.transforms import RigidTransform

__all__ = [
    "CoarseCenter",
    "Matches",
    "coarse_projector_center",
    "crop_to_seen",
    "focal_length_eq1",
    "grid_points",
    "intersect_lines",
    "match_along_baseline",
    "median_pattern",
    "plane_points",
    "projector_for_coverage",
    "reconstruct_pattern",
]


def plane_points(camera: CameraModel, plane: Plane, pixels: np.ndarray) -> np.ndarray:
    """Points ``(..., 3)`` (camera frame) where the rays of ``pixels`` ``(..., 2)`` meet ``plane``.

    NaN where a ray misses the plane (parallel, or the plane behind the camera).
    """
    rays = camera.unproject(pixels)
    t, _ = plane.intersect(np.zeros(3), rays)
    t = np.where(np.isfinite(t), t, np.nan)
    return rays * t[..., None]


def grid_points(
    camera: CameraModel, n_cols: int = 16, n_rows: int = 12, margin_px: int = 24
) -> np.ndarray:
    """``n_cols × n_rows`` pixels ``(N, 2)`` spread evenly over the image, ``margin_px`` in."""
    if n_cols < 2 or n_rows < 2:
        raise ValueError(f"grid needs at least 2x2 points, got {n_cols}x{n_rows}")
    u = np.linspace(margin_px, camera.width - 1 - margin_px, n_cols)
    v = np.linspace(margin_px, camera.height - 1 - margin_px, n_rows)
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], axis=-1).round()


@dataclass(frozen=True)
class Matches:
    """Block-matching correspondences: ``points_a`` ``(N, 2)`` ↔ ``points_b`` ``(N, 2)`` pixels.

    ``score`` is the normalised cross-correlation of each match (in ``[-1, 1]``).
    """

    points_a: np.ndarray
    points_b: np.ndarray
    score: np.ndarray

    def __len__(self) -> int:
        return len(self.points_a)


def _subpixel(c_m: float, c_0: float, c_p: float) -> float:
    den = c_m - 2.0 * c_0 + c_p
    if den >= -1e-12:
        return 0.0
    return float(np.clip(0.5 * (c_m - c_p) / den, -0.5, 0.5))


def match_along_baseline(
    image_a: np.ndarray,
    image_b: np.ndarray,
    points_a: np.ndarray,
    search_x_px: int,
    search_y_px: int = 4,
    patch_px: int = 21,
    min_score: float = 0.6,
    min_margin: float = 0.05,
) -> Matches:
    """Find ``points_a`` (pixels of ``image_a``) in ``image_b`` by block matching along rows.

    The ``patch_px × patch_px`` block around each point is searched in
    ``image_b`` over ``±search_x_px`` columns and ``±search_y_px`` rows
    (``cv2.matchTemplate``, normalised cross-correlation), with a parabolic
    sub-pixel peak. A match is kept when its score is ``>= min_score`` and
    beats the best score away from the peak (more than 2 px off) by
    ``min_margin`` — the dot pattern's pseudo-randomness makes the true peak
    unique. Images ``(H, W)`` of any real dtype.
    """
    if patch_px < 5 or patch_px % 2 == 0:
        raise ValueError(f"patch_px must be an odd number >= 5, got {patch_px}")
    if search_x_px < 1 or search_y_px < 0:
        raise ValueError(
            f"search range must be >= 1 px in x and >= 0 in y, got {search_x_px}, {search_y_px}"
        )
    a = np.asarray(image_a, dtype=np.float32)
    b = np.asarray(image_b, dtype=np.float32)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"images must be 2-D of one shape, got {a.shape} and {b.shape}")
    h, w = a.shape
    r = patch_px // 2
    out_a, out_b, out_s = [], [], []
    for u, v in np.asarray(points_a, dtype=np.float64).reshape(-1, 2):
        ui, vi = round(u), round(v)
        if not (r <= ui < w - r and r <= vi < h - r):
            continue
        tmpl = a[vi - r : vi + r + 1, ui - r : ui + r + 1]
        if float(tmpl.std()) < 1e-6:
            continue
        x0, x1 = max(0, ui - r - search_x_px), min(w, ui + r + 1 + search_x_px)
        y0, y1 = max(0, vi - r - search_y_px), min(h, vi + r + 1 + search_y_px)
        region = b[y0:y1, x0:x1]
        if region.shape[0] < patch_px or region.shape[1] < patch_px:
            continue
        ncc = cv2.matchTemplate(region, tmpl, cv2.TM_CCOEFF_NORMED)
        j, i = np.unravel_index(int(np.argmax(ncc)), ncc.shape)
        best = float(ncc[j, i])
        if best < min_score:
            continue
        away = ncc.copy()
        away[max(0, j - 2) : j + 3, max(0, i - 2) : i + 3] = -1.0
        if away.size and best - float(away.max()) < min_margin:
            continue
        di = _subpixel(ncc[j, i - 1], best, ncc[j, i + 1]) if 0 < i < ncc.shape[1] - 1 else 0.0
        dj = _subpixel(ncc[j - 1, i], best, ncc[j + 1, i]) if 0 < j < ncc.shape[0] - 1 else 0.0
        out_a.append((u, v))
        out_b.append((x0 + i + r + di, y0 + j + r + dj))
        out_s.append(best)
    return Matches(
        np.array(out_a, dtype=np.float64).reshape(-1, 2),
        np.array(out_b, dtype=np.float64).reshape(-1, 2),
        np.array(out_s, dtype=np.float64),
    )


def intersect_lines(
    points: np.ndarray,
    directions: np.ndarray,
    weights: np.ndarray | None = None,
    trim: float = 3.0,
    iterations: int = 5,
) -> tuple[np.ndarray, np.ndarray]:
    """The point nearest (least squares) to lines through ``points`` along ``directions`` (N, 3).

    Minimises ``Σ w_i |(I − d_i d_iᵀ)(x − p_i)|²`` with unit ``d_i``; then
    ``iterations`` rounds drop lines farther than ``trim`` × the median
    distance (and more than 0.2 mm) from the current point. Returns
    ``(point (3,), inlier mask (N,))``. Needs two non-parallel lines.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    if len(p) != len(d):
        raise ValueError(f"{len(p)} points but {len(d)} directions")
    finite = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(d), axis=1)
    norm = np.linalg.norm(d, axis=1)
    finite &= norm > 1e-12
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    d = d / np.where(norm > 1e-12, norm, 1.0)[:, None]
    inliers = finite.copy()
    x = np.full(3, np.nan)
    for it in range(iterations + 1):
        if np.count_nonzero(inliers) < 2:
            raise ValueError(
                "the projector centre needs at least 2 usable rays, "
                f"got {np.count_nonzero(inliers)}"
            )
        di, pi, wi = d[inliers], p[inliers], w[inliers]
        proj = np.eye(3)[None] - di[:, :, None] * di[:, None, :]  # (N,3,3)
        a = np.einsum("n,nij->ij", wi, proj)
        b = np.einsum("n,nij,nj->i", wi, proj, pi)
        if np.linalg.cond(a) > 1e10:
            raise ValueError("the rays are (nearly) parallel: their intersection is undetermined")
        x = np.linalg.solve(a, b)
        if it == iterations:
            break
        diff = x - p
        dist = np.linalg.norm(diff - np.einsum("ij,ij->i", diff, d)[:, None] * d, axis=1)
        limit = max(trim * float(np.median(dist[inliers])), 2e-4)
        new = finite & (dist <= limit)
        if np.array_equal(new, inliers):
            break
        inliers = new
    return x, inliers


@dataclass(frozen=True)
class CoarseCenter:
    """The §4.2 projector centre ``center_c`` (camera frame, metres) and how it was found.

    ``n_rays``: correspondences used (after trimming) of ``n_matches`` found;
    ``rms_m``: RMS distance of the inlier rays from the centre.
    """

    center_c: np.ndarray
    n_rays: int
    n_matches: int
    rms_m: float


def _pairs_far_apart(distances: list[float]) -> list[tuple[int, int]]:
    """Pairs of shot indices with a large distance difference: sorted i with i + ⌈M/2⌉."""
    order = np.argsort(distances)
    m = len(order)
    half = (m + 1) // 2
    return [(int(order[i]), int(order[i + half])) for i in range(m - half)]


def coarse_projector_center(
    camera: CameraModel,
    images: list[np.ndarray],
    planes: list[Plane],
    max_baseline_m: float = 0.2,
    grid: tuple[int, int] = (16, 12),
    patch_px: int = 21,
    search_y_px: int = 4,
    masks: list[np.ndarray | None] | None = None,
) -> CoarseCenter:
    """§4.2: the projector centre from dot images of ``M >= 2`` known planes.

    Shots are paired far apart in distance; in each pair the grid points of
    the nearer image are block-matched in the farther one along the rows,
    within the disparity a projector up to ``max_baseline_m`` away can cause;
    each correspondence gives the 3-D line through its two plane points, and
    the lines meet (least squares, trimmed) at the projector centre.
    ``masks`` (bool ``(H, W)`` per image, None = all) restrict the blocks to
    the pixels that show the known plane.
    """
    if len(images) != len(planes):
        raise ValueError(f"{len(images)} images but {len(planes)} planes")
    if masks is None:
        masks = [None] * len(images)
    if len(masks) != len(images):
        raise ValueError(f"{len(images)} images but {len(masks)} masks")
    half = patch_px // 2
    kernel = np.ones((2 * half + 1, 2 * half + 1), np.uint8)
    # a block counts only when it lies wholly on the plane
    inner = [
        None if m is None else cv2.erode(np.asarray(m, np.uint8), kernel).astype(bool)
        for m in masks
    ]
    if len(images) < 2:
        raise ValueError(f"the projector centre needs at least 2 plane images, got {len(images)}")
    centre_px = np.array([[camera.cx, camera.cy]])
    distances = [float(plane_points(camera, p, centre_px)[0, 2]) for p in planes]
    starts, dirs, weights = [], [], []
    n_matches = 0
    all_pts = grid_points(camera, grid[0], grid[1], margin_px=patch_px)
    for ia, ib in _pairs_far_apart(distances):
        pts = all_pts
        if inner[ia] is not None:
            pts = pts[inner[ia][pts[:, 1].astype(int), pts[:, 0].astype(int)]]
        if len(pts) == 0:
            continue
        za = plane_points(camera, planes[ia], pts)[:, 2]
        zb = plane_points(camera, planes[ib], pts)[:, 2]
        with np.errstate(invalid="ignore"):
            span = np.nanmax(np.abs(1.0 / za - 1.0 / zb))
        search = int(np.ceil(camera.fx * max_baseline_m * span)) + 3
        m = match_along_baseline(
            images[ia], images[ib], pts, search, search_y_px=search_y_px, patch_px=patch_px
        )
        if inner[ib] is not None and len(m):
            ub = np.clip(np.round(m.points_b), 0, [camera.width - 1, camera.height - 1])
            keep = inner[ib][ub[:, 1].astype(int), ub[:, 0].astype(int)]
            m = Matches(m.points_a[keep], m.points_b[keep], m.score[keep])
        n_matches += len(m)
        if len(m) == 0:
            continue
        xa = plane_points(camera, planes[ia], m.points_a)
        xb = plane_points(camera, planes[ib], m.points_b)
        starts.append(xa)
        dirs.append(xa - xb)
        # a line's lever arm: its two points far apart pin it down better
        weights.append(np.linalg.norm(xa - xb, axis=1) ** 2)
    if n_matches < 2:
        raise ValueError(
            "block matching found fewer than 2 correspondences between the calibration planes: "
            "are the emitter-on images of different distances, with the dot pattern visible?"
        )
    p, d, w = np.concatenate(starts), np.concatenate(dirs), np.concatenate(weights)
    centre, inliers = intersect_lines(p, d, w)
    diff = centre - p[inliers]
    du = d[inliers] / np.linalg.norm(d[inliers], axis=1)[:, None]
    dist = np.linalg.norm(diff - np.einsum("ij,ij->i", diff, du)[:, None] * du, axis=1)
    return CoarseCenter(
        centre, int(np.count_nonzero(inliers)), n_matches, float(np.sqrt(np.mean(dist**2)))
    )


def focal_length_eq1(points_p: np.ndarray, width_px: float) -> float:
    """Paper eq. 1: ``f_p = (W/2) · Z⁽ᵖ⁾ / |X⁽ᵖ⁾|`` for the point ``(N, 3)`` (projector frame)
    farthest off the projector's axis in x — the camera's outermost view must
    land on the edge of a ``W`` pixel wide pattern."""
    pts = np.asarray(points_p, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1) & (pts[:, 2] > 0)]
    if len(pts) == 0:
        raise ValueError("eq. 1 needs at least one point in front of the projector")
    tan_x = np.abs(pts[:, 0] / pts[:, 2]).max()
    if tan_x < 1e-9:
        raise ValueError("eq. 1 needs a point off the projector's axis")
    return float(width_px / 2.0 / tan_x)


def _border_pixels(camera: CameraModel, n: int = 16) -> np.ndarray:
    u = np.linspace(0, camera.width - 1, n)
    v = np.linspace(0, camera.height - 1, n)
    top = np.stack([u, np.zeros(n)], -1)
    bottom = np.stack([u, np.full(n, camera.height - 1.0)], -1)
    left = np.stack([np.zeros(n), v], -1)
    right = np.stack([np.full(n, camera.width - 1.0), v], -1)
    return np.concatenate([top, bottom, left, right])


def projector_for_coverage(
    camera: CameraModel,
    planes: list[Plane],
    camera_to_projector: RigidTransform,
    scale: float = 1.0,
    margin_px: int = 4,
) -> Projector:
    """The pattern pinhole (principal point at its centre) seeing every camera pixel on ``planes``.

    The resolution is the calibration's choice: ``f_p = scale · fx`` (about
    the camera's angular resolution); ``W`` and ``H`` are then the smallest
    sizes for which eq. 1 (in x, and its analogue in y) gives that ``f_p``
    when the camera's border pixels on any of the planes land on the
    pattern's edge (plus ``margin_px``).
    """
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"pattern scale must be positive, got {scale}")
    f = scale * camera.fx
    border = _border_pixels(camera)
    pts_p = np.concatenate(
        [camera_to_projector.apply(plane_points(camera, pl, border)) for pl in planes]
    )
    pts_p = pts_p[np.all(np.isfinite(pts_p), axis=1) & (pts_p[:, 2] > 0)]
    if len(pts_p) == 0:
        raise ValueError("no calibration plane is in front of the projector")
    tan_x = np.abs(pts_p[:, 0] / pts_p[:, 2]).max()
    tan_y = np.abs(pts_p[:, 1] / pts_p[:, 2]).max()
    half_w = int(np.ceil(f * tan_x)) + margin_px
    half_h = int(np.ceil(f * tan_y)) + margin_px
    width, height = 2 * half_w + 1, 2 * half_h + 1
    f_eq1 = focal_length_eq1(pts_p, 2.0 * (f * tan_x))  # = f by construction
    return Projector(width, height, f_eq1, (width - 1) / 2.0, (height - 1) / 2.0)


def reconstruct_pattern(
    image: np.ndarray,
    camera: CameraModel,
    plane: Plane,
    projector: Projector,
    camera_to_projector: RigidTransform,
    mask: np.ndarray | None = None,
    window: int = 11,
    normalize: bool = True,
) -> np.ndarray:
    """Eq. 2: the pattern as seen in one image of a known plane.

    For every pattern pixel ``p``: the ray from the projector centre meets
    ``plane`` at ``x_c``; ``S_j(p) = interp(I', Π_c(x_c))`` with ``I'`` the
    image divided by its local mean (``window``, within ``mask``) so that
    reconstructions from different distances share one intensity scale.
    Returns float32 ``(projector.height, projector.width)``; NaN where the
    camera does not see the point (outside the image or the mask, plane
    behind the projector).
    """
    img = np.asarray(image, dtype=np.float32)
    if img.shape != camera.shape:
        raise ValueError(f"image is {img.shape} but the camera is {camera.shape}")
    valid_img = np.ones(img.shape, bool) if mask is None else np.asarray(mask, bool)
    src = normalize_local_mean(img, window, valid_img) if normalize else img
    pu, pv = np.meshgrid(
        np.arange(projector.width, dtype=np.float64), np.arange(projector.height, dtype=np.float64)
    )
    rays_p = projector.unproject(np.stack([pu, pv], axis=-1))
    dirs_c = rays_p @ camera_to_projector.rotation  # R^T d for each row vector
    centre = camera_to_projector.center_in_a
    t, _ = plane.intersect(centre, dirs_c)
    x_c = centre + dirs_c * np.where(np.isfinite(t), t, np.nan)[..., None]
    uv = camera.project(x_c)
    u, v = uv[..., 0], uv[..., 1]
    inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u <= camera.width - 1)
    inside &= (v >= 0) & (v <= camera.height - 1)
    # cv2.remap wants float32 maps; a NaN-marked validity image carries the mask
    valid_f = np.where(valid_img, 1.0, 0.0).astype(np.float32)
    mu = np.where(inside, u, -1).astype(np.float32)
    mv = np.where(inside, v, -1).astype(np.float32)
    out = cv2.remap(src, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    cover = cv2.remap(
        valid_f, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    ok = inside & (cover > 0.999)
    return np.where(ok, out, np.nan).astype(np.float32)


def median_pattern(reconstructions: list[np.ndarray], fill: float | None = None) -> np.ndarray:
    """Eq. 5: the pixel-wise median of per-image patterns ``(H, W)`` (NaN = not seen).

    Pattern pixels no image saw become ``fill`` (default: the median of the
    seen pixels); float32 ``(H, W)``.
    """
    if not reconstructions:
        raise ValueError("the pattern median needs at least one reconstruction")
    stack = np.stack([np.asarray(r, dtype=np.float32) for r in reconstructions])
    seen = np.isfinite(stack).any(axis=0)
    out = np.full(stack.shape[1:], np.nan, dtype=np.float32)
    if seen.any():
        out[seen] = np.nanmedian(stack[:, seen], axis=0)
    if fill is None:
        fill = float(np.median(out[seen])) if seen.any() else 0.0
    out[~seen] = fill
    return out


def crop_to_seen(
    projector: Projector, pattern: np.ndarray, seen: np.ndarray, min_fraction: float = 0.02
) -> tuple[Projector, np.ndarray]:
    """Crop the pattern to the bounding box of the pixels the shots saw lit.

    ``seen`` ``(H, W)`` bool; rows and columns with fewer than ``min_fraction``
    of the fullest one's seen pixels count as unseen (stray mask pixels).
    The projector's field of view is where the dots fall: the pattern
    ``projector_for_coverage`` sizes to cover every camera pixel also spans
    directions the projector never lights (the camera sees past the
    projector's edge at short range), and a refiner that rendered them would
    compare the dots with a guessed pattern there. Returns the projector
    with its principal point shifted into the crop, and the cropped pattern.
    """
    seen = np.asarray(seen, bool)
    if seen.shape != (projector.height, projector.width) or pattern.shape != seen.shape:
        raise ValueError(
            f"seen map {seen.shape} and pattern {np.shape(pattern)} must both be the "
            f"projector's {projector.height}x{projector.width}"
        )
    cols, rows = seen.sum(axis=0), seen.sum(axis=1)
    if cols.max(initial=0) == 0:
        raise ValueError("no pattern pixel was seen by any calibration shot")
    xs = np.nonzero(cols >= min_fraction * cols.max())[0]
    ys = np.nonzero(rows >= min_fraction * rows.max())[0]
    x0, x1, y0, y1 = int(xs[0]), int(xs[-1]), int(ys[0]), int(ys[-1])
    cropped = Projector(x1 - x0 + 1, y1 - y0 + 1, projector.f, projector.cx - x0, projector.cy - y0)
    return cropped, np.ascontiguousarray(pattern[y0 : y1 + 1, x0 : x1 + 1])
