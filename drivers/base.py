"""The camera interface every backend implements, its frames, errors and the scheme registry.

Lifecycle: ``open() → start() → read()* → stop() → close()``; a ``Camera`` is
also a context manager (``with open_device(uri) as cam:`` opens and starts it,
and stops and closes it on exit). Discovery is separate from opening:
``list_devices()`` asks every registered backend what it can see, and
``open_device(uri)`` dispatches on the URI's scheme (``sim://``,
``replay://``, ``openni2://``, ``freenect://``, ``uvc://``).

Backends join the registry with ``register_backend`` when their module is
imported; ``drivers.registry`` imports each backend module and skips the
ones whose import fails (a missing native library), remembering why.
"""

from __future__ import annotations

import abc
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from urllib.parse import parse_qs, urlsplit

import numpy as np

from core.camera import CameraModel
from core.primitives import Plane

__all__ = [
    "Backend",
    "Camera",
    "CaptureError",
    "DeviceBusy",
    "DeviceInfo",
    "DeviceNotFound",
    "EndOfStream",
    "Frame",
    "StreamError",
    "StreamTimeout",
    "parse_uri",
    "register_backend",
    "registered_backends",
]


# -- errors -------------------------------------------------------------------------------


class CaptureError(Exception):
    """Base of every device error. ``status`` keeps a native status code where there is one."""

    def __init__(self, message: str, *, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status


class DeviceNotFound(CaptureError):
    """No device answers to that URI (or its backend is unavailable)."""


class DeviceBusy(CaptureError):
    """The device exists but is in use or cannot be claimed (permissions)."""


class StreamTimeout(CaptureError):
    """No frame arrived within the time-out."""


class StreamError(CaptureError):
    """The stream failed: unplugged, broken data, a call in the wrong state."""


class EndOfStream(StreamError):
    """A finite source (a recording) has no more frames."""


# -- frames and device descriptions --------------------------------------------------------


@dataclass(frozen=True)
class Frame:
    """One capture: IR and/or depth with clocks and the camera model it was taken with.

    - ``ir``: uint16 ``(H, W)`` raw IR intensity, or None (depth-only devices).
    - ``depth``: uint16 ``(H, W)`` in units of ``depth_unit_m``, 0 = invalid, or None.
    - ``device_timestamp_s``: the device's clock; ``host_monotonic_ns``:
      ``time.monotonic_ns()`` at receipt; ``sequence``: 0, 1, 2 … per stream start.
    - ``emitter``: whether the projector was on.
    - ``reference_plane``: the known plane of a calibration shot, when known.
    - ``extra``: backend-specific metadata (JSON-serialisable), kept in recordings.
    """

    ir: np.ndarray | None
    depth: np.ndarray | None
    depth_unit_m: float
    device_timestamp_s: float
    host_monotonic_ns: int
    sequence: int
    emitter: bool
    camera: CameraModel
    reference_plane: Plane | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.ir is None and self.depth is None:
            raise ValueError("a frame needs IR, depth or both")
        for name in ("ir", "depth"):
            img = getattr(self, name)
            if img is not None and (img.dtype != np.uint16 or img.ndim != 2):
                raise ValueError(
                    f"frame {name} must be a 2-D uint16 array, got {img.dtype} {img.shape}"
                )

    def depth_m(self) -> np.ndarray:
        """Depth in metres as float64, NaN where invalid."""
        if self.depth is None:
            raise ValueError("this frame has no depth")
        d = self.depth.astype(np.float64) * self.depth_unit_m
        d[self.depth == 0] = np.nan
        return d


@dataclass(frozen=True)
class DeviceInfo:
    """What discovery found: enough to show a person and to open the device."""

    uri: str
    backend: str
    vendor: str = ""
    model: str = ""
    serial: str = ""
    vid: int | None = None
    pid: int | None = None
    bus_path: str = ""
    accessible: bool = True
    note: str = ""

    def to_dict(self) -> dict:
        return {
            "uri": self.uri, "backend": self.backend, "vendor": self.vendor, "model": self.model,
            "serial": self.serial, "vid": self.vid, "pid": self.pid, "bus_path": self.bus_path,
            "accessible": self.accessible, "note": self.note,
        }


def parse_uri(uri: str) -> tuple[str, str, dict[str, str]]:
    """``scheme://rest?k=v`` → ``(scheme, rest, {k: v})`` (last value wins)."""
    if "://" not in uri:
        raise DeviceNotFound(f"device URI {uri!r} has no scheme; expected e.g. sim://astra or replay://PATH")
    parts = urlsplit(uri)
    rest = uri.split("://", 1)[1].split("?", 1)[0]
    query = {k: v[-1] for k, v in parse_qs(parts.query, keep_blank_values=True).items()}
    return parts.scheme.lower(), rest, query


# -- the abstract camera -------------------------------------------------------------------


class Camera(abc.ABC):
    """One device. Subclasses implement the ``_open``/``_start``/``_read``/``_stop``/``_close``
    hooks.

    The public methods check the lifecycle state and raise ``StreamError`` for
    calls in the wrong state; ``read`` drops frames whose device timestamp
    does not increase and counts them in ``dropped_frames``.
    """

    def __init__(self, uri: str) -> None:
        self._uri = uri
        self._opened = False
        self._streaming = False
        self._sequence = 0
        self._last_device_ts: float | None = None
        self._dropped = 0
        self._lock = threading.RLock()

    # read-only state
    @property
    def uri(self) -> str:
        return self._uri

    @property
    def is_open(self) -> bool:
        return self._opened

    @property
    def is_streaming(self) -> bool:
        return self._streaming

    @property
    def dropped_frames(self) -> int:
        """Frames dropped because their device timestamp did not increase."""
        return self._dropped

    @property
    @abc.abstractmethod
    def info(self) -> DeviceInfo:
        """Vendor, model and serial of the opened device."""

    @property
    @abc.abstractmethod
    def camera_model(self) -> CameraModel:
        """Intrinsics of the IR camera (from the device, a preset, or a recording)."""

    @property
    @abc.abstractmethod
    def emitter(self) -> bool:
        """Whether the projector is on."""

    @abc.abstractmethod
    def set_emitter(self, on: bool) -> None:
        """Switch the projector; raise ``CaptureError`` where the device cannot."""

    @abc.abstractmethod
    def _open(self) -> None: ...

    @abc.abstractmethod
    def _start(self) -> None: ...

    @abc.abstractmethod
    def _read(self, timeout_s: float) -> Frame:
        """Return the next frame, built by ``_stamp`` (which fills ``sequence`` and
        ``host_monotonic_ns``)."""

    @abc.abstractmethod
    def _stop(self) -> None: ...

    @abc.abstractmethod
    def _close(self) -> None: ...

    # lifecycle
    def open(self) -> None:
        with self._lock:
            if self._opened:
                return
            self._open()
            self._opened = True

    def start(self) -> None:
        with self._lock:
            if not self._opened:
                raise StreamError(f"{self._uri}: start() before open()")
            if self._streaming:
                return
            self._sequence = 0
            self._last_device_ts = None
            self._start()
            self._streaming = True

    def read(self, timeout_s: float = 1.0) -> Frame:
        """The next frame; ``StreamTimeout`` when none arrives within ``timeout_s``."""
        if timeout_s < 0 or not np.isfinite(timeout_s):
            raise ValueError(f"timeout_s must be a non-negative number, got {timeout_s}")
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                if not self._streaming:
                    raise StreamError(f"{self._uri}: read() while not streaming (call start())")
                remaining = max(0.0, deadline - time.monotonic())
                frame = self._read(remaining)
                ts = frame.device_timestamp_s
                if self._last_device_ts is not None and ts <= self._last_device_ts:
                    self._dropped += 1
                    if time.monotonic() >= deadline:
                        raise StreamTimeout(f"{self._uri}: no new frame within {timeout_s:.3f} s")
                    continue
                self._last_device_ts = ts
                return frame

    def _stamp(self, **kwargs) -> Frame:
        """Build a ``Frame`` with the next sequence number and the host receipt time."""
        seq = self._sequence
        self._sequence += 1
        return Frame(sequence=seq, host_monotonic_ns=time.monotonic_ns(), **kwargs)

    def stop(self) -> None:
        with self._lock:
            if not self._streaming:
                return
            try:
                self._stop()
            finally:
                self._streaming = False

    def close(self) -> None:
        with self._lock:
            if self._streaming:
                self.stop()
            if not self._opened:
                return
            try:
                self._close()
            finally:
                self._opened = False

    def __enter__(self) -> Camera:
        self.open()
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "streaming" if self._streaming else ("open" if self._opened else "closed")
        return f"<{type(self).__name__} {self._uri} {state}>"


# -- the scheme registry -------------------------------------------------------------------


@dataclass(frozen=True)
class Backend:
    """A backend: its scheme, how to open a URI, and how to list what it can see."""

    scheme: str
    opener: Callable[[str], Camera]
    lister: Callable[[], list[DeviceInfo]]
    description: str = ""


_BACKENDS: dict[str, Backend] = {}


def register_backend(backend: Backend) -> None:
    """Add a backend to the registry (called by a backend module when it is imported)."""
    _BACKENDS[backend.scheme] = backend


def registered_backends() -> dict[str, Backend]:
    return dict(_BACKENDS)
