"""Image sequences of other tools → the recording format (``slcapture import``).

Two layouts of 16-bit single-channel PNGs, told by what the folder holds:

- **TUM RGB-D** (``tum``): ``depth/<timestamp>.png`` — listed in ``depth.txt``
  (``timestamp filename`` lines, ``#`` comments) when it exists, else every PNG
  in ``depth/`` with its name as the timestamp in seconds — and, the same way,
  an optional ``ir/`` with ``ir.txt``. TUM stores depth in 1/5000 m, the
  default unit of this layout.
- **Prefixed** (``prefixed``): ``ir_<key>.png`` and ``depth_<key>.png`` in the
  folder itself. A key of digits alone is a frame number (timestamp = number /
  ``fps``); a key with a decimal point is a timestamp in seconds. All names of
  a folder use one kind. Default depth unit 1 mm.

IR and depth images are paired by equal frame numbers, or by timestamps within
``max_dt_s`` of each other (nearest first, one to one); an image left without
a partner is an error naming it. A frame's timestamp is its IR image's (its
depth image's when the sequence has no IR). The PNGs are checked as they are
read (16-bit, single-channel, the camera's size; ``read_png16`` names the
file). The recording is written into a staging directory beside ``out`` and
renamed into place when complete: a failed import leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

import numpy as np

from core.camera import CameraModel
from core.formats import FormatError
from drivers.base import Frame
from drivers.storage import RecordingWriter, read_png16

__all__ = ["LAYOUTS", "SequenceFrame", "SequenceScan", "import_sequence", "scan_sequence"]

#: layout → default depth unit (metres per count)
LAYOUTS = {"tum": 1.0 / 5000.0, "prefixed": 0.001}

_NUMBER = re.compile(r"^\d+$")
_SECONDS = re.compile(r"^\d+\.\d*$")


@dataclass(frozen=True)
class SequenceFrame:
    """One frame to import: its timestamp and its images (either may be None, not both)."""

    timestamp_s: float
    ir: Path | None
    depth: Path | None


@dataclass(frozen=True)
class SequenceScan:
    """What a folder holds: its layout and the paired frames in time order."""

    layout: str
    frames: tuple[SequenceFrame, ...]

    @property
    def default_depth_unit_m(self) -> float:
        return LAYOUTS[self.layout]


def _fail(path: Path | str, what: str) -> FormatError:
    return FormatError(f"{path}: {what}", source=str(path))


# -- the streams ----------------------------------------------------------------------------------


def _tum_list(directory: Path, stream: str) -> list[tuple[float, Path]]:
    """``<stream>.txt`` (or the PNGs of ``<stream>/``) → ``[(timestamp_s, path)]``."""
    listing = directory / f"{stream}.txt"
    out: list[tuple[float, Path]] = []
    if listing.is_file():
        for n, line in enumerate(listing.read_text(encoding="utf-8").splitlines(), start=1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.split()
            if len(parts) != 2:
                raise _fail(listing, f"line {n}: expected 'timestamp filename', got {line!r}")
            try:
                ts = float(parts[0])
            except ValueError:
                raise _fail(listing, f"line {n}: timestamp {parts[0]!r} is not a number") from None
            path = directory / parts[1]
            if not path.is_file():
                raise _fail(listing, f"line {n}: {path} does not exist")
            out.append((ts, path))
        return out
    folder = directory / stream
    for path in sorted(folder.glob("*.png")):
        if not _SECONDS.match(path.stem) and not _NUMBER.match(path.stem):
            raise _fail(path, "expected <timestamp>.png (seconds) in the TUM layout")
        out.append((float(path.stem), path))
    return out


def _prefixed(directory: Path, prefix: str, fps: float) -> tuple[str, list[tuple[float, Path]]]:
    """``<prefix>_<key>.png`` → (``"number"`` or ``"seconds"``, ``[(timestamp_s, path)]``)."""
    kinds: dict[str, Path] = {}
    out: list[tuple[float, Path]] = []
    for path in sorted(directory.glob(f"{prefix}_*.png")):
        key = path.stem[len(prefix) + 1:]
        if _NUMBER.match(key):
            kind, ts = "number", int(key) / fps
        elif _SECONDS.match(key):
            kind, ts = "seconds", float(key)
        else:
            raise _fail(path, f"expected {prefix}_<frame number>.png or "
                              f"{prefix}_<seconds>.png, got the key {key!r}")
        kinds.setdefault(kind, path)
        out.append((ts, path))
    if len(kinds) > 1:
        raise _fail(kinds["seconds"], f"a timestamp name, but {kinds['number'].name} is a frame "
                                      "number: a folder's names use one kind")
    return (next(iter(kinds)) if kinds else "number"), out


def _check_increasing(items: list[tuple[float, Path]]) -> list[tuple[float, Path]]:
    items = sorted(items, key=lambda it: it[0])
    for (t0, p0), (t1, p1) in pairwise(items):
        if t1 == t0:
            raise _fail(p1, f"has the same timestamp ({t1} s) as {p0.name}")
    return items


def _pair(ir: list[tuple[float, Path]], depth: list[tuple[float, Path]], exact: bool,
          max_dt_s: float, directory: Path) -> list[SequenceFrame]:
    if not ir or not depth:
        return [SequenceFrame(t, p, None) for t, p in ir] + \
               [SequenceFrame(t, None, p) for t, p in depth]
    counts = f"({len(ir)} IR, {len(depth)} depth images in {directory})"
    if exact:
        by_time = {t: p for t, p in depth}
        for t, p in ir:
            if t not in by_time:
                raise _fail(p, f"has no depth image of the same frame number {counts}")
        ir_times = {t for t, _ in ir}
        for t, p in depth:
            if t not in ir_times:
                raise _fail(p, f"has no IR image of the same frame number {counts}")
        return [SequenceFrame(t, p, by_time[t]) for t, p in ir]
    # nearest timestamps, one to one: the closest pairs first
    d_times = np.array([t for t, _ in depth])
    candidates = []
    for i, (t, _) in enumerate(ir):
        j = int(np.argmin(np.abs(d_times - t)))
        candidates.append((abs(d_times[j] - t), i, j))
    used_i: set[int] = set()
    used_j: set[int] = set()
    pairs: dict[int, int] = {}
    for dt, i, j in sorted(candidates):
        if dt <= max_dt_s and i not in used_i and j not in used_j:
            pairs[i] = j
            used_i.add(i)
            used_j.add(j)
    for i, (t, p) in enumerate(ir):
        if i not in pairs:
            raise _fail(p, f"has no depth image within {max_dt_s} s of its timestamp {t} "
                           f"{counts}")
    for j, (t, p) in enumerate(depth):
        if j not in used_j:
            raise _fail(p, f"has no IR image within {max_dt_s} s of its timestamp {t} {counts}")
    return [SequenceFrame(ir[i][0], ir[i][1], depth[j][1]) for i, j in sorted(pairs.items())]


def scan_sequence(directory: str | os.PathLike, *, fps: float = 30.0,
                  max_dt_s: float = 0.02) -> SequenceScan:
    """Find the layout and pair the images of ``directory`` (nothing is read yet)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise _fail(directory, "not a directory")
    if not (fps > 0 and np.isfinite(fps)):
        raise ValueError(f"fps must be positive, got {fps}")
    if (directory / "depth").is_dir() or (directory / "depth.txt").is_file() \
            or (directory / "ir").is_dir():
        layout = "tum"
        ir = _tum_list(directory, "ir")
        depth = _tum_list(directory, "depth")
        exact = False
    else:
        layout = "prefixed"
        ir_kind, ir = _prefixed(directory, "ir", fps)
        depth_kind, depth = _prefixed(directory, "depth", fps)
        if ir and depth and ir_kind != depth_kind:
            raise _fail(directory, f"the IR images are named by {ir_kind} and the depth "
                                   f"images by {depth_kind}: both must use one kind")
        exact = (ir_kind if ir else depth_kind) == "number"
    if not ir and not depth:
        raise _fail(directory, "no images found: expected depth/<timestamp>.png (TUM RGB-D, "
                               "optionally with ir/) or ir_*.png / depth_*.png")
    frames = _pair(_check_increasing(ir), _check_increasing(depth), exact, max_dt_s, directory)
    frames.sort(key=lambda f: f.timestamp_s)
    return SequenceScan(layout, tuple(frames))


# -- the import -----------------------------------------------------------------------------------


def import_sequence(directory: str | os.PathLike, out: str | os.PathLike, camera: CameraModel,
                    *, depth_unit_m: float | None = None, fps: float = 30.0,
                    max_dt_s: float = 0.02, emitter: bool = True, overwrite: bool = False,
                    device: dict | None = None,
                    progress: Callable[[int, int], None] | None = None) -> Path:
    """Import the sequence in ``directory`` as the recording ``out``; returns ``out``.

    ``depth_unit_m`` defaults to the layout's (TUM 1/5000 m, prefixed 1 mm); the
    PNGs' counts are kept as they are. ``progress(done, total)`` after each frame.
    """
    directory, out = Path(directory), Path(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out}: directory exists and is not empty (--overwrite "
                              "replaces it)")
    if out.resolve() == directory.resolve() or directory.resolve() in out.resolve().parents:
        raise ValueError(f"{out}: the recording may not be written inside the sequence "
                         f"{directory}")
    scan = scan_sequence(directory, fps=fps, max_dt_s=max_dt_s)
    unit = scan.default_depth_unit_m if depth_unit_m is None else float(depth_unit_m)
    if not (unit > 0 and np.isfinite(unit)):
        raise ValueError(f"depth_unit_m must be positive, got {depth_unit_m}")
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.import-"))
    dev = {"vendor": "imported", "model": f"{scan.layout} image sequence", "serial": ""}
    dev.update(device or {})
    try:
        with RecordingWriter(stage, device=dev, camera=camera, depth_unit_m=unit,
                             extra={"imported_from": str(directory),
                                    "import_layout": scan.layout}) as writer:
            for n, f in enumerate(scan.frames):
                ir = None if f.ir is None else read_png16(f.ir, camera.shape)
                depth = None if f.depth is None else read_png16(f.depth, camera.shape)
                extra = {k: str(p.relative_to(directory))
                         for k, p in (("source_ir", f.ir), ("source_depth", f.depth))
                         if p is not None}
                writer.add(Frame(ir=ir, depth=depth, depth_unit_m=unit,
                                 device_timestamp_s=f.timestamp_s,
                                 host_monotonic_ns=time.monotonic_ns(), sequence=n,
                                 emitter=emitter, camera=camera, extra=extra))
                if progress is not None:
                    progress(n + 1, len(scan.frames))
        _replace_dir(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return out


def _replace_dir(stage: Path, out: Path) -> None:
    """Rename ``stage`` to ``out``; an existing ``out`` is moved aside first, then removed."""
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.old-"))
        os.rmdir(old)
        os.rename(out, old)
    try:
        os.rename(stage, out)
    except BaseException:
        if old is not None:
            with contextlib.suppress(OSError):
                os.rename(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
