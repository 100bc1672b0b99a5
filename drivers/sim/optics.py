"""Materials, lens blur and the IR sensor: albedo textures, defocus, shot/read noise, 10 bits.

- Textures are solid textures in object coordinates: a checkerboard (optionally bounded
  to ``squares`` = [columns, rows] centred on the object, white outside) and
  two-octave value noise.
- Blur: a Gaussian PSF of ``psf_sigma_px`` plus defocus growing with
  ``|1/z - 1/z_focus|``; implemented as a per-pixel blend between a few
  Gaussian blur levels chosen by the pixel's depth. Opt-in PSF shapes of the same σ:
  a pillbox (uniform disc) or a Gaussian with a wide halo.
- Sensor: expected signal in DN → electrons (``electrons_per_dn``) → Poisson
  shot noise → + Gaussian read noise → rounding → clipping at 0 and the
  saturation level (10 bits, 1023).
"""

from __future__ import annotations

import cv2
import numpy as np

from drivers.sim.scene import Material

__all__ = ["albedo_at", "blur_sigma_px", "defocus", "masked_blur", "pillbox_kernel",
           "sensor_readout", "speckle_intensity", "value_noise"]

_SPECKLE_TABLE = 1 << 20  # complex Gaussian values hashed from the lattice cells


def _lattice_corners(points: np.ndarray):
    """The 8 lattice corners around each of ``points (N, 3)`` (spacing 1) with smoothstep
    weights: yields ``(cx, cy, cz, w)``, integer corner coordinates ``(N,)`` and weights
    ``(N,)`` that sum to 1."""
    base = np.floor(points)
    f = points - base
    f = f * f * (3.0 - 2.0 * f)  # smoothstep
    b = base.astype(np.int64)
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1.0 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1.0 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1.0 - f[:, 2]
                yield b[:, 0] + dx, b[:, 1] + dy, b[:, 2] + dz, wx * wy * wz


def value_noise(points: np.ndarray, seed: int) -> np.ndarray:
    """Smooth pseudo-random values in [0, 1] at ``points (N, 3)`` (lattice spacing 1)."""
    rng = np.random.default_rng([int(seed), 0x7E47])
    perm = rng.permutation(256).astype(np.int64)
    values = rng.uniform(0.0, 1.0, 256)
    p = np.asarray(points, dtype=np.float64)
    out = np.zeros(len(p))
    for cx, cy, cz, w in _lattice_corners(p):
        h = perm[cx & 255]
        h = perm[(h + cy) & 255]
        h = perm[(h + cz) & 255]
        out += w * values[h]
    return out


def albedo_at(material: Material, local: np.ndarray) -> np.ndarray:
    """Albedo ``(N,)`` at object coordinates ``local (N, 3)``."""
    n = len(local)
    albedo = np.full(n, material.albedo)
    tex = material.texture
    if tex is None:
        return albedo
    if tex.kind == "checker":
        sq = tex.params["square_m"]
        x = local[:, 0] - tex.params["offset_m"][0]
        y = local[:, 1] - tex.params["offset_m"][1]
        if "squares" in tex.params:
            cols, rows = tex.params["squares"]
            # squares counted from the board's corner so that the corners are symmetric
            gx = np.floor(x / sq + cols / 2.0)
            gy = np.floor(y / sq + rows / 2.0)
            inside = (gx >= 0) & (gx < cols) & (gy >= 0) & (gy < rows)
        else:
            gx, gy = np.floor(x / sq), np.floor(y / sq)
            inside = np.ones(n, dtype=bool)
        dark = ((gx + gy) % 2 == 0) & inside
        return np.where(dark, tex.params["dark_albedo"], albedo)
    # value noise: two octaves, contrast scales the deviation from the base albedo
    s = tex.params["scale_m"]
    noise = 0.65 * value_noise(local / s, tex.params["seed"])
    noise += 0.35 * value_noise(local / (0.4 * s), tex.params["seed"] + 1)
    return np.clip(albedo * (1.0 + tex.params["contrast"] * 2.0 * (noise - 0.5)), 0.0, 1.0)


def speckle_intensity(points: np.ndarray, grain_m: float, seed: int) -> np.ndarray:
    """Fully developed speckle intensity ``(N,)`` (exponential statistics, mean 1, contrast 1)
    at surface points ``points (N, 3)`` (camera frame, metres).

    The complex amplitude is a circular Gaussian random field over space: unit-variance
    complex normals on a lattice of spacing ``grain_m`` (hashed from the cell), blended with
    smoothstep weights and renormalised by ``sqrt(Σ w²)`` so that the amplitude is a unit
    circular Gaussian at every point; ``|A|²`` is then exactly exponential with mean 1. The
    field is a function of the point: static for a static scene, decorrelated when the
    surface moves or tilts by more than about a grain.
    """
    rng = np.random.default_rng([int(seed), 0x5BEC])
    table = (rng.normal(size=_SPECKLE_TABLE) + 1j * rng.normal(size=_SPECKLE_TABLE)) / np.sqrt(2)
    q = np.asarray(points, dtype=np.float64) / float(grain_m)
    amp = np.zeros(len(q), dtype=np.complex128)
    wsum = np.zeros(len(q))
    for cx, cy, cz, w in _lattice_corners(q):
        h = (cx * 73856093) ^ (cy * 19349663) ^ (cz * 83492791)
        amp += w * table[h & (_SPECKLE_TABLE - 1)]
        wsum += w * w
    return (amp.real**2 + amp.imag**2) / wsum


def masked_blur(image: np.ndarray, mask: np.ndarray, sigma_px: np.ndarray) -> np.ndarray:
    """Blur ``image (H, W)`` inside ``mask`` only (normalised convolution: light does not leak
    in from outside the mask), with a per-pixel Gaussian ``sigma_px (H, W)``; pixels outside
    the mask are returned unchanged."""
    m = mask.astype(np.float32)
    img = np.asarray(image, dtype=np.float32)
    sig = np.where(mask, sigma_px, float(np.max(sigma_px[mask])) if np.any(mask) else 0.0)
    num = defocus(img * m, sig)
    den = defocus(m, sig)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(mask & (den > 1e-6), num / np.maximum(den, 1e-6), img)
    return out.astype(np.float32)


def blur_sigma_px(depth_m: np.ndarray, psf_sigma_px: float, defocus_px_m: float,
                  focus_distance_m: float) -> np.ndarray:
    """Blur standard deviation (pixels) at each depth: PSF ⊕ defocus (added in quadrature)."""
    with np.errstate(divide="ignore"):
        inv = np.where(np.isfinite(depth_m) & (depth_m > 0), 1.0 / depth_m, 0.0)
    defocus = defocus_px_m * np.abs(inv - 1.0 / focus_distance_m)
    return np.sqrt(psf_sigma_px**2 + defocus**2)


def defocus(image: np.ndarray, sigma_px: np.ndarray, levels: int = 4, shape: str = "gaussian",
            halo_fraction: float = 0.1, halo_sigma_px: float = 3.0) -> np.ndarray:
    """Blur ``image (H, W)`` with a per-pixel PSF of standard deviation ``sigma_px (H, W)``
    per axis (blend of levels). ``shape``: ``gaussian``; ``pillbox`` (a uniform disc of
    radius 2σ: its per-axis σ is the radius / 2); ``halo`` (``1 − halo_fraction`` of the
    Gaussian plus ``halo_fraction`` of a Gaussian of ``halo_sigma_px``: stray light)."""
    lo, hi = float(np.min(sigma_px)), float(np.max(sigma_px))
    img = np.asarray(image, dtype=np.float32)
    if shape == "gaussian":
        blur = _gauss
    elif shape == "pillbox":
        blur = _pillbox
    elif shape == "halo":
        def blur(im: np.ndarray, sigma: float) -> np.ndarray:
            return ((1.0 - halo_fraction) * _gauss(im, sigma)
                    + halo_fraction * _gauss(im, halo_sigma_px)).astype(np.float32)
    else:
        raise ValueError(f"unknown PSF shape {shape!r}; expected gaussian, pillbox or halo")
    if hi - lo < 0.05:
        return blur(img, 0.5 * (lo + hi))
    sigmas = np.linspace(lo, hi, levels)
    stack = [blur(img, s) for s in sigmas]
    pos = (sigma_px - lo) / (hi - lo) * (levels - 1)
    k = np.clip(np.floor(pos).astype(np.int64), 0, levels - 2)
    w = (pos - k).astype(np.float32)
    out = np.zeros_like(img)
    for j in range(levels - 1):
        sel = k == j
        out[sel] = (1.0 - w[sel]) * stack[j][sel] + w[sel] * stack[j + 1][sel]
    return out


def pillbox_kernel(radius_px: float, oversample: int = 16) -> np.ndarray:
    """A uniform disc of ``radius_px`` as a normalised float32 kernel (odd size), each tap the
    disc's area inside that pixel (``oversample²`` sub-samples)."""
    half = int(np.ceil(radius_px - 0.5)) if radius_px > 0.5 else 0
    n = 2 * half + 1
    sub = (np.arange(n * oversample) + 0.5) / oversample - 0.5 - half
    inside = (sub[None, :] ** 2 + sub[:, None] ** 2) <= radius_px**2
    k = inside.reshape(n, oversample, n, oversample).mean(axis=(1, 3))
    if k.sum() == 0:  # a disc smaller than the sub-sample spacing: a delta
        k[half, half] = 1.0
    return (k / k.sum()).astype(np.float32)


def _pillbox(img: np.ndarray, sigma: float) -> np.ndarray:
    return cv2.filter2D(img, -1, pillbox_kernel(2.0 * sigma), borderType=cv2.BORDER_REFLECT)


def _gauss(img: np.ndarray, sigma: float) -> np.ndarray:
    ksize = 2 * int(np.ceil(3.0 * sigma)) + 1
    return cv2.GaussianBlur(img, (ksize, ksize), sigma, borderType=cv2.BORDER_REFLECT)


def sensor_readout(signal_dn: np.ndarray, rng: np.random.Generator, electrons_per_dn: float,
                   read_noise_dn: float, saturation_dn: int,
                   noise_scale: float = 1.0) -> np.ndarray:
    """Expected signal ``(H, W)`` in DN → a noisy, quantised, saturated uint16 image.

    ``noise_scale`` < 1 models an average of several exposures (the factory reference).
    """
    mean = np.maximum(np.asarray(signal_dn, dtype=np.float64), 0.0)
    electrons = mean * electrons_per_dn
    shot = rng.poisson(electrons).astype(np.float64) - electrons
    read = rng.normal(0.0, read_noise_dn, mean.shape)
    noisy = mean + noise_scale * (shot / electrons_per_dn + read)
    return np.clip(np.rint(noisy), 0, saturation_dn).astype(np.uint16)
