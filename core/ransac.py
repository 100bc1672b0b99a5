"""RANSAC for planes and spheres, the fixed-normal plane search, and least-squares polishing.

Plane RANSAC follows the second seed (§3): its inputs are the point cloud, a
distance threshold ``t``, the expected support (the number of points a plane
may be expected to have) and the success probability ``α`` (0.90–0.99). The
number of trials is the classical

    N = log(1 − α) / log(1 − w^s),   w = expected_support / n_points, s = 3,

the number of draws after which at least one all-inlier sample has been
drawn with probability ``α``. Without an expected support the trial count
adapts to the best consensus found so far. *Local sampling* (the octree idea
of the seed, here on the image grid of an organised cloud): the three points
of a sample are drawn from one cell, so that samples from small planes are
not diluted by the rest of the scene; the trial count above stays the
conservative global one. Hypotheses are scored in vectorised batches on a
random subset of the points; the best is re-scored on all of them and
polished by a least-squares fit to its inliers.

Sphere RANSAC (paper §7.8: threshold 2.5 mm): minimal samples of four points
solved linearly, hypotheses outside a radius range or with the centre on the
camera's side of the surface rejected, then a geometric least-squares fit
(Levenberg–Marquardt on ``|p − c| − r``) of the inliers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.primitives import Plane, Sphere

__all__ = [
    "RansacResult",
    "fit_sphere",
    "fixed_normal_plane",
    "ransac_plane",
    "ransac_sphere",
    "ransac_trials",
]

_SCORE_POINTS = 4096
_BATCH = 64


@dataclass(frozen=True)
class RansacResult:
    """A RANSAC estimate: the polished ``model``, the inliers ``(N,)`` bool of the input
    points under the threshold, their count and the number of hypotheses drawn."""

    model: Plane | Sphere
    inliers: np.ndarray
    support: int
    n_trials: int


def ransac_trials(alpha: float, inlier_ratio: float, sample_size: int = 3,
                  max_trials: int = 100_000) -> int:
    """Trials ``N = ⌈log(1 − α) / log(1 − w^s)⌉`` for success probability ``alpha``.

    ``inlier_ratio`` ``w`` in ``(0, 1]``; ``w = 1`` needs one trial. The result
    is capped at ``max_trials``.
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    if not 0.0 < inlier_ratio <= 1.0:
        raise ValueError(f"inlier_ratio must be in (0, 1], got {inlier_ratio}")
    if sample_size < 1:
        raise ValueError(f"sample_size must be at least 1, got {sample_size}")
    p_good = inlier_ratio**sample_size
    if p_good >= 1.0:
        return 1
    if p_good <= 0.0:
        return max_trials
    n = math.log(1.0 - alpha) / math.log1p(-p_good)
    return int(min(max_trials, max(1, math.ceil(n))))


def _as_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{name} must be finite (drop invalid pixels first)")
    return pts


def _check_common(threshold_m: float, alpha: float) -> None:
    if not (np.isfinite(threshold_m) and threshold_m > 0):
        raise ValueError(f"threshold_m must be positive, got {threshold_m}")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")


class _LocalSampler:
    """Draws index samples of ``k`` points, all from one cell (``cells`` given) or global."""

    def __init__(self, n: int, cells: np.ndarray | None, rng: np.random.Generator) -> None:
        self.n = n
        self.rng = rng
        if cells is None:
            self.order = None
            return
        cells = np.asarray(cells).reshape(-1)
        if cells.shape != (n,):
            raise ValueError(f"cells must have one id per point ({n}), got {cells.shape}")
        self.order = np.argsort(cells, kind="stable")
        sorted_cells = cells[self.order]
        starts = np.flatnonzero(np.r_[True, sorted_cells[1:] != sorted_cells[:-1]])
        counts = np.diff(np.r_[starts, n])
        # position of every point in the sorted order → its cell's start and size
        self.rank = np.empty(n, dtype=np.int64)
        self.rank[self.order] = np.arange(n)
        cell_of_rank = np.repeat(np.arange(len(starts)), counts)
        self.start_of_rank = starts[cell_of_rank]
        self.count_of_rank = counts[cell_of_rank]

    def draw(self, batch: int, k: int) -> np.ndarray:
        first = self.rng.integers(0, self.n, size=batch)
        if self.order is None:
            rest = self.rng.integers(0, self.n, size=(batch, k - 1))
            return np.concatenate([first[:, None], rest], axis=1)
        r = self.rank[first]
        start, count = self.start_of_rank[r], self.count_of_rank[r]
        offs = (self.rng.random((batch, k - 1)) * count[:, None]).astype(np.int64)
        rest = self.order[start[:, None] + offs]
        return np.concatenate([first[:, None], rest], axis=1)


def _score_subset(n: int, rng: np.random.Generator, size: int = _SCORE_POINTS) -> np.ndarray:
    if n <= size:
        return np.arange(n)
    return rng.choice(n, size=size, replace=False)


def ransac_plane(
    points: np.ndarray,
    threshold_m: float,
    *,
    expected_support: int | None = None,
    alpha: float = 0.99,
    cells: np.ndarray | None = None,
    rng: np.random.Generator | int | None = 0,
    max_trials: int = 5000,
) -> RansacResult:
    """RANSAC plane of ``points`` ``(N, 3)`` (camera frame, finite).

    - ``threshold_m``: inlier distance ``t``.
    - ``expected_support``: points the plane is expected to have (sets ``w``);
      None adapts ``w`` to the best consensus seen.
    - ``alpha``: success probability, 0.90–0.99 in the second seed.
    - ``cells``: ``(N,)`` integer cell id per point for local sampling (e.g.
      ``(v // 16) * n_cols + u // 16`` of the pixels); None samples globally.

    Returns the least-squares plane of the inliers (refitted twice) and the
    inlier mask under ``threshold_m``. Raises ``ValueError`` when no
    hypothesis is supported by at least 3 points.
    """
    pts = _as_points(points)
    _check_common(threshold_m, alpha)
    n = len(pts)
    if n < 3:
        raise ValueError(f"plane RANSAC needs at least 3 points, got {n}")
    if expected_support is not None and not 3 <= expected_support:
        raise ValueError(f"expected_support must be at least 3, got {expected_support}")
    rng = np.random.default_rng(rng)
    sampler = _LocalSampler(n, cells, rng)
    sub = pts[_score_subset(n, rng)]
    scale = n / len(sub)

    w = 0.5 if expected_support is None else min(1.0, expected_support / n)
    n_needed = ransac_trials(alpha, w, 3, max_trials)
    best_score, best = -1, None
    trials = 0
    while trials < n_needed:
        k = min(_BATCH, n_needed - trials)
        idx = sampler.draw(k, 3)
        trials += k
        a, b, c = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
        nrm = np.cross(b - a, c - a)
        length = np.linalg.norm(nrm, axis=1)
        ok = length > 1e-12
        if not np.any(ok):
            continue
        nrm = nrm[ok] / length[ok, None]
        d = np.einsum("ij,ij->i", nrm, a[ok])
        score = (np.abs(sub @ nrm.T - d) < threshold_m).sum(axis=0)
        i = int(np.argmax(score))
        if score[i] > best_score:
            best_score, best = int(score[i]), (nrm[i], d[i])
            if expected_support is None:
                w = min(1.0, max(best_score * scale / n, 1e-6))
                n_needed = max(trials, ransac_trials(alpha, w, 3, max_trials))
    if best is None or best_score < 3:
        raise ValueError("plane RANSAC found no plane supported by at least 3 points")
    normal, d = best
    inliers = np.abs(pts @ normal - d) < threshold_m
    plane = Plane(normal, d)
    for _ in range(2):
        if inliers.sum() < 3:
            break
        plane = Plane.fit(pts[inliers])
        inliers = np.abs(plane.signed_distance(pts)) < threshold_m
    return RansacResult(plane, inliers, int(inliers.sum()), trials)


def fixed_normal_plane(
    points: np.ndarray, normal: np.ndarray, threshold_m: float,
    *, min_distance_m: float | None = None, max_distance_m: float | None = None,
) -> RansacResult:
    """The plane with a given ``normal`` that has the most points within ``threshold_m``.

    With the normal fixed the model has one parameter, the distance ``d``, and
    one point is a minimal sample, so the search is exhaustive instead of
    random: every ``d`` on a grid of ``threshold_m / 8`` is scored (a sliding
    window over the histogram of ``n·p``, deterministic, O(N)), over the
    points with ``min_distance_m ≤ n·p ≤ max_distance_m``; the best ``d`` is
    polished as the mean of its inliers' ``n·p`` (the least-squares distance
    for a fixed normal), three times. ``n_trials`` is the number of grid
    hypotheses.
    """
    pts = _as_points(points)
    if not (np.isfinite(threshold_m) and threshold_m > 0):
        raise ValueError(f"threshold_m must be positive, got {threshold_m}")
    n_vec = np.asarray(normal, dtype=np.float64).reshape(-1)
    if n_vec.shape != (3,) or not np.all(np.isfinite(n_vec)) or np.linalg.norm(n_vec) < 1e-12:
        raise ValueError(f"normal must be a finite non-zero 3-vector, got {n_vec.tolist()}")
    n_vec = n_vec / np.linalg.norm(n_vec)
    s = pts @ n_vec
    keep = np.ones(len(s), dtype=bool)
    if min_distance_m is not None:
        keep &= s >= min_distance_m
    if max_distance_m is not None:
        keep &= s <= max_distance_m
    vals = s[keep]
    if len(vals) == 0:
        raise ValueError("fixed-normal plane search: no points in the allowed distance range")
    # every hypothesis d on a grid of t/8: the points within d ± t are a sliding window of
    # 16 bins over the histogram of n·p (O(N), no sort)
    bin_m = threshold_m / 8.0
    lo_m = float(vals.min())
    counts = np.bincount(((vals - lo_m) / bin_m).astype(np.int64))
    csum = np.concatenate([[0], np.cumsum(counts)])
    win = min(16, len(counts))
    in_window = csum[win:] - csum[:-win]
    j = int(np.argmax(in_window))
    d = lo_m + (j + win / 2.0) * bin_m
    for _ in range(3):
        inl = keep & (np.abs(s - d) < threshold_m)
        d = float(s[inl].mean())
    inliers = keep & (np.abs(s - d) < threshold_m)
    plane = Plane(n_vec, d)  # a negative d flips the normal to the DESIGN.md convention
    return RansacResult(plane, inliers, int(inliers.sum()), len(in_window))


# -- spheres ------------------------------------------------------------------------------


def _spheres_from_samples(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples ``(K, 4, 3)`` → centres ``(K, 3)``, radii ``(K,)`` and an ok mask (non-degenerate).

    Solves ``2 c·(p_i − p_0) = |p_i|² − |p_0|²`` for ``i = 1..3``.
    """
    a = 2.0 * (p[:, 1:] - p[:, :1])
    sq = np.einsum("kij,kij->ki", p, p)
    b = sq[:, 1:] - sq[:, :1]
    det = np.linalg.det(a)
    scale = np.einsum("kij,kij->k", a, a) ** 1.5
    ok = np.abs(det) > 1e-9 * np.maximum(scale, 1e-300)
    centres = np.zeros((len(p), 3))
    if np.any(ok):
        centres[ok] = np.linalg.solve(a[ok], b[ok][..., None])[..., 0]
    radii = np.linalg.norm(p[:, 0] - centres, axis=1)
    return centres, radii, ok


def fit_sphere(points: np.ndarray, initial: Sphere | None = None, iterations: int = 50) -> Sphere:
    """Geometric least-squares sphere of ``points`` ``(N, 3)``, N ≥ 4.

    Starts from the algebraic (linear) fit, or ``initial``, and runs
    Levenberg–Marquardt on the residuals ``|p − c| − r`` (Jacobian
    ``[−u, −1]`` with ``u`` the unit vector from the centre to the point).
    """
    pts = _as_points(points)
    if len(pts) < 4:
        raise ValueError(f"a sphere fit needs at least 4 points, got {len(pts)}")
    if initial is None:
        # |p|² = 2 c·p + (r² − |c|²): linear in (c, k)
        a = np.concatenate([2.0 * pts, np.ones((len(pts), 1))], axis=1)
        b = np.einsum("ij,ij->i", pts, pts)
        sol, _, rank, _ = np.linalg.lstsq(a, b, rcond=None)
        c = sol[:3]
        r2 = sol[3] + c @ c
        if rank < 4 or not np.isfinite(r2) or r2 <= 0:
            raise ValueError(
                "the points do not determine a sphere (coplanar or otherwise degenerate)")
        r = math.sqrt(r2)
    else:
        c, r = initial.center_m.copy(), initial.radius_m
    def residuals(c, r):
        diff = pts - c
        dist = np.linalg.norm(diff, axis=1)
        return dist - r, diff / np.maximum(dist, 1e-12)[:, None]

    res, u = residuals(c, r)
    cost = float(res @ res)
    lam = 1e-3
    for _ in range(iterations):
        jac = np.concatenate([-u, -np.ones((len(pts), 1))], axis=1)
        jtj, jtr = jac.T @ jac, jac.T @ res
        # Levenberg–Marquardt: damped Gauss–Newton, the damping adapted to the cost
        step = np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-12), -jtr)
        c_new, r_new = c + step[:3], r + step[3]
        res_new, u_new = residuals(c_new, r_new)
        cost_new = float(res_new @ res_new)
        if cost_new <= cost:
            c, r, res, u, cost = c_new, r_new, res_new, u_new, cost_new
            lam = max(lam / 10.0, 1e-9)
            if np.abs(step).max() < 1e-10:
                break
        else:
            lam *= 10.0
    return Sphere(c, float(r))  # raises ValueError if the iteration left r ≤ 0 or NaN


def ransac_sphere(
    points: np.ndarray,
    threshold_m: float = 0.0025,
    *,
    expected_support: int | None = None,
    alpha: float = 0.99,
    radius_range_m: tuple[float, float] = (0.01, 1.0),
    rng: np.random.Generator | int | None = 0,
    max_trials: int = 5000,
) -> RansacResult:
    """RANSAC sphere of ``points`` ``(N, 3)`` in the camera frame (the paper's 2.5 mm threshold).

    Hypotheses need a radius within ``radius_range_m`` and their centre beyond
    the sampled surface (farther from the camera than the sample's mean point,
    as for any sphere seen from outside). The best is polished by
    ``fit_sphere`` on its inliers, twice. Raises ``ValueError`` when no
    admissible hypothesis is found.
    """
    pts = _as_points(points)
    _check_common(threshold_m, alpha)
    r_min, r_max = (float(v) for v in radius_range_m)
    if not 0 < r_min < r_max:
        raise ValueError(
            f"radius_range_m must be (min, max) with 0 < min < max, got {radius_range_m}")
    n = len(pts)
    if n < 4:
        raise ValueError(f"sphere RANSAC needs at least 4 points, got {n}")
    rng = np.random.default_rng(rng)
    sampler = _LocalSampler(n, None, rng)
    sub = pts[_score_subset(n, rng)]
    scale = n / len(sub)
    w = 0.5 if expected_support is None else min(1.0, expected_support / n)
    n_needed = ransac_trials(alpha, w, 4, max_trials)
    best_score, best = -1, None
    trials = 0
    while trials < n_needed:
        k = min(_BATCH, n_needed - trials)
        idx = sampler.draw(k, 4)
        trials += k
        samp = pts[idx]
        c, r, ok = _spheres_from_samples(samp)
        mean_pt = samp.mean(axis=1)
        ok &= (r >= r_min) & (r <= r_max)
        ok &= np.linalg.norm(c, axis=1) > np.linalg.norm(mean_pt, axis=1)
        if not np.any(ok):
            continue
        c, r = c[ok], r[ok]
        sq = (np.einsum("ij,ij->i", sub, sub)[:, None] - 2.0 * sub @ c.T
              + np.einsum("ij,ij->i", c, c))
        dist = np.sqrt(np.maximum(sq, 0.0))
        score = (np.abs(dist - r) < threshold_m).sum(axis=0)
        i = int(np.argmax(score))
        if score[i] > best_score:
            best_score, best = int(score[i]), Sphere(c[i], float(r[i]))
            if expected_support is None:
                w = min(1.0, max(best_score * scale / n, 1e-6))
                n_needed = max(trials, ransac_trials(alpha, w, 4, max_trials))
    if best is None or best_score < 4:
        raise ValueError(
            "sphere RANSAC found no admissible sphere (radius in "
            f"[{r_min}, {r_max}] m, centre behind the surface) supported by at least 4 points"
        )
    sphere = best
    inliers = np.abs(np.linalg.norm(pts - sphere.center_m, axis=1) - sphere.radius_m) < threshold_m
    for _ in range(2):
        if inliers.sum() < 4:
            break
        sphere = fit_sphere(pts[inliers], initial=sphere)
        inliers = (np.abs(np.linalg.norm(pts - sphere.center_m, axis=1) - sphere.radius_m)
                   < threshold_m)
    if not r_min <= sphere.radius_m <= r_max:
        raise ValueError(
            f"the least-squares sphere of the RANSAC inliers has radius {sphere.radius_m:.4f} m, "
            f"outside [{r_min}, {r_max}] m"
        )
    return RansacResult(sphere, inliers, int(inliers.sum()), trials)
