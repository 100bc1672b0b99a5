"""Plane segmentation of an organised point cloud by region growing over cells.

In the spirit of Holz et al. (the segmentation the paper uses for its
initial planes): local planes from integral statistics, merged into segments
of one plane each, and a least-squares fit per segment. Vectorised (a VGA
frame in about 80 ms on one core of the reference machine):

1. **Cells.** The image is cut into ``cell_px × cell_px`` cells; each cell's
   first and second moments give its least-squares plane (smallest
   eigenvector of the covariance) and its RMS residual. A cell is *planar*
   when at least ``min_fill`` of its pixels are valid, the RMS is within
   ``cell_rms_factor · σ(z)`` of a depth-dependent noise model
   ``σ(z) = noise_m + noise_per_m2 · z²`` (structured light: disparity noise,
   so depth noise grows with z²), and the plane is seen at less than
   ``max_incidence_rad`` from its normal.
2. **Growing.** Each planar cell grows with the plane of the planar cells in
   its 3 × 3 cell neighbourhood (9× the points: far cells, whose depth comes
   in coarse 1/8-px disparity steps, get usable normals); cells whose
   neighbourhood is not one plane (creases, depth edges) do not grow, so a
   region cannot turn round a box's edge. Neighbouring growing cells are
   linked when their normals differ by less than ``max_angle_rad`` plus each
   normal's own uncertainty ``atan(rms / in-plane spread)`` and each cell's
   centroid lies within ``2 σ(z)`` of the other's plane; the connected
   components are the candidate segments.
3. **Pruning and merging.** Each component is refitted from the summed moments
   of its cells; cells whose centroid is farther than ``2 σ(z)`` from it (or
   whose normal is off by more than ``max_angle_rad``) are dropped and the
   components recomputed, so that smoothly curved surfaces do not chain into
   one "plane". Adjacent components with compatible planes are merged
   (union–find).
4. **Pixels.** Every valid pixel joins the segment, among those of the cells
   within two cells of its own, whose plane is nearest, if that distance is
   below ``pixel_factor · σ(z)``. Each segment's plane is then the
   least-squares (total) fit of its pixels.

Points in the camera frame, metres; masks ``(H, W)`` bool.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from core.primitives import Plane

__all__ = ["PlaneSegment", "Segmentation", "depth_noise_m", "segment_planes"]

_REACH = 2  # pixels join segments of cells up to this many cells away


@dataclass(frozen=True)
class PlaneSegment:
    """One planar segment: its least-squares ``plane``, the supporting pixels ``mask`` (H, W),
    their count ``support``, the RMS point-to-plane distance ``rms_m``, the centroid of its
    points ``centroid_m`` (camera frame) and its ``label`` in ``Segmentation.labels``."""

    plane: Plane
    mask: np.ndarray
    support: int
    rms_m: float
    centroid_m: np.ndarray
    label: int


@dataclass(frozen=True)
class Segmentation:
    """``labels`` (H, W) int32: segment index per pixel, −1 for none; ``segments`` sorted by
    decreasing support (``segments[i].label == i``)."""

    labels: np.ndarray
    segments: list[PlaneSegment]

    def segment_at(self, u: int, v: int) -> PlaneSegment | None:
        """The segment pixel ``(u, v)`` belongs to, or None."""
        lab = int(self.labels[v, u])
        return None if lab < 0 else self.segments[lab]


def depth_noise_m(z_m: np.ndarray, noise_m: float = 0.0005, noise_per_m2: float = 0.0015
                  ) -> np.ndarray:
    """The depth noise model ``σ(z) = noise_m + noise_per_m2 · z²`` (metres)."""
    return noise_m + noise_per_m2 * np.square(z_m)


def _cell_moments(points: np.ndarray, valid: np.ndarray, cell: int):
    """Per-cell count ``(R, C)``, sum ``(R, C, 3)`` and second moment ``(R, C, 3, 3)``."""
    h, w = valid.shape
    rows, cols = h // cell, w // cell
    p = np.where(valid[..., None], points, 0.0)[: rows * cell, : cols * cell]
    p = p.reshape(rows, cell, cols, cell, 3)
    count = valid[: rows * cell, : cols * cell].reshape(rows, cell, cols, cell).sum(axis=(1, 3))
    s1 = p.sum(axis=(1, 3))
    s2 = np.einsum("aibjk,aibjl->abkl", p, p, optimize=True)
    return count.astype(np.float64), s1, s2


def _planes_from_moments(count, s1, s2, with_spread: bool = False):
    """Moments (…) → centroid (…, 3), unit normal (…, 3) pointing away from the camera,
    RMS residual (…) — for count ≥ 3; other entries are NaN. ``with_spread`` adds the
    smaller in-plane standard deviation of the points (…)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = s1 / count[..., None]
        cov = s2 / count[..., None, None] - mean[..., :, None] * mean[..., None, :]
    ok = count >= 3
    cov = np.where(ok[..., None, None], cov, np.eye(3))
    evals, evecs = np.linalg.eigh(cov)
    normal = evecs[..., :, 0]
    flip = np.einsum("...i,...i->...", normal, np.where(ok[..., None], mean, 0.0)) < 0
    normal = np.where(flip[..., None], -normal, normal)
    rms = np.sqrt(np.maximum(evals[..., 0], 0.0))
    mean = np.where(ok[..., None], mean, np.nan)
    normal = np.where(ok[..., None], normal, np.nan)
    rms = np.where(ok, rms, np.nan)
    if with_spread:
        return mean, normal, rms, np.where(ok, np.sqrt(np.maximum(evals[..., 1], 0.0)), np.nan)
    return mean, normal, rms


def _box3(a: np.ndarray) -> np.ndarray:
    """Sum over the 3 × 3 neighbourhood of the first two axes (zero outside)."""
    rows, cols = a.shape[:2]
    pad = np.pad(a, [(1, 1), (1, 1)] + [(0, 0)] * (a.ndim - 2))
    out = np.zeros_like(a)
    for dy in range(3):
        for dx in range(3):
            out += pad[dy: dy + rows, dx: dx + cols]
    return out


def _components(n_nodes: int, ea: np.ndarray, eb: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Connected components of ``nodes`` (bool (n_nodes,)) under edges ``ea–eb``; −1 off-node."""
    graph = coo_matrix((np.ones(len(ea)), (ea, eb)), shape=(n_nodes, n_nodes))
    _, lab = connected_components(graph, directed=False)
    lab = np.where(nodes, lab, -1)
    # relabel 0..k-1 over the nodes only
    _, inv = np.unique(lab[nodes], return_inverse=True)
    out = np.full(n_nodes, -1, dtype=np.int64)
    out[nodes] = inv
    return out


def _group_moments(labels: np.ndarray, n: int, count, s1, s2):
    sel = labels >= 0
    lab = labels[sel]
    c = np.bincount(lab, weights=count[sel], minlength=n)
    m1 = np.stack([np.bincount(lab, weights=s1[sel, i], minlength=n) for i in range(3)], -1)
    m2 = np.stack([np.bincount(lab, weights=s2[sel, i, j], minlength=n)
                   for i in range(3) for j in range(3)], -1).reshape(n, 3, 3)
    return c, m1, m2


def segment_planes(
    points: np.ndarray,
    valid: np.ndarray,
    *,
    cell_px: int = 8,
    min_fill: float = 0.6,
    max_incidence_rad: float = np.deg2rad(80.0),
    max_angle_rad: float = np.deg2rad(15.0),
    merge_angle_rad: float = np.deg2rad(4.0),
    noise_m: float = 0.0005,
    noise_per_m2: float = 0.0015,
    cell_rms_factor: float = 1.5,
    pixel_factor: float = 3.0,
    min_cells: int = 3,
    min_support: int = 100,
) -> Segmentation:
    """Segment an organised cloud ``points`` ``(H, W, 3)`` with validity ``valid`` ``(H, W)``
    into planes (see the module docstring for the algorithm and its parameters).

    Segments with fewer than ``min_cells`` planar cells or ``min_support``
    pixels are dropped. Returns the label image and the segments by
    decreasing support.
    """
    points = np.asarray(points, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"points must be an organised (H, W, 3) cloud, got shape {points.shape}")
    if valid.shape != points.shape[:2]:
        raise ValueError(f"valid must have shape {points.shape[:2]}, got {valid.shape}")
    if cell_px < 2:
        raise ValueError(f"cell_px must be at least 2, got {cell_px}")
    h, w = valid.shape
    rows, cols = h // cell_px, w // cell_px
    if rows < 1 or cols < 1:
        raise ValueError(f"image {w}x{h} is smaller than one {cell_px}-pixel cell")

    def sigma(z):
        return depth_noise_m(z, noise_m, noise_per_m2)

    # 1. cells
    count, s1, s2 = _cell_moments(points, valid, cell_px)
    mean, normal, rms = _planes_from_moments(count, s1, s2)
    z = mean[..., 2]
    planar = (count >= min_fill * cell_px * cell_px) & (rms < cell_rms_factor * sigma(z))
    planar &= np.isfinite(z)
    # surfaces seen at grazing incidence are not measured reliably (and a cell of random
    # depths along nearly parallel rays looks like a thin plane containing the rays)
    with np.errstate(invalid="ignore"):
        view = mean / np.linalg.norm(mean, axis=-1, keepdims=True)
        planar &= np.abs(np.einsum("...i,...i->...", view, normal)) > np.cos(max_incidence_rad)
    # Growing uses each cell's *neighbourhood* plane: the fit of the planar cells in its 3x3
    # cell neighbourhood (9x the points, 3x the extent, so far, coarsely quantised cells get
    # usable normals). Cells whose neighbourhood is not one plane (creases, depth edges) do
    # not take part in growing: that gap keeps the growth from turning round a box's edge;
    # their pixels are assigned in step 4. The angle tolerance widens by each normal's own
    # uncertainty, atan(rms / in-plane spread).
    wgt = planar.astype(np.float64)
    _, nb_normal, nb_rms, nb_spread = _planes_from_moments(
        _box3(count * wgt), _box3(s1 * wgt[..., None]), _box3(s2 * wgt[..., None, None]),
        with_spread=True)
    with np.errstate(invalid="ignore"):
        grows = planar & (nb_rms < cell_rms_factor * sigma(z))
    with np.errstate(invalid="ignore", divide="ignore"):
        slack = np.arctan(nb_rms / nb_spread)
    slack = np.where(np.isfinite(slack), slack, 0.0)
    n_cells = rows * cols
    flat = np.arange(n_cells).reshape(rows, cols)
    cnt_f, s1_f, s2_f = count.reshape(-1), s1.reshape(-1, 3), s2.reshape(-1, 3, 3)
    mean_f, grows_f = mean.reshape(-1, 3), grows.reshape(-1)
    normal_f = np.where(grows[..., None], nb_normal, normal).reshape(-1, 3)
    cell_tol = np.minimum(max_angle_rad + slack.reshape(-1), np.deg2rad(45.0))
    sig_f = sigma(mean_f[:, 2])

    # 2. links between 4-neighbour growing cells
    ea = np.concatenate([flat[:, :-1].ravel(), flat[:-1, :].ravel()])
    eb = np.concatenate([flat[:, 1:].ravel(), flat[1:, :].ravel()])
    both = grows_f[ea] & grows_f[eb]
    ea, eb = ea[both], eb[both]
    na, nb = normal_f[ea], normal_f[eb]
    diff = mean_f[eb] - mean_f[ea]
    tol = 2.0 * np.maximum(sig_f[ea], sig_f[eb])
    link = np.einsum("ij,ij->i", na, nb) > np.cos(np.maximum(cell_tol[ea], cell_tol[eb]))
    link &= np.abs(np.einsum("ij,ij->i", na, diff)) < tol
    link &= np.abs(np.einsum("ij,ij->i", nb, diff)) < tol
    ea, eb = ea[link], eb[link]
    nodes = grows_f.copy()
    labels = _components(n_cells, ea, eb, nodes)

    # 3. prune cells against their component's plane, recompute; then merge
    for _ in range(3):
        k = int(labels.max()) + 1
        if k == 0:
            break
        c, m1, m2 = _group_moments(labels, k, cnt_f, s1_f, s2_f)
        g_mean, g_normal, _ = _planes_from_moments(c, m1, m2)
        lab = np.maximum(labels, 0)
        dist = np.abs(np.einsum("ij,ij->i", g_normal[lab], mean_f - g_mean[lab]))
        ang_ok = np.einsum("ij,ij->i", g_normal[lab], normal_f) > np.cos(cell_tol)
        keep = (labels >= 0) & (dist < 2.0 * sig_f) & ang_ok
        if np.array_equal(keep, labels >= 0):
            break
        nodes = keep
        e_ok = keep[ea] & keep[eb]
        ea, eb = ea[e_ok], eb[e_ok]
        labels = _components(n_cells, ea, eb, nodes)

    k = int(labels.max()) + 1
    if k > 1:
        labels = _merge(labels, k, flat, cnt_f, s1_f, s2_f, sig_f, merge_angle_rad)
        k = int(labels.max()) + 1
    # drop small components
    if k > 0:
        sizes = np.bincount(labels[labels >= 0], minlength=k)
        big = sizes >= min_cells
        remap = np.full(k, -1)
        remap[big] = np.arange(int(big.sum()))
        labels = np.where(labels >= 0, remap[np.maximum(labels, 0)], -1)
        k = int(big.sum())
    if k == 0:
        return Segmentation(np.full((h, w), -1, dtype=np.int32), [])
    c, m1, m2 = _group_moments(labels, k, cnt_f, s1_f, s2_f)
    g_mean, g_normal, _ = _planes_from_moments(c, m1, m2)
    g_d = np.einsum("ij,ij->i", g_normal, g_mean)

    # 4. pixels: nearest plane among the 3x3 neighbouring cells' segments
    pix_labels = _assign_pixels(points, valid, labels.reshape(rows, cols), cell_px,
                                g_normal, g_d, lambda zz: pixel_factor * sigma(zz))
    return _finish(points, pix_labels, k, min_support)


def _merge(labels, k, flat, cnt_f, s1_f, s2_f, sig_f, merge_angle_rad):
    """Union adjacent components whose least-squares planes agree."""
    c, m1, m2 = _group_moments(labels, k, cnt_f, s1_f, s2_f)
    g_mean, g_normal, _ = _planes_from_moments(c, m1, m2)
    lab2 = labels.reshape(flat.shape)
    pa = np.concatenate([lab2[:, :-1].ravel(), lab2[:-1, :].ravel(),
                         lab2[:-1, :-1].ravel(), lab2[:-1, 1:].ravel()])
    pb = np.concatenate([lab2[:, 1:].ravel(), lab2[1:, :].ravel(),
                         lab2[1:, 1:].ravel(), lab2[1:, :-1].ravel()])
    sel = (pa >= 0) & (pb >= 0) & (pa != pb)
    if not np.any(sel):
        return labels
    pairs = np.unique(np.sort(np.stack([pa[sel], pb[sel]], 1), axis=1), axis=0)
    g_sig = sig_f[np.flatnonzero(labels >= 0)]
    tol = 2.0 * float(np.median(g_sig)) if len(g_sig) else 0.0
    parent = np.arange(k)

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    cos_m = np.cos(merge_angle_rad)
    for a, b in pairs:
        na, nb = g_normal[a], g_normal[b]
        diff = g_mean[b] - g_mean[a]
        if na @ nb > cos_m and abs(na @ diff) < tol and abs(nb @ diff) < tol:
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[rb] = ra
    roots = np.array([find(i) for i in range(k)])
    _, new = np.unique(roots, return_inverse=True)
    return np.where(labels >= 0, new[np.maximum(labels, 0)], -1)


def _assign_pixels(points, valid, cell_labels, cell_px, g_normal, g_d, tol_fn):
    """Per-pixel segment label (H, W), −1 for none.

    Pixels of a cell whose 5×5 cell neighbourhood is one segment are tested
    against that plane only (cell by cell, without gathers); the others
    against every segment of the cells around them, segment by segment.
    """
    h, w = valid.shape
    rows, cols = cell_labels.shape
    k = len(g_d)
    padded = np.pad(cell_labels, _REACH, constant_values=-1)
    # the candidate labels of every cell, (rows * cols, (2 * _REACH + 1)²)
    cand = np.stack([padded[_REACH + dy: _REACH + dy + rows, _REACH + dx: _REACH + dx + cols]
                     .ravel() for dy in range(-_REACH, _REACH + 1)
                     for dx in range(-_REACH, _REACH + 1)], axis=1)
    own = cell_labels.ravel()
    uniform = np.all(cand == own[:, None], axis=1) & (own >= 0)
    out = np.full((h, w), -1, dtype=np.int64)

    # interior cells: one plane per cell, computed on the (rows, cell, cols, cell) view
    hc, wc = rows * cell_px, cols * cell_px
    lab_c = np.where(uniform, own, 0).reshape(rows, cols)
    p5 = np.where(valid[..., None], points, 0.0)[:hc, :wc].reshape(rows, cell_px, cols, cell_px, 3)
    n_c = g_normal[lab_c]
    dist5 = np.abs(np.einsum("aibjk,abk->aibj", p5, n_c) - g_d[lab_c][:, None, :, None])
    ok5 = (valid[:hc, :wc].reshape(rows, cell_px, cols, cell_px)
           & uniform.reshape(rows, 1, cols, 1) & (dist5 < tol_fn(p5[..., 2])))
    out[:hc, :wc] = np.where(ok5, lab_c[:, None, :, None], -1).reshape(hc, wc)

    # boundary cells (and the margins right and below the last full cells)
    cv = np.minimum(np.arange(h) // cell_px, rows - 1)
    cu = np.minimum(np.arange(w) // cell_px, cols - 1)
    cellpix = cv[:, None] * cols + cu[None, :]
    interior = np.zeros((h, w), dtype=bool)
    interior[:hc, :wc] = True
    member = np.zeros((rows * cols, k + 1), dtype=bool)
    np.put_along_axis(member, np.where(cand >= 0, cand, k), True, axis=1)
    member = member[:, :k]
    boundary = valid & ~(interior & uniform[cellpix]) & member.any(axis=1)[cellpix]
    vb, ub = np.nonzero(boundary)
    if len(vb):
        p = points[vb, ub]
        tol = tol_fn(p[:, 2])
        cells_b = cellpix[vb, ub]
        best = np.full(len(vb), np.inf)
        lab_b = np.full(len(vb), -1, dtype=np.int64)
        for seg in np.flatnonzero(member[np.unique(cells_b)].any(axis=0)):
            sel = np.flatnonzero(member[cells_b, seg])
            dist = np.abs(p[sel] @ g_normal[seg] - g_d[seg])
            better = (dist < best[sel]) & (dist < tol[sel])
            best[sel[better]] = dist[better]
            lab_b[sel[better]] = seg
        out[vb, ub] = lab_b
    return out


def _finish(points, pix_labels, k, min_support) -> Segmentation:
    sel = pix_labels >= 0
    lab = pix_labels[sel]
    p = points[sel]
    c = np.bincount(lab, minlength=k).astype(np.float64)
    m1 = np.stack([np.bincount(lab, weights=p[:, i], minlength=k) for i in range(3)], -1)
    m2 = np.empty((k, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            m2[:, i, j] = m2[:, j, i] = np.bincount(lab, weights=p[:, i] * p[:, j], minlength=k)
    mean, normal, rms = _planes_from_moments(c, m1, m2)
    order = [i for i in np.argsort(-c, kind="stable") if c[i] >= max(min_support, 3)]
    remap = np.full(k, -1, dtype=np.int32)
    remap[order] = np.arange(len(order), dtype=np.int32)
    labels = np.where(pix_labels >= 0, remap[np.maximum(pix_labels, 0)], -1).astype(np.int32)
    segments = []
    for new, old in enumerate(order):
        d = float(normal[old] @ mean[old])
        segments.append(PlaneSegment(
            plane=Plane(normal[old], d),
            mask=labels == new,
            support=int(c[old]),
            rms_m=float(rms[old]),
            centroid_m=mean[old].copy(),
            label=new,
        ))
    return Segmentation(labels, segments)
