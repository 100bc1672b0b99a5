"""The service's cameras: each configured URI opened once, with its own grabber thread.

Devices get short ids in configuration order (``dev0``, ``dev1`` …). A device
that fails to open is still listed, with the reason, so that a person can see
why it is missing; routes that need it answer 503 with that reason.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

from drivers.base import Camera, CaptureError, Frame
from drivers.registry import open_device
from slcapture.service.errors import ApiError
from slcapture.service.grabber import Grabber, GrabberReport

__all__ = ["DeviceHandle", "DeviceManager"]

log = logging.getLogger(__name__)


@dataclass
class DeviceHandle:
    """One configured device: its id and URI, and the open camera with its grabber (or why not)."""

    id: str
    uri: str
    camera: Camera | None = None
    grabber: Grabber | None = None
    error: str | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)  # serialises emitter switching

    def describe(self) -> dict:
        d: dict = {"id": self.id, "uri": self.uri, "available": self.camera is not None,
                   "error": self.error}
        if self.camera is not None:
            cam = self.camera.camera_model
            d.update(info=self.camera.info.to_dict(), emitter=self.camera.emitter,
                     camera={"width": cam.width, "height": cam.height})
        if self.grabber is not None:
            d["grabber"] = self.grabber.report().to_dict()
        return d

    def require(self) -> tuple[Camera, Grabber]:
        if self.camera is None or self.grabber is None:
            raise ApiError(503, "device_unavailable",
                           f"device {self.id} ({self.uri}) is not available: {self.error}")
        return self.camera, self.grabber

    def capture(self, *, emitter: bool | None = None, accept=None,
                timeout_s: float = 5.0) -> Frame:
        """A frame taken after this call began (with the emitter switched first if asked);
        ``accept(frame) -> bool`` may refuse frames (see ``Grabber.wait_frame``)."""
        camera, grabber = self.require()
        with self.lock:
            if emitter is not None and camera.emitter != emitter:
                camera.set_emitter(emitter)
            t0 = time.monotonic_ns()
            return grabber.wait_frame(newer_than_ns=t0, emitter=emitter, accept=accept,
                                      timeout_s=timeout_s)


class DeviceManager:
    """Opens the configured URIs, starts their grabbers and closes them at shutdown."""

    def __init__(self, handles: list[DeviceHandle] | None = None) -> None:
        self._handles: dict[str, DeviceHandle] = {h.id: h for h in (handles or [])}

    @classmethod
    def open(cls, uris: list[str], *, rate_hz: float | None = None, buffer_size: int = 2,
             idle_after_s: float | None = None) -> DeviceManager:
        handles = []
        for i, uri in enumerate(uris):
            handle = DeviceHandle(id=f"dev{i}", uri=uri)
            try:
                camera = open_device(uri)
                grabber = Grabber(camera, rate_hz=rate_hz, buffer_size=buffer_size,
                                  idle_after_s=idle_after_s, name=handle.id)
                grabber.start()
                handle.camera, handle.grabber = camera, grabber
            except (CaptureError, ValueError, OSError) as exc:
                handle.error = f"{type(exc).__name__}: {exc}"
                log.warning("device %s (%s) is unavailable: %s", handle.id, uri, handle.error)
            handles.append(handle)
        return cls(handles)

    @classmethod
    def from_cameras(cls, cameras: dict[str, Camera], *, rate_hz: float | None = None,
                     idle_after_s: float | None = None) -> DeviceManager:
        """Wrap already-made cameras (tests, embedding); starts their grabbers."""
        handles = []
        for dev_id, camera in cameras.items():
            grabber = Grabber(camera, rate_hz=rate_hz, idle_after_s=idle_after_s, name=dev_id)
            grabber.start()
            handles.append(DeviceHandle(id=dev_id, uri=camera.uri, camera=camera, grabber=grabber))
        return cls(handles)

    def ids(self) -> list[str]:
        return list(self._handles)

    def get(self, device_id: str) -> DeviceHandle:
        handle = self._handles.get(device_id)
        if handle is None:
            known = ", ".join(self._handles) or "none"
            raise ApiError(404, "not_found", f"no device {device_id!r}; known devices: {known}")
        return handle

    def describe(self) -> list[dict]:
        return [h.describe() for h in self._handles.values()]

    def close(self, timeout_s: float = 5.0) -> dict[str, GrabberReport]:
        """Stop every grabber and close every camera; the grabbers' reports by device id."""
        reports = {}
        for handle in self._handles.values():
            if handle.grabber is not None:
                reports[handle.id] = handle.grabber.stop(timeout_s)
                log.info("grabber %s ended: %s", handle.id, reports[handle.id].reason)
            if handle.camera is not None:
                try:
                    handle.camera.close()
                except CaptureError as exc:
                    log.warning("closing %s failed: %s", handle.id, exc)
        return reports
