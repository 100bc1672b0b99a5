"""One grabber thread per device, feeding a bounded latest-wins buffer.

The thread reads frames from a started ``drivers.base.Camera`` and keeps the
newest ``buffer_size`` of them (older ones fall out: a slow client never
stalls the device). Readers take ``latest()`` or wait for a frame newer than
a host time with ``wait_frame`` (e.g. the first frame after the emitter was
switched). ``stop(timeout_s)`` joins the thread and reports why it ended:
``stopped`` (asked to), ``end_of_stream`` (a finite source ran out) or
``error`` (the device failed; the message is kept).

With ``idle_after_s`` the thread reads only on demand: it pauses when no
reader has asked for a frame for that long and wakes on the next request,
so an idle service costs no CPU (a simulated camera renders each frame).
"""

from __future__ import annotations

import atexit
import logging
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from drivers.base import Camera, CaptureError, EndOfStream, Frame, StreamTimeout

__all__ = ["Grabber", "GrabberReport"]

log = logging.getLogger(__name__)

# every started grabber, so that the process stops them before it ends: a daemon thread
# still inside a device's or OpenCV's native code when the interpreter finalises is killed
# there, and C++ code aborts the whole process ("terminate called without an active
# exception") — seen at the end of a test run that left servers' grabbers running
_LIVE: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _stop_all_at_exit(timeout_s: float = 2.0) -> None:
    """Stop every grabber still running (atexit runs before daemon threads are killed)."""
    for grabber in list(_LIVE):
        grabber.stop(timeout_s)


@dataclass(frozen=True)
class GrabberReport:
    """Why and how a grabber thread ended (or that it is still running)."""

    reason: str  # running | stopped | end_of_stream | error | not_started
    error: str | None
    frames: int
    timeouts: int
    joined: bool

    def to_dict(self) -> dict:
        return {"reason": self.reason, "error": self.error, "frames": self.frames,
                "timeouts": self.timeouts, "joined": self.joined}


class Grabber:
    """Reads ``camera`` on its own thread at most ``rate_hz`` times a second."""

    def __init__(self, camera: Camera, *, buffer_size: int = 2, rate_hz: float | None = None,
                 read_timeout_s: float = 1.0, idle_after_s: float | None = None,
                 name: str = "") -> None:
        if buffer_size < 1:
            raise ValueError(f"buffer_size must be at least 1, got {buffer_size}")
        if rate_hz is not None and rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.camera = camera
        # (frame, host monotonic ns when its read began): a setting changed before a read began
        # (the emitter) holds for that frame, one changed during the read may not
        self._buffer: deque[tuple[Frame, int]] = deque(maxlen=buffer_size)
        self._cond = threading.Condition()
        self._stop = threading.Event()
        if idle_after_s is not None and idle_after_s <= 0:
            raise ValueError(f"idle_after_s must be positive, got {idle_after_s}")
        self._period_s = 0.0 if rate_hz is None else 1.0 / rate_hz
        self._idle_after_s = idle_after_s
        self._demand = threading.Event()
        self._last_demand = -float("inf")  # on demand: idle until the first reader
        self._read_timeout_s = read_timeout_s
        self._thread: threading.Thread | None = None
        self._name = name or camera.uri
        self._reason = "not_started"
        self._error: str | None = None
        self._frames = 0
        self._timeouts = 0

    # -- state ---------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def report(self, joined: bool = False) -> GrabberReport:
        return GrabberReport(self._reason, self._error, self._frames, self._timeouts, joined)

    @property
    def idle(self) -> bool:
        """Whether the thread is paused for want of readers (``idle_after_s``)."""
        return (self._idle_after_s is not None
                and time.monotonic() - self._last_demand > self._idle_after_s)

    def touch(self) -> None:
        """Note that a reader wants frames (wakes an idle thread)."""
        self._last_demand = time.monotonic()
        self._demand.set()

    def latest(self) -> Frame | None:
        self.touch()
        with self._cond:
            return self._buffer[-1][0] if self._buffer else None

    def wait_frame(self, *, newer_than_ns: int | None = None, emitter: bool | None = None,
                   accept: Callable[[Frame], bool] | None = None,
                   timeout_s: float = 5.0) -> Frame:
        """The newest frame whose read began after ``newer_than_ns`` (host monotonic), with that
        emitter state.

        ``accept`` may refuse frames further. Raises ``StreamTimeout`` after
        ``timeout_s``, or ``CaptureError`` at once when the thread has ended and
        no buffered frame fits.
        """
        self.touch()
        deadline = time.monotonic() + timeout_s

        def fits(f: Frame, began_ns: int) -> bool:
            return ((newer_than_ns is None or began_ns > newer_than_ns)
                    and (emitter is None or f.emitter == emitter)
                    and (accept is None or accept(f)))

        with self._cond:
            while True:
                for f, began_ns in reversed(self._buffer):
                    if fits(f, began_ns):
                        return f
                if not self.running:
                    raise CaptureError(
                        f"{self._name}: the grabber is not running ({self._reason}"
                        + (f": {self._error}" if self._error else "") + ") and has no such frame")
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise StreamTimeout(f"{self._name}: no suitable frame within {timeout_s:.1f} s")
                self._cond.wait(min(remaining, 0.5))
                self.touch()

    def fresh_frame(self, max_age_s: float = 1.0, timeout_s: float = 5.0) -> Frame:
        """A frame received at most ``max_age_s`` ago (waiting for one if needed)."""
        newer = time.monotonic_ns() - int(max_age_s * 1e9)
        return self.wait_frame(newer_than_ns=newer, timeout_s=timeout_s)

    # -- the thread ----------------------------------------------------------------------
    def start(self) -> None:
        """Open and start the camera if needed and start the thread."""
        if self.running:
            return
        if not self.camera.is_open:
            self.camera.open()
        if not self.camera.is_streaming:
            self.camera.start()
        self._stop.clear()
        self._reason, self._error = "running", None
        self._thread = threading.Thread(target=self._loop, name=f"grab {self._name}", daemon=True)
        self._thread.start()
        _LIVE.add(self)

    def _loop(self) -> None:
        reason, error = "stopped", None
        try:
            while not self._stop.is_set():
                if self.idle:
                    self._demand.clear()
                    self._demand.wait(0.5)
                    continue
                t0 = time.monotonic()
                began_ns = time.monotonic_ns()
                try:
                    frame = self.camera.read(self._read_timeout_s)
                except StreamTimeout:
                    self._timeouts += 1
                    continue
                with self._cond:
                    self._buffer.append((frame, began_ns))
                    self._frames += 1
                    self._cond.notify_all()
                wait = self._period_s - (time.monotonic() - t0)
                if wait > 0:
                    self._stop.wait(wait)
        except EndOfStream as exc:
            reason, error = "end_of_stream", str(exc)
        except CaptureError as exc:
            reason, error = "error", f"{type(exc).__name__}: {exc}"
            log.warning("grabber %s ended: %s", self._name, error)
        finally:
            with self._cond:
                self._reason, self._error = reason, error
                self._cond.notify_all()

    def stop(self, timeout_s: float = 5.0) -> GrabberReport:
        """Ask the thread to end, join it for up to ``timeout_s`` and say why it ended."""
        if self._thread is None:
            return self.report(joined=True)
        self._stop.set()
        self._demand.set()
        self._thread.join(timeout_s)
        joined = not self._thread.is_alive()
        if not joined:
            log.warning("grabber %s did not end within %.1f s", self._name, timeout_s)
            return GrabberReport("running", "did not end within the time-out", self._frames,
                                 self._timeouts, False)
        self._thread = None
        return self.report(joined=True)
