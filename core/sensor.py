"""The structured-light sensor model: projector pinhole and the full calibration.

``x_p = R @ x_c + t`` maps camera-frame points into the projector frame; the
projector is a pinhole with one focal length ``f`` (pixels of the pattern
image) and principal point ``(cx, cy)``; the pattern image ``S`` (float32,
``height × width``) holds relative intensities.

Identifiability (paper §4, and why the calibration is judged by the projector
centre and by virtual-view cost): a rotation of the projector about its own
centre, or a change of ``f``, can be absorbed by relabelling the pattern, so
``R`` and ``f`` alone are not meaningful measures of a calibration's quality.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.camera import CameraModel
from core.transforms import RigidTransform

__all__ = ["Calibration", "Projector"]


@dataclass(frozen=True)
class Projector:
    """The projector as a pinhole: pattern size (pixels), focal length and principal point."""

    width: int
    height: int
    f: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"projector size must be positive, got {self.width}x{self.height}")
        for name in ("f", "cx", "cy"):
            v = float(getattr(self, name))
            if not np.isfinite(v):
                raise ValueError(f"projector {name} must be finite, got {v}")
            object.__setattr__(self, name, v)
        if self.f <= 0:
            raise ValueError(f"projector focal length must be positive, got {self.f}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    def project(self, points_p: np.ndarray) -> np.ndarray:
        """Projector-frame points ``(..., 3)`` → pattern pixels ``(..., 2)``; NaN if ``z <= 0``."""
        points_p = np.asarray(points_p, dtype=np.float64)
        z = points_p[..., 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            inv_z = np.where(z > 0, 1.0 / np.where(z > 0, z, 1.0), np.nan)
        u = self.f * points_p[..., 0] * inv_z + self.cx
        v = self.f * points_p[..., 1] * inv_z + self.cy
        return np.stack([u, v], axis=-1)

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Pattern pixels ``(..., 2)`` → projector-frame ray directions, scaled to ``z = 1``."""
        pixels = np.asarray(pixels, dtype=np.float64)
        x = (pixels[..., 0] - self.cx) / self.f
        y = (pixels[..., 1] - self.cy) / self.f
        return np.stack([x, y, np.ones_like(x)], axis=-1)

    def in_pattern(self, pixels: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether pattern pixels ``(..., 2)`` fall inside the pattern (bilinear lookup works)."""
        u, v = pixels[..., 0], pixels[..., 1]
        return (
            np.isfinite(u) & np.isfinite(v)
            & (u >= margin) & (u <= self.width - 1 - margin)
            & (v >= margin) & (v <= self.height - 1 - margin)
        )

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "f": self.f, "cx": self.cx,
                "cy": self.cy}


@dataclass(frozen=True)
class Calibration:
    """Everything the refiner needs: camera, projector, camera→projector transform and pattern.

    ``quality`` holds the figures the calibration measured; ``extra`` holds
    unknown keys of the file it was read from, so that a rewrite preserves them; ``device``
    the camera it belongs to (``core.trust.calibration_problem`` compares it).
    """

    camera: CameraModel
    projector: Projector
    camera_to_projector: RigidTransform
    pattern: np.ndarray
    quality: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    psf_sigma_px: float = 0.0
    device: dict = field(default_factory=dict)
    """The camera the calibration belongs to: ``{"vendor", "model", "serial"}`` of the
    recording it was solved from (empty: unknown — a file from before it was recorded)."""
    """The camera blur the pattern does not hold (Gaussian σ, camera pixels): what a virtual
    view rendered from ``pattern`` must be blurred by in image space to look like the camera's
    image (estimated by the calibration from its planes; 0: not modelled)."""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.psf_sigma_px) and 0.0 <= self.psf_sigma_px <= 10.0):
            raise ValueError(f"psf_sigma_px must be in [0, 10] px, got {self.psf_sigma_px}")
        pattern = np.asarray(self.pattern, dtype=np.float32)
        if pattern.shape != (self.projector.height, self.projector.width):
            raise ValueError(
                f"pattern is {pattern.shape[1]}x{pattern.shape[0]} but the projector is "
                f"{self.projector.width}x{self.projector.height}"
            )
        object.__setattr__(self, "pattern", pattern)

    @property
    def projector_center_c(self) -> np.ndarray:
        """The projector's centre of projection in the camera frame (metres)."""
        return self.camera_to_projector.center_in_a

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.projector_center_c))
