"""Files on disk: 16-bit PNGs, recordings and calibrations, all written atomically.

Every write goes to a temporary file in the target's directory, is flushed
and fsync'ed, and then renamed over the target (``os.replace``), so a reader
sees the old file or the new one, never half of one.

A recording is a directory (DESIGN.md, ``core.formats``)::

    recording.json
    frames/000000_ir.png      uint16, raw IR
    frames/000000_depth.png   uint16, depth in depth_unit_m, 0 = invalid

``load_recording`` validates ``recording.json`` at once and the frame files
when a frame is loaded (missing file, truncated or corrupt PNG, wrong dtype,
wrong size for the camera block → ``FormatError`` naming the file).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from core.camera import CameraModel
from core.formats import (
    DEFAULT_PATTERN_SCALE,
    FormatError,
    FrameEntry,
    RecordingMeta,
    calibration_from_dict,
    calibration_pattern_name,
    calibration_pattern_scale,
    calibration_to_dict,
    jsonable,
    recording_from_dict,
    recording_to_dict,
)
from core.sensor import Calibration
from drivers.base import Frame

__all__ = [
    "CALIBRATION_JSON",
    "MAX_PNG_PIXELS",
    "RECORDING_JSON",
    "Recording",
    "RecordingWriter",
    "atomic_write_bytes",
    "atomic_write_text",
    "load_calibration",
    "load_recording",
    "png_size",
    "read_json",
    "read_png16",
    "save_calibration",
    "write_png16",
    "write_recording_meta",
]

RECORDING_JSON = "recording.json"
CALIBRATION_JSON = "calibration.json"
PATTERN_PNG = "pattern.png"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
#: the largest PNG decoded (width × height; 2**26 = 64 Mpx, 128 MB as uint16): a PNG states
#: its size in its header, so a decompression bomb (a small file of a huge image) is refused
#: before anything is inflated
MAX_PNG_PIXELS = 1 << 26


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: mkstemp creates files 0600; written files get the mode ``open()`` would give them
_FILE_MODE = 0o666 & ~_current_umask()


# -- atomic writes --------------------------------------------------------------------------


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same directory, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _FILE_MODE)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)
    return path


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode(encoding))


def _fsync_dir(directory: Path) -> None:
    # makes the rename itself durable; not every platform can open a directory
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        return  # a filesystem that cannot sync a directory: the data itself is synced
    finally:
        os.close(fd)


def _write_json(path: Path, data: Any) -> Path:
    return atomic_write_text(path, json.dumps(data, indent=1, allow_nan=False) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    """Parse a JSON file; ``FormatError`` naming the file when it is missing or not JSON."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FormatError(f"{path}: missing", source=str(path)) from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
        raise FormatError(f"{path}: cannot be read ({exc})", source=str(path)) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise FormatError(
            f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})",
            source=str(path),
        ) from None


# -- 16-bit PNG -----------------------------------------------------------------------------


def png_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` from a PNG's IHDR chunk (the first), without decoding; ``None``
    when ``data`` does not start with a PNG signature and an IHDR chunk."""
    if len(data) < 24 or not data.startswith(_PNG_SIGNATURE) or data[12:16] != b"IHDR":
        return None
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def read_png16(path: str | os.PathLike, shape: tuple[int, int] | None = None,
               max_pixels: int = MAX_PNG_PIXELS) -> np.ndarray:
    """A single-channel uint16 PNG → ``(H, W)`` uint16 array.

    ``shape`` (``(height, width)``), when given, is checked. Raises
    ``FormatError`` naming the file when it is missing, not a PNG, truncated
    or corrupt, not 16-bit single-channel, or of another size. The size in the
    header is checked (against ``shape`` and ``max_pixels``) before decoding.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FormatError(f"{path}: missing", source=str(path)) from None
    except (IsADirectoryError, PermissionError) as exc:
        raise FormatError(f"{path}: cannot be read ({exc})", source=str(path)) from None
    if not data.startswith(_PNG_SIGNATURE):
        raise FormatError(f"{path}: not a PNG file", source=str(path))
    if _PNG_IEND not in data[-1024:]:
        raise FormatError(f"{path}: truncated PNG (no IEND chunk; {len(data)} bytes)",
                          source=str(path))
    size = png_size(data)
    if size is None:
        raise FormatError(f"{path}: corrupt PNG (no IHDR chunk first)", source=str(path))
    w, h = size
    if w * h > max_pixels:
        raise FormatError(f"{path}: image is {w}x{h}, more than the limit of {max_pixels} "
                          "pixels (not decoded)", source=str(path))
    if shape is not None and (h, w) != tuple(shape):
        raise FormatError(f"{path}: image is {w}x{h} but the camera is {shape[1]}x{shape[0]}",
                          source=str(path))
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FormatError(f"{path}: corrupt PNG (cannot be decoded)", source=str(path))
    if img.dtype != np.uint16 or img.ndim != 2:
        channels = 1 if img.ndim == 2 else img.shape[2]
        raise FormatError(
            f"{path}: expected a 16-bit single-channel PNG, got {img.dtype} with "
            f"{channels} channel(s)", source=str(path),
        )
    return img


def write_png16(path: str | os.PathLike, array: np.ndarray, compression: int = 3) -> Path:
    """Write a 2-D uint16 array as a 16-bit greyscale PNG, atomically.

    ``compression`` is zlib's level 0–9 (lossless either way).
    """
    array = np.asarray(array)
    if array.dtype != np.uint16 or array.ndim != 2:
        raise ValueError(f"write_png16 wants a 2-D uint16 array, got {array.dtype} {array.shape}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(array),
                           [cv2.IMWRITE_PNG_COMPRESSION, int(compression)])
    if not ok:  # OpenCV fails to encode only on exhausted memory
        raise OSError(f"{path}: OpenCV could not encode the PNG")
    return atomic_write_bytes(path, buf.tobytes())


# -- recordings -----------------------------------------------------------------------------


class Recording:
    """A recording on disk: validated metadata and frames loaded on demand.

    ``recording.frames[i]`` is the ``FrameEntry`` (paths, timestamp,
    emitter, reference plane, extra); ``load_frame(i)`` reads its images.
    ``i`` is the position in ``frames`` (not the entry's ``index`` field).
    """

    def __init__(self, directory: Path, meta: RecordingMeta) -> None:
        self.path = directory
        self.meta = meta

    @property
    def frames(self) -> tuple[FrameEntry, ...]:
        return self.meta.frames

    @property
    def camera(self) -> CameraModel:
        return self.meta.camera

    @property
    def device(self) -> dict:
        return self.meta.device

    @property
    def depth_unit_m(self) -> float:
        return self.meta.depth_unit_m

    @property
    def duration_s(self) -> float:
        return self.meta.duration_s

    def __len__(self) -> int:
        return len(self.meta.frames)

    def _entry(self, i: int) -> FrameEntry:
        n = len(self.meta.frames)
        if not isinstance(i, int | np.integer) or not -n <= i < n:
            raise IndexError(f"{self.path}: frame {i} out of range (the recording has {n})")
        return self.meta.frames[int(i)]

    def load_ir(self, i: int) -> np.ndarray | None:
        """IR of frame ``i`` as uint16 ``(H, W)``, or None when the frame has none."""
        entry = self._entry(i)
        return None if entry.ir is None else read_png16(self.path / entry.ir, self.camera.shape)

    def load_depth(self, i: int) -> np.ndarray | None:
        """Depth of frame ``i`` as uint16 ``(H, W)`` in ``depth_unit_m``, or None."""
        entry = self._entry(i)
        if entry.depth is None:
            return None
        return read_png16(self.path / entry.depth, self.camera.shape)

    def load_frame(self, i: int, sequence: int | None = None) -> Frame:
        """Frame ``i`` as a ``drivers.base.Frame`` (``sequence`` defaults to ``i``)."""
        entry = self._entry(i)
        pos = int(i) % len(self.meta.frames)
        return Frame(
            ir=self.load_ir(pos),
            depth=self.load_depth(pos),
            depth_unit_m=self.depth_unit_m,
            device_timestamp_s=entry.timestamp_s,
            host_monotonic_ns=time.monotonic_ns(),
            sequence=pos if sequence is None else sequence,
            emitter=entry.emitter,
            camera=self.camera,
            reference_plane=entry.reference_plane,
            extra=json.loads(json.dumps(entry.extra)),  # a private copy
        )

    def __repr__(self) -> str:
        return f"<Recording {self.path} {len(self)} frames>"


def _recording_dir(path: str | os.PathLike) -> Path:
    path = Path(path)
    if path.name == RECORDING_JSON and path.is_file():
        return path.parent
    return path


def load_recording(path: str | os.PathLike) -> Recording:
    """Open a recording directory (or its ``recording.json``); metadata validated now."""
    directory = _recording_dir(path)
    if not directory.is_dir():
        raise FormatError(f"{directory}: not a recording (no such directory)",
                          source=str(directory))
    json_path = directory / RECORDING_JSON
    if not json_path.exists():
        raise FormatError(f"{json_path}: missing (is {directory} a recording?)",
                          source=str(json_path))
    meta = recording_from_dict(read_json(json_path), source=str(json_path))
    return Recording(directory, meta)


def write_recording_meta(path: str | os.PathLike, meta: RecordingMeta) -> Path:
    """Rewrite ``recording.json`` of a recording directory atomically (e.g. to add planes)."""
    return _write_json(_recording_dir(path) / RECORDING_JSON, recording_to_dict(meta))


class RecordingWriter:
    """Write frames of any device as a recording; ``close()`` writes ``recording.json``.

    ``camera`` and ``depth_unit_m`` default to those of the first frame.
    A directory that exists and is not empty is refused unless
    ``overwrite=True`` (which removes its ``recording.json`` and ``frames/``
    first). Use as a context manager: the JSON is written on exit, also when
    an exception ends the block, so a writer that fails midway leaves a
    readable recording of the frames completely written (each image file is
    itself written atomically) — or, if the process dies, no
    ``recording.json`` at all, never half of one.
    """

    def __init__(self, path: str | os.PathLike, device: dict | None = None,
                 camera: CameraModel | None = None, depth_unit_m: float | None = None,
                 *, overwrite: bool = False, extra: dict | None = None,
                 compression: int = 3) -> None:
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise FileExistsError(f"{self.path}: exists and is not a directory")
        if self.path.is_dir() and any(self.path.iterdir()):
            if not overwrite:
                raise FileExistsError(
                    f"{self.path}: directory exists and is not empty (pass overwrite=True, "
                    "or --overwrite on the command line, to replace the recording)"
                )
            with contextlib.suppress(FileNotFoundError):
                (self.path / RECORDING_JSON).unlink()
            shutil.rmtree(self.path / "frames", ignore_errors=True)
        if depth_unit_m is not None and not (np.isfinite(depth_unit_m) and depth_unit_m > 0):
            raise ValueError(f"depth_unit_m must be positive, got {depth_unit_m}")
        (self.path / "frames").mkdir(parents=True, exist_ok=True)
        self.device = dict(device or {})
        self.camera = camera
        self.depth_unit_m = None if depth_unit_m is None else float(depth_unit_m)
        self.extra = jsonable(dict(extra or {}))
        self._compression = compression
        self._entries: list[FrameEntry] = []
        self._closed = False

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def closed(self) -> bool:
        return self._closed

    def add(self, frame: Frame) -> FrameEntry:
        """Write one frame's images and remember its entry; returns the entry."""
        if self._closed:
            raise ValueError(f"{self.path}: add() after close()")
        if self.camera is None:
            self.camera = frame.camera
        if self.depth_unit_m is None:
            self.depth_unit_m = float(frame.depth_unit_m)
        shape = self.camera.shape
        for name in ("ir", "depth"):
            img = getattr(frame, name)
            if img is not None and img.shape != shape:
                raise ValueError(
                    f"{self.path}: frame {name} is {img.shape[1]}x{img.shape[0]} but the "
                    f"recording's camera is {shape[1]}x{shape[0]}"
                )
        if frame.depth is not None and not np.isclose(frame.depth_unit_m, self.depth_unit_m,
                                                      rtol=1e-9, atol=0.0):
            raise ValueError(
                f"{self.path}: frame depth unit {frame.depth_unit_m} m differs from the "
                f"recording's {self.depth_unit_m} m"
            )
        extra = jsonable(dict(frame.extra))
        try:
            json.dumps(extra, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{self.path}: frame extra is not JSON-serialisable ({exc})") from None
        n = len(self._entries)
        ir_name = depth_name = None
        if frame.ir is not None:
            ir_name = f"frames/{n:06d}_ir.png"
            write_png16(self.path / ir_name, frame.ir, self._compression)
        if frame.depth is not None:
            depth_name = f"frames/{n:06d}_depth.png"
            write_png16(self.path / depth_name, frame.depth, self._compression)
        entry = FrameEntry(
            index=n, timestamp_s=float(frame.device_timestamp_s), ir=ir_name, depth=depth_name,
            emitter=bool(frame.emitter), reference_plane=frame.reference_plane, extra=extra,
        )
        self._entries.append(entry)
        return entry

    def meta(self) -> RecordingMeta:
        """The metadata of the frames written so far."""
        if self.camera is None:
            raise ValueError(f"{self.path}: no camera given and no frame added yet")
        return RecordingMeta(
            device=self.device, camera=self.camera,
            depth_unit_m=self.depth_unit_m if self.depth_unit_m is not None else 0.001,
            frames=tuple(self._entries), extra=self.extra,
        )

    def flush(self) -> Path:
        """Write ``recording.json`` of the frames so far now (atomically); the writer stays open.

        A long capture that flushes now and then loses at most the frames since
        the last flush if the process dies.
        """
        if self._closed:
            raise ValueError(f"{self.path}: flush() after close()")
        return write_recording_meta(self.path, self.meta())

    def close(self) -> Path | None:
        """Write ``recording.json`` (once); returns its path, or None when nothing can be written
        (no camera given and no frame added)."""
        if self._closed:
            return self.path / RECORDING_JSON
        self._closed = True
        if self.camera is None:
            return None
        return write_recording_meta(self.path, self.meta())

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- calibrations ---------------------------------------------------------------------------


def load_calibration(path: str | os.PathLike) -> Calibration:
    """Read ``calibration.json`` (or a directory holding one) and its pattern image.

    The pattern path is relative to the JSON; the uint16 PNG becomes float32
    relative intensities (PNG value × ``pattern_scale``).
    """
    path = Path(path)
    if path.is_dir():
        path = path / CALIBRATION_JSON
    data = read_json(path)
    source = str(path)
    pattern_path = path.parent / calibration_pattern_name(data, source)
    scale = calibration_pattern_scale(data, source)
    pattern = read_png16(pattern_path).astype(np.float64) * scale
    return calibration_from_dict(data, pattern.astype(np.float32), source)


def save_calibration(cal: Calibration, directory: str | os.PathLike,
                     pattern_name: str = PATTERN_PNG) -> Path:
    """Write ``calibration.json`` and the pattern PNG into ``directory``; returns the JSON's path.

    The float pattern is scaled so that its maximum uses the full uint16 range
    (no offset: the refiner's local-mean normalisation is not offset-invariant)
    and the scale is recorded as ``pattern_scale``, so loading returns the
    pattern to within half a quantisation step (``max / 131070``).
    """
    directory = Path(directory)
    pattern = np.asarray(cal.pattern, dtype=np.float64)
    if not np.all(np.isfinite(pattern)) or (pattern.size and pattern.min() < 0):
        raise ValueError("the calibration pattern must be finite and non-negative")
    peak = float(pattern.max()) if pattern.size else 0.0
    scale = peak / 65535.0 if peak > 0 else DEFAULT_PATTERN_SCALE
    png = np.clip(np.rint(pattern / scale), 0, 65535).astype(np.uint16)
    data = calibration_to_dict(cal, pattern_name=pattern_name, pattern_scale=scale)
    write_png16(directory / pattern_name, png)
    return _write_json(directory / CALIBRATION_JSON, data)
