"""The device's depth pipeline: block matching against the factory reference image.

As a PrimeSense-family device does it:

1. The factory stored a *reference* IR image of a flat wall at distance ``z0``
   (really at the unit's true, slightly tilted pose).
2. Each live IR image is matched against it along the baseline (image rows):
   zero-normalised cross-correlation over a ``window × window`` block, computed
   for every integer disparity in the device's range with box filters.
   ``disparity = u_ref − u_live``.
3. The best integer disparity is refined by a parabola through its neighbours
   and quantised to ``1/subpixel_steps`` px.
4. Pixels are invalid where the peak is weak (``min_zncc``), ambiguous (a second,
   separate peak above ``max_second_ratio`` × the best), the live image has no
   texture (``min_texture_dn``: projector shadows, outside the pattern), or the
   best disparity is at the end of the search range.
5. Depth from the *generic* model ``1/z = 1/z0 + d/(f·b)`` with the firmware's
   nominal ``z0`` and ``f·b`` and an assumed perpendicular reference wall.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["DepthEngine", "DepthResult"]


@dataclass(frozen=True)
class DepthResult:
    """``depth_m`` float64 ``(H, W)`` (NaN invalid), ``disparity_px`` float32 (NaN invalid),
    ``score`` float32 (the ZNCC peak)."""

    depth_m: np.ndarray
    disparity_px: np.ndarray
    score: np.ndarray


class DepthEngine:
    """Block matcher with a stored reference image and the firmware's depth conversion."""

    def __init__(self, reference: np.ndarray, *, fb_px_m: float, z0_m: float,
                 range_m: tuple[float, float], window_px: int = 9, min_zncc: float = 0.5,
                 max_second_ratio: float = 0.95, min_texture_dn: float = 1.5,
                 subpixel_steps: int = 8, window_sigma_px: float | None = None,
                 edge_jump_px: float | None = 1.0, speckle_px: int = 50) -> None:
        ref = np.asarray(reference, dtype=np.float32)
        if ref.ndim != 2:
            raise ValueError(f"reference image must be 2-D, got shape {ref.shape}")
        if window_px < 3 or window_px % 2 == 0:
            raise ValueError(f"window_px must be odd and >= 3, got {window_px}")
        z_near, z_far = range_m
        if not 0 < z_near < z_far:
            raise ValueError(f"range_m must be 0 < near < far, got {range_m}")
        self.reference = ref
        self.fb_px_m = float(fb_px_m)
        self.z0_m = float(z0_m)
        self.range_m = (float(z_near), float(z_far))
        self.window = int(window_px)
        self.min_zncc = float(min_zncc)
        self.max_second_ratio = float(max_second_ratio)
        self.min_texture_dn = float(min_texture_dn)
        self.subpixel_steps = int(subpixel_steps)
        if window_sigma_px is not None and not window_sigma_px > 0:
            raise ValueError(f"window_sigma_px must be positive or None, got {window_sigma_px}")
        self.window_sigma_px = None if window_sigma_px is None else float(window_sigma_px)
        self.edge_jump_px = None if edge_jump_px is None else float(edge_jump_px)
        self.speckle_px = int(speckle_px)
        d_hi = self.fb_px_m * (1.0 / z_near - 1.0 / self.z0_m)
        d_lo = self.fb_px_m * (1.0 / z_far - 1.0 / self.z0_m)
        self.disparities = np.arange(int(np.floor(d_lo)) - 1, int(np.ceil(d_hi)) + 2)
        self._ref_mean, self._ref_std = self._stats(ref)

    def _box(self, img: np.ndarray) -> np.ndarray:
        """Window mean: uniform (box) or Gaussian-weighted within the window."""
        if self.window_sigma_px is None:
            return cv2.boxFilter(img, cv2.CV_32F, (self.window, self.window),
                                 normalize=True, borderType=cv2.BORDER_REFLECT)
        return cv2.GaussianBlur(img, (self.window, self.window), self.window_sigma_px,
                                borderType=cv2.BORDER_REFLECT)

    def _stats(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mean = self._box(img)
        var = self._box(img * img) - mean * mean
        return mean, np.sqrt(np.maximum(var, 0.0))

    def _filter(self, disparity: np.ndarray) -> np.ndarray:
        """Post-filter as stereo firmware does: drop pixels at disparity discontinuities
        (a neighbour differs by more than ``edge_jump_px``) and small speckles (connected
        regions under ``speckle_px`` pixels whose disparity differs from around them)."""
        out = disparity.copy()
        valid = np.isfinite(out)
        if self.edge_jump_px is not None:
            # max and min over the valid 3x3 neighbours (an invalid neighbour is not a jump)
            kernel = np.ones((3, 3), np.uint8)
            hi = cv2.dilate(np.where(valid, out, -1e6).astype(np.float32), kernel)
            lo = cv2.erode(np.where(valid, out, 1e6).astype(np.float32), kernel)
            with np.errstate(invalid="ignore"):
                edge = valid & ((hi - out > self.edge_jump_px) | (out - lo > self.edge_jump_px))
            out[edge] = np.nan
        if self.speckle_px:
            steps = self.subpixel_steps
            fixed = np.where(np.isfinite(out), np.rint(out * steps) + 4096, 0)
            fixed = np.clip(fixed, 0, 32767).astype(np.int16)
            # cv2.filterSpeckles works in place on int16 disparities (here 1/steps px units)
            cv2.filterSpeckles(fixed, 0, self.speckle_px, steps)
            out[fixed == 0] = np.nan
        return out

    def depth_from_disparity(self, disparity_px: np.ndarray) -> np.ndarray:
        """The firmware's conversion ``z = 1 / (1/z0 + d / (f·b))`` (NaN stays NaN)."""
        inv = 1.0 / self.z0_m + np.asarray(disparity_px, dtype=np.float64) / self.fb_px_m
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(inv > 0, 1.0 / inv, np.nan)

    def compute(self, ir: np.ndarray) -> DepthResult:
        """Depth of a live IR image ``(H, W)`` (any numeric dtype, same shape as the reference)."""
        live = np.asarray(ir, dtype=np.float32)
        if live.shape != self.reference.shape:
            raise ValueError(f"IR image is {live.shape}, the reference is {self.reference.shape}")
        h, w = live.shape
        mean_l, std_l = self._stats(live)
        ref, mref, sref = self.reference, self._ref_mean, self._ref_std
        nd = len(self.disparities)
        scores = np.full((nd, h, w), -1.0, dtype=np.float32)
        shifted = np.empty_like(ref)
        for k, d in enumerate(self.disparities):
            # reference column u + d against live column u
            lo, hi = max(0, -d), min(w, w - d)
            if hi - lo < self.window:
                continue
            shifted[:, lo:hi] = ref[:, lo + d:hi + d]
            shifted[:, :lo] = 0.0
            shifted[:, hi:] = 0.0
            cross = self._box(live * shifted)
            m_r = np.zeros_like(ref)
            s_r = np.zeros_like(ref)
            m_r[:, lo:hi] = mref[:, lo + d:hi + d]
            s_r[:, lo:hi] = sref[:, lo + d:hi + d]
            denom = std_l * s_r
            with np.errstate(divide="ignore", invalid="ignore"):
                z = (cross - mean_l * m_r) / denom
            z[~(denom > 1e-6)] = -1.0
            # a window reaching past the overlap would mix in the zero fill
            half = self.window // 2
            z[:, :lo + half] = -1.0
            z[:, max(hi - half, 0):] = -1.0
            scores[k] = z
        best = np.argmax(scores, axis=0)
        rows, cols = np.indices((h, w))
        c0 = scores[best, rows, cols]
        inner = (best > 0) & (best < nd - 1)
        cm = scores[np.clip(best - 1, 0, nd - 1), rows, cols]
        cp = scores[np.clip(best + 1, 0, nd - 1), rows, cols]
        curv = cm - 2.0 * c0 + cp
        with np.errstate(divide="ignore", invalid="ignore"):
            delta = np.where(curv < 0, 0.5 * (cm - cp) / curv, 0.0)
        delta = np.clip(delta, -0.5, 0.5)
        # ambiguity: the best score outside the peak's ±2 neighbourhood
        masked = scores.copy()
        for off in (-2, -1, 0, 1, 2):
            masked[np.clip(best + off, 0, nd - 1), rows, cols] = -1.0
        second = masked.max(axis=0)
        disparity = self.disparities[best] + delta
        disparity = np.round(disparity * self.subpixel_steps) / self.subpixel_steps
        valid = (inner & (c0 >= self.min_zncc) & (second < self.max_second_ratio * c0)
                 & (std_l >= self.min_texture_dn))
        disparity = self._filter(np.where(valid, disparity, np.nan).astype(np.float32))
        depth = self.depth_from_disparity(disparity)
        z_near, z_far = self.range_m
        depth = np.where((depth >= z_near) & (depth <= z_far), depth, np.nan)
        disparity = np.where(np.isfinite(depth), disparity, np.nan).astype(np.float32)
        return DepthResult(depth_m=depth, disparity_px=disparity, score=c0.astype(np.float32))
