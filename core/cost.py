"""Local-mean normalisation and the masked cost of paper eq. 4 and 7–9.

Each pixel of the observed image ``I`` and of the virtual image ``V`` is
divided by the mean of its ``window × window`` neighbourhood (a box filter,
i.e. an integral image). Inside a mask ``m`` the mean is taken over the
masked pixels only, so that a primitive's border and its occluders do not
leak into the normalisation::

    V' = V · B(m) / B(V m)        (B: the box sum, zero outside the image)

The cost is the mean squared difference of ``I'`` and ``V'`` over the
primitive's mask eroded at its border (paper §6: border pixels are outliers).

``normalize_local_mean_jacobian`` carries a Jacobian ``dV/dθ`` through that
linear-fractional map (the mask held fixed)::

    dV'/dθ = (dV/dθ) B(m) / B(V m) − V B(m) B((dV/dθ) m) / B(V m)²
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

__all__ = [
    "MIN_LOCAL_MEAN",
    "cost_mask",
    "erode_mask",
    "label_boxes",
    "masked_cost",
    "normalize_local_mean",
    "normalize_local_mean_jacobian",
    "normalize_local_mean_labels",
    "normalize_local_mean_labels_jacobian",
]

MIN_LOCAL_MEAN = 1e-6
"""Local means below this (a dark or empty neighbourhood) give 0 and are left out of the cost."""


def _check_window(window: int) -> int:
    window = int(window)
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be a positive odd number of pixels, got {window}")
    return window


def _box_sum(image: np.ndarray, window: int) -> np.ndarray:
    # cv2.boxFilter keeps float32; zero padding so that the masked mean is exact at borders
    return cv2.boxFilter(image, -1, (window, window), normalize=False,
                         borderType=cv2.BORDER_CONSTANT)


def _prepare(img: np.ndarray, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    img = np.asarray(img)
    if img.ndim != 2:
        raise ValueError(f"image must be 2-D (H, W), got shape {img.shape}")
    img = img.astype(np.float32, copy=False)
    if mask is None:
        m = np.ones(img.shape, dtype=np.float32)
    else:
        mask = np.asarray(mask)
        if mask.shape != img.shape:
            raise ValueError(f"mask shape {mask.shape} differs from the image's {img.shape}")
        m = (mask != 0).astype(np.float32)
    return img, m


def normalize_local_mean(img: np.ndarray, window: int = 11,
                         mask: np.ndarray | None = None) -> np.ndarray:
    """``img / local mean`` over a ``window × window`` neighbourhood (within ``mask`` if given).

    ``img`` ``(H, W)`` any real dtype; ``mask`` ``(H, W)`` non-zero = use.
    Returns float32 ``(H, W)``: 0 outside the mask and where the local mean is
    below ``MIN_LOCAL_MEAN``.
    """
    window = _check_window(window)
    img, m = _prepare(img, mask)
    im = img * m
    mean_num = _box_sum(im, window)
    count = _box_sum(m, window)
    ok = (m > 0) & (mean_num > MIN_LOCAL_MEAN * np.maximum(count, 1.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(ok, im * count / np.where(ok, mean_num, 1.0), 0.0)
    return out.astype(np.float32)


def normalize_local_mean_labels(img: np.ndarray, labels: np.ndarray,
                                window: int = 11, *, boxes: list | None = None) -> np.ndarray:
    """``img`` normalised by its local mean within each region of ``labels`` separately.

    ``labels`` ``(H, W)`` integers, 0 = outside; each pixel with label ``k > 0`` is
    divided by the mean of the ``window × window`` neighbours that carry label ``k``
    (``normalize_local_mean(img, window, labels == k)`` on those pixels). Regions of
    different albedo or shading (the faces of a box, the floor around it) then do not
    darken or brighten each other at their borders. Returns float32 ``(H, W)``, 0 at label 0.
    ``boxes``: ``label_boxes(labels)`` when the caller has it already.
    """
    img = np.asarray(img)
    labels = np.asarray(labels)
    if labels.shape != img.shape:
        raise ValueError(f"labels shape {labels.shape} differs from the image's {img.shape}")
    window = _check_window(window)
    img = img.astype(np.float32, copy=False)
    out = np.zeros(img.shape, dtype=np.float32)
    for k, box in label_boxes(labels) if boxes is None else boxes:
        # normalize_local_mean(img[box], window, region) on the region's pixels, inlined: the
        # label's bounding box holds all its pixels, so its box sums there are exact
        region = labels[box] == k
        m = region.astype(np.float32)
        im = img[box] * m
        mean_num = _box_sum(im, window)
        count = _box_sum(m, window)
        ok = region & (mean_num > MIN_LOCAL_MEAN * np.maximum(count, 1.0))
        out[box][ok] = im[ok] * count[ok] / mean_num[ok]
    return out


def label_boxes(labels: np.ndarray) -> list[tuple[int, tuple[slice, slice]]]:
    """``(label, bounding slices)`` of every label > 0 present (pixels outside a label's
    bounding box do not enter its box sums: they are outside its mask)."""
    labels = np.asarray(labels)
    if labels.size == 0:
        return []
    if labels.min() < 0:
        raise ValueError("labels must be >= 0 (0 = outside)")
    boxes = ndimage.find_objects(labels.astype(np.int32, copy=False))
    return [(k + 1, b) for k, b in enumerate(boxes) if b is not None]


def normalize_local_mean_labels_jacobian(
    img: np.ndarray, jac: np.ndarray, labels: np.ndarray, window: int = 11, *,
    boxes: list | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``normalize_local_mean_labels`` and its Jacobian (the labels held fixed).

    ``img`` ``(H, W)``, ``jac`` ``(P, H, W)``, ``labels`` ``(H, W)`` (0 = outside);
    returns ``(img' float32 (H, W), jac' float32 (P, H, W))``, 0 at label 0.
    """
    img = np.asarray(img)
    labels = np.asarray(labels)
    if labels.shape != img.shape:
        raise ValueError(f"labels shape {labels.shape} differs from the image's {img.shape}")
    jac = np.asarray(jac, dtype=np.float32)
    out = np.zeros(img.shape, dtype=np.float32)
    jout = np.zeros(jac.shape, dtype=np.float32)
    for k, box in label_boxes(labels) if boxes is None else boxes:
        region = labels[box] == k
        o, j = normalize_local_mean_jacobian(img[box], jac[(slice(None), *box)], window, region)
        out[box][region] = o[region]
        jout[(slice(None), *box)][:, region] = j[:, region]
    return out, jout


def normalize_local_mean_jacobian(
    img: np.ndarray, jac: np.ndarray, window: int = 11, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image and its Jacobian.

    ``img`` ``(H, W)``, ``jac`` ``(P, H, W)`` = ``d img / dθ_k`` (one contiguous
    image per parameter); returns ``(img' float32 (H, W), jac' float32 (P, H, W))``
    with ``img'`` equal to ``normalize_local_mean(img, window, mask)`` (to float32 rounding).
    """
    window = _check_window(window)
    img, m = _prepare(img, mask)
    jac = np.asarray(jac, dtype=np.float32)
    if jac.ndim != 3 or jac.shape[1:] != img.shape:
        raise ValueError(f"jacobian must be (P, H, W) with (H, W) = {img.shape}, got {jac.shape}")
    im = img * m
    s_v = _box_sum(im, window)
    count = _box_sum(m, window)
    ok = (m > 0) & (s_v > MIN_LOCAL_MEAN * np.maximum(count, 1.0))
    inv = np.where(ok, 1.0 / np.where(ok, s_v, 1.0), 0.0).astype(np.float32)
    scale = count * inv                        # B(m) / B(Vm), 0 where not ok
    out = im * scale
    out_inv = out * inv
    jout = np.empty_like(jac)
    for k in range(jac.shape[0]):
        jm = jac[k] * m
        s_j = _box_sum(jm, window)
        np.multiply(jm, scale, out=jout[k])
        jout[k] -= out_inv * s_j
    return out.astype(np.float32, copy=False), jout


def erode_mask(mask: np.ndarray, radius_px: int) -> np.ndarray:
    """``mask`` ``(H, W)`` eroded by a disc of ``radius_px`` (0 = unchanged); bool.

    Pixels outside the image count as outside the mask.
    """
    m = np.asarray(mask) != 0
    radius_px = int(radius_px)
    if radius_px < 0:
        raise ValueError(f"erosion radius must be >= 0 pixels, got {radius_px}")
    if radius_px == 0:
        return m
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))
    # constant 0 border: the image edge is a border of the segment too
    out = cv2.erode(m.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return out.astype(bool)


def cost_mask(valid: np.ndarray, mask: np.ndarray | None = None, erode_px: int = 3) -> np.ndarray:
    """The pixels the cost runs over: ``erode(mask ∧ valid, erode_px)``; bool ``(H, W)``."""
    v = np.asarray(valid) != 0
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != v.shape:
            raise ValueError(f"mask shape {mask.shape} differs from the image's {v.shape}")
        v = v & (mask != 0)
    return erode_mask(v, erode_px)


def masked_cost(observed_norm: np.ndarray, virtual_norm: np.ndarray, mask: np.ndarray) -> float:
    """Mean squared difference of two normalised images over ``mask`` (paper eq. 9).

    Raises ``ValueError`` when the mask selects no pixel or the shapes differ.
    """
    a = np.asarray(observed_norm, dtype=np.float32)
    b = np.asarray(virtual_norm, dtype=np.float32)
    m = np.asarray(mask) != 0
    if a.shape != b.shape or a.shape != m.shape:
        raise ValueError(
            f"shapes differ: observed {a.shape}, virtual {b.shape}, mask {m.shape}"
        )
    n = int(np.count_nonzero(m))
    if n == 0:
        raise ValueError("the cost mask selects no pixel")
    d = (a[m] - b[m]).astype(np.float64)
    return float(d @ d / n)
