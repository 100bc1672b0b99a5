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
import stat
import struct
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
    calibration_projector_shape,
    calibration_to_dict,
    jsonable,
    parse_json_text,
    recording_from_dict,
    recording_to_dict,
)
from core.plausible import IMAGE_SIDE_PX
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
    "check_regular_file",
    "is_recording_dir",
    "load_calibration",
    "load_recording",
    "png_header",
    "png_size",
    "read_json",
    "read_png16",
    "read_png_file_header",
    "save_calibration",
    "write_png16",
    "write_recording_meta",
]

RECORDING_JSON = "recording.json"
CALIBRATION_JSON = "calibration.json"
PATTERN_PNG = "pattern.png"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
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


#: a JSON file larger than this is refused before it is read (the formats' files are kB)
MAX_JSON_BYTES = 64 * 1024 * 1024


def check_regular_file(path: str | os.PathLike) -> os.stat_result:
    """``os.stat`` of an input file, refused unless it is a regular file (after symlinks).

    A FIFO or a device would block or never end a read, so they are refused
    before anything opens them. ``FormatError`` naming the file (missing, a
    directory, not a regular file, a symlink loop, a path through a file,
    no permission).
    """
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FormatError(f"{path}: missing", source=str(path)) from None
    except OSError as exc:  # ELOOP, ENOTDIR, EACCES, ENAMETOOLONG, a NUL byte (ValueError below)
        raise FormatError(f"{path}: cannot be read ({exc.strerror or exc})",
                          source=str(path)) from None
    except ValueError as exc:  # an embedded NUL byte
        raise FormatError(f"{path!r}: cannot be read ({exc})", source=str(path)) from None
    if stat.S_ISDIR(st.st_mode):
        raise FormatError(f"{path}: cannot be read (is a directory; expected a file)",
                          source=str(path))
    if not stat.S_ISREG(st.st_mode):
        kind = ("a FIFO" if stat.S_ISFIFO(st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode)
                else "a device")
        raise FormatError(f"{path}: cannot be read (is {kind}; expected a regular file)",
                          source=str(path))
    return st


def _read_bytes(path: Path) -> bytes:
    check_regular_file(path)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise FormatError(f"{path}: missing", source=str(path)) from None
    except OSError as exc:
        raise FormatError(f"{path}: cannot be read ({exc.strerror or exc})",
                          source=str(path)) from None


def read_json(path: str | os.PathLike) -> Any:
    """Parse a JSON file; ``FormatError`` naming the file when it is missing, not a regular file,
    larger than ``MAX_JSON_BYTES``, not UTF-8 or not JSON, nested too deeply or holding a number
    of absurd length (``core.formats.parse_json_text``)."""
    path = Path(path)
    st = check_regular_file(path)
    if st.st_size > MAX_JSON_BYTES:
        raise FormatError(f"{path}: {st.st_size} bytes; a JSON file of this format is at most "
                          f"{MAX_JSON_BYTES // (1024 * 1024)} MB", source=str(path))
    try:
        text = _read_bytes(path).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FormatError(f"{path}: cannot be read ({exc})", source=str(path)) from None
    return parse_json_text(text, str(path))


# -- 16-bit PNG -----------------------------------------------------------------------------


def png_header(data: bytes, path: str | os.PathLike = "") -> tuple[int, int, int, int]:
    """``(width, height, bit depth, colour type)`` from a PNG's IHDR chunk, before decoding;
    ``FormatError`` naming ``path`` unless ``data`` starts like a PNG."""
    if not data.startswith(_PNG_SIGNATURE):
        raise FormatError(f"{path}: not a PNG file", source=str(path))
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise FormatError(f"{path}: corrupt PNG (no IHDR header)", source=str(path))
    width, height = struct.unpack(">II", data[16:24])
    return width, height, data[24], data[25]


def read_png_file_header(path: str | os.PathLike) -> tuple[int, int, int, int]:
    """``png_header`` of a file, reading its first 33 bytes only (a regular file: checked)."""
    path = Path(path)
    check_regular_file(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(33)
    except OSError as exc:
        raise FormatError(f"{path}: cannot be read ({exc.strerror or exc})",
                          source=str(path)) from None
    return png_header(head, path)


def png_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` from a PNG's IHDR chunk (the first), without decoding; ``None``
    when ``data`` does not start with a PNG signature and an IHDR chunk."""
    if len(data) < 24 or not data.startswith(_PNG_SIGNATURE) or data[12:16] != b"IHDR":
        return None
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def read_png16(path: str | os.PathLike, shape: tuple[int, int] | None = None,
               what: str = "camera", max_pixels: int = MAX_PNG_PIXELS) -> np.ndarray:
    """A single-channel uint16 PNG → ``(H, W)`` uint16 array.

    Refused before it is opened unless a regular file; the header (IHDR) is
    checked before decoding: 16-bit greyscale, and ``shape``
    (``(height, width)`` of the ``what``) when given, else at most
    ``core.plausible.IMAGE_SIDE_PX`` a side. Raises
    ``FormatError`` naming the file when it is missing, not a PNG, truncated
    or corrupt, not 16-bit single-channel, or of another size. The size in the
    header is checked (against ``shape`` and ``max_pixels``) before decoding.
    """
    path = Path(path)
    data = _read_bytes(path)
    width, height, bit_depth, colour = png_header(data, path)
    if bit_depth != 16 or colour != 0:
        dtype = {16: "uint16"}.get(bit_depth, "uint8") if colour != 3 else "uint8"
        raise FormatError(
            f"{path}: expected a 16-bit single-channel PNG, got {dtype} with "
            f"{_PNG_CHANNELS.get(colour, '?')} channel(s) ({bit_depth}-bit, colour type "
            f"{colour})", source=str(path),
        )
    if shape is not None and (height, width) != tuple(shape):
        raise FormatError(
            f"{path}: image is {width}x{height} but the {what} is {shape[1]}x{shape[0]}",
            source=str(path),
        )
    if width * height > max_pixels:  # a decompression bomb: refused from its header
        raise FormatError(f"{path}: image is {width}x{height}, more than the limit of "
                          f"{max_pixels} pixels (not decoded)", source=str(path))
    side = IMAGE_SIDE_PX[1]
    if width > side or height > side:
        raise FormatError(f"{path}: image is {width}x{height}; expected at most {side} pixels "
                          "a side", source=str(path))
    if _PNG_IEND not in data[-1024:]:
        raise FormatError(f"{path}: truncated PNG (no IEND chunk; {len(data)} bytes)",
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

    def frame_path(self, i: int, stream: str) -> Path | None:
        """The file of frame ``i``'s ``stream`` (``"ir"`` or ``"depth"``), or None; a
        ``FormatError`` when it resolves (through symlinks) outside the recording."""
        entry = self._entry(i)
        name = getattr(entry, stream)
        if name is None:
            return None
        path = self.path / name
        real = Path(os.path.realpath(path))
        root = Path(os.path.realpath(self.path))
        if not real.is_relative_to(root):
            pos = int(i) % len(self.meta.frames)
            raise FormatError(
                f"{self.path / RECORDING_JSON}: frames[{pos}].{stream}: {name!r} resolves to "
                f"{real}, outside the recording; expected a file inside {self.path}",
                source=str(self.path / RECORDING_JSON), field=f"frames[{pos}].{stream}",
            )
        return path

    def load_ir(self, i: int) -> np.ndarray | None:
        """IR of frame ``i`` as uint16 ``(H, W)``, or None when the frame has none."""
        path = self.frame_path(i, "ir")
        return None if path is None else read_png16(path, self.camera.shape)

    def load_depth(self, i: int) -> np.ndarray | None:
        """Depth of frame ``i`` as uint16 ``(H, W)`` in ``depth_unit_m``, or None."""
        path = self.frame_path(i, "depth")
        return None if path is None else read_png16(path, self.camera.shape)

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


def is_recording_dir(path: str | os.PathLike) -> bool:
    """True when ``path`` is a directory holding a ``recording.json`` of this format (what
    slcapture wrote; ``--overwrite`` replaces nothing else)."""
    path = Path(path)
    json_path = path / RECORDING_JSON
    try:
        if not path.is_dir() or not json_path.is_file():
            return False
        return recording_from_dict(read_json(json_path), str(json_path)) is not None
    except (FormatError, OSError):
        return False


def load_recording(path: str | os.PathLike) -> Recording:
    """Open a recording directory (or its ``recording.json``); metadata validated now."""
    directory = _recording_dir(path)
    try:
        st = os.stat(directory)
    except (OSError, ValueError) as exc:
        why = "no such directory" if isinstance(exc, FileNotFoundError) else (
            getattr(exc, "strerror", None) or str(exc))
        raise FormatError(f"{directory}: not a recording ({why})", source=str(directory)) from None
    if not stat.S_ISDIR(st.st_mode):
        raise FormatError(f"{directory}: not a recording (not a directory)",
                          source=str(directory))
    json_path = directory / RECORDING_JSON
    if not os.path.lexists(json_path):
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
    ``overwrite=True`` and it is a recording (``is_recording_dir``): then its
    ``recording.json`` and ``frames/`` are removed first. (The CLI writes into a
    fresh staged directory instead and renames it into place on success.)
    Use as a context manager: the JSON is written on exit, also when an
    exception ends the block, so a writer that fails midway leaves a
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
            if not is_recording_dir(self.path):
                raise FileExistsError(
                    f"{self.path}: is not a recording (no valid {RECORDING_JSON}); overwrite "
                    "only replaces recordings"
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
    ph, pw = calibration_projector_shape(data, source)
    width, height, _, _ = read_png_file_header(pattern_path)
    if (height, width) != (ph, pw):  # before decoding: the header tells the size
        raise FormatError(f"{source}: pattern: the pattern image is {width}x{height} but the "
                          f"projector is {pw}x{ph} ({pattern_path.name})", source=source,
                          field="pattern")
    with np.errstate(over="ignore"):  # an overflow is refused by calibration_from_dict
        pattern = read_png16(pattern_path, (ph, pw), "projector").astype(np.float64) * scale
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
