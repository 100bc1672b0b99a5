"""Image encodings at the service's edge: 16-bit PNG for data, 8-bit JPEG for a person's preview."""

from __future__ import annotations

import cv2
import numpy as np
from fastapi.responses import Response, StreamingResponse

__all__ = [
    "JPEGResponse",
    "MJPEGResponse",
    "PNGResponse",
    "encode_png8",
    "encode_png16",
    "encode_preview_jpeg",
    "preview_with_board",
    "to_display8",
]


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


def preview_with_board(image: np.ndarray, board_size: tuple[int, int] | None,
                       quality: int = 80) -> tuple[bytes, bool | None]:
    """The preview JPEG with the checkerboard's inner corners drawn where they are found
    (``core.intrinsics.find_checkerboard``; a red frame when not); ``(jpeg, found)`` —
    ``found`` is None when no ``board_size`` (cols, rows) was asked for."""
    if board_size is None:
        return encode_preview_jpeg(image, quality), None
    from core.intrinsics import Checkerboard, find_checkerboard

    corners = find_checkerboard(image, Checkerboard(board_size[0], board_size[1], 1.0))
    canvas = cv2.cvtColor(to_display8(image), cv2.COLOR_GRAY2BGR)
    if corners is not None:
        # drawChessboardCorners wants float32 (N, 1, 2) corners
        cv2.drawChessboardCorners(canvas, board_size,
                                  corners.astype(np.float32).reshape(-1, 1, 2), True)
    else:
        h, w = canvas.shape[:2]
        cv2.rectangle(canvas, (1, 1), (w - 2, h - 2), (0, 0, 255), 3)
    ok, buf = cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes(), corners is not None


def encode_png8(image: np.ndarray) -> bytes:
    """An 8-bit grey or BGR image as PNG bytes."""
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


class PNGResponse(Response):
    """A PNG answer (so that OpenAPI documents ``image/png``, not JSON)."""

    media_type = "image/png"


class JPEGResponse(Response):
    media_type = "image/jpeg"


class MJPEGResponse(StreamingResponse):
    media_type = "multipart/x-mixed-replace; boundary=frame"
