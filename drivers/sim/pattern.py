"""Dot patterns: the real Kinect v1 pattern and a procedurally generated Kinect-like one.

The Kinect v1 pattern (``data/kinect-pattern_3x3.mat``, 495 × 633 {0, 1}, 3 × 3
tiles of 165 × 211) is from KinectSimulator by M. Landau (2015, BSD-3-Clause,
``data/KinectSimulator-LICENSE.txt``). The procedural pattern repeats one
pseudo-random tile 3 × 3 with the same dot density (≈ 11 %).

Both become a :class:`DotPattern`: every dot gets a log-normal brightness,
a sub-pixel position jitter and a Gaussian spot; the dot nearest each tile
centre (the registration dot) is brighter; projector vignetting (cos^p of the
ray angle) is baked in. The image is rendered ``oversample`` times finer than
the projector's native resolution for the renderer's lookups; ``native`` is
its pixel-area average (what a calibration can recover, and what
``true_calibration()`` exports).

Pixel centres are at integer coordinates at both resolutions: native
coordinate ``u`` is fine coordinate ``(u + 0.5) * s - 0.5``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import scipy.io

from drivers.sim.presets import SensorPreset

__all__ = ["KINECT_PATTERN_PATH", "DotPattern", "binary_pattern", "dot_pattern"]

KINECT_PATTERN_PATH = Path(__file__).resolve().parent / "data" / "kinect-pattern_3x3.mat"


@dataclass(frozen=True)
class DotPattern:
    """A rendered projector image.

    - ``fine``: float32 ``(H*s, W*s)``, relative irradiance (an average dot ≈ 1 per native pixel).
    - ``native``: float32 ``(H, W)``, the pixel-area average of ``fine``.
    - ``binary``: uint8 ``(H, W)``, the {0, 1} dot layout it was made from.
    - ``oversample``: ``s``.
    """

    fine: np.ndarray
    native: np.ndarray
    binary: np.ndarray
    oversample: int

    @property
    def width(self) -> int:
        return int(self.native.shape[1])

    @property
    def height(self) -> int:
        return int(self.native.shape[0])


def _load_kinect_binary() -> np.ndarray:
    data = scipy.io.loadmat(str(KINECT_PATTERN_PATH))
    pattern = np.asarray(data["dotPattern"], dtype=np.uint8)
    if pattern.shape != (495, 633):
        raise ValueError(
            f"{KINECT_PATTERN_PATH}: dotPattern is {pattern.shape}, expected (495, 633)")
    return (pattern > 0).astype(np.uint8)


def _procedural_binary(tile_w: int, tile_h: int, density: float, seed: int) -> np.ndarray:
    """One pseudo-random tile with dots never 4-adjacent (like a diffractive pattern), 3×3 tiled."""
    rng = np.random.default_rng(seed)
    tile = np.zeros((tile_h, tile_w), dtype=np.uint8)
    target = round(density * tile_w * tile_h)
    # draw candidates in random order and keep those with no 4-neighbour already set
    order = rng.permutation(tile_w * tile_h)
    count = 0
    for idx in order:
        y, x = divmod(int(idx), tile_w)
        if (tile[y, x - 1] if x > 0 else 0) or (tile[y, x + 1] if x + 1 < tile_w else 0):
            continue
        if (tile[y - 1, x] if y > 0 else 0) or (tile[y + 1, x] if y + 1 < tile_h else 0):
            continue
        tile[y, x] = 1
        count += 1
        if count >= target:
            break
    return np.tile(tile, (3, 3))


def binary_pattern(preset: SensorPreset) -> np.ndarray:
    """The {0, 1} dot layout ``(H, W)`` of a preset."""
    if preset.pattern == "kinect":
        return _load_kinect_binary()
    if preset.pattern == "procedural":
        tw, th = preset.pattern_tile_px
        return _procedural_binary(tw, th, preset.pattern_density, preset.pattern_seed)
    raise ValueError(f"preset {preset.name}: unknown pattern kind {preset.pattern!r}")


@functools.lru_cache(maxsize=4)
def dot_pattern(preset: SensorPreset, projector_f: float) -> DotPattern:
    """Render the preset's pattern (cached): brightness spread, jitter, spots, vignetting."""
    binary = binary_pattern(preset)
    h, w = binary.shape
    s = int(preset.pattern_oversample)
    rng = np.random.default_rng([preset.pattern_seed, 7])
    ys, xs = np.nonzero(binary)
    n = len(xs)
    amp = np.exp(rng.normal(0.0, preset.dot_brightness_spread, n))
    tw, th = w // 3, h // 3
    # the registration dot: nearest to each tile centre
    for ty in range(3):
        for tx in range(3):
            cy, cx = ty * th + th // 2, tx * tw + tw // 2
            k = int(np.argmin((xs - cx) ** 2 + (ys - cy) ** 2))
            amp[k] = preset.registration_gain
    jx = rng.uniform(-1, 1, n) * preset.dot_position_jitter_px
    jy = rng.uniform(-1, 1, n) * preset.dot_position_jitter_px
    # splat each dot (weight amp * s^2 so that its native-pixel integral is amp) bilinearly
    fx = (xs + jx + 0.5) * s - 0.5
    fy = (ys + jy + 0.5) * s - 0.5
    x0 = np.floor(fx).astype(np.int64)
    y0 = np.floor(fy).astype(np.int64)
    ax = fx - x0
    ay = fy - y0
    fine = np.zeros((h * s, w * s), dtype=np.float64)
    weight = amp * s * s
    for dy, wy in ((0, 1 - ay), (1, ay)):
        for dx, wx in ((0, 1 - ax), (1, ax)):
            yy = np.clip(y0 + dy, 0, h * s - 1)
            xx = np.clip(x0 + dx, 0, w * s - 1)
            np.add.at(fine, (yy, xx), weight * wy * wx)
    sigma = preset.dot_sigma_px * s
    ksize = 2 * int(np.ceil(3.5 * sigma)) + 1
    fine = cv2.GaussianBlur(fine, (ksize, ksize), sigma, borderType=cv2.BORDER_CONSTANT)
    # projector vignetting: cos^p of the angle of the ray through each fine pixel
    cxp, cyp = (w - 1) / 2.0, (h - 1) / 2.0
    u = (np.arange(w * s) + 0.5) / s - 0.5
    v = (np.arange(h * s) + 0.5) / s - 0.5
    r2 = ((u[None, :] - cxp) ** 2 + (v[:, None] - cyp) ** 2) / (projector_f**2)
    fine *= (1.0 + r2) ** (-preset.projector_vignetting_power / 2.0)
    fine32 = fine.astype(np.float32)
    native = cv2.resize(fine32, (w, h), interpolation=cv2.INTER_AREA)
    fine32.setflags(write=False)
    native.setflags(write=False)
    binary.setflags(write=False)
    return DotPattern(fine=fine32, native=native, binary=binary, oversample=s)
