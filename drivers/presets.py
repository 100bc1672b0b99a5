"""Nominal IR-camera intrinsics for devices that do not report their own.

A preset is a pinhole at a reference resolution (640 × 480 for all of these),
scaled to the resolution the device streams. The figures are the published
approximate values (see ``/work/shared/data/README.md`` and DESIGN.md): Orbbec
Astra ≈ 570 px, Kinect v1 ≈ 580 px, PrimeSense PS1080 devices ≈ 570 px. They
are good to a few per cent — enough to start a calibration, never a substitute
for one. Frames built from a preset say so in ``extra["intrinsics_source"]``.

This table belongs to the real drivers; the simulator keeps its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from core.camera import CameraModel

__all__ = ["PRESETS", "CameraPreset", "camera_from_fov", "preset_camera", "preset_for_usb"]


@dataclass(frozen=True)
class CameraPreset:
    """Nominal intrinsics at ``width × height`` (pixels); principal point at the image centre."""

    key: str
    description: str
    width: int
    height: int
    focal_px: float

    def camera(self, width: int, height: int) -> CameraModel:
        """The preset scaled to a ``width × height`` stream (same field of view horizontally).

        A stream with extra rows at the same horizontal scale (Kinect IR 640 × 488)
        keeps the focal length and centres the principal point on its own rows.
        """
        if width <= 0 or height <= 0:
            raise ValueError(f"stream size must be positive, got {width}x{height}")
        f = self.focal_px * width / self.width
        return CameraModel(
            width=width, height=height, fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0
        )


PRESETS: dict[str, CameraPreset] = {
    p.key: p
    for p in (
        CameraPreset("astra", "Orbbec Astra family IR camera (nominal)", 640, 480, 570.0),
        CameraPreset("kinect_v1", "Microsoft Kinect v1 IR camera (nominal)", 640, 480, 580.0),
        CameraPreset("primesense", "PrimeSense PS1080 IR camera (nominal)", 640, 480, 570.0),
        CameraPreset("generic", "unknown structured-light IR camera (nominal)", 640, 480, 570.0),
    )
}

#: USB vendor id → preset key
_VENDOR_PRESET = {0x2BC5: "astra", 0x045E: "kinect_v1", 0x1D27: "primesense"}


def preset_camera(key: str, width: int, height: int) -> CameraModel:
    """The camera model of preset ``key`` at ``width × height``; ``KeyError`` names known keys."""
    try:
        preset = PRESETS[key]
    except KeyError:
        raise KeyError(
            f"no intrinsics preset {key!r}; known: {', '.join(sorted(PRESETS))}"
        ) from None
    return preset.camera(width, height)


def preset_for_usb(vid: int | None) -> str:
    """The preset key for a USB vendor id (``generic`` when unknown or None)."""
    return _VENDOR_PRESET.get(vid if vid is not None else -1, "generic")


def camera_from_fov(width: int, height: int, hfov_rad: float, vfov_rad: float) -> CameraModel:
    """A pinhole from the horizontal and vertical fields of view (radians), centred principal point.

    ``fx = (W / 2) / tan(hfov / 2)``, ``fy = (H / 2) / tan(vfov / 2)`` — what
    OpenNI2 devices report instead of a camera matrix.
    """
    for name, fov in (("hfov_rad", hfov_rad), ("vfov_rad", vfov_rad)):
        if not (math.isfinite(fov) and 0.0 < fov < math.pi):
            raise ValueError(f"{name} must be in (0, pi), got {fov}")
    fx = (width / 2.0) / math.tan(hfov_rad / 2.0)
    fy = (height / 2.0) / math.tan(vfov_rad / 2.0)
    return CameraModel(
        width=width, height=height, fx=fx, fy=fy, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0
    )
