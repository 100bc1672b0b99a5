"""Helpers for the service tests: a small fast camera, zips of directories, app construction."""

from __future__ import annotations

import io
import time
import zipfile
from pathlib import Path

import numpy as np

from core.camera import CameraModel
from drivers.base import Camera, DeviceInfo, EndOfStream, StreamError

SMALL_CAMERA = CameraModel(64, 48, 60.0, 60.0, 31.5, 23.5)


class _InMemoryCamera(Camera):
    """What the test cameras share: a switchable emitter flag and nothing to open or close."""

    _emitter = True

    @property
    def emitter(self) -> bool:
        return self._emitter

    def set_emitter(self, on: bool) -> None:
        self._emitter = bool(on)

    def _open(self) -> None:
        pass

    def _start(self) -> None:
        pass

    def _stop(self) -> None:
        pass

    def _close(self) -> None:
        pass


class FakeCamera(_InMemoryCamera):
    """A deterministic camera: IR = sequence-dependent ramp, depth = 1 m; ``limit`` frames."""

    def __init__(self, uri: str = "fake://cam", *, limit: int | None = None,
                 fail_after: int | None = None, period_s: float = 0.005) -> None:
        super().__init__(uri)
        self._emitter = True
        self._n = 0
        self._limit = limit
        self._fail_after = fail_after
        self._period_s = period_s

    @property
    def info(self) -> DeviceInfo:
        return DeviceInfo(uri=self.uri, backend="fake", vendor="Test", model="Fake", serial="0")

    @property
    def camera_model(self) -> CameraModel:
        return SMALL_CAMERA


    @staticmethod
    def ir_for(n: int, emitter: bool) -> np.ndarray:
        yy, xx = np.mgrid[0:48, 0:64]
        return ((xx * 7 + yy * 3 + n * 11) % 1000 + (200 if emitter else 0)).astype(np.uint16)

    def _read(self, timeout_s: float):
        if self._limit is not None and self._n >= self._limit:
            raise EndOfStream(f"{self.uri}: end after {self._limit} frames")
        if self._fail_after is not None and self._n >= self._fail_after:
            raise StreamError(f"{self.uri}: unplugged")
        time.sleep(self._period_s)
        n = self._n
        self._n += 1
        return self._stamp(ir=self.ir_for(n, self._emitter),
                           depth=np.full((48, 64), 1000, np.uint16), depth_unit_m=0.001,
                           device_timestamp_s=n * 0.033, emitter=self._emitter,
                           camera=SMALL_CAMERA, extra={"n": n})


def zip_dir(directory: Path, prefix: str = "") -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(Path(directory).rglob("*")):
            if p.is_file():
                zf.write(p, prefix + p.relative_to(directory).as_posix())
    return buf.getvalue()


def zip_members(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


class ShotCamera(_InMemoryCamera):
    """Serves pre-rendered calibration shots: ``pose`` picks the shot, the emitter its frame."""

    def __init__(self, frames) -> None:
        super().__init__("test://shots")
        self._frames = frames  # off, on, off, on … as the simulator renders a shot sequence
        self.pose = 0
        self._emitter = True
        self._n = 0

    @property
    def info(self) -> DeviceInfo:
        return DeviceInfo(uri=self.uri, backend="test", model="shots")

    @property
    def camera_model(self):
        return self._frames[0].camera


    def _read(self, timeout_s: float):
        time.sleep(0.01)
        f = self._frames[2 * self.pose + (1 if self._emitter else 0)]
        self._n += 1
        return self._stamp(ir=f.ir, depth=f.depth, depth_unit_m=f.depth_unit_m,
                           device_timestamp_s=self._n * 0.033, emitter=f.emitter,
                           camera=f.camera, reference_plane=f.reference_plane, extra=f.extra)


def png_bomb(width: int = 20000, height: int = 20000) -> bytes:
    """A valid 16-bit greyscale PNG of ``width × height`` zeros in well under a megabyte
    (a decompression bomb), built without compressing the image: full-flushed deflate blocks
    of identical input are identical, so one block of 100 rows is repeated."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    row = bytes(1 + 2 * width)  # filter byte 0 + zero pixels
    assert height % 100 == 0
    comp = zlib.compressobj(9)
    header = comp.compress(b"")  # the zlib header comes out with the first flush
    first = comp.compress(row * 100) + comp.flush(zlib.Z_FULL_FLUSH)
    again = comp.compress(row * 100) + comp.flush(zlib.Z_FULL_FLUSH)
    n = len(row) * height
    adler = ((n % 65521) << 16) | 1  # adler32 of n zero bytes
    stream = (header + first + again * (height // 100 - 1) + b"\x03\x00"
              + struct.pack(">I", adler))
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", stream)
            + chunk(b"IEND", b""))
