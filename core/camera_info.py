"""The camera and the projector in the terms of OpenCV and ROS: pure dict conversions.

``drivers.camera_files`` reads and writes the files (OpenCV ``FileStorage``
YAML, ROS ``camera_info`` YAML); here are the mappings, with validation
errors that name the file (``source``) and the field.

Distortion model names (ROS ``distortion_model``; the OpenCV file carries the
same name):

| slcapture | ROS / OpenCV file | coefficients |
|---|---|---|
| ``brown`` | ``plumb_bob`` | k1 k2 p1 p2 k3 (a 4-coefficient Brown gets k3 = 0) |
| ``kannala_brandt`` | ``equidistant`` | k1 k2 k3 k4 (``cv2.fisheye``) |
| ``none`` | ``plumb_bob`` | five zeros |

Read back, ``plumb_bob`` with five zeros is ``none`` (the same map), and
``radtan`` / ``fisheye`` / ``kannala_brandt`` are taken as aliases.

The projector is a second camera: a pinhole with one focal length and no
distortion, ``K_p = [[f, 0, cx], [0, f, cy], [0, 0, 1]]``, posed by the
camera → projector transform ``x_p = R x_c + t`` (OpenCV's ``stereoCalibrate``
``R``, ``T`` convention). In ROS terms its ``projection_matrix`` is
``P = K_p [R | t]``: it maps points of the IR camera's frame to pattern
pixels, the way a stereo pair's second ``camera_info`` does; nothing is
rectified, so both ``rectification_matrix`` are the identity.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from core.camera import CameraModel, Distortion
from core.formats import FormatError
from core.sensor import Projector
from core.transforms import RigidTransform

__all__ = [
    "camera_from_parts",
    "camera_from_ros",
    "camera_to_ros",
    "distortion_from_name",
    "distortion_to_name",
    "projector_from_ros",
    "projector_matrix",
    "projector_to_ros",
]

_BROWN_NAMES = ("plumb_bob", "brown", "radtan", "brown_conrady")
_KB_NAMES = ("equidistant", "kannala_brandt", "fisheye")


def _fail(source: str, field: str, what: str) -> FormatError:
    return FormatError(f"{source}: {field}: {what}", source=source, field=field)


def distortion_to_name(distortion: Distortion) -> tuple[str, list[float]]:
    """slcapture's distortion → (ROS/OpenCV model name, coefficients)."""
    if distortion.model == "kannala_brandt":
        return "equidistant", [float(c) for c in distortion.coeffs]
    if distortion.model == "brown":
        return "plumb_bob", [float(c) for c in distortion.opencv_coeffs()]
    return "plumb_bob", [0.0] * 5


def distortion_from_name(name: Any, coeffs: Any, source: str,
                         field: str = "distortion_model") -> Distortion:
    """(ROS/OpenCV model name, coefficients) → slcapture's distortion; errors name the field."""
    if not isinstance(name, str):
        raise _fail(source, field, f"expected a model name, got {name!r}")
    try:
        values = [float(c) for c in np.asarray(coeffs, dtype=np.float64).reshape(-1)]
    except (TypeError, ValueError):
        raise _fail(source, "distortion_coefficients", "expected numbers") from None
    key = name.strip().lower()
    if key in _BROWN_NAMES:
        if len(values) not in (4, 5) and not (len(values) > 5 and not any(values[5:])):
            raise _fail(source, "distortion_coefficients",
                        f"plumb_bob takes 5 coefficients (k1 k2 p1 p2 k3), got {len(values)}")
        values = values[:5]
        if not any(values):
            return Distortion()
        model = "brown"
    elif key in _KB_NAMES:
        if len(values) != 4:
            raise _fail(source, "distortion_coefficients",
                        f"equidistant takes 4 coefficients (k1 k2 k3 k4), got {len(values)}")
        model = "kannala_brandt"
    elif key == "none":
        if any(values):
            raise _fail(source, "distortion_coefficients", "model 'none' takes no coefficients")
        return Distortion()
    else:
        raise _fail(source, field, f"unsupported distortion model {name!r}: expected "
                                   "plumb_bob (brown) or equidistant (kannala_brandt)")
    try:
        return Distortion(model, tuple(values))
    except ValueError as exc:
        raise _fail(source, "distortion_coefficients", str(exc)) from None


def camera_from_parts(width: Any, height: Any, K: Any, distortion: Distortion,
                      source: str) -> CameraModel:
    """Image size and a 3×3 camera matrix → ``CameraModel`` (skew must be zero)."""
    try:
        k = np.asarray(K, dtype=np.float64).reshape(3, 3)
    except (TypeError, ValueError):
        raise _fail(source, "camera_matrix", "expected 9 numbers (a 3x3 matrix)") from None
    if not np.all(np.isfinite(k)):
        raise _fail(source, "camera_matrix", "expected finite numbers")
    if abs(k[0, 1]) > 1e-9 * abs(k[0, 0]) or np.any(np.abs(k[2] - [0, 0, 1]) > 1e-12) \
            or abs(k[1, 0]) > 0:
        raise _fail(source, "camera_matrix",
                    "expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
    for name, value in (("image_width", width), ("image_height", height)):
        if isinstance(value, bool) or not isinstance(value, int | float) \
                or not float(value).is_integer() or value < 1:
            raise _fail(source, name, f"expected a positive integer, got {value!r}")
    try:
        return CameraModel(int(width), int(height), k[0, 0], k[1, 1], k[0, 2], k[1, 2],
                           distortion)
    except ValueError as exc:
        raise _fail(source, "camera_matrix", str(exc)) from None


def _matrix(rows: int, cols: int, values) -> dict:
    return {"rows": rows, "cols": cols,
            "data": [float(v) for v in np.asarray(values, dtype=np.float64).reshape(-1)]}


def camera_to_ros(camera: CameraModel, name: str) -> dict:
    """The IR camera as a ROS ``camera_info`` dict (``P = [K | 0]``, ``R = I``)."""
    model, coeffs = distortion_to_name(camera.distortion)
    return {
        "image_width": camera.width,
        "image_height": camera.height,
        "camera_name": name,
        "camera_matrix": _matrix(3, 3, camera.K),
        "distortion_model": model,
        "distortion_coefficients": _matrix(1, len(coeffs), coeffs),
        "rectification_matrix": _matrix(3, 3, np.eye(3)),
        "projection_matrix": _matrix(3, 4, np.hstack([camera.K, np.zeros((3, 1))])),
    }


def projector_matrix(projector: Projector) -> np.ndarray:
    """``K_p`` (3×3) of the projector pinhole."""
    return np.array([[projector.f, 0.0, projector.cx], [0.0, projector.f, projector.cy],
                     [0.0, 0.0, 1.0]])


def projector_to_ros(projector: Projector, camera_to_projector: RigidTransform,
                     name: str) -> dict:
    """The projector as a ROS ``camera_info`` dict: ``P = K_p [R | t]`` (camera frame → pattern
    pixels), no distortion, ``R = I`` (unrectified)."""
    kp = projector_matrix(projector)
    rt = np.hstack([camera_to_projector.rotation, camera_to_projector.translation_m[:, None]])
    return {
        "image_width": projector.width,
        "image_height": projector.height,
        "camera_name": name,
        "camera_matrix": _matrix(3, 3, kp),
        "distortion_model": "plumb_bob",
        "distortion_coefficients": _matrix(1, 5, np.zeros(5)),
        "rectification_matrix": _matrix(3, 3, np.eye(3)),
        "projection_matrix": _matrix(3, 4, kp @ rt),
    }


def _ros_matrix(d: dict, key: str, shape: tuple[int, int], source: str) -> np.ndarray:
    if key not in d:
        raise _fail(source, key, "missing")
    m = d[key]
    if not isinstance(m, dict) or "data" not in m:
        raise _fail(source, key, "expected a mapping with rows, cols and data")
    try:
        arr = np.asarray(m["data"], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise _fail(source, f"{key}.data", "expected a list of numbers") from None
    rows, cols = m.get("rows", shape[0]), m.get("cols", shape[1])
    if shape[0] > 0 and (rows, cols) != shape:
        raise _fail(source, key, f"expected rows {shape[0]}, cols {shape[1]}, got {rows}, {cols}")
    n = int(rows) * int(cols) if shape[0] > 0 else arr.size
    if arr.size != n:
        raise _fail(source, f"{key}.data", f"expected {n} numbers, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise _fail(source, f"{key}.data", "expected finite numbers")
    return arr.reshape(shape) if shape[0] > 0 else arr


def camera_from_ros(d: Any, source: str) -> CameraModel:
    """A parsed ROS ``camera_info`` YAML → ``CameraModel`` (``image_width``, ``image_height``,
    ``camera_matrix``, ``distortion_model``, ``distortion_coefficients``)."""
    if not isinstance(d, dict):
        raise FormatError(f"{source}: expected a ROS camera_info mapping", source=source)
    for key in ("image_width", "image_height"):
        if key not in d:
            raise _fail(source, key, "missing")
    k = _ros_matrix(d, "camera_matrix", (3, 3), source)
    coeffs = (_ros_matrix(d, "distortion_coefficients", (0, 0), source)
              if "distortion_coefficients" in d else np.zeros(0))
    name = d.get("distortion_model", "plumb_bob" if not coeffs.size or coeffs.size == 5
                 else None)
    if name is None:
        raise _fail(source, "distortion_model", "missing")
    dist = distortion_from_name(name, coeffs if coeffs.size else np.zeros(5), source)
    return camera_from_parts(d["image_width"], d["image_height"], k, dist, source)


def projector_from_ros(d: Any, source: str) -> tuple[Projector, RigidTransform]:
    """The projector's ``camera_info`` (``projector_to_ros``) → projector and its pose
    (``[R | t] = K_p⁻¹ P``)."""
    if not isinstance(d, dict):
        raise FormatError(f"{source}: expected a ROS camera_info mapping", source=source)
    k = _ros_matrix(d, "camera_matrix", (3, 3), source)
    p = _ros_matrix(d, "projection_matrix", (3, 4), source)
    if abs(k[0, 0] - k[1, 1]) > 1e-9 * k[0, 0]:
        raise _fail(source, "camera_matrix", "a projector has one focal length (fx = fy)")
    for key in ("image_width", "image_height"):
        if key not in d:
            raise _fail(source, key, "missing")
    try:
        projector = Projector(int(d["image_width"]), int(d["image_height"]), k[0, 0], k[0, 2],
                              k[1, 2])
        rt = np.linalg.solve(k, p)
        return projector, RigidTransform(rt[:, :3], rt[:, 3])
    except (TypeError, ValueError, np.linalg.LinAlgError) as exc:
        raise _fail(source, "projection_matrix", f"not K_p [R | t] ({exc})") from None
