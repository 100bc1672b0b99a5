"""The IR camera: a pinhole with optional lens distortion.

Conventions (see DESIGN.md): camera frame x right, y down, z forward, metres;
pixel centres at integer coordinates (OpenCV's convention).

Distortion models, all in OpenCV's parameterisation so that calibrations made
with ``cv2.calibrateCamera`` / ``cv2.fisheye.calibrate`` load unchanged:

- ``none``: the pinhole alone.
- ``brown`` (Brown–Conrady): ``coeffs = (k1, k2, p1, p2[, k3])`` acting on the
  normalised image point ``(x, y) = (X/Z, Y/Z)``.
- ``kannala_brandt`` (the fisheye model of the second seed, OpenCV's
  ``cv2.fisheye``): ``coeffs = (k1, k2, k3, k4)``; the angle ``θ`` of a ray to
  the optical axis maps to ``θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)`` and
  the normalised point is ``(θd / r) (x, y)`` with ``r = |(x, y)|``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["DISTORTION_MODELS", "CameraModel", "Distortion"]

DISTORTION_MODELS = ("none", "brown", "kannala_brandt")
_N_COEFFS = {"none": (0,), "brown": (4, 5), "kannala_brandt": (4,)}


@dataclass(frozen=True)
class Distortion:
    """Lens distortion: a model name and its coefficients (OpenCV order)."""

    model: str = "none"
    coeffs: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.model not in DISTORTION_MODELS:
            raise ValueError(
                f"distortion model {self.model!r} is not one of {', '.join(DISTORTION_MODELS)}"
            )
        coeffs = tuple(float(c) for c in self.coeffs)
        if self.model == "none" and coeffs and any(c != 0.0 for c in coeffs):
            raise ValueError("distortion model 'none' takes no coefficients")
        if self.model == "none":
            coeffs = ()
        if len(coeffs) not in _N_COEFFS[self.model]:
            raise ValueError(
                f"distortion model {self.model!r} takes "
                f"{' or '.join(map(str, _N_COEFFS[self.model]))} coefficients, got {len(coeffs)}"
            )
        if not all(np.isfinite(coeffs)):
            raise ValueError("distortion coefficients must be finite")
        object.__setattr__(self, "coeffs", coeffs)

    @property
    def is_identity(self) -> bool:
        """Whether ``distort`` is the identity. Not so for Kannala–Brandt with zero
        coefficients: that is the equidistant fisheye ``θd = θ``, not the pinhole."""
        return self.model == "none" or (
            self.model == "brown" and all(c == 0.0 for c in self.coeffs)
        )

    def opencv_coeffs(self) -> np.ndarray:
        """Coefficients as OpenCV wants them (float64 row; Brown padded to 5)."""
        if self.model == "brown":
            return np.array([*self.coeffs, 0.0][:5] if len(self.coeffs) == 4 else self.coeffs)
        return np.array(self.coeffs, dtype=np.float64)

    # -- the distortion maps on normalised coordinates -------------------------------

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Ideal normalised points ``(..., 2)`` → distorted normalised points ``(..., 2)``."""
        xy = np.asarray(xy, dtype=np.float64)
        if self.is_identity:
            return xy.copy()
        x, y = xy[..., 0], xy[..., 1]
        if self.model == "brown":
            k1, k2, p1, p2, k3 = (*self.coeffs, 0.0)[:5]
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            return np.stack([xd, yd], axis=-1)
        # Kannala–Brandt
        r = np.hypot(x, y)
        theta = np.arctan(r)
        theta_d = _kb_theta_d(theta, self.coeffs)
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(r > 1e-12, theta_d / np.where(r > 1e-12, r, 1.0), 1.0)
        return xy * scale[..., None]

    def undistort(self, xy_d: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Distorted normalised points ``(..., 2)`` → ideal normalised points.

        Brown: Newton iterations on the 2-D map, started at the distorted point.
        Kannala–Brandt: Newton on ``θd(θ)`` for the ray angle. Both converge to
        machine precision within the models' usable field of view.
        """
        xy_d = np.asarray(xy_d, dtype=np.float64)
        if self.is_identity:
            return xy_d.copy()
        if self.model == "kannala_brandt":
            rd = np.hypot(xy_d[..., 0], xy_d[..., 1])
            theta = rd.copy()
            k = self.coeffs
            for _ in range(iterations):
                t2 = theta * theta
                f = _kb_theta_d(theta, k) - rd
                df = 1.0 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
                theta = theta - f / df
            theta = np.clip(theta, 0.0, np.pi / 2 - 1e-9)
            with np.errstate(invalid="ignore", divide="ignore"):
                scale = np.where(rd > 1e-12, np.tan(theta) / np.where(rd > 1e-12, rd, 1.0), 1.0)
            return xy_d * scale[..., None]
        # Brown: Newton with the analytic 2x2 Jacobian.
        xy = xy_d.copy()
        k1, k2, p1, p2, k3 = (*self.coeffs, 0.0)[:5]
        for _ in range(iterations):
            x, y = xy[..., 0], xy[..., 1]
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
            fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xy_d[..., 0]
            fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - xy_d[..., 1]
            j11 = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
            j12 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            j21 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            j22 = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
            det = j11 * j22 - j12 * j21
            dx = (j22 * fx - j12 * fy) / det
            dy = (-j21 * fx + j11 * fy) / det
            xy = np.stack([x - dx, y - dy], axis=-1)
            if np.nanmax(np.abs(dx) + np.abs(dy), initial=0.0) < 1e-15:
                break
        return xy

    def to_dict(self) -> dict:
        return {"model": self.model, "coeffs": list(self.coeffs)}


def _kb_theta_d(theta: np.ndarray, k: tuple[float, ...]) -> np.ndarray:
    t2 = theta * theta
    return theta * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of the IR camera: image size, focal lengths and principal point (pixels)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: Distortion = field(default_factory=Distortion)

    def __post_init__(self) -> None:
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        for name in ("fx", "fy", "cx", "cy"):
            v = float(getattr(self, name))
            if not np.isfinite(v):
                raise ValueError(f"camera {name} must be finite, got {v}")
            object.__setattr__(self, name, v)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"camera focal lengths must be positive, got {self.fx}, {self.fy}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def K(self) -> np.ndarray:
        """The 3×3 camera matrix (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape as numpy wants it: ``(height, width)``."""
        return (self.height, self.width)

    def project(self, points_c: np.ndarray) -> np.ndarray:
        """Points in the camera frame ``(..., 3)`` → pixels ``(..., 2)``.

        Precondition: ``z > 0``; points with ``z <= 0`` come back as NaN.
        """
        points_c = np.asarray(points_c, dtype=np.float64)
        z = points_c[..., 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            inv_z = np.where(z > 0, 1.0 / np.where(z > 0, z, 1.0), np.nan)
        xy = points_c[..., :2] * inv_z[..., None]
        xy = self.distortion.distort(xy)
        u = self.fx * xy[..., 0] + self.cx
        v = self.fy * xy[..., 1] + self.cy
        return np.stack([u, v], axis=-1)

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels ``(..., 2)`` → camera-frame ray directions ``(..., 3)``, scaled to ``z = 1``.

        ``unproject(p) * Z`` is the point at depth ``Z`` seen at pixel ``p``.
        """
        pixels = np.asarray(pixels, dtype=np.float64)
        xd = (pixels[..., 0] - self.cx) / self.fx
        yd = (pixels[..., 1] - self.cy) / self.fy
        xy = self.distortion.undistort(np.stack([xd, yd], axis=-1))
        return np.concatenate([xy, np.ones((*xy.shape[:-1], 1))], axis=-1)

    def pixel_grid(self) -> np.ndarray:
        """Pixel centres of the whole image, ``(height, width, 2)`` as ``(u, v)``."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64),
                           np.arange(self.height, dtype=np.float64))
        return np.stack([u, v], axis=-1)

    def ray_image(self) -> np.ndarray:
        """Ray directions (``z = 1``) through every pixel centre, ``(height, width, 3)``."""
        return self.unproject(self.pixel_grid())

    def scaled(self, factor: float) -> CameraModel:
        """The same camera with its image resampled by ``factor`` (e.g. 0.5 for half size).

        Pixel centres stay at integer coordinates: ``c' = (c + 0.5) * factor - 0.5``.
        """
        return CameraModel(
            width=max(1, round(self.width * factor)),
            height=max(1, round(self.height * factor)),
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            distortion=self.distortion,
        )

    def to_dict(self) -> dict:
        """The ``camera`` block of the recording and calibration formats."""
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "distortion": self.distortion.to_dict(),
        }
