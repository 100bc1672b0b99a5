"""uvc:// — device lookup through a fake sysfs tree, capture through a fake cv2.VideoCapture."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from drivers.base import CaptureError, DeviceNotFound, EndOfStream, StreamError, StreamTimeout
from drivers.uvc import UvcCamera, find_video_nodes, list_uvc_devices, parse_size


def fourcc_int(s: str) -> int:
    return cv2.VideoWriter_fourcc(*s)


class FakeCapture:
    """What UvcCamera uses of cv2.VideoCapture; ``frames`` is a list of images or None (= fail)."""

    def __init__(self, frames, offered=("Y16 ",), size=(640, 480), opened=True, gate=None,
                 one_row=False):
        self.frames, self.offered, self.size, self.opened = list(frames), offered, size, opened
        self.props = {cv2.CAP_PROP_FOURCC: fourcc_int("YUYV")}
        self.gate = gate  # a threading.Semaphore: each read takes one permit
        self.one_row = one_row
        self.pos_ms = 0.0
        self.released = False

    def isOpened(self):  # OpenCV's name
        return self.opened

    def set(self, prop, value):
        if prop == cv2.CAP_PROP_FOURCC:
            name = "".join(chr((int(value) >> (8 * k)) & 0xFF) for k in range(4))
            if name in self.offered:
                self.props[prop] = int(value)
            return True
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            return True  # this fake camera has one size
        self.props[prop] = value
        return True

    def get(self, prop):
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            return float(self.size[0])
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return float(self.size[1])
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self.pos_ms
        return float(self.props.get(prop, 0))

    def read(self):
        if self.gate is not None:
            while not self.gate.acquire(timeout=0.01):
                if self.released:
                    return False, None
        if not self.frames:
            time.sleep(0.005)
            return False, None
        img = self.frames.pop(0)
        if img is None:
            return False, None
        self.pos_ms += 33.3
        if self.one_row:
            img = np.frombuffer(img.tobytes(), dtype=np.uint8).reshape(1, -1)
        return True, img

    def release(self):
        self.released = True


def fake_sysfs(tmp_path, vid="2bc5", pid="0502"):
    """/sys/class/video4linux/video2 → a USB interface of device 1-2 with the given ids."""
    usbdev = tmp_path / "devices" / "usb1" / "1-2"
    iface = usbdev / "1-2:1.0"
    iface.mkdir(parents=True)
    (usbdev / "idVendor").write_text(vid + "\n")
    (usbdev / "idProduct").write_text(pid + "\n")
    cls = tmp_path / "class"
    for n, name in (("video2", "Orbbec Femto IR"), ("video0", "Integrated Camera")):
        (cls / n).mkdir(parents=True)
        (cls / n / "name").write_text(name + "\n")
    (cls / "video2" / "device").symlink_to(iface)
    (cls / "video0" / "device").mkdir()  # not USB
    return cls


def y16(value=1000, size=(640, 480)):
    img = np.full((size[1], size[0]), value, dtype=np.uint16)
    img[0, 0] = 65535
    return img


def test_sysfs_lookup(tmp_path):
    cls = fake_sysfs(tmp_path)
    nodes = find_video_nodes(cls)
    assert [n["path"] for n in nodes] == ["/dev/video0", "/dev/video2"]
    assert nodes[1] == {"path": "/dev/video2", "vid": 0x2BC5, "pid": 0x0502,
                        "name": "Orbbec Femto IR"}
    assert nodes[0]["vid"] is None
    assert find_video_nodes(tmp_path / "none") == []
    (dev,) = list_uvc_devices(cls)
    assert dev.uri == "uvc:///dev/video2" and dev.vendor == "Orbbec"


def test_open_by_vid_pid_and_read_y16(tmp_path):
    cls = fake_sysfs(tmp_path)
    opened = []

    gate = threading.Semaphore(0)

    def factory(path):
        opened.append(path)
        return FakeCapture([y16(1000), y16(1001)], gate=gate)

    with UvcCamera("uvc://2bc5:0502", capture_factory=factory, sysfs_root=cls) as cam:
        assert opened == ["/dev/video2"]
        assert cam.info.vid == 0x2BC5 and cam.info.model == "Orbbec Femto IR"
        gate.release()
        a = cam.read(1.0)
        gate.release()
        b = cam.read(1.0)
        gate.release(5)  # let the grabber run out of frames so that stop() joins it at once
    assert a.ir.dtype == np.uint16 and a.ir.shape == (480, 640) and a.depth is None
    assert a.ir[0, 0] == 65535 and b.ir[1, 1] == 1001  # 16-bit samples kept, no RGB conversion
    assert a.extra["intrinsics_source"] == "preset:astra" and a.camera.fx == pytest.approx(570.0)
    assert a.extra["timestamp_source"] == "v4l2"
    assert b.device_timestamp_s == pytest.approx(a.device_timestamp_s + 0.0333)


def test_depth_stream_grey_and_one_row_buffers(tmp_path):
    cap = FakeCapture([y16(1234)], one_row=True)
    with UvcCamera("uvc:///dev/video5?stream=depth&depth_unit_mm=0.5",
                   capture_factory=lambda p: cap) as cam:
        f = cam.read(1.0)
    assert f.ir is None and f.depth.shape == (480, 640) and f.depth[1, 1] == 1234
    assert f.depth_unit_m == pytest.approx(0.0005) and cap.released
    grey = np.full((480, 640), 200, dtype=np.uint8)
    cap = FakeCapture([grey], offered=("GREY",))
    with UvcCamera("uvc:///dev/video5?format=GREY", capture_factory=lambda p: cap) as cam:
        f = cam.read(1.0)
    assert f.ir.dtype == np.uint16 and f.ir.max() == 200


def test_open_errors(tmp_path):
    cls = fake_sysfs(tmp_path)
    with pytest.raises(DeviceNotFound, match="cannot open /dev/video9"):
        UvcCamera("uvc:///dev/video9",
                  capture_factory=lambda p: FakeCapture([], opened=False)).open()
    with pytest.raises(DeviceNotFound, match=r"no video node #0 of USB device 2bc5:0999 \(0 "):
        UvcCamera("uvc://2bc5:0999", capture_factory=FakeCapture, sysfs_root=cls).open()
    with pytest.raises(DeviceNotFound, match="hex"):
        UvcCamera("uvc://zz:yy", capture_factory=FakeCapture, sysfs_root=cls).open()
    with pytest.raises(DeviceNotFound, match="expected uvc:///dev/videoN"):
        UvcCamera("uvc://video2", capture_factory=FakeCapture).open()
    cap = FakeCapture([], offered=("GREY",))
    with pytest.raises(CaptureError, match="does not offer Y16"):
        UvcCamera("uvc:///dev/video2", capture_factory=lambda p: cap).open()
    assert cap.released
    with pytest.raises(CaptureError, match="does not offer 1280x720 in Y16"):
        UvcCamera("uvc:///dev/video2?size=1280x720",
                  capture_factory=lambda p: FakeCapture([])).open()


def test_uri_errors():
    for uri, match in [("uvc:///dev/video0?colour=1", "unknown parameter"),
                       ("uvc:///dev/video0?format=MJPG", "expected one of Y16, GREY"),
                       ("uvc:///dev/video0?stream=rgb", "expected ir or depth"),
                       ("uvc:///dev/video0?fps=abc", "is not a number"),
                       ("uvc:///dev/video0?fps=-1", "must be positive"),
                       ("uvc:///dev/video0?size=640", "expected WIDTHxHEIGHT")]:
        with pytest.raises(ValueError, match=match):
            UvcCamera(uri)
    with pytest.raises(DeviceNotFound, match="not a uvc"):
        UvcCamera("sim://astra")
    with pytest.raises(ValueError, match="must be positive"):
        parse_size("0x480", "size")


def test_timeout_unplug_and_emitter():
    gate = threading.Semaphore(0)
    cap = FakeCapture([y16()], gate=gate)
    with UvcCamera("uvc:///dev/video2", capture_factory=lambda p: cap) as cam:
        t0 = time.monotonic()
        with pytest.raises(StreamTimeout, match="no frame within"):
            cam.read(0.1)
        assert time.monotonic() - t0 < 1.0
        gate.release()
        assert cam.read(1.0).ir is not None
        gate.release(3)
        with pytest.raises(StreamError, match="unplugged") as exc:  # no more frames: reads fail
            cam.read(1.0)
        assert not isinstance(exc.value, (EndOfStream, StreamTimeout))
        cam.set_emitter(True)
        with pytest.raises(CaptureError, match="no standard projector control"):
            cam.set_emitter(False)
    assert cap.released and not cam.is_open


def test_frame_of_the_wrong_size_is_a_stream_error():
    cap = FakeCapture([np.zeros((10, 10), dtype=np.uint16)])
    with UvcCamera("uvc:///dev/video2", capture_factory=lambda p: cap) as cam:
        with pytest.raises(StreamError, match="does not match 640x480 Y16"):
            cam.read(1.0)
    with pytest.raises(StreamError, match="once the device is open"):
        _ = UvcCamera("uvc:///dev/video2").camera_model
