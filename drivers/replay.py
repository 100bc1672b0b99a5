"""``replay://PATH`` — play a recording directory through the camera interface.

URI: ``replay://PATH[?realtime=1][&loop=1]``. ``PATH`` is the recording
directory, absolute (``replay:///tmp/rec``) or relative to the working
directory (``replay://fixtures/recordings/wall``).

- Frames come out in the recorded order with the recorded device
  timestamps, IR/depth, emitter state, reference planes and ``extra``
  (simulator ground truth included).
- ``realtime=1`` paces reads by the recorded timestamps (the first frame at
  once); without it frames come as fast as they are read.
- ``loop=1`` wraps around at the end; each pass adds the recording's span
  plus one frame period to the timestamps, so they keep increasing.
  Without it, reading past the last frame raises ``EndOfStream``.
- A recording cannot switch its projector: ``set_emitter(on)`` succeeds
  only when ``on`` is the state of the next frame, else ``CaptureError``.
- Broken recordings raise ``RecordingBroken`` — both a ``StreamError`` and
  a ``core.formats.FormatError`` — naming the file (missing frame file,
  truncated PNG, wrong image size, bad ``recording.json``).
- Replay URIs are not discoverable: ``list_devices()`` lists none.
"""

from __future__ import annotations

import copy
import time
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from core.camera import CameraModel
from core.formats import FormatError
from drivers.base import (
    Backend,
    Camera,
    CaptureError,
    DeviceInfo,
    DeviceNotFound,
    EndOfStream,
    Frame,
    StreamError,
    StreamTimeout,
    parse_uri,
    register_backend,
)
from drivers.storage import Recording, load_recording

__all__ = ["RecordingBroken", "ReplayCamera", "open_replay"]

_PARAMS = ("realtime", "loop")
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off", "")
#: frame period assumed for looping a recording with fewer than two distinct timestamps
_NOMINAL_PERIOD_S = 1.0 / 30.0


class RecordingBroken(StreamError, FormatError):
    """A recording that cannot be played: a ``StreamError`` for device code and a ``FormatError``
    for file code; the message names the file (and field)."""


def _broken(exc: FormatError) -> RecordingBroken:
    out = RecordingBroken(str(exc))
    out.source, out.field = exc.source, exc.field
    return out


def _flag(uri: str, query: dict[str, str], name: str) -> bool:
    value = query.get(name, "0").strip().lower()
    if value in _TRUE:
        return True
    if value in _FALSE:
        return False
    raise DeviceNotFound(f"{uri}: parameter {name}={value!r}: expected 0 or 1")


class ReplayCamera(Camera):
    """A ``Camera`` over a recording on disk (see the module docstring)."""

    def __init__(self, uri: str, path: str | Path, *, realtime: bool = False,
                 loop: bool = False) -> None:
        super().__init__(uri)
        self.path = Path(path)
        self.realtime = realtime
        self.loop = loop
        if not self.path.is_dir():
            raise DeviceNotFound(f"{uri}: no recording directory at {self.path}")
        try:
            self._recording: Recording = load_recording(self.path)
        except FormatError as exc:
            raise _broken(exc) from exc
        ts = np.array([f.timestamp_s for f in self._recording.frames], dtype=np.float64)
        steps = np.diff(ts)
        steps = steps[steps > 0]
        self._period_s = float(np.median(steps)) if steps.size else _NOMINAL_PERIOD_S
        self._span_s = float(ts.max() - ts.min()) if ts.size else 0.0
        self._position = 0
        self._pass = 0
        self._t0_host: float | None = None
        self._ts0: float = float(ts[0]) if ts.size else 0.0

    # -- state ------------------------------------------------------------------------------

    @property
    def recording(self) -> Recording:
        return self._recording

    @property
    def position(self) -> int:
        """Index (in ``recording.frames``) of the next frame to be read."""
        return self._position

    @property
    def info(self) -> DeviceInfo:
        dev = self._recording.device
        return DeviceInfo(
            uri=self.uri, backend="replay", vendor=str(dev.get("vendor", "")),
            model=str(dev.get("model", "")), serial=str(dev.get("serial", "")),
            note=f"recording of {len(self._recording)} frames at {self.path}",
        )

    @property
    def camera_model(self) -> CameraModel:
        return self._recording.camera

    @property
    def emitter(self) -> bool:
        """The emitter state of the next frame (of the first, once past the end)."""
        frames = self._recording.frames
        if not frames:
            return False
        return frames[self._position % len(frames)].emitter

    def set_emitter(self, on: bool) -> None:
        if bool(on) != self.emitter:
            raise CaptureError(
                f"{self.uri}: a recording cannot switch its emitter (the next frame was recorded "
                f"with the emitter {'on' if self.emitter else 'off'})"
            )

    # -- lifecycle hooks --------------------------------------------------------------------

    def _open(self) -> None:
        if not self.path.is_dir():
            raise DeviceNotFound(f"{self.uri}: the recording directory {self.path} has gone")

    def _start(self) -> None:
        self._position = 0
        self._pass = 0
        self._t0_host = None

    def _read(self, timeout_s: float) -> Frame:
        frames = self._recording.frames
        n = len(frames)
        if self._position >= n:
            if not self.loop or n == 0:
                raise EndOfStream(f"{self.uri}: end of the recording ({n} frames)")
            self._position = 0
            self._pass += 1
        entry = frames[self._position]
        ts = entry.timestamp_s + self._pass * (self._span_s + self._period_s)
        if self.realtime:
            now = time.monotonic()
            if self._t0_host is None:
                self._t0_host = now
            wait_s = self._t0_host + (ts - self._ts0) - now
            if wait_s > timeout_s:
                time.sleep(timeout_s)
                raise StreamTimeout(
                    f"{self.uri}: the next frame is due in {wait_s:.3f} s, after the "
                    f"{timeout_s:.3f} s time-out"
                )
            if wait_s > 0:
                time.sleep(wait_s)
        try:
            ir = self._recording.load_ir(self._position)
            depth = self._recording.load_depth(self._position)
        except FormatError as exc:
            raise _broken(exc) from exc
        self._position += 1
        extra = copy.deepcopy(entry.extra)  # a reader may change its frame, not the recording
        return self._stamp(
            ir=ir, depth=depth, depth_unit_m=self._recording.depth_unit_m,
            device_timestamp_s=ts, emitter=entry.emitter, camera=self._recording.camera,
            reference_plane=entry.reference_plane, extra=extra,
        )

    def _stop(self) -> None:
        self._t0_host = None

    def _close(self) -> None:
        self._t0_host = None


def open_replay(uri: str) -> ReplayCamera:
    """The opener of the ``replay`` scheme."""
    scheme, rest, query = parse_uri(uri)
    if scheme != "replay":
        raise DeviceNotFound(f"{uri}: not a replay:// URI")
    unknown = sorted(set(query) - set(_PARAMS))
    if unknown:
        raise DeviceNotFound(
            f"{uri}: unknown parameter(s) {', '.join(unknown)}; expected {', '.join(_PARAMS)}"
        )
    path = unquote(rest)
    if not path:
        raise DeviceNotFound(f"{uri}: no recording path; expected replay://PATH")
    return ReplayCamera(uri, path, realtime=_flag(uri, query, "realtime"),
                        loop=_flag(uri, query, "loop"))


def _list() -> list[DeviceInfo]:
    return []


register_backend(Backend(
    scheme="replay",
    opener=open_replay,
    lister=_list,
    description=(
        "replay://PATH[?realtime=1][&loop=1] — play a recording directory made by "
        "`slcapture record` or `slcapture simulate` (not discoverable: give the path)"
    ),
))
