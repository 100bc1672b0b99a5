"""Rigid transforms and rotation parameterisations (float64 throughout)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["RigidTransform", "is_rotation", "matrix_to_rotvec", "rotvec_to_matrix"]


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vector ``(3,)`` (axis × angle, radians) → 3×3 rotation matrix (Rodrigues)."""
    w = np.asarray(rotvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-8:
        # second-order Taylor expansion keeps the map smooth at the origin
        return np.eye(3) + k + 0.5 * (k @ k)
    a = np.sin(theta) / theta
    b = (1.0 - np.cos(theta)) / (theta * theta)
    return np.eye(3) + a * k + b * (k @ k)


def matrix_to_rotvec(rotation: np.ndarray) -> np.ndarray:
    """3×3 rotation matrix → rotation vector ``(3,)`` with angle in ``[0, π]``."""
    r = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    cos_theta = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    axis_sin = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2.0
    sin_theta = float(np.linalg.norm(axis_sin))
    # atan2 keeps θ accurate everywhere (arccos alone loses digits near 0 and π)
    theta = float(np.arctan2(sin_theta, cos_theta))
    if theta < 1e-8:
        return axis_sin
    if np.pi - theta < 1e-4:
        # near π the antisymmetric part vanishes: take the axis from the symmetric part,
        # (R + Rᵀ)/2 − cos θ I = (1 − cos θ) k kᵀ (R + I alone keeps an O(π − θ) skew error),
        # and its sign from the antisymmetric part
        m = (r + r.T) / 2.0 - cos_theta * np.eye(3)
        i = int(np.argmax(np.diag(m)))
        axis = m[:, i] / np.sqrt(max(m[i, i], 1e-300))
        if np.dot(axis, axis_sin) < 0:
            axis = -axis
        return axis / np.linalg.norm(axis) * theta
    return axis_sin * (theta / sin_theta)


def is_rotation(rotation: np.ndarray, tol: float = 1e-6) -> bool:
    """Whether ``rotation`` is a proper 3×3 rotation (orthonormal, det +1) within ``tol``."""
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        return False
    return bool(np.allclose(r.T @ r, np.eye(3), atol=tol) and abs(np.linalg.det(r) - 1.0) < tol)


@dataclass(frozen=True)
class RigidTransform:
    """``x_b = rotation @ x_a + translation_m`` — maps points of frame *a* into frame *b*."""

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation_m: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        r = np.array(self.rotation, dtype=np.float64)
        t = np.array(self.translation_m, dtype=np.float64).reshape(-1)
        if r.shape != (3, 3):
            raise ValueError(f"rotation must be 3x3, got shape {r.shape}")
        if t.shape != (3,):
            raise ValueError(f"translation must have 3 elements, got {t.shape[0]}")
        if not is_rotation(r, tol=1e-5):
            raise ValueError("rotation is not orthonormal with determinant +1")
        if not np.all(np.isfinite(t)):
            raise ValueError("translation must be finite")
        r.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation_m", t)

    @classmethod
    def from_rotvec(cls, rotvec: np.ndarray, translation_m: np.ndarray) -> RigidTransform:
        return cls(rotvec_to_matrix(rotvec), translation_m)

    @property
    def rotvec(self) -> np.ndarray:
        return matrix_to_rotvec(self.rotation)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Points ``(..., 3)`` in frame *a* → the same points in frame *b*."""
        points = np.asarray(points, dtype=np.float64)
        return points @ self.rotation.T + self.translation_m

    def apply_direction(self, directions: np.ndarray) -> np.ndarray:
        """Directions ``(..., 3)`` (rotation only)."""
        return np.asarray(directions, dtype=np.float64) @ self.rotation.T

    def inverse(self) -> RigidTransform:
        rt = self.rotation.T
        return RigidTransform(rt, -rt @ self.translation_m)

    def compose(self, first: RigidTransform) -> RigidTransform:
        """``self ∘ first``: apply ``first``, then ``self``."""
        return RigidTransform(
            self.rotation @ first.rotation,
            self.rotation @ first.translation_m + self.translation_m,
        )

    @property
    def center_in_a(self) -> np.ndarray:
        """The origin of frame *b* expressed in frame *a* (e.g. the projector centre in the
        camera frame)."""
        return -self.rotation.T @ self.translation_m

    def to_dict(self) -> dict:
        """The ``camera_to_projector`` block of the calibration format."""
        return {
            "rotation": self.rotation.tolist(),
            "translation_m": self.translation_m.tolist(),
        }
