"""Camera and calibration files of other tools: OpenCV ``FileStorage`` YAML and ROS
``camera_info`` YAML, written atomically; and ``load_camera_file``, which reads a camera
model from any of them (or slcapture's own JSON), telling the format by the content.

The mappings (distortion names, the projector as a second camera with
``x_p = R x_c + t``) are ``core.camera_info``'s.

OpenCV file (``cv2.FileStorage``; keys as OpenCV's calibration samples name them)::

    image_width, image_height            int
    camera_matrix                        3x3 (fx 0 cx; 0 fy cy; 0 0 1)
    distortion_model                     plumb_bob | equidistant
    distortion_coefficients              1x5 (k1 k2 p1 p2 k3) or 1x4 (k1..k4)
    projector_width, projector_height    int          } with a calibration
    projector_matrix                     3x3          }
    projector_distortion_coefficients    1x5 zeros    }
    R, T                                 3x3, 3x1 m: x_p = R x_c + T (stereoCalibrate's)
    baseline_m                           |projector centre| in the camera frame

ROS: one ``camera_info`` YAML per camera, in the layout of
``camera_calibration_parsers``; the projector's file sits beside the camera's
as ``<stem>_projector.yaml`` (``core.camera_info`` says what it holds).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import yaml

from core.camera import CameraModel
from core.camera_info import (
    camera_from_parts,
    camera_from_ros,
    camera_to_ros,
    distortion_from_name,
    distortion_to_name,
    projector_from_ros,
    projector_matrix,
    projector_to_ros,
)
from core.formats import CALIBRATION_FORMAT, FormatError, camera_from_dict
from core.sensor import Calibration, Projector
from core.transforms import RigidTransform
from drivers.storage import atomic_write_text

__all__ = [
    "CAMERA_FILE_FORMATS",
    "CAMERA_FORMAT",
    "load_camera_file",
    "opencv_yaml",
    "read_opencv_file",
    "read_ros_file",
    "ros_projector_path",
    "ros_yaml",
    "write_opencv",
    "write_ros",
]

CAMERA_FORMAT = "slcapture.camera/1"
#: what ``load_camera_file`` reads, for error messages and help texts
CAMERA_FILE_FORMATS = ("slcapture.camera/1 JSON (slcapture calibrate-camera), an "
                       "slcapture.calibration/1 JSON, an OpenCV FileStorage YAML/XML/JSON "
                       "(image_width, image_height, camera_matrix, distortion_coefficients) "
                       "or a ROS camera_info YAML")


# -- OpenCV -------------------------------------------------------------------------------------


def opencv_yaml(camera: CameraModel, projector: Projector | None = None,
                camera_to_projector: RigidTransform | None = None) -> str:
    """The camera (and the projector with its pose) as OpenCV FileStorage YAML text."""
    fs = cv2.FileStorage("calibration.yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    model, coeffs = distortion_to_name(camera.distortion)
    fs.write("image_width", camera.width)
    fs.write("image_height", camera.height)
    fs.write("camera_matrix", camera.K)
    fs.write("distortion_model", model)
    fs.write("distortion_coefficients", np.array([coeffs], dtype=np.float64))
    if projector is not None:
        if camera_to_projector is None:
            raise ValueError("the projector needs its pose (camera_to_projector)")
        fs.write("projector_width", projector.width)
        fs.write("projector_height", projector.height)
        fs.write("projector_matrix", projector_matrix(projector))
        fs.write("projector_distortion_coefficients", np.zeros((1, 5)))
        fs.write("R", np.asarray(camera_to_projector.rotation, dtype=np.float64))
        fs.write("T", np.asarray(camera_to_projector.translation_m, np.float64).reshape(3, 1))
        fs.write("baseline_m", float(np.linalg.norm(camera_to_projector.center_in_a)))
    return fs.releaseAndGetString()


def write_opencv(path: str | os.PathLike, calibration: Calibration | CameraModel) -> Path:
    """Write a calibration (camera + projector) or a camera alone as OpenCV YAML, atomically."""
    if isinstance(calibration, CameraModel):
        return atomic_write_text(path, opencv_yaml(calibration))
    return atomic_write_text(path, opencv_yaml(calibration.camera, calibration.projector,
                                               calibration.camera_to_projector))


def _fs_int(fs, key: str, source: str) -> int:
    node = fs.getNode(key)
    if node.empty():
        raise FormatError(f"{source}: {key}: missing", source=source, field=key)
    if not node.isInt():
        raise FormatError(f"{source}: {key}: expected an integer", source=source, field=key)
    return int(node.real())


def _fs_mat(fs, key: str, source: str, required: bool = True) -> np.ndarray | None:
    node = fs.getNode(key)
    if node.empty():
        if not required:
            return None
        raise FormatError(f"{source}: {key}: missing", source=source, field=key)
    try:
        mat = node.mat() if node.isMap() else None
    except cv2.error:
        mat = None
    if mat is None:
        raise FormatError(f"{source}: {key}: expected an opencv-matrix", source=source,
                          field=key)
    return np.asarray(mat, dtype=np.float64)


def _open_storage(text: str, source: str):
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except cv2.error as exc:
        msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else "parse error"
        raise FormatError(f"{source}: not a readable OpenCV FileStorage file ({msg})",
                          source=source) from None
    if not fs.isOpened():
        raise FormatError(f"{source}: not a readable OpenCV FileStorage file", source=source)
    return fs


def read_opencv_file(path: str | os.PathLike, text: str | None = None
                     ) -> tuple[CameraModel, Projector | None, RigidTransform | None]:
    """An OpenCV FileStorage file → the camera, and the projector and its pose if it has them.

    Without ``distortion_model`` the coefficients are Brown's (``cv2.calibrateCamera``).
    """
    source = str(path)
    if text is None:
        text = Path(path).read_text(encoding="utf-8")
    fs = _open_storage(text, source)
    try:
        width = _fs_int(fs, "image_width", source)
        height = _fs_int(fs, "image_height", source)
        k = _fs_mat(fs, "camera_matrix", source)
        d = _fs_mat(fs, "distortion_coefficients", source, required=False)
        node = fs.getNode("distortion_model")
        if not node.empty() and not node.isString():
            raise FormatError(f"{source}: distortion_model: expected a string", source=source,
                              field="distortion_model")
        name = "plumb_bob" if node.empty() else node.string()
        coeffs = np.zeros(5) if d is None else d
        if d is not None and node.empty() and d.size == 4:
            coeffs = np.concatenate([d.reshape(-1), [0.0]])
        camera = camera_from_parts(width, height, k, distortion_from_name(name, coeffs, source),
                                   source)
        if fs.getNode("projector_matrix").empty():
            return camera, None, None
        kp = _fs_mat(fs, "projector_matrix", source)
        try:
            projector = Projector(_fs_int(fs, "projector_width", source),
                                  _fs_int(fs, "projector_height", source), kp[0, 0], kp[0, 2],
                                  kp[1, 2])
            transform = RigidTransform(_fs_mat(fs, "R", source), _fs_mat(fs, "T", source))
        except ValueError as exc:
            raise FormatError(f"{source}: projector: {exc}", source=source) from None
        return camera, projector, transform
    except cv2.error as exc:  # a node of another type than the key needs
        msg = str(exc).strip().splitlines()[-1]
        raise FormatError(f"{source}: not an OpenCV camera file ({msg})", source=source) from None
    finally:
        fs.release()


# -- ROS ----------------------------------------------------------------------------------------


def ros_yaml(info: dict) -> str:
    """A ``camera_info`` dict as YAML text in ``camera_calibration_parsers``' layout
    (numbers written with ``repr``: they read back exactly)."""
    lines = [f"image_width: {int(info['image_width'])}",
             f"image_height: {int(info['image_height'])}",
             f"camera_name: {json.dumps(str(info['camera_name']))}"]
    for key in ("camera_matrix", "distortion_model", "distortion_coefficients",
                "rectification_matrix", "projection_matrix"):
        value = info[key]
        if isinstance(value, str):
            lines.append(f"{key}: {value}")
            continue
        data = ", ".join(repr(float(v)) for v in value["data"])
        lines += [f"{key}:", f"  rows: {value['rows']}", f"  cols: {value['cols']}",
                  f"  data: [{data}]"]
    return "\n".join(lines) + "\n"


def ros_projector_path(path: str | os.PathLike) -> Path:
    """Where ``write_ros`` puts the projector's file beside the camera's ``path``."""
    path = Path(path)
    return path.with_name(f"{path.stem}_projector{path.suffix or '.yaml'}")


def write_ros(path: str | os.PathLike, calibration: Calibration | CameraModel,
              camera_name: str = "ir", projector_name: str = "projector") -> list[Path]:
    """Write the camera's ``camera_info`` YAML to ``path`` and, for a calibration, the
    projector's to ``ros_projector_path(path)``; returns the paths written."""
    camera = calibration if isinstance(calibration, CameraModel) else calibration.camera
    written = [atomic_write_text(path, ros_yaml(camera_to_ros(camera, camera_name)))]
    if not isinstance(calibration, CameraModel):
        info = projector_to_ros(calibration.projector, calibration.camera_to_projector,
                                projector_name)
        written.append(atomic_write_text(ros_projector_path(path), ros_yaml(info)))
    return written


def _yaml(text: str, source: str):
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise FormatError(f"{source}: not valid YAML ({str(exc).splitlines()[0]})",
                          source=source) from None


def read_ros_file(path: str | os.PathLike, projector: bool = False):
    """A ROS ``camera_info`` YAML → ``CameraModel``; with ``projector`` the projector's file
    → ``(Projector, RigidTransform)``."""
    source = str(path)
    data = _yaml(_read_text(path), source)
    return projector_from_ros(data, source) if projector else camera_from_ros(data, source)


# -- any camera file ----------------------------------------------------------------------------


def _read_text(path: str | os.PathLike) -> str:
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise FormatError(f"{path}: missing", source=str(path)) from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
        raise FormatError(f"{path}: cannot be read ({exc})", source=str(path)) from None


def load_camera_file(path: str | os.PathLike) -> CameraModel:
    """The camera model in ``path``, whichever of ``CAMERA_FILE_FORMATS`` it is (told by the
    content, not the name)."""
    source = str(path)
    text = _read_text(path)
    head = text.lstrip()
    if head.startswith("{"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise FormatError(f"{source}: not valid JSON (line {exc.lineno}, column "
                              f"{exc.colno}: {exc.msg})", source=source) from None
        if isinstance(data, dict) and "opencv-matrix" in text and "camera_matrix" in data:
            return read_opencv_file(path, text)[0]
        fmt = data.get("format") if isinstance(data, dict) else type(data).__name__
        if fmt not in (CAMERA_FORMAT, CALIBRATION_FORMAT):
            raise FormatError(f"{source}: field 'format': expected {CAMERA_FORMAT!r} (or "
                              f"{CALIBRATION_FORMAT!r}), got {fmt!r}", source=source,
                              field="format")
        if "camera" not in data:
            raise FormatError(f"{source}: field 'camera': missing", source=source,
                              field="camera")
        return camera_from_dict(data["camera"], source)
    if head.startswith(("%YAML", "<?xml", "<opencv_storage")) or "!!opencv-matrix" in text:
        return read_opencv_file(path, text)[0]
    data = _yaml(text, source)
    if isinstance(data, dict) and "camera_matrix" in data:
        return camera_from_ros(data, source)
    raise FormatError(f"{source}: not a camera file: expected {CAMERA_FILE_FORMATS}",
                      source=source)
