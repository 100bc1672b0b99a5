"""``openni2://[URI]``: PrimeSense-family cameras (Orbbec Astra, Carmine, Xtion) through OpenNI2.

The native library is the real libOpenNI2 (Debian/Ubuntu ``libopenni2-0``, or
a vendor SDK), driven through the PyPI ``openni`` ctypes bindings. The
library is looked for in ``$SLCAPTURE_OPENNI2_LIB`` (a file),
``$OPENNI2_REDIST64`` / ``$OPENNI2_REDIST`` (a directory), then the usual
system paths; when none is found this module fails to import and the
registry reports the backend as unavailable with the reason.

URIs:

- ``openni2://`` — the first device OpenNI2 finds;
- ``openni2://Dummy`` — Debian's Dummy device (depth 320 × 240 @ 30, no IR):
  a real driver path without hardware;
- ``openni2://2bc5/0401@1/7`` — a device by its OpenNI2 URI (what
  ``slcapture devices`` prints).

``.oni`` files are refused: Debian's libOpenNI2 plays them without
delivering frames; use ``slcapture record`` and ``replay://`` instead.

Query parameters: ``streams=ir,depth`` (default: every one of IR and depth
the device has), ``ir_mode=WxH@FPS``, ``depth_mode=WxH@FPS`` (default 640 ×
480 @ 30 where offered, else the device's current mode), ``emitter=on|off``
(initial projector state, where the device allows), ``alternate=auto|always``.

What the driver does on open: registration off, mirroring off, 16-bit grey
IR and 1 mm depth, intrinsics from the device's fields of view where it
reports them (else a preset, said in ``frame.extra["intrinsics_source"]``),
and the serial number. Where a device cannot stream IR and depth at once
(starting the second stream fails), it says so in a warning and alternates:
each ``read()`` then returns a frame with only IR or only depth, in turn, and
``extra["alternating"] = True``.

Debian's Dummy driver crashes the process (segfault) at unload unless at
least 50 ms pass after a stream's ``stop()``, and when a stream is stopped
right after ``start()`` (before its frame thread has run). This module
guards both itself — a stream runs at least ``START_GUARD_S`` before it is
stopped, and ``UNLOAD_GUARD_S`` passes after a stop before streams are
closed or the library unloads (on ``close()`` and at interpreter exit) — so
callers need not know.
"""

from __future__ import annotations

import atexit
import ctypes
import logging
import math
import os
import re
import threading
import time
import weakref

import numpy as np

from core.camera import CameraModel
from drivers.base import (
    Backend,
    Camera,
    CaptureError,
    DeviceBusy,
    DeviceInfo,
    DeviceNotFound,
    Frame,
    StreamError,
    StreamTimeout,
    parse_uri,
    register_backend,
)
from drivers.presets import camera_from_fov, preset_camera, preset_for_usb

try:
    from openni import _openni2 as c_api
    from openni import openni2
    from openni.utils import OpenNIError
except ImportError as exc:  # the registry turns this into "backend unavailable"
    raise ImportError(
        f"the PyPI 'openni' bindings are missing ({exc}); pip install openni"
    ) from exc

__all__ = [
    "EMITTER_PROPERTIES",
    "LIBRARY_PATH",
    "START_GUARD_S",
    "UNLOAD_GUARD_S",
    "OpenNI2Camera",
    "find_library",
    "list_openni2_devices",
    "parse_mode",
]

log = logging.getLogger(__name__)

#: time to let pass between a stream's stop() and unloading the library (the Dummy needs 50 ms)
UNLOAD_GUARD_S = 0.1
#: time to let pass between a stream's start() and its stop() (the Dummy crashes when stopped
#: before its frame thread has run; 20 ms was enough in tests, this leaves a margin)
START_GUARD_S = 0.1

# Device property ids (OniProperties.h, PS1080.h, Orbbec's OpenNI2 extension).
ONI_DEVICE_PROPERTY_SERIAL_NUMBER = 3
XN_MODULE_PROPERTY_SERIAL_NUMBER = 0x1080F006
OBEXTENSION_ID_SERIALNUMBER = 16
XN_MODULE_PROPERTY_EMITTER_STATE = 0x1080E007
OBEXTENSION_ID_LASER_EN = 15
#: property ids that switch the projector, tried in order with these value types
EMITTER_PROPERTIES = (
    (XN_MODULE_PROPERTY_EMITTER_STATE, ctypes.c_uint64),
    (XN_MODULE_PROPERTY_EMITTER_STATE, ctypes.c_int32),
    (OBEXTENSION_ID_LASER_EN, ctypes.c_int32),
)

_SENSOR_NAMES = {"ir": openni2.SENSOR_IR, "depth": openni2.SENSOR_DEPTH}
_IR_FORMATS = (openni2.PIXEL_FORMAT_GRAY16, openni2.PIXEL_FORMAT_GRAY8)
_DEPTH_FORMATS = (openni2.PIXEL_FORMAT_DEPTH_1_MM, openni2.PIXEL_FORMAT_DEPTH_100_UM)


# -- the native library --------------------------------------------------------------------


def _library_candidates() -> list[str]:
    out: list[str] = []
    if os.environ.get("SLCAPTURE_OPENNI2_LIB"):
        out.append(os.environ["SLCAPTURE_OPENNI2_LIB"])
    for var in ("OPENNI2_REDIST64", "OPENNI2_REDIST"):
        if os.environ.get(var):
            out += [os.path.join(os.environ[var], n) for n in ("libOpenNI2.so", "libOpenNI2.so.0")]
    for d in (
        "/usr/lib/x86_64-linux-gnu",
        "/usr/lib/aarch64-linux-gnu",
        "/usr/lib/arm-linux-gnueabihf",
        "/usr/local/lib",
        "/usr/lib",
        "/lib",
    ):
        out += [os.path.join(d, "libOpenNI2.so.0"), os.path.join(d, "libOpenNI2.so")]
    return out


def find_library() -> str | None:
    """The path of libOpenNI2 to load, or None when there is none."""
    for path in _library_candidates():
        if os.path.isfile(path):
            return path
    return None


LIBRARY_PATH = find_library()
if LIBRARY_PATH is None:
    raise ImportError(
        "libOpenNI2 was not found (install libopenni2-0 on Debian/Ubuntu, or set "
        "SLCAPTURE_OPENNI2_LIB to the vendor SDK's libOpenNI2.so)"
    )

_init_lock = threading.Lock()
_last_stop_monotonic = 0.0
_live_cameras: weakref.WeakSet = weakref.WeakSet()


def _ensure_initialized() -> None:
    """Load libOpenNI2 and call ``oniInitialize`` once per process."""
    with _init_lock:
        if openni2.is_initialized():
            return
        try:
            if not openni2.loaded_dll_directory:
                # The bindings only look for "libOpenNI2.so"; Debian ships "libOpenNI2.so.0".
                c_api.load_dll(LIBRARY_PATH)
                openni2.loaded_dll_directory = os.path.dirname(LIBRARY_PATH)
            openni2.initialize()
        except (OpenNIError, OSError, openni2.InitializationError) as exc:
            raise DeviceNotFound(f"OpenNI2 ({LIBRARY_PATH}) failed to initialise: {exc}") from exc


def _wait_unload_guard() -> None:
    """Sleep until ``UNLOAD_GUARD_S`` has passed since the last stream stop (Dummy crash guard)."""
    remaining = _last_stop_monotonic + UNLOAD_GUARD_S - time.monotonic()
    if remaining > 0:
        time.sleep(remaining)


def _note_stop() -> None:
    global _last_stop_monotonic
    _last_stop_monotonic = time.monotonic()


@atexit.register
def _close_all_at_exit() -> None:
    # Registered after the bindings' own atexit unload, so it runs before it.
    for cam in list(_live_cameras):
        try:
            cam.close()
        except CaptureError as exc:
            log.warning("closing %s at exit: %s", cam.uri, exc)
    _wait_unload_guard()


def _status(exc: OpenNIError) -> int | None:
    code = getattr(exc, "code", None)
    return int(getattr(code, "value", code)) if code is not None else None


def _message(exc: OpenNIError) -> str:
    msg = exc.args[1] if len(exc.args) > 1 else ""
    if isinstance(msg, bytes):
        msg = msg.decode("utf-8", "replace")
    return str(msg or exc).strip()


def _check(what: str, fn, *args, error=StreamError):
    """Call a bindings function; an ``OpenNIError`` becomes ``error`` keeping the native status."""
    try:
        return fn(*args)
    except OpenNIError as exc:
        raise error(f"{what}: {_message(exc)}", status=_status(exc)) from exc


def _not_supported(exc: OpenNIError) -> bool:
    code = getattr(exc, "code", None)
    return code in (
        c_api.OniStatus.ONI_STATUS_NOT_IMPLEMENTED,
        c_api.OniStatus.ONI_STATUS_NOT_SUPPORTED,
    )


# -- helpers -------------------------------------------------------------------------------


_MODE_RE = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*(?:@\s*(\d+))?\s*$")


def parse_mode(text: str, parameter: str) -> tuple[int, int, int | None]:
    """``"640x480@30"`` → ``(640, 480, 30)``; the fps is optional (None)."""
    m = _MODE_RE.match(text)
    if not m:
        raise ValueError(f"{parameter}={text!r}: expected WIDTHxHEIGHT[@FPS], e.g. 640x480@30")
    w, h, fps = int(m.group(1)), int(m.group(2)), m.group(3)
    if w <= 0 or h <= 0:
        raise ValueError(f"{parameter}={text!r}: width and height must be positive")
    return w, h, (int(fps) if fps else None)


def _mode_str(mode) -> str:
    fmt = str(getattr(mode.pixelFormat, "name", mode.pixelFormat)).rsplit(".", 1)[-1]
    fmt = fmt.replace("ONI_PIXEL_FORMAT_", "")
    return f"{mode.resolutionX}x{mode.resolutionY}@{mode.fps} {fmt}"


def _choose_mode(modes, formats, wanted: tuple[int, int, int | None] | None, current, what: str):
    """The video mode to use: the wanted size/fps in the most preferred pixel format."""
    usable = [m for m in modes if m.pixelFormat in formats]
    if not usable:
        raise CaptureError(
            f"the {what} stream offers no usable pixel format (offered: "
            f"{', '.join(_mode_str(m) for m in modes) or 'none'})"
        )

    def rank(m):
        return formats.index(m.pixelFormat)

    if wanted is not None:
        w, h, fps = wanted
        match = [
            m
            for m in usable
            if m.resolutionX == w and m.resolutionY == h and (fps is None or m.fps == fps)
        ]
        if not match:
            raise CaptureError(
                f"{what}_mode={w}x{h}{'@' + str(fps) if fps else ''} is not offered; "
                f"the device offers {', '.join(_mode_str(m) for m in usable)}"
            )
        return min(match, key=lambda m: (rank(m), -m.fps))
    vga = [m for m in usable if (m.resolutionX, m.resolutionY, m.fps) == (640, 480, 30)]
    if vga:
        return min(vga, key=rank)
    if current is not None and current.pixelFormat in formats:
        return current
    return min(usable, key=lambda m: (rank(m), -m.resolutionX * m.resolutionY, -m.fps))


def _frame_array(frame) -> np.ndarray:
    """A VideoFrame's pixels as a fresh ``(H, W)`` uint16 array (8-bit formats widened)."""
    h, w, stride = int(frame.height), int(frame.width), int(frame.stride)
    fmt = frame.videoMode.pixelFormat
    if fmt == openni2.PIXEL_FORMAT_GRAY8:
        raw = np.frombuffer(frame.get_buffer_as_uint8(), dtype=np.uint8)
        return raw[: h * stride].reshape(h, stride)[:, :w].astype(np.uint16)
    raw = np.frombuffer(frame.get_buffer_as_uint16(), dtype=np.uint16)
    per_row = stride // 2 if stride else w
    img = raw[: h * per_row].reshape(h, per_row)[:, :w].copy()
    if fmt == openni2.PIXEL_FORMAT_DEPTH_100_UM:
        img = ((img.astype(np.uint32) + 5) // 10).astype(np.uint16)  # 100 µm → 1 mm
    return img


def _decode(value) -> str:
    if isinstance(value, bytes):
        return value.split(b"\0", 1)[0].decode("utf-8", "replace").strip()
    return str(value or "").strip()


# -- the camera ----------------------------------------------------------------------------


class OpenNI2Camera(Camera):
    """One OpenNI2 device. ``api`` replaces the ``openni2`` bindings module (tests use a fake)."""

    def __init__(self, uri: str, api=None) -> None:
        super().__init__(uri)
        scheme, rest, query = parse_uri(uri)
        if scheme != "openni2":
            raise DeviceNotFound(f"{uri}: not an openni2:// URI")
        self._api = api if api is not None else openni2
        self._device_uri = rest or None
        if rest.lower().endswith(".oni"):
            raise CaptureError(
                f"{uri}: .oni playback is not supported (Debian's libOpenNI2 delivers no frames "
                "from .oni files); record with `slcapture record` and play with replay://"
            )
        known = {"streams", "ir_mode", "depth_mode", "emitter", "alternate"}
        unknown = sorted(set(query) - known)
        if unknown:
            raise ValueError(
                f"{uri}: unknown parameter(s) {', '.join(unknown)}; "
                f"known: {', '.join(sorted(known))}"
            )
        self._want_streams: list[str] | None = None
        if query.get("streams"):
            names = [s.strip().lower() for s in query["streams"].split(",") if s.strip()]
            bad = [s for s in names if s not in _SENSOR_NAMES]
            if bad or not names:
                raise ValueError(
                    f"{uri}: streams={query['streams']!r}: expected a list of ir, depth"
                )
            self._want_streams = list(dict.fromkeys(names))
        self._want_mode = {
            k: parse_mode(query[f"{k}_mode"], f"{k}_mode")
            for k in ("ir", "depth")
            if query.get(f"{k}_mode")
        }
        emitter = query.get("emitter", "").lower()
        if emitter not in ("", "on", "off"):
            raise ValueError(f"{uri}: emitter={query['emitter']!r}: expected on or off")
        self._initial_emitter = None if not emitter else emitter == "on"
        alternate = query.get("alternate", "auto").lower()
        if alternate not in ("auto", "always"):
            raise ValueError(f"{uri}: alternate={query['alternate']!r}: expected auto or always")
        self._force_alternate = alternate == "always"
        self._dev = None
        self._streams: dict[str, object] = {}
        self._modes: dict[str, object] = {}
        self._info = DeviceInfo(uri=uri, backend="openni2")
        self._camera: CameraModel | None = None
        self._notes: dict = {}
        self._emitter_state = True
        self._emitter_prop: tuple[int, type] | None = None
        self._alternating = False
        self._alt_index = 0
        self._active: list[str] = []
        self._started_at = 0.0

    # -- state -----------------------------------------------------------------------------
    @property
    def info(self) -> DeviceInfo:
        return self._info

    @property
    def camera_model(self) -> CameraModel:
        if self._camera is None:
            raise StreamError(f"{self.uri}: the camera model is known once the device is open")
        return self._camera

    @property
    def emitter(self) -> bool:
        return self._emitter_state

    @property
    def alternating(self) -> bool:
        """Whether IR and depth are streamed in turn because the device cannot do both at once."""
        return self._alternating

    @property
    def stream_names(self) -> list[str]:
        return list(self._streams)

    # -- lifecycle hooks -------------------------------------------------------------------
    def _open(self) -> None:
        if self._api is openni2:
            _ensure_initialized()
        target = self._device_uri.encode() if self._device_uri else None
        try:
            dev = self._api.Device(target)
        except OpenNIError as exc:
            msg = _message(exc)
            low = msg.lower()
            cls = (
                DeviceBusy
                if ("use" in low or "access" in low or "permission" in low)
                else DeviceNotFound
            )
            hint = (
                ""
                if cls is DeviceNotFound
                else " (is another program using it? are the udev rules installed?)"
            )
            raise cls(f"{self.uri}: {msg}{hint}", status=_status(exc)) from exc
        self._dev = dev
        try:
            self._configure(dev)
        except BaseException:
            self._release()
            raise
        _live_cameras.add(self)

    def _configure(self, dev) -> None:
        info = dev.get_device_info()
        vid = int(getattr(info, "usbVendorId", 0)) or None
        pid = int(getattr(info, "usbProductId", 0)) or None
        serial = self._read_serial(dev)
        self._info = DeviceInfo(
            uri=self.uri,
            backend="openni2",
            vendor=_decode(info.vendor),
            model=_decode(info.name),
            serial=serial,
            vid=vid,
            pid=pid,
            bus_path=_decode(info.uri),
        )
        # Registration off (depth in the IR camera's own pixels).
        self._notes["registration"] = "off"
        try:
            if dev.is_image_registration_mode_supported(openni2.IMAGE_REGISTRATION_OFF):
                dev.set_image_registration_mode(openni2.IMAGE_REGISTRATION_OFF)
        except OpenNIError as exc:
            if not _not_supported(exc):
                raise CaptureError(
                    f"{self.uri}: could not switch registration off: {_message(exc)}",
                    status=_status(exc),
                ) from exc
            self._notes["registration"] = "device default (not settable)"
        present = [k for k, s in _SENSOR_NAMES.items() if dev.has_sensor(s)]
        wanted = self._want_streams if self._want_streams is not None else present
        missing = [k for k in wanted if k not in present]
        if missing:
            raise CaptureError(
                f"{self.uri}: the device has no {' or '.join(missing)} sensor "
                f"(it has: {', '.join(present) or 'neither IR nor depth'})"
            )
        if not wanted:
            raise CaptureError(f"{self.uri}: the device has neither an IR nor a depth sensor")
        for kind in wanted:
            stream = dev.create_ir_stream() if kind == "ir" else dev.create_depth_stream()
            if stream is None:
                raise CaptureError(f"{self.uri}: the device did not create its {kind} stream")
            self._streams[kind] = stream
            self._setup_stream(kind, stream)
        # One camera model for the frame: the IR camera's (depth is unregistered, so same pixels).
        self._camera, self._notes["intrinsics_source"] = self._intrinsics(vid)
        self._emitter_prop = self._find_emitter_property(dev)
        if self._initial_emitter is not None:
            self.set_emitter(self._initial_emitter)

    def _read_serial(self, dev) -> str:
        for prop in (
            ONI_DEVICE_PROPERTY_SERIAL_NUMBER,
            XN_MODULE_PROPERTY_SERIAL_NUMBER,
            OBEXTENSION_ID_SERIALNUMBER,
        ):
            try:
                value = dev.get_property(prop, ctypes.c_char * 200).value
            except OpenNIError:
                continue
            serial = _decode(value)
            if serial:
                return serial
        return ""

    def _setup_stream(self, kind: str, stream) -> None:
        formats = _IR_FORMATS if kind == "ir" else _DEPTH_FORMATS
        current = stream.get_video_mode()
        modes = list(stream.get_sensor_info().videoModes)
        mode = _choose_mode(modes, formats, self._want_mode.get(kind), current, kind)
        same = (current.pixelFormat, current.resolutionX, current.resolutionY, current.fps) == (
            mode.pixelFormat,
            mode.resolutionX,
            mode.resolutionY,
            mode.fps,
        )
        if not same:
            _check(
                f"{self.uri}: setting the {kind} mode to {_mode_str(mode)}",
                stream.set_video_mode,
                mode,
                error=CaptureError,
            )
        self._modes[kind] = mode
        try:
            stream.set_mirroring_enabled(False)
            self._notes[f"{kind}_mirroring"] = "off"
        except OpenNIError as exc:
            if not _not_supported(exc):
                raise CaptureError(
                    f"{self.uri}: could not switch {kind} mirroring off: {_message(exc)}",
                    status=_status(exc),
                ) from exc
            self._notes[f"{kind}_mirroring"] = "device default (not settable)"

    def _intrinsics(self, vid: int | None) -> tuple[CameraModel, str]:
        kind = "ir" if "ir" in self._streams else "depth"
        stream, mode = self._streams[kind], self._modes[kind]
        w, h = int(mode.resolutionX), int(mode.resolutionY)
        try:
            hfov, vfov = float(stream.get_horizontal_fov()), float(stream.get_vertical_fov())
        except OpenNIError:
            hfov = vfov = math.nan
        if all(math.isfinite(v) and 0 < v < math.pi for v in (hfov, vfov)):
            return camera_from_fov(w, h, hfov, vfov), f"device:{kind}_fov"
        key = preset_for_usb(vid)
        log.info("%s reports no field of view; using the %s intrinsics preset", self.uri, key)
        return preset_camera(key, w, h), f"preset:{key}"

    def _find_emitter_property(self, dev) -> tuple[int, type] | None:
        for prop, ctype in EMITTER_PROPERTIES:
            try:
                value = dev.get_property(prop, ctype).value
            except OpenNIError:
                continue
            self._emitter_state = bool(value)
            return prop, ctype
        return None

    def set_emitter(self, on: bool) -> None:
        if self._dev is None:
            raise StreamError(f"{self.uri}: set_emitter() before open()")
        candidates = [self._emitter_prop] if self._emitter_prop else list(EMITTER_PROPERTIES)
        errors = []
        for prop, ctype in candidates:
            try:
                self._dev.set_property(prop, ctype(1 if on else 0))
            except OpenNIError as exc:
                errors.append(f"0x{prop:08x}: {_message(exc)}")
                continue
            self._emitter_prop = (prop, ctype)
            self._emitter_state = bool(on)
            return
        raise CaptureError(
            f"{self.uri}: this device does not let the emitter be switched ({'; '.join(errors)})"
        )

    def _start(self) -> None:
        kinds = list(self._streams)
        self._alternating = False
        self._active = []
        if len(kinds) == 2 and self._force_alternate:
            self._begin_alternating("alternate=always was asked for")
            return
        for kind in kinds:
            try:
                self._streams[kind].start()
            except OpenNIError as exc:
                if self._active and len(kinds) == 2:
                    for k in self._active:
                        self._streams[k].stop()
                    _note_stop()
                    self._begin_alternating(
                        f"starting {kind} while {self._active[0]} runs failed: {_message(exc)}"
                    )
                    return
                self._stop_active()
                raise StreamError(
                    f"{self.uri}: starting the {kind} stream: {_message(exc)}", status=_status(exc)
                ) from exc
            self._active.append(kind)
            self._started_at = time.monotonic()

    def _begin_alternating(self, why: str) -> None:
        log.warning(
            "%s cannot stream IR and depth at once (%s); alternating: each frame carries "
            "only IR or only depth",
            self.uri,
            why,
        )
        self._alternating = True
        self._alt_index = 0
        self._switch_to(next(iter(self._streams)))

    def _switch_to(self, kind: str) -> None:
        self._stop_active()
        _check(f"{self.uri}: starting the {kind} stream", self._streams[kind].start)
        self._started_at = time.monotonic()
        self._active = [kind]

    def _stop_active(self) -> None:
        if self._active:
            remaining = self._started_at + START_GUARD_S - time.monotonic()
            if remaining > 0:
                time.sleep(remaining)
        for kind in self._active:
            try:
                self._streams[kind].stop()
            except OpenNIError as exc:
                log.warning("%s: stopping %s: %s", self.uri, kind, _message(exc))
        if self._active:
            _note_stop()
        self._active = []

    def _read(self, timeout_s: float) -> Frame:
        deadline = time.monotonic() + timeout_s
        if self._alternating:
            kinds = list(self._streams)
            kind = kinds[self._alt_index % len(kinds)]
            if self._active != [kind]:
                self._switch_to(kind)
            got = self._collect([kind], deadline, timeout_s)
            self._alt_index += 1
        else:
            got = self._collect(list(self._active), deadline, timeout_s)
        ts = {k: int(f.timestamp) * 1e-6 for k, f in got.items()}  # OpenNI2: microseconds
        main = "depth" if "depth" in got else "ir"
        extra = dict(self._notes)
        extra.update({f"{k}_timestamp_s": v for k, v in ts.items()})
        extra.update({f"{k}_frame_index": int(f.frameIndex) for k, f in got.items()})
        extra["alternating"] = self._alternating
        return self._stamp(
            ir=_frame_array(got["ir"]) if "ir" in got else None,
            depth=_frame_array(got["depth"]) if "depth" in got else None,
            depth_unit_m=0.001,
            device_timestamp_s=ts[main],
            emitter=self._emitter_state,
            camera=self._camera,
            extra=extra,
        )

    def _collect(self, kinds: list[str], deadline: float, timeout_s: float) -> dict:
        """One frame from each stream in ``kinds`` (waiting on the ones still missing)."""
        got: dict = {}
        while len(got) < len(kinds):
            waiting = [k for k in kinds if k not in got]
            remaining = max(0.0, deadline - time.monotonic())
            streams = [self._streams[k] for k in waiting]
            try:
                ready = self._api.wait_for_any_stream(streams, remaining)
            except OpenNIError as exc:
                raise StreamError(
                    f"{self.uri}: waiting for frames: {_message(exc)} (was the camera unplugged?)",
                    status=_status(exc),
                ) from exc
            if ready is None:
                raise StreamTimeout(
                    f"{self.uri}: no {' and '.join(waiting)} frame within {timeout_s:.3f} s"
                )
            kind = waiting[[id(s) for s in streams].index(id(ready))]
            got[kind] = _check(
                f"{self.uri}: reading a {kind} frame (was the camera unplugged?)", ready.read_frame
            )
        return got

    def _stop(self) -> None:
        self._stop_active()

    def _close(self) -> None:
        self._release()

    def _release(self) -> None:
        self._stop_active()
        _wait_unload_guard()
        for kind, stream in list(self._streams.items()):
            try:
                stream.close()
            except OpenNIError as exc:
                log.warning("%s: closing the %s stream: %s", self.uri, kind, _message(exc))
        self._streams.clear()
        if self._dev is not None:
            try:
                self._dev.close()
            except OpenNIError as exc:
                log.warning("%s: closing the device: %s", self.uri, _message(exc))
        self._dev = None
        _live_cameras.discard(self)


# -- discovery -----------------------------------------------------------------------------


def list_openni2_devices() -> list[DeviceInfo]:
    """The devices OpenNI2 enumerates (the Dummy only after it was opened: open openni2://Dummy)."""
    _ensure_initialized()
    pdevs = ctypes.POINTER(c_api.OniDeviceInfo)()
    count = ctypes.c_int()
    _check(
        "OpenNI2 device enumeration",
        c_api.oniGetDeviceList,
        ctypes.byref(pdevs),
        ctypes.byref(count),
        error=CaptureError,
    )
    out = []
    try:
        for i in range(count.value):
            info = pdevs[i]
            uri = _decode(info.uri)
            out.append(
                DeviceInfo(
                    uri=f"openni2://{uri}",
                    backend="openni2",
                    vendor=_decode(info.vendor),
                    model=_decode(info.name),
                    vid=int(info.usbVendorId) or None,
                    pid=int(info.usbProductId) or None,
                    bus_path=uri,
                )
            )
    finally:
        c_api.oniReleaseDeviceList(pdevs)
    return out


register_backend(
    Backend(
        scheme="openni2",
        opener=OpenNI2Camera,
        lister=list_openni2_devices,
        description=f"OpenNI2 ({LIBRARY_PATH}): Astra, Carmine, Xtion; openni2://Dummy to test",
    )
)
