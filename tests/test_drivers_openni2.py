"""openni2:// — mode choice, intrinsics, emitter, alternation, errors (fake bindings), the Dummy.

The fake replaces the ``openni2`` bindings module with Python objects of the
same methods; the Dummy tests use Debian's real libOpenNI2 and its Dummy
device (apt: libopenni2-0) and are skipped where it is not installed.
"""

from __future__ import annotations

import ctypes
import itertools
import math
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

ni = pytest.importorskip("drivers.openni2", exc_type=ImportError)

from openni import _openni2 as c_api  # noqa: E402
from openni import openni2  # noqa: E402
from openni.utils import OpenNIError  # noqa: E402

from drivers.base import (  # noqa: E402
    CaptureError,
    DeviceBusy,
    DeviceNotFound,
    EndOfStream,
    StreamError,
    StreamTimeout,
)
from drivers.openni2 import OpenNI2Camera, parse_mode  # noqa: E402

ST = c_api.OniStatus
GRAY16, GRAY8 = openni2.PIXEL_FORMAT_GRAY16, openni2.PIXEL_FORMAT_GRAY8
MM, UM100 = openni2.PIXEL_FORMAT_DEPTH_1_MM, openni2.PIXEL_FORMAT_DEPTH_100_UM


def err(status=ST.ONI_STATUS_ERROR, msg=b"failed"):
    return OpenNIError(status, msg, None)


def mode(fmt, w, h, fps=30):
    return c_api.OniVideoMode(pixelFormat=fmt, resolutionX=w, resolutionY=h, fps=fps)


class FakeFrame:
    def __init__(self, img, fmt, ts_us, index, pad=0):
        h, w = img.shape
        self.width, self.height, self.timestamp, self.frameIndex = w, h, ts_us, index
        self.videoMode = mode(fmt, w, h)
        dtype = np.uint8 if fmt == GRAY8 else np.uint16
        padded = np.zeros((h, w + pad), dtype=dtype)
        padded[:, :w] = img
        self.stride = padded.shape[1] * padded.itemsize
        self._bytes = padded.tobytes()

    def get_buffer_as_uint16(self):
        return self._bytes

    def get_buffer_as_uint8(self):
        return self._bytes


class FakeStream:
    def __init__(self, kind, modes, current, fov=(1.0225, 0.7959), pad=0, start_fails=False,
                 set_fails=False, mirror_error=None):
        self.kind, self.modes, self.current = kind, modes, current
        self.fov, self.pad, self.start_fails, self.set_fails = fov, pad, start_fails, set_fails
        self.mirror_error = mirror_error
        self.running = False
        self.mirroring = True
        self.n = 0
        self.read_error = None
        self.starts = 0

    def get_video_mode(self):
        return self.current

    def set_video_mode(self, m):
        if self.set_fails:
            raise err(ST.ONI_STATUS_NOT_IMPLEMENTED, b"Stream setProperty(3) failed")
        self.current = m

    def get_sensor_info(self):
        return type("SI", (), {"videoModes": self.modes})()

    def set_mirroring_enabled(self, on):
        if self.mirror_error is not None:
            raise self.mirror_error
        self.mirroring = on

    def get_horizontal_fov(self):
        if self.fov is None:
            raise err(ST.ONI_STATUS_NOT_IMPLEMENTED, b"Stream getProperty(1) failed")
        return self.fov[0]

    def get_vertical_fov(self):
        return self.fov[1]

    def start(self):
        if self.start_fails and self.starts_blocked():
            raise err(ST.ONI_STATUS_ERROR, b"Stream start failed")
        self.running = True
        self.starts += 1

    def starts_blocked(self):
        return any(s.running for s in self.device.streams.values() if s is not self)

    def stop(self):
        self.running = False

    def close(self):
        self.running = False

    def read_frame(self):
        if self.read_error is not None:
            raise self.read_error
        self.n += 1
        m = self.current
        img = (np.arange(m.resolutionX * m.resolutionY).reshape(m.resolutionY, m.resolutionX)
               % (250 if m.pixelFormat == GRAY8 else 4000)).astype(np.uint16)
        self.device.clock_us += 1000  # one device clock for all streams
        ts = 33_333 * self.n + self.device.clock_us
        return FakeFrame(img, m.pixelFormat, ts, self.n, self.pad)


class FakeDevice:
    def __init__(self, streams, vendor=b"Orbbec", name=b"Astra", vid=0x2BC5, pid=0x0401,
                 emitter=True, serial=b"17122730029", registration_error=None):
        self.streams = streams
        for s in streams.values():
            s.device = self
        self.info = c_api.OniDeviceInfo(uri=b"2bc5/0401@1/7", vendor=vendor, name=name,
                                        usbVendorId=vid, usbProductId=pid)
        self.props = {ni.XN_MODULE_PROPERTY_EMITTER_STATE: 1} if emitter else {}
        self.serial = serial
        self.registration = "on"
        self.registration_error = registration_error
        self.closed = False
        self.clock_us = 0

    def get_device_info(self):
        return self.info

    def has_sensor(self, s):
        return {openni2.SENSOR_IR: "ir", openni2.SENSOR_DEPTH: "depth"}.get(s) in self.streams

    def create_ir_stream(self):
        return self.streams.get("ir")

    def create_depth_stream(self):
        return self.streams.get("depth")

    def is_image_registration_mode_supported(self, m):
        return True

    def set_image_registration_mode(self, m):
        if self.registration_error is not None:
            raise self.registration_error
        self.registration = "off"

    def get_property(self, prop, ctype):
        if prop == ni.ONI_DEVICE_PROPERTY_SERIAL_NUMBER and self.serial:
            return ctype.from_buffer_copy(self.serial.ljust(ctypes.sizeof(ctype), b"\0"))
        if prop in self.props:
            return ctype(self.props[prop])
        raise err(ST.ONI_STATUS_ERROR, b"Unknown property")

    def set_property(self, prop, value):
        if prop not in self.props:
            raise err(ST.ONI_STATUS_NOT_SUPPORTED, b"Device.setProperty failed")
        self.props[prop] = value.value

    def close(self):
        self.closed = True


class FakeApi:
    """Stands in for the ``openni2`` module: ``Device(uri)`` and ``wait_for_any_stream``."""

    def __init__(self, device=None, open_error=None, wait_error=None, silent=False):
        self.device, self.open_error, self.wait_error = device, open_error, wait_error
        self.silent = silent
        self.opened_with = None

    def Device(self, uri):  # the bindings' name
        self.opened_with = uri
        if self.open_error is not None:
            raise self.open_error
        return self.device

    def wait_for_any_stream(self, streams, timeout):
        if self.wait_error is not None:
            raise self.wait_error
        running = [s for s in streams if s.running]
        if self.silent or not running:
            time.sleep(timeout)
            return None
        return running[0]


def astra(**kw):
    ir_modes = [mode(GRAY16, 640, 480), mode(GRAY16, 320, 240), mode(GRAY8, 640, 480)]
    d_modes = [mode(MM, 640, 480), mode(UM100, 640, 480), mode(MM, 320, 240)]
    streams = {"ir": FakeStream("ir", ir_modes, mode(GRAY16, 320, 240), **kw.pop("ir", {})),
               "depth": FakeStream("depth", d_modes, mode(MM, 320, 240), **kw.pop("depth", {}))}
    return FakeDevice(streams, **kw)


# -- configuration on open -------------------------------------------------------------------


def test_open_configures_astra_like_device():
    dev = astra()
    api = FakeApi(dev)
    with OpenNI2Camera("openni2://2bc5/0401@1/7", api=api) as cam:
        assert api.opened_with == b"2bc5/0401@1/7"
        info = cam.info
        assert (info.vendor, info.model, info.serial) == ("Orbbec", "Astra", "17122730029")
        assert (info.vid, info.pid) == (0x2BC5, 0x0401)
        assert dev.registration == "off"
        assert not dev.streams["ir"].mirroring and not dev.streams["depth"].mirroring
        for s in dev.streams.values():  # VGA@30 chosen over the device's QVGA default
            assert (s.current.resolutionX, s.current.resolutionY, s.current.fps) == (640, 480, 30)
        assert dev.streams["ir"].current.pixelFormat == GRAY16
        assert dev.streams["depth"].current.pixelFormat == MM
        cm = cam.camera_model
        assert cm.fx == pytest.approx(320 / math.tan(1.0225 / 2))
        assert cm.fy == pytest.approx(240 / math.tan(0.7959 / 2))
        assert (cm.cx, cm.cy) == (319.5, 239.5)
        f = cam.read(1.0)
    assert dev.closed
    assert f.ir.shape == f.depth.shape == (480, 640) and f.ir.dtype == np.uint16
    assert f.extra["intrinsics_source"] == "device:ir_fov" and f.extra["registration"] == "off"
    ts = {k: f.extra[f"{k}_timestamp_s"] for k in ("ir", "depth")}
    assert sorted(ts.values()) == pytest.approx([34_333e-6, 35_333e-6])  # µs → s
    assert f.device_timestamp_s == ts["depth"]  # the frame keeps the depth frame's clock
    assert f.extra["alternating"] is False
    assert f.depth_unit_m == 0.001


def test_preset_intrinsics_when_no_fov():
    dev = astra(ir={"fov": None})
    with OpenNI2Camera("openni2://?streams=ir", api=FakeApi(dev)) as cam:
        f = cam.read(1.0)
    assert f.extra["intrinsics_source"] == "preset:astra" and f.camera.fx == pytest.approx(570.0)


def test_explicit_modes_and_conversions():
    dev = astra(ir={"pad": 8}, depth={"pad": 4})
    uri = "openni2://?ir_mode=640x480@30&depth_mode=640x480"
    dev.streams["depth"].modes = [mode(UM100, 640, 480)]
    with OpenNI2Camera(uri, api=FakeApi(dev)) as cam:
        f = cam.read(1.0)
    expected = (np.arange(640 * 480).reshape(480, 640) % 4000).astype(np.uint32)
    np.testing.assert_array_equal(f.ir, expected)  # stride padding removed
    np.testing.assert_array_equal(f.depth, (expected + 5) // 10)  # 100 µm → mm
    dev = astra()
    dev.streams["ir"].modes = [mode(GRAY8, 640, 480)]
    with OpenNI2Camera("openni2://?streams=ir", api=FakeApi(dev)) as cam:
        f = cam.read(1.0)
    assert f.ir.dtype == np.uint16 and f.ir.max() == 249  # 8-bit grey widened


def test_mode_errors():
    offered = r"the device offers 640x480@30 GRAY16, 320x240@30 GRAY16, 640x480@30 GRAY8"
    with pytest.raises(CaptureError, match=r"ir_mode=1280x1024@30 is not offered; " + offered):
        OpenNI2Camera("openni2://?ir_mode=1280x1024@30", api=FakeApi(astra())).open()
    dev = astra()
    dev.streams["ir"].modes = [mode(openni2.PIXEL_FORMAT_RGB888, 640, 480)]
    with pytest.raises(CaptureError, match="no usable pixel format"):
        OpenNI2Camera("openni2://", api=FakeApi(dev)).open()
    dev = astra(ir={"set_fails": True})
    with pytest.raises(CaptureError, match="setting the ir mode"):
        OpenNI2Camera("openni2://", api=FakeApi(dev)).open()
    assert dev.closed  # a failed open releases the device


def test_unsettable_mode_is_fine_when_current_matches():
    dev = astra(ir={"set_fails": True}, depth={"set_fails": True})
    for s in dev.streams.values():
        s.modes = [s.current]
    with OpenNI2Camera("openni2://", api=FakeApi(dev)) as cam:
        assert cam.read(1.0).ir.shape == (240, 320)


def test_not_settable_registration_and_mirroring_are_reported():
    ni_err = err(ST.ONI_STATUS_NOT_IMPLEMENTED)
    dev = astra(registration_error=ni_err, ir={"mirror_error": ni_err})
    with OpenNI2Camera("openni2://", api=FakeApi(dev)) as cam:
        f = cam.read(1.0)
    assert f.extra["registration"] == "device default (not settable)"
    assert f.extra["ir_mirroring"] == "device default (not settable)"
    with pytest.raises(CaptureError, match="could not switch registration off"):
        OpenNI2Camera("openni2://", api=FakeApi(astra(registration_error=err()))).open()
    with pytest.raises(CaptureError, match="could not switch ir mirroring off"):
        OpenNI2Camera("openni2://", api=FakeApi(astra(ir={"mirror_error": err()}))).open()


def test_missing_sensors():
    dev = astra()
    del dev.streams["ir"]
    with pytest.raises(CaptureError, match="has no ir sensor"):
        OpenNI2Camera("openni2://?streams=ir,depth", api=FakeApi(dev)).open()
    dev = FakeDevice({})
    with pytest.raises(CaptureError, match="neither an IR nor a depth sensor"):
        OpenNI2Camera("openni2://", api=FakeApi(dev)).open()


def test_stream_not_created():
    dev = astra()
    dev.create_depth_stream = lambda: None
    with pytest.raises(CaptureError, match="did not create its depth stream"):
        OpenNI2Camera("openni2://", api=FakeApi(dev)).open()


def test_library_lookup(monkeypatch, tmp_path):
    lib = tmp_path / "libOpenNI2.so.0"
    lib.write_bytes(b"")
    monkeypatch.setenv("SLCAPTURE_OPENNI2_LIB", str(lib))
    assert ni.find_library() == str(lib)
    monkeypatch.setattr(ni, "_library_candidates", lambda: [str(tmp_path / "missing.so")])
    assert ni.find_library() is None


def test_uri_errors():
    for uri, match in [("openni2://?fps=3", "unknown parameter"),
                       ("openni2://?streams=color", "expected a list of ir, depth"),
                       ("openni2://?emitter=maybe", "expected on or off"),
                       ("openni2://?alternate=never", "expected auto or always"),
                       ("openni2://?ir_mode=big", "expected WIDTHxHEIGHT")]:
        with pytest.raises(ValueError, match=match):
            OpenNI2Camera(uri, api=FakeApi(astra()))
    with pytest.raises(DeviceNotFound, match="not an openni2"):
        OpenNI2Camera("sim://astra")
    with pytest.raises(CaptureError, match=r"\.oni playback is not supported"):
        OpenNI2Camera("openni2:///data/session.oni")
    assert parse_mode("320x240", "m") == (320, 240, None)
    with pytest.raises(ValueError, match="must be positive"):
        parse_mode("0x240@30", "m")


def test_open_errors_map_to_error_types():
    no_dev = err(ST.ONI_STATUS_NO_DEVICE, b"DeviceOpen: Couldn't open device 'x'")
    with pytest.raises(DeviceNotFound, match="Couldn't open device") as exc:
        OpenNI2Camera("openni2://x", api=FakeApi(open_error=no_dev)).open()
    assert exc.value.status == ST.ONI_STATUS_NO_DEVICE.value
    busy = err(ST.ONI_STATUS_ERROR, b"Device is in use by another application")
    with pytest.raises(DeviceBusy, match="udev rules"):
        OpenNI2Camera("openni2://x", api=FakeApi(open_error=busy)).open()


# -- emitter ---------------------------------------------------------------------------------


def test_emitter_switching():
    dev = astra()
    with OpenNI2Camera("openni2://?emitter=off", api=FakeApi(dev)) as cam:
        assert dev.props[ni.XN_MODULE_PROPERTY_EMITTER_STATE] == 0 and cam.emitter is False
        assert cam.read(1.0).emitter is False
        cam.set_emitter(True)
        assert dev.props[ni.XN_MODULE_PROPERTY_EMITTER_STATE] == 1
        assert cam.read(1.0).emitter is True
    dev = astra(emitter=False)
    with OpenNI2Camera("openni2://", api=FakeApi(dev)) as cam:
        with pytest.raises(CaptureError, match="does not let the emitter be switched"):
            cam.set_emitter(False)
    with pytest.raises(StreamError, match="before open"):
        OpenNI2Camera("openni2://", api=FakeApi(astra())).set_emitter(True)
    with pytest.raises(StreamError, match="once the device is open"):
        _ = OpenNI2Camera("openni2://", api=FakeApi(astra())).camera_model


# -- alternation, time-outs, unplug ----------------------------------------------------------


def test_alternates_when_streams_cannot_run_together():
    dev = astra(depth={"start_fails": True})
    with OpenNI2Camera("openni2://", api=FakeApi(dev)) as cam:
        frames = [cam.read(1.0) for _ in range(4)]
        assert cam.alternating
    kinds = ["ir" if f.ir is not None else "depth" for f in frames]
    assert kinds == ["ir", "depth", "ir", "depth"]
    assert all(f.extra["alternating"] for f in frames)
    assert all((f.ir is None) != (f.depth is None) for f in frames)
    with OpenNI2Camera("openni2://?alternate=always", api=FakeApi(astra())) as cam:
        assert cam.alternating and cam.read(1.0).depth is None


def test_start_failure_of_a_single_stream():
    dev = astra(ir={"start_fails": True})
    dev.streams["ir"].starts_blocked = lambda: True
    cam = OpenNI2Camera("openni2://?streams=ir", api=FakeApi(dev))
    cam.open()
    with pytest.raises(StreamError, match="starting the ir stream"):
        cam.start()
    cam.close()


def test_read_timeout():
    with OpenNI2Camera("openni2://", api=FakeApi(astra(), silent=True)) as cam:
        t0 = time.monotonic()
        with pytest.raises(StreamTimeout, match=r"no ir and depth frame within 0\.100 s"):
            cam.read(0.1)
        assert time.monotonic() - t0 < 1.0


def test_unplug_mid_stream():
    dev = astra()
    with OpenNI2Camera("openni2://", api=FakeApi(dev)) as cam:
        cam.read(1.0)
        dev.streams["depth"].read_error = err(ST.ONI_STATUS_ERROR, b"device disconnected")
        with pytest.raises(StreamError, match="unplugged") as exc:
            cam.read(1.0)
        assert not isinstance(exc.value, (EndOfStream, StreamTimeout))
    assert dev.closed
    api = FakeApi(astra(), wait_error=err())
    with OpenNI2Camera("openni2://", api=api) as cam:
        with pytest.raises(StreamError, match="waiting for frames"):
            cam.read(1.0)


# -- the real library and its Dummy ----------------------------------------------------------


def test_dummy_device_depth_only():
    with OpenNI2Camera("openni2://Dummy") as cam:
        assert cam.stream_names == ["depth"]
        assert cam.info.vendor == "Table Tennis"  # what Debian's Dummy calls itself
        frames = [cam.read(1.0) for _ in range(3)]
        with pytest.raises(CaptureError, match="emitter"):
            cam.set_emitter(False)
    for f in frames:
        assert f.ir is None and f.depth.shape == (240, 320) and f.depth.dtype == np.uint16
        assert f.extra["intrinsics_source"] == "preset:generic"
        assert f.camera.fx == pytest.approx(285.0)  # 570 px at 640 wide, scaled to 320
    ts = [f.device_timestamp_s for f in frames]
    assert all(b > a for a, b in itertools.pairwise(ts))
    with pytest.raises(CaptureError, match="has no ir sensor"):
        OpenNI2Camera("openni2://Dummy?streams=ir").open()
    with pytest.raises(DeviceNotFound, match="Couldn't open device"):
        OpenNI2Camera("openni2://no-such-device").open()
    # No hardware here; OpenNI2 lists the Dummy only once something has opened it.
    assert [d.uri for d in ni.list_openni2_devices()] == ["openni2://Dummy"]


def test_initialisation_failure_is_device_not_found(monkeypatch):
    monkeypatch.setattr(openni2, "is_initialized", lambda: False)
    monkeypatch.setattr(openni2, "loaded_dll_directory", "/already/loaded")

    def fail(*a, **k):
        raise openni2.InitializationError("OpenNI2 could not be loaded")

    monkeypatch.setattr(openni2, "initialize", fail)
    with pytest.raises(DeviceNotFound, match="failed to initialise"):
        ni._ensure_initialized()


def test_dummy_quick_start_stop_cycles_do_not_crash():
    """Stopping the Dummy right after start() segfaults; the driver's start guard prevents it."""
    code = textwrap.dedent("""
        from drivers.registry import open_device
        for _ in range(8):
            with open_device("openni2://Dummy"):
                pass
        print("done", flush=True)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    assert r.stdout.strip() == "done"


@pytest.mark.parametrize("close", [True, False])
def test_dummy_does_not_crash_the_process_at_exit(close):
    """The Dummy segfaults at unload < 50 ms after stop(); the driver's guard prevents it."""
    code = textwrap.dedent(f"""
        from drivers.registry import open_device
        cam = open_device("openni2://Dummy")
        cam.open(); cam.start(); cam.read(1.0); cam.stop()
        if {close}:
            cam.close()
        print("done", flush=True)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    assert r.stdout.strip() == "done"
