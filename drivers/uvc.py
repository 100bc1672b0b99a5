"""``uvc://...``: cameras that expose IR or depth as a UVC video device (newer Orbbec models).

Captured with OpenCV's V4L2 backend in a raw 16-bit (``Y16``) or 8-bit
(``GREY``) format, without colour conversion.

URIs:

- ``uvc:///dev/video2`` — a device node;
- ``uvc://2bc5:0502`` — the first video node of the USB device with that
  vendor:product id (``index=N`` picks the N-th node of it);

Query parameters: ``format=Y16|GREY`` (default Y16), ``size=640x480``,
``fps=30``, ``stream=ir|depth`` (what the 16-bit values are: IR intensity,
or depth in ``depth_unit_mm`` millimetres, default 1).

Intrinsics come from a preset (UVC reports none), said in
``extra["intrinsics_source"]``. Device timestamps are the V4L2 buffer
timestamps OpenCV reports (``CAP_PROP_POS_MSEC``) where non-zero, else the
host's receipt time (``extra["timestamp_source"]`` says which). One grabber
thread per device keeps the latest frame; ``read(timeout_s)`` waits for a
new one. A failing ``read`` of the capture (the camera unplugged) ends the
stream with ``StreamError``.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from core.camera import CameraModel
from drivers.base import (
    Backend,
    Camera,
    CaptureError,
    DeviceInfo,
    DeviceNotFound,
    Frame,
    StreamError,
    StreamTimeout,
    parse_uri,
    register_backend,
)
from drivers.presets import preset_camera, preset_for_usb

__all__ = ["FORMATS", "UvcCamera", "find_video_nodes", "list_uvc_devices", "parse_size"]

log = logging.getLogger(__name__)

#: format name → (FOURCC, bytes per pixel)
FORMATS = {"Y16": ("Y16 ", 2), "GREY": ("GREY", 1)}
SYSFS_VIDEO = "/sys/class/video4linux"
_MAX_FAILED_READS = 3


def _read_id(path: Path) -> int | None:
    try:
        return int(path.read_text().strip(), 16)
    except (OSError, ValueError):
        return None


def find_video_nodes(sysfs_root: str | os.PathLike = SYSFS_VIDEO) -> list[dict]:
    """Video nodes with their USB ids: ``[{"path", "vid", "pid", "name"}]``, sorted by node.

    Reads ``<sysfs_root>/videoN/name`` and the ``idVendor``/``idProduct`` of
    the USB device above ``videoN/device``; nodes that are not USB get None ids.
    """
    root = Path(sysfs_root)
    if not root.is_dir():
        return []
    out = []
    for node in sorted(
        root.glob("video*"), key=lambda p: int("".join(filter(str.isdigit, p.name)) or 0)
    ):
        vid = pid = None
        dev = node / "device"
        for parent in (dev, dev / ".."):
            vid, pid = _read_id(parent / "idVendor"), _read_id(parent / "idProduct")
            if vid is not None:
                break
        try:
            name = (node / "name").read_text().strip()
        except OSError:
            name = ""
        out.append({"path": f"/dev/{node.name}", "vid": vid, "pid": pid, "name": name})
    return out


def _default_capture(path: str):
    return cv2.VideoCapture(path, cv2.CAP_V4L2)


class UvcCamera(Camera):
    """One UVC IR/depth stream. ``capture_factory(path)`` and ``sysfs_root`` are for tests."""

    def __init__(
        self,
        uri: str,
        capture_factory: Callable[[str], object] | None = None,
        sysfs_root: str | os.PathLike = SYSFS_VIDEO,
    ) -> None:
        super().__init__(uri)
        scheme, rest, query = parse_uri(uri)
        if scheme != "uvc":
            raise DeviceNotFound(f"{uri}: not a uvc:// URI")
        known = {"format", "size", "fps", "stream", "depth_unit_mm", "index"}
        unknown = sorted(set(query) - known)
        if unknown:
            raise ValueError(
                f"{uri}: unknown parameter(s) {', '.join(unknown)}; "
                f"known: {', '.join(sorted(known))}"
            )
        self._target = rest
        self._format = query.get("format", "Y16").upper()
        if self._format not in FORMATS:
            raise ValueError(
                f"{uri}: format={query['format']!r}: expected one of {', '.join(FORMATS)}"
            )
        self._size = parse_size(query["size"], "size") if query.get("size") else None
        self._fps = _positive(query, "fps", float, uri)
        self._stream = query.get("stream", "ir").lower()
        if self._stream not in ("ir", "depth"):
            raise ValueError(f"{uri}: stream={query['stream']!r}: expected ir or depth")
        self._depth_unit_mm = _positive(query, "depth_unit_mm", float, uri) or 1.0
        self._node_index = int(_positive(query, "index", int, uri, allow_zero=True) or 0)
        self._factory = capture_factory or _default_capture
        self._sysfs = sysfs_root
        self._cap = None
        self._path = ""
        self._info = DeviceInfo(uri=uri, backend="uvc")
        self._camera: CameraModel | None = None
        self._vid: int | None = None
        self._cond = threading.Condition()
        self._latest: tuple[int, float | None, np.ndarray] | None = None
        self._counter = 0
        self._delivered = 0
        self._error: str | None = None
        self._running = False
        self._thread: threading.Thread | None = None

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
        return True

    def set_emitter(self, on: bool) -> None:
        if not on:
            raise CaptureError(f"{self.uri}: UVC offers no standard projector control")

    def _resolve(self) -> str:
        t = self._target
        if t.startswith("/"):
            return t
        if ":" in t:
            try:
                vid, pid = (int(x, 16) for x in t.split(":", 1))
            except ValueError:
                raise DeviceNotFound(
                    f"{self.uri}: expected uvc:///dev/videoN or uvc://VID:PID (hex, e.g. 2bc5:0502)"
                ) from None
            nodes = [n for n in find_video_nodes(self._sysfs) if (n["vid"], n["pid"]) == (vid, pid)]
            if self._node_index >= len(nodes):
                raise DeviceNotFound(
                    f"{self.uri}: no video node #{self._node_index} of USB device "
                    f"{vid:04x}:{pid:04x} "
                    f"({len(nodes)} found)"
                )
            self._vid = vid
            self._info = DeviceInfo(
                uri=self.uri, backend="uvc", vid=vid, pid=pid, model=nodes[self._node_index]["name"]
            )
            return nodes[self._node_index]["path"]
        raise DeviceNotFound(f"{self.uri}: expected uvc:///dev/videoN or uvc://VID:PID")

    def _open(self) -> None:
        path = self._resolve()
        cap = self._factory(path)
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            raise DeviceNotFound(
                f"{self.uri}: cannot open {path} with V4L2 (missing, busy, or no "
                "permission — is your user in the 'video' group?)"
            )
        self._cap, self._path = cap, path
        fourcc = FORMATS[self._format][0]
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc))
        cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)  # keep the raw 16-bit samples
        if self._size:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self._size[0])
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self._size[1])
        if self._fps:
            cap.set(cv2.CAP_PROP_FPS, self._fps)
        got = int(cap.get(cv2.CAP_PROP_FOURCC)) & 0xFFFFFFFF
        got_str = "".join(chr((got >> (8 * k)) & 0xFF) for k in range(4))
        if got_str != fourcc:
            self._release()
            raise CaptureError(
                f"{self.uri}: {path} does not offer {self._format} (the driver chose {got_str!r})"
            )
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if self._size and (w, h) != tuple(self._size):
            self._release()
            raise CaptureError(
                f"{self.uri}: {path} does not offer {self._size[0]}x{self._size[1]} "
                f"in {self._format} (it chose {w}x{h})"
            )
        key = preset_for_usb(self._vid)
        self._camera = preset_camera(key, w, h)
        self._intrinsics_source = f"preset:{key}"
        if not self._info.bus_path:
            self._info = DeviceInfo(
                uri=self.uri,
                backend="uvc",
                vid=self._info.vid,
                pid=self._info.pid,
                model=self._info.model,
                bus_path=path,
            )

    def _start(self) -> None:
        with self._cond:
            self._latest, self._error = None, None
            self._delivered = self._counter
        self._running = True
        self._thread = threading.Thread(target=self._grab, name=f"uvc-{self._path}", daemon=True)
        self._thread.start()

    def _grab(self) -> None:
        failures = 0
        while self._running:
            ok, img = self._cap.read()
            if not ok or img is None:
                failures += 1
                if failures >= _MAX_FAILED_READS:
                    with self._cond:
                        self._error = (
                            f"{self.uri}: {self._path} stopped delivering frames "
                            "(was the camera unplugged?)"
                        )
                        self._cond.notify_all()
                    return
                continue
            failures = 0
            pos_ms = float(self._cap.get(cv2.CAP_PROP_POS_MSEC) or 0.0)
            with self._cond:
                self._counter += 1
                self._latest = (self._counter, pos_ms / 1000.0 if pos_ms > 0 else None, img)
                self._cond.notify_all()

    def _to_image(self, img: np.ndarray) -> np.ndarray:
        h, w = self._camera.shape
        a = np.asarray(img)
        if a.ndim == 3 and a.shape[2] == 1:
            a = a[..., 0]
        if a.ndim != 2 or a.size != h * w:
            if a.size * a.itemsize == h * w * FORMATS[self._format][1]:
                # OpenCV hands unconverted formats over as one row of bytes.
                a = np.frombuffer(
                    a.tobytes(), dtype=np.uint16 if self._format == "Y16" else np.uint8
                )
            else:
                raise StreamError(
                    f"{self.uri}: frame of shape {a.shape} {a.dtype} does not match "
                    f"{w}x{h} {self._format}"
                )
        return a.reshape(h, w).astype(np.uint16)

    def _read(self, timeout_s: float) -> Frame:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._latest is None or self._latest[0] <= self._delivered:
                if self._error:
                    raise StreamError(self._error)
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise StreamTimeout(f"{self.uri}: no frame within {timeout_s:.3f} s")
                self._cond.wait(remaining)
            n, ts, img = self._latest
            skipped = n - self._delivered - 1
            self._delivered = n
        image = self._to_image(img)
        if ts is None:
            ts, source = time.monotonic(), "host"
        else:
            source = "v4l2"
        extra = {
            "intrinsics_source": self._intrinsics_source,
            "timestamp_source": source,
            "format": self._format,
            "skipped_frames": skipped,
        }
        if self._stream == "depth":
            unit = self._depth_unit_mm * 1e-3
            return self._stamp(
                ir=None,
                depth=image,
                depth_unit_m=unit,
                device_timestamp_s=ts,
                emitter=True,
                camera=self._camera,
                extra=extra,
            )
        return self._stamp(
            ir=image,
            depth=None,
            depth_unit_m=0.001,
            device_timestamp_s=ts,
            emitter=True,
            camera=self._camera,
            extra=extra,
        )

    def _stop(self) -> None:
        self._running = False
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=2.0)
            if thread.is_alive():
                log.warning("%s: the grabber thread did not end within 2 s", self.uri)

    def _close(self) -> None:
        self._release()

    def _release(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()


def parse_size(text: str, parameter: str) -> tuple[int, int]:
    """``"640x480"`` → ``(640, 480)``."""
    parts = text.lower().split("x")
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"{parameter}={text!r}: expected WIDTHxHEIGHT, e.g. 640x480") from None
    if w <= 0 or h <= 0:
        raise ValueError(f"{parameter}={text!r}: width and height must be positive")
    return w, h


def _positive(query: dict, name: str, kind, uri: str, allow_zero: bool = False):
    if not query.get(name):
        return None
    try:
        v = kind(query[name])
    except ValueError:
        raise ValueError(f"{uri}: {name}={query[name]!r} is not a number") from None
    if v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{uri}: {name}={query[name]!r} must be positive")
    return v


def list_uvc_devices(sysfs_root: str | os.PathLike = SYSFS_VIDEO) -> list[DeviceInfo]:
    """Video nodes of known structured-light vendors (Orbbec, PrimeSense)."""
    from drivers.usb import KNOWN_VENDORS, MICROSOFT

    out = []
    for n in find_video_nodes(sysfs_root):
        if n["vid"] in KNOWN_VENDORS and n["vid"] != MICROSOFT:
            out.append(
                DeviceInfo(
                    uri=f"uvc://{n['path']}",
                    backend="uvc",
                    vendor=KNOWN_VENDORS[n["vid"]],
                    model=n["name"],
                    vid=n["vid"],
                    pid=n["pid"],
                    bus_path=n["path"],
                    accessible=os.access(n["path"], os.R_OK | os.W_OK),
                    note=""
                    if os.access(n["path"], os.R_OK | os.W_OK)
                    else "no permission: add yourself to the 'video' group",
                )
            )
    return out


register_backend(
    Backend(
        scheme="uvc",
        opener=UvcCamera,
        lister=list_uvc_devices,
        description="UVC IR/depth via OpenCV V4L2 (Y16/GREY): uvc:///dev/videoN or uvc://VID:PID",
    )
)
