"""The recording and calibration formats: dicts ↔ dataclasses, with validation.

Pure: no file access here (``drivers.storage`` reads and writes the files).
Every error is a ``FormatError`` whose message names the file (``source``)
and the field, e.g. ``recording.json: frames[3].ir: missing``. Keys this
version does not know are kept (``extra``) and written back on rewrite, at
the top level and per frame.

Formats (DESIGN.md):

- ``slcapture.recording/1``: ``format``, ``device`` (object), ``camera``
  (object: ``width``, ``height``, ``fx``, ``fy``, ``cx``, ``cy``,
  ``distortion`` {``model``, ``coeffs``}), ``depth_unit_m`` (> 0),
  ``frames`` (list of ``index``, ``timestamp_s``, ``ir`` and/or ``depth``
  (paths relative to the recording directory), ``emitter`` (bool),
  optional ``reference_plane`` (plane JSON)).
- ``slcapture.calibration/1``: ``format``, ``camera``, ``projector``
  {``width``, ``height``, ``f``, ``cx``, ``cy``}, ``camera_to_projector``
  {``rotation`` 3×3, ``translation_m`` 3}, ``pattern`` (file name relative to
  the JSON), optional ``quality`` (object), optional ``pattern_scale``
  (float: pattern value = PNG value × scale; written by ``save_calibration``
  so that a save/load round trip returns the pattern up to the uint16
  quantisation; absent means 1/65535), optional ``device`` {``vendor``, ``model``,
  ``serial``} (strings: the camera the calibration was solved from; absent in files written
  before calibrations were bound to a camera, which keep loading with no device).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import PurePosixPath
from typing import Any

import numpy as np

from core import plausible
from core.camera import CameraModel, Distortion
from core.primitives import Plane, PrimitiveFieldError, primitive_from_json
from core.sensor import Calibration, Projector
from core.transforms import RigidTransform

__all__ = [
    "CALIBRATION_FORMAT",
    "DEFAULT_PATTERN_SCALE",
    "RECORDING_FORMAT",
    "FormatError",
    "FrameEntry",
    "RecordingMeta",
    "calibration_from_dict",
    "calibration_pattern_name",
    "calibration_pattern_scale",
    "calibration_projector_shape",
    "calibration_to_dict",
    "camera_from_dict",
    "frame_entry_from_dict",
    "frame_entry_to_dict",
    "jsonable",
    "parse_json_text",
    "recording_from_dict",
    "recording_to_dict",
]

RECORDING_FORMAT = "slcapture.recording/1"
CALIBRATION_FORMAT = "slcapture.calibration/1"
#: pattern value per PNG count when a calibration does not say (full uint16 range = 1.0)
DEFAULT_PATTERN_SCALE = 1.0 / 65535.0

_RECORDING_KEYS = ("format", "device", "camera", "depth_unit_m", "frames")
_FRAME_KEYS = ("index", "timestamp_s", "ir", "depth", "emitter", "reference_plane")
_CALIBRATION_KEYS = (
    "format", "camera", "projector", "camera_to_projector", "pattern", "quality", "pattern_scale",
    "camera_psf", "device",
)
#: the keys of a calibration's ``device`` (each a string)
CALIBRATION_DEVICE_KEYS = ("vendor", "model", "serial")
_CAMERA_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "distortion")


class FormatError(Exception):
    """A file does not follow its format. ``source`` is the file, ``field`` the JSON path."""

    def __init__(self, message: str, *, source: str = "", field: str = "") -> None:
        super().__init__(message)
        self.source = source
        self.field = field


def _fail(source: str, field_path: str, what: str) -> FormatError:
    where = f"{source}: {field_path}: " if field_path else f"{source}: "
    return FormatError(f"{where}{what}", source=source, field=field_path)


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


# -- JSON text ----------------------------------------------------------------------------


class _Oversized:
    """A JSON number with more digits than ``plausible.JSON_MAX_DIGITS`` (never a value)."""

    def __init__(self, text: str) -> None:
        self.digits = sum(ch.isdigit() for ch in text)


def _parse_number(text: str, convert):
    mantissa = re.split(r"[eE]", text, maxsplit=1)[0]
    if sum(ch.isdigit() for ch in mantissa) > plausible.JSON_MAX_DIGITS:
        return _Oversized(text)
    return convert(text)


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.S)


def _check_nesting(text: str, source: str) -> None:
    """Refuse nesting deeper than ``plausible.JSON_MAX_DEPTH`` before the parser recurses."""
    if text.count("[") + text.count("{") <= plausible.JSON_MAX_DEPTH:
        return
    raw = np.frombuffer(_JSON_STRING.sub('""', text).encode("utf-8", "replace"), np.uint8)
    step = (np.isin(raw, (ord("["), ord("{"))).astype(np.int64)
            - np.isin(raw, (ord("]"), ord("}"))).astype(np.int64))
    depth = np.cumsum(step)
    if depth.size and int(depth.max()) > plausible.JSON_MAX_DEPTH:
        at = int(np.argmax(depth > plausible.JSON_MAX_DEPTH))
        line = int(np.count_nonzero(raw[:at] == ord("\n"))) + 1
        raise FormatError(
            f"{source}: JSON nested deeper than {plausible.JSON_MAX_DEPTH} levels (line {line}); "
            "expected a file of this format", source=source,
        )


def _find_oversized(value: Any, source: str) -> None:
    stack: list[tuple[Any, str]] = [(value, "")]
    while stack:
        v, where = stack.pop()
        if isinstance(v, _Oversized):
            raise _fail(source, where or "(top level)",
                        f"a {v.digits}-digit number; expected at most "
                        f"{plausible.JSON_MAX_DIGITS} digits")
        if isinstance(v, dict):
            stack.extend((x, _join(where, str(k))) for k, x in v.items())
        elif isinstance(v, list):
            stack.extend((x, f"{where}[{i}]") for i, x in enumerate(v))


def parse_json_text(text: str, source: str) -> Any:
    """Parse the JSON of a file (``source`` names it in errors), bounded: nesting deeper than
    ``plausible.JSON_MAX_DEPTH`` and numbers longer than ``plausible.JSON_MAX_DIGITS`` digits
    are ``FormatError``s naming the file (and the field of the number)."""
    _check_nesting(text, source)
    try:
        data = json.loads(text, parse_int=lambda t: _parse_number(t, int),
                          parse_float=lambda t: _parse_number(t, float))
    except json.JSONDecodeError as exc:
        raise FormatError(
            f"{source}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})",
            source=source,
        ) from None
    except RecursionError:
        raise FormatError(f"{source}: JSON nested too deeply", source=source) from None
    _find_oversized(data, source)
    return data


# -- typed getters ------------------------------------------------------------------------


def _require(d: dict, key: str, source: str, prefix: str) -> Any:
    if key not in d:
        raise _fail(source, _join(prefix, key), "missing")
    return d[key]


def _object(value: Any, source: str, path: str) -> dict:
    if not isinstance(value, dict):
        raise _fail(source, path, f"expected an object, got {_typename(value)}")
    return value


def _typename(value: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean",
            type(None): "null"}.get(type(value), type(value).__name__)


def _number(value: Any, source: str, path: str, *, positive: bool = False,
            bounds: tuple[float, float] | None = None, unit: str = "") -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(source, path, f"expected a number, got {_typename(value)}")
    try:
        v = float(value)
    except OverflowError:
        raise _fail(source, path, f"expected a finite number, got a {len(str(abs(value)))}-digit "
                                  "integer") from None
    if not math.isfinite(v):
        raise _fail(source, path, f"expected a finite number, got {value}")
    if positive and v <= 0:
        raise _fail(source, path, f"expected a positive number, got {value}")
    if bounds is not None and (problem := plausible.check_range(v, bounds, unit)) is not None:
        raise _fail(source, path, problem)
    return v


def _integer(value: Any, source: str, path: str, *, minimum: int | None = None,
             maximum: int | None = None) -> int:
    if isinstance(value, bool) or not (
        isinstance(value, int) or (isinstance(value, float) and value.is_integer())
    ):
        raise _fail(source, path, f"expected an integer, got {value!r}")
    v = int(value)
    if minimum is not None and v < minimum:
        raise _fail(source, path, f"expected an integer >= {minimum}, got {v}")
    if maximum is not None and v > maximum:
        shown = v if v < 10**20 else f"a {len(str(v))}-digit integer"
        raise _fail(source, path, f"expected an integer <= {maximum}, got {shown}")
    return v


def _boolean(value: Any, source: str, path: str) -> bool:
    if not isinstance(value, bool):
        raise _fail(source, path, f"expected true or false, got {value!r}")
    return value


def _array(value: Any, shape: tuple[int, ...], source: str, path: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail(source, path, f"expected numbers of shape {list(shape)}") from None
    if arr.shape != shape:
        raise _fail(source, path, f"expected shape {list(shape)}, got {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise _fail(source, path, "expected finite numbers")
    return arr


def _relative_path(value: Any, source: str, path: str) -> str:
    """A file name relative to the directory of ``source``; may not leave that directory."""
    if not isinstance(value, str) or not value:
        raise _fail(source, path, f"expected a relative file path, got {value!r}")
    if any(ord(ch) < 32 or ord(ch) == 127 for ch in value):
        raise _fail(source, path, f"expected a file path without control characters (such as "
                                  f"NUL), got {value!r}")
    p = PurePosixPath(value)
    if p.is_absolute() or ".." in p.parts or "\\" in value:
        raise _fail(source, path, f"expected a path inside the directory, got {value!r}")
    return value


def _format(d: dict, expected: str, source: str) -> str:
    fmt = _require(d, "format", source, "")
    if fmt != expected:
        raise _fail(
            source, "format",
            f"unsupported format {fmt!r}; this version reads {expected!r} only",
        )
    return fmt


def jsonable(value: Any) -> Any:
    """Numpy scalars/arrays and tuples → plain JSON types (recursively); other values unchanged."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


# -- camera -------------------------------------------------------------------------------


def _check_intrinsics(fx: float, fy: float | None, cx: float, cy: float, w: int, h: int,
                      source: str, field_path: str, f_key: str = "fx") -> None:
    """Plausible focal lengths and principal point (``core.plausible``)."""
    for key, f in ((f_key, fx), ("fy", fy)):
        if f is not None and (problem := plausible.check_focal(f, w, h)) is not None:
            raise _fail(source, _join(field_path, key), problem)
    for key, c, side in (("cx", cx, w), ("cy", cy, h)):
        if (problem := plausible.check_principal_point(c, side)) is not None:
            raise _fail(source, _join(field_path, key), problem)


def camera_from_dict(d: Any, source: str, field_path: str = "camera") -> CameraModel:
    """The ``camera`` block → ``CameraModel``; ``distortion`` may be omitted (= none)."""
    d = _object(d, source, field_path)
    lo, hi = plausible.IMAGE_SIDE_PX
    w = _integer(_require(d, "width", source, field_path), source, _join(field_path, "width"),
                 minimum=lo, maximum=hi)
    h = _integer(_require(d, "height", source, field_path), source,
                 _join(field_path, "height"), minimum=lo, maximum=hi)
    vals = {}
    for key in ("fx", "fy", "cx", "cy"):
        vals[key] = _number(_require(d, key, source, field_path), source, _join(field_path, key),
                            positive=key in ("fx", "fy"))
    _check_intrinsics(vals["fx"], vals["fy"], vals["cx"], vals["cy"], w, h, source, field_path)
    dist = Distortion()
    if "distortion" in d:
        dpath = _join(field_path, "distortion")
        dd = _object(d["distortion"], source, dpath)
        model = _require(dd, "model", source, dpath)
        coeffs = dd.get("coeffs", [])
        if not isinstance(coeffs, list):
            raise _fail(source, _join(dpath, "coeffs"), f"expected a list, got {_typename(coeffs)}")
        cvals = [_number(c, source, f"{dpath}.coeffs[{i}]") for i, c in enumerate(coeffs)]
        try:
            dist = Distortion(model, tuple(cvals))
        except ValueError as exc:
            raise _fail(source, dpath, str(exc)) from None
    return CameraModel(w, h, vals["fx"], vals["fy"], vals["cx"], vals["cy"], dist)


# -- recording ----------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameEntry:
    """One frame of ``recording.json``: image paths (relative), clocks and metadata.

    ``extra`` holds every key this version does not know (e.g. ``sim_truth``
    from the simulator), written back unchanged.
    """

    index: int
    timestamp_s: float
    ir: str | None
    depth: str | None
    emitter: bool
    reference_plane: Plane | None = None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class RecordingMeta:
    """The whole of ``recording.json``; ``extra`` holds unknown top-level keys."""

    device: dict
    camera: CameraModel
    depth_unit_m: float
    frames: tuple[FrameEntry, ...]
    extra: dict = field(default_factory=dict)
    format: str = RECORDING_FORMAT

    @property
    def duration_s(self) -> float:
        """Time from the first to the last frame (0 for fewer than two frames)."""
        if len(self.frames) < 2:
            return 0.0
        ts = [f.timestamp_s for f in self.frames]
        return max(ts) - min(ts)


def frame_entry_from_dict(d: Any, source: str, field_path: str) -> FrameEntry:
    d = _object(d, source, field_path)
    index = _integer(_require(d, "index", source, field_path), source,
                     _join(field_path, "index"), minimum=0)
    ts = _number(_require(d, "timestamp_s", source, field_path), source,
                 _join(field_path, "timestamp_s"))
    paths: dict[str, str | None] = {}
    for key in ("ir", "depth"):
        v = d.get(key)
        paths[key] = None if v is None else _relative_path(v, source, _join(field_path, key))
    if paths["ir"] is None and paths["depth"] is None:
        raise _fail(source, _join(field_path, "ir"),
                    "missing (a frame needs 'ir', 'depth' or both)")
    emitter = _boolean(_require(d, "emitter", source, field_path), source,
                       _join(field_path, "emitter"))
    plane = None
    if d.get("reference_plane") is not None:
        ppath = _join(field_path, "reference_plane")
        _object(d["reference_plane"], source, ppath)
        try:
            plane = primitive_from_json(d["reference_plane"], kind="plane")
        except PrimitiveFieldError as exc:
            raise _fail(source, _join(ppath, exc.field), exc.what) from None
        except ValueError as exc:
            raise _fail(source, ppath, str(exc)) from None
        _number(plane.distance_m, source, _join(ppath, "distance_m"), bounds=plausible.DISTANCE_M,
                unit="m")
    extra = {k: v for k, v in d.items() if k not in _FRAME_KEYS}
    return FrameEntry(index, ts, paths["ir"], paths["depth"], emitter, plane, extra)


def frame_entry_to_dict(entry: FrameEntry) -> dict:
    out: dict[str, Any] = {"index": int(entry.index), "timestamp_s": float(entry.timestamp_s)}
    if entry.ir is not None:
        out["ir"] = entry.ir
    if entry.depth is not None:
        out["depth"] = entry.depth
    out["emitter"] = bool(entry.emitter)
    if entry.reference_plane is not None:
        out["reference_plane"] = entry.reference_plane.to_json()
    for k, v in entry.extra.items():
        if k not in _FRAME_KEYS:  # an extra key never stands in for a known one
            out[k] = jsonable(v)
    return out


def recording_from_dict(d: Any, source: str = "recording.json") -> RecordingMeta:
    """Validate a parsed ``recording.json``; frame indices must be unique."""
    d = _object(d, source, "")
    fmt = _format(d, RECORDING_FORMAT, source)
    device = _object(_require(d, "device", source, ""), source, "device")
    camera = camera_from_dict(_require(d, "camera", source, ""), source, "camera")
    unit = _number(_require(d, "depth_unit_m", source, ""), source, "depth_unit_m", positive=True,
                   bounds=plausible.DEPTH_UNIT_M, unit="m")
    frames_raw = _require(d, "frames", source, "")
    if not isinstance(frames_raw, list):
        raise _fail(source, "frames", f"expected a list, got {_typename(frames_raw)}")
    frames = tuple(frame_entry_from_dict(f, source, f"frames[{i}]")
                   for i, f in enumerate(frames_raw))
    seen: dict[int, int] = {}
    for i, f in enumerate(frames):
        if f.index in seen:
            raise _fail(source, f"frames[{i}].index",
                        f"index {f.index} repeats that of frames[{seen[f.index]}]")
        seen[f.index] = i
    extra = {k: v for k, v in d.items() if k not in _RECORDING_KEYS}
    return RecordingMeta(dict(device), camera, unit, frames, extra, fmt)


def recording_to_dict(meta: RecordingMeta) -> dict:
    out: dict[str, Any] = {
        "format": RECORDING_FORMAT,
        "device": jsonable(meta.device),
        "camera": meta.camera.to_dict(),
        "depth_unit_m": float(meta.depth_unit_m),
        "frames": [frame_entry_to_dict(f) for f in meta.frames],
    }
    for k, v in meta.extra.items():
        if k not in _RECORDING_KEYS:
            out[k] = jsonable(v)
    return out


# -- calibration --------------------------------------------------------------------------


def calibration_pattern_name(d: Any, source: str = "calibration.json") -> str:
    """The pattern file named by a calibration dict (validated), relative to the JSON."""
    d = _object(d, source, "")
    _format(d, CALIBRATION_FORMAT, source)
    return _relative_path(_require(d, "pattern", source, ""), source, "pattern")


def calibration_pattern_scale(d: Any, source: str = "calibration.json") -> float:
    """Pattern value per PNG count (``pattern_scale``, default ``1/65535``)."""
    d = _object(d, source, "")
    if "pattern_scale" not in d:
        return DEFAULT_PATTERN_SCALE
    return _number(d["pattern_scale"], source, "pattern_scale", positive=True,
                   bounds=plausible.PATTERN_SCALE)


def calibration_projector_shape(d: Any, source: str = "calibration.json") -> tuple[int, int]:
    """``(height, width)`` of the projector of a calibration dict (validated): the size its
    pattern image must have, checked before the image is decoded."""
    d = _object(d, source, "")
    pd = _object(_require(d, "projector", source, ""), source, "projector")
    lo, hi = plausible.IMAGE_SIDE_PX
    pw = _integer(_require(pd, "width", source, "projector"), source, "projector.width",
                  minimum=lo, maximum=hi)
    ph = _integer(_require(pd, "height", source, "projector"), source, "projector.height",
                  minimum=lo, maximum=hi)
    return ph, pw


def calibration_from_dict(d: Any, pattern: np.ndarray,
                          source: str = "calibration.json") -> Calibration:
    """A parsed ``calibration.json`` plus its pattern image (float32 ``(H, W)``) → ``Calibration``.

    The pattern must have the projector's size. Unknown top-level keys go to
    ``Calibration.extra`` (and ``pattern_scale`` is consumed, not kept).
    """
    d = _object(d, source, "")
    _format(d, CALIBRATION_FORMAT, source)
    camera = camera_from_dict(_require(d, "camera", source, ""), source, "camera")
    pd = _object(_require(d, "projector", source, ""), source, "projector")
    ph, pw = calibration_projector_shape(d, source)
    pf = _number(_require(pd, "f", source, "projector"), source, "projector.f", positive=True)
    pcx = _number(_require(pd, "cx", source, "projector"), source, "projector.cx")
    pcy = _number(_require(pd, "cy", source, "projector"), source, "projector.cy")
    _check_intrinsics(pf, None, pcx, pcy, pw, ph, source, "projector", f_key="f")
    projector = Projector(pw, ph, pf, pcx, pcy)
    td = _object(_require(d, "camera_to_projector", source, ""), source, "camera_to_projector")
    rot = _array(_require(td, "rotation", source, "camera_to_projector"), (3, 3), source,
                 "camera_to_projector.rotation")
    trans = _array(_require(td, "translation_m", source, "camera_to_projector"), (3,), source,
                   "camera_to_projector.translation_m")
    try:
        transform = RigidTransform(rot, trans)
    except ValueError as exc:
        raise _fail(source, "camera_to_projector.rotation", str(exc)) from None
    baseline = float(np.linalg.norm(trans))
    if (problem := plausible.check_range(baseline, plausible.BASELINE_M, "m")) is not None:
        raise _fail(source, "camera_to_projector.translation_m",
                    f"the baseline (its length) is implausible: {problem}")
    calibration_pattern_name(d, source)
    calibration_pattern_scale(d, source)
    pattern = np.asarray(pattern)
    if pattern.ndim != 2 or pattern.shape != (ph, pw):
        got = "x".join(str(n) for n in pattern.shape[::-1])
        raise _fail(source, "pattern",
                    f"the pattern image is {got} but the projector is {pw}x{ph}")
    if not np.all(np.isfinite(pattern)):
        raise _fail(source, "pattern_scale", "the pattern image times pattern_scale overflows")
    if pattern.size and float(np.max(pattern)) == float(np.min(pattern)):
        raise _fail(source, "pattern",
                    f"the pattern image has no dots (every pixel is {float(np.max(pattern)):g}); "
                    "expected a dot pattern")
    quality = _object(d.get("quality", {}), source, "quality")
    extra = {k: v for k, v in d.items() if k not in _CALIBRATION_KEYS}
    psf = 0.0  # absent (files before it existed): no camera blur modelled
    if "camera_psf" in d:
        pd = _object(d["camera_psf"], source, "camera_psf")
        model = _require(pd, "model", source, "camera_psf")
        if model != "gaussian":
            raise _fail(source, "camera_psf.model", f"expected \"gaussian\", got {model!r}")
        psf = _number(_require(pd, "sigma_px", source, "camera_psf"), source,
                      "camera_psf.sigma_px")
        if not 0.0 <= psf <= 10.0:
            raise _fail(source, "camera_psf.sigma_px",
                        f"expected a blur of 0 to 10 camera pixels, got {psf}")
    device = {}
    if "device" in d:
        dd = _object(d["device"], source, "device")
        for key in CALIBRATION_DEVICE_KEYS:
            value = dd.get(key, "")
            if not isinstance(value, str):
                raise _fail(source, f"device.{key}", f"expected a string, got {value!r}")
            device[key] = value
    return Calibration(camera, projector, transform, pattern.astype(np.float32),
                       dict(quality), extra, psf, device)


def calibration_to_dict(cal: Calibration, pattern_name: str = "pattern.png",
                        pattern_scale: float | None = None) -> dict:
    """``Calibration`` → the ``calibration.json`` dict (the pattern image is written separately)."""
    _relative_path(pattern_name, "calibration.json", "pattern")
    out: dict[str, Any] = {
        "format": CALIBRATION_FORMAT,
        "camera": cal.camera.to_dict(),
        "projector": cal.projector.to_dict(),
        "camera_to_projector": cal.camera_to_projector.to_dict(),
        "pattern": pattern_name,
    }
    if pattern_scale is not None:
        out["pattern_scale"] = float(pattern_scale)
    if cal.psf_sigma_px > 0:
        out["camera_psf"] = {"model": "gaussian", "sigma_px": float(cal.psf_sigma_px)}
    out["quality"] = jsonable(cal.quality)
    if any(cal.device.get(k) for k in CALIBRATION_DEVICE_KEYS):
        out["device"] = {k: str(cal.device.get(k, "")) for k in CALIBRATION_DEVICE_KEYS}
    for k, v in cal.extra.items():
        if k not in _CALIBRATION_KEYS:
            out[k] = jsonable(v)
    return out
