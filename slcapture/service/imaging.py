"""Image encodings at the service's edge: 16-bit PNG for data, 8-bit JPEG for a person's preview."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["encode_png16", "encode_preview_jpeg", "overlay_png", "to_display8"]


def encode_png16(image: np.ndarray) -> bytes:
    """A uint16 ``(H, W)`` image as PNG bytes (lossless)."""
    if image.dtype != np.uint16 or image.ndim != 2:
        raise ValueError(f"expected a 2-D uint16 image, got {image.dtype} {image.shape}")
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def to_display8(image: np.ndarray) -> np.ndarray:
    """Scale an image to uint8 for display: 0 → 0, the 99.5th percentile → 255."""
    img = np.asarray(image, dtype=np.float32)
    finite = img[np.isfinite(img)]
    top = float(np.percentile(finite, 99.5)) if finite.size else 0.0
    if top <= 0:
        return np.zeros(img.shape, np.uint8)
    return np.clip(np.nan_to_num(img) * (255.0 / top), 0, 255).astype(np.uint8)


def encode_preview_jpeg(image: np.ndarray, quality: int = 80) -> bytes:
    """An image (any dtype, ``(H, W)``) as a display-scaled 8-bit JPEG."""
    ok, buf = cv2.imencode(".jpg", to_display8(image), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def _silhouette(camera, primitive) -> np.ndarray:
    t, _ = primitive.intersect(np.zeros(3), camera.ray_image())
    return np.isfinite(t).astype(np.uint8)


def overlay_png(ir: np.ndarray, camera, refined, initial=None) -> bytes:
    """An 8-bit colour PNG: the IR image with the outline of ``refined`` (green) and ``initial``.

    Outlines are the silhouettes of the primitives' ray intersections
    (``primitive.intersect`` over ``camera.ray_image()``); a cuboid also gets
    its twelve edges (``camera.project`` of its corners), ``initial`` in red.
    """
    base = cv2.cvtColor(to_display8(ir), cv2.COLOR_GRAY2BGR)
    for primitive, colour in ((initial, (0, 0, 255)), (refined, (0, 255, 0))):
        if primitive is None:
            continue
        sil = _silhouette(camera, primitive)
        contours, _ = cv2.findContours(sil, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(base, contours, -1, colour, 1)
        if primitive.kind == "cuboid":
            corners = primitive.corners()
            if np.all(corners[:, 2] > 0):
                px = np.clip(camera.project(corners), -1e5, 1e5)
                for i in range(8):
                    for j in range(i + 1, 8):
                        if bin(i ^ j).count("1") == 1:  # corners differing in one sign
                            a = tuple(round(float(v)) for v in px[i])
                            b = tuple(round(float(v)) for v in px[j])
                            cv2.line(base, a, b, colour, 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", base)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()
