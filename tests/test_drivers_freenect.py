"""freenect:// — raw→mm conversions, fakenect dump checks, the real fakenect library, fakes.

The fakenect tests play dumps written here through Debian's fakenect build of
the real libfreenect (apt: libfreenect0.5); they are skipped where it is not
installed.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers import _freenect_ctypes as fn_mod
from drivers.base import (
    CaptureError,
    DeviceBusy,
    DeviceNotFound,
    EndOfStream,
    StreamError,
    StreamTimeout,
)

# Importable without libfreenect so that other modules can use the dump helpers below.
try:
    from drivers import freenect
    from drivers.freenect import (
        FreenectCamera,
        check_fakenect_dump,
        raw_to_mm_registration,
        raw_to_mm_standard,
    )
except ImportError as exc:
    freenect = None
    _MISSING = str(exc)
else:
    _MISSING = ""

pytestmark = pytest.mark.skipif(freenect is None, reason=f"freenect unavailable: {_MISSING}")

HAVE_FAKENECT = os.path.isfile(fn_mod.FAKENECT_LIBRARY)
needs_fakenect = pytest.mark.skipif(not HAVE_FAKENECT, reason=f"fakenect not installed "
                                    f"({fn_mod.FAKENECT_LIBRARY}; apt install libfreenect0.5)")
#: libfreenect's built-in default zero-plane constants (registration.c)
DEFAULT_ZP = fn_mod.ZeroPlane(7.5, 120.0, 0.1042, 200.0)


def write_fakenect_dump(path: Path, raws, times_s=None, ticks=None) -> Path:
    """A fakenect dump: INDEX.txt and d-<t>-<ticks>.pgm files (one-line P5 header, LE uint16)."""
    path.mkdir(parents=True, exist_ok=True)
    lines = []
    for i, raw in enumerate(raws):
        t = 1000.0 + i / 30.0 if times_s is None else times_s[i]
        ts = 1_000_000 + 2_000_000 * i if ticks is None else ticks[i]
        img = np.broadcast_to(np.asarray(raw, dtype="<u2"), (480, 640))
        name = f"d-{t:.6f}-{ts}.pgm"
        (path / name).write_bytes(b"P5 640 480 65535\n" + np.ascontiguousarray(img).tobytes())
        lines.append(name)
    (path / "INDEX.txt").write_text("\n".join(lines) + "\n")
    return path


def ramp(base: int) -> np.ndarray:
    img = np.full((480, 640), base, dtype=np.uint16)
    img[0, :] = 2047  # no measurement
    img[1, :10] = np.arange(600, 610)
    return img


# -- conversions ------------------------------------------------------------------------------


def test_standard_conversion_values():
    table = raw_to_mm_standard()
    assert table.shape == (2048,) and table.dtype == np.uint16
    assert 1150 <= table[800] <= 1200  # the Kinect v1 figure: raw 800 ≈ 1.15–1.2 m
    assert table[2047] == 0
    valid = np.flatnonzero(table)
    assert np.all(np.diff(table[valid].astype(int)) >= 0)  # depth grows with raw
    assert table[valid].min() >= 300 and table[valid].max() <= 10000


def test_registration_conversion_is_triangulation():
    table = raw_to_mm_registration(DEFAULT_ZP)
    # metric shift 0 on the reference plane: raw = 4·const_shift + 1.5 → z = 10·Z0 exactly
    raw0 = 4 * 200 + 1.5
    z = lambda r: 10 * 120 * 7.5 / (7.5 - ((r - 800) / 4 - 0.375) * 0.1042)  # noqa: E731
    assert z(raw0) == pytest.approx(1200.0)
    # 1/z is linear in raw (triangulation against a reference plane)
    raw = np.arange(500, 1000)
    inv = 1.0 / table[raw].astype(float)
    slope = np.polyfit(raw, inv, 1)
    assert np.max(np.abs(np.polyval(slope, raw) - inv)) < 2e-6  # rounding to mm only
    assert table[2047] == 0


def test_standard_and_registration_agree():
    """Two independent models of the same sensor agree within 3 % over 0.6–3.5 m."""
    std, reg = raw_to_mm_standard().astype(float), raw_to_mm_registration(DEFAULT_ZP).astype(float)
    raw = np.arange(450, 1000)
    ok = (std[raw] > 0) & (reg[raw] > 0)
    assert ok.all()
    assert np.max(np.abs(std[raw] / reg[raw] - 1)) < 0.03


def test_registration_rejects_bad_constants():
    with pytest.raises(ValueError, match="registration data out of range"):
        raw_to_mm_registration(fn_mod.ZeroPlane(0.0, 120.0, 0.1042, 200.0))


# -- dump checks -------------------------------------------------------------------------------


def test_dump_checks(tmp_path):
    with pytest.raises(DeviceNotFound, match="no such directory"):
        check_fakenect_dump(tmp_path / "nope")
    with pytest.raises(DeviceNotFound, match=r"no INDEX\.txt"):
        check_fakenect_dump(tmp_path)
    d = write_fakenect_dump(tmp_path / "ok", [ramp(800)] * 2)
    assert len(check_fakenect_dump(d)) == 2
    (d / "INDEX.txt").write_text("a-1.0-1.dump\n")
    (d / "a-1.0-1.dump").write_bytes(b"x")
    with pytest.raises(StreamError, match="no depth frames"):
        check_fakenect_dump(d)
    (d / "INDEX.txt").write_text("d-1.000000-1.pgm\nx-y.pgm\n")
    (d / "d-1.000000-1.pgm").write_bytes(b"P5 640 480 65535\n" + bytes(640 * 480 * 2))
    with pytest.raises(StreamError, match=r"INDEX.txt:2: 'x-y.pgm' is not a fakenect entry"):
        check_fakenect_dump(d)
    (d / "INDEX.txt").write_text("d-1.000000-1.pgm\nd-2.0-2.pgm\n")
    with pytest.raises(StreamError, match=r"d-2\.0-2\.pgm does not exist"):
        check_fakenect_dump(d)
    (d / "d-2.0-2.pgm").write_bytes(b"P6 640 480 255\n")
    with pytest.raises(StreamError, match="one-line 'P5 640 480 65535' header"):
        check_fakenect_dump(d)
    (d / "d-2.0-2.pgm").write_bytes(b"P5 640 480 65535\n" + bytes(100))
    with pytest.raises(StreamError, match="truncated"):
        check_fakenect_dump(d)


# -- URIs --------------------------------------------------------------------------------------


def test_uri_errors(monkeypatch):
    monkeypatch.delenv("FAKENECT_PATH", raising=False)
    with pytest.raises(DeviceNotFound, match="device index"):
        FreenectCamera("freenect://abc")
    with pytest.raises(ValueError, match="unknown parameter"):
        FreenectCamera("freenect://0?fps=30")
    with pytest.raises(ValueError, match="streams='color'"):
        FreenectCamera("freenect://0?streams=color")
    with pytest.raises(DeviceNotFound, match="not a freenect"):
        FreenectCamera("sim://astra")


def test_fakenect_refuses_ir(monkeypatch, tmp_path):
    monkeypatch.setenv("FAKENECT_PATH", str(tmp_path))
    with pytest.raises(CaptureError, match="fakenect cannot replay IR"):
        FreenectCamera("freenect://0?streams=ir,depth")
    assert FreenectCamera("freenect://0")._kinds == ["depth"]  # the default under fakenect


def test_fakenect_library_missing(monkeypatch, tmp_path):
    write_fakenect_dump(tmp_path, [ramp(800)])
    monkeypatch.setenv("FAKENECT_PATH", str(tmp_path))
    monkeypatch.setattr(fn_mod, "FAKENECT_LIBRARY", str(tmp_path / "no-such-lib.so"))
    with pytest.raises(DeviceNotFound, match=r"fakenect .* is not installed"):
        FreenectCamera("freenect://0").open()


# -- the real fakenect library ---------------------------------------------------------------


@needs_fakenect
def test_fakenect_plays_dump_in_mm_and_ends(monkeypatch, tmp_path, capfd):
    raws = [ramp(800), ramp(801), ramp(900)]
    d = write_fakenect_dump(tmp_path, raws, ticks=[10, 2_000_010, 4_000_010])
    monkeypatch.setenv("FAKENECT_PATH", str(d))
    table = raw_to_mm_standard()
    for _ in range(2):  # each open replays the dump from its start
        with FreenectCamera("freenect://0") as cam:
            assert cam.info.model == "Kinect v1 (fakenect replay)"
            frames = [cam.read(2.0) for _ in range(3)]
            with pytest.raises(EndOfStream, match="no more frames"):
                cam.read(2.0)
        for raw, f in zip(raws, frames, strict=True):
            assert f.ir is None and f.depth.shape == (480, 640) and f.depth.dtype == np.uint16
            np.testing.assert_array_equal(f.depth, table[raw])
            assert f.extra["depth_conversion"] == "standard"
            assert f.extra["intrinsics_source"] == "preset:kinect_v1"
            assert f.camera.shape == (480, 640) and f.camera.fx == pytest.approx(580.0)
        assert [f.device_timestamp_s for f in frames] == pytest.approx([10 / 60e6, 2_000_010 / 60e6,
                                                                        4_000_010 / 60e6])
        assert 1150 <= frames[0].depth[5, 5] <= 1200
    assert "No more lines" not in capfd.readouterr().out  # never asked fakenect past the end


@needs_fakenect
def test_fakenect_read_timeout(monkeypatch, tmp_path):
    # fakenect paces playback by the recorded times: a 1.2 s gap is a real wait.
    d = write_fakenect_dump(tmp_path, [ramp(800), ramp(810)], times_s=[1000.0, 1001.2])
    monkeypatch.setenv("FAKENECT_PATH", str(d))
    with FreenectCamera("freenect://0") as cam:
        cam.read(2.0)
        t0 = time.monotonic()
        with pytest.raises(StreamTimeout):
            cam.read(0.2)
        assert time.monotonic() - t0 < 1.0
        assert cam.read(3.0).depth[5, 5] == raw_to_mm_standard()[810]


@needs_fakenect
def test_fakenect_listing(monkeypatch, tmp_path):
    monkeypatch.setenv("FAKENECT_PATH", str(tmp_path))
    assert freenect.list_freenect_devices() == []
    write_fakenect_dump(tmp_path, [ramp(800)])
    (dev,) = freenect.list_freenect_devices()
    assert dev.uri == "freenect://0" and str(tmp_path) in dev.note


def test_real_library_without_kinect(monkeypatch):
    monkeypatch.delenv("FAKENECT_PATH", raising=False)
    if fn_mod.REAL_LIBRARY is None:
        pytest.skip("libfreenect not installed")
    assert freenect.list_freenect_devices() == []  # no USB Kinect on this machine
    with pytest.raises(DeviceNotFound, match="no Kinect v1 #0"):
        FreenectCamera("freenect://0").open()


# -- fakes: pairing, registration, unplug, time-outs, errors -----------------------------------


class FakeFreenect:
    """The methods of ``_freenect_ctypes.Freenect``, driven from Python."""

    fake = False
    index_lines = None

    def __init__(self, events, n_devices=1, zero_plane=None, open_fails=False, mode_fails=False,
                 start_fails=False):
        self.events = list(events)  # ("depth"|"ir", ticks, image) or ("fail",) or ("idle",)
        self.n, self.zp = n_devices, zero_plane
        self.open_fails, self.mode_fails, self.start_fails = open_fails, mode_fails, start_fails
        self.cb = {}
        self.unloaded = False

    def num_devices(self):
        return self.n

    def serials(self):
        return ["A00362A09046123A"]

    def open_device(self, i):
        if self.open_fails:
            raise fn_mod.FreenectLibraryError("freenect_open_device(0) failed (-3)", -3)

    def zero_plane(self):
        return self.zp

    def set_depth_mode(self, fmt):
        if self.mode_fails:
            raise fn_mod.FreenectLibraryError("libfreenect offers no such depth mode")
        return (480, 640)

    def set_video_mode(self, fmt):
        return (488, 640)

    def set_callbacks(self, depth, video):
        self.cb = {"depth": depth, "ir": video}

    def start_depth(self):
        if self.start_fails:
            raise fn_mod.FreenectLibraryError("freenect_start_depth failed (-1)", -1)

    stop_depth = start_video = stop_video = lambda self: None

    def process_events(self, timeout_s):
        if not self.events:
            time.sleep(0.01)
            return 0
        if self.events[0][0] == "idle":  # stays until the test replaces the events
            time.sleep(0.01)
            return 0
        ev = self.events.pop(0)
        if ev[0] == "fail":
            return -1
        self.cb[ev[0]](ev[1], ev[2])
        return 0

    def unload(self):
        self.unloaded = True


def test_fake_ir_and_depth_pairing_with_registration():
    ir = np.arange(488 * 640, dtype=np.uint16).reshape(488, 640) % 1024
    raw = np.full((480, 640), 800, dtype=np.uint16)
    lib = FakeFreenect([("ir", 100, ir), ("depth", 120, raw), ("ir", 2_000_100, ir),
                        ("depth", 2_000_120, raw)], zero_plane=DEFAULT_ZP)
    with FreenectCamera("freenect://0", library=lib) as cam:
        assert cam.info.serial == "A00362A09046123A"
        assert cam.depth_conversion == "registration"
        a, b = cam.read(2.0), cam.read(2.0)
    assert lib.unloaded
    for f in (a, b):
        assert f.ir.shape == f.depth.shape == f.camera.shape == (480, 640)
        np.testing.assert_array_equal(f.ir, ir[:480])
        assert f.extra["ir_rows"] == [0, 480] and f.extra["depth_conversion"] == "registration"
        assert f.depth[0, 0] == raw_to_mm_registration(DEFAULT_ZP)[800]
    assert b.device_timestamp_s > a.device_timestamp_s


def test_fake_ir_only_frames_are_640x488():
    ir = np.full((488, 640), 1023, dtype=np.uint16)
    lib = FakeFreenect([("ir", 5, ir)])
    with FreenectCamera("freenect://0?streams=ir", library=lib) as cam:
        f = cam.read(2.0)
    assert f.depth is None and f.ir.shape == (488, 640) and f.camera.shape == (488, 640)
    assert f.camera.cy == pytest.approx(243.5)


def test_fake_tick_wraparound_stays_monotonic():
    raw = np.full((480, 640), 800, dtype=np.uint16)
    lib = FakeFreenect([("depth", 2**32 - 1_000_000, raw), ("depth", 1_000_000, raw)])
    with FreenectCamera("freenect://0?streams=depth", library=lib) as cam:
        a, b = cam.read(2.0), cam.read(2.0)
    assert b.device_timestamp_s - a.device_timestamp_s == pytest.approx(2_000_000 / 60e6)


def test_fake_unplug_mid_stream():
    raw = np.full((480, 640), 800, dtype=np.uint16)
    lib = FakeFreenect([("depth", 1, raw), ("fail",)])
    with FreenectCamera("freenect://0?streams=depth", library=lib) as cam:
        cam.read(2.0)
        with pytest.raises(StreamError, match="unplugged") as exc:
            cam.read(2.0)
        assert not isinstance(exc.value, (EndOfStream, StreamTimeout))
    assert lib.unloaded and not cam.is_open


def test_fake_timeout():
    lib = FakeFreenect([("idle",)])
    with FreenectCamera("freenect://0?streams=depth", library=lib) as cam:
        t0 = time.monotonic()
        with pytest.raises(StreamTimeout, match=r"no frame within 0\.100 s"):
            cam.read(0.1)
        assert time.monotonic() - t0 < 1.0


def test_fake_open_errors():
    with pytest.raises(DeviceNotFound, match="no Kinect v1 #1"):
        FreenectCamera("freenect://1", library=FakeFreenect([])).open()
    with pytest.raises(DeviceBusy, match="udev"):
        FreenectCamera("freenect://0", library=FakeFreenect([], open_fails=True)).open()
    with pytest.raises(CaptureError, match="no such depth mode"):
        FreenectCamera("freenect://0", library=FakeFreenect([], mode_fails=True)).open()
    cam = FreenectCamera("freenect://0?streams=depth", library=FakeFreenect([], start_fails=True))
    cam.open()
    with pytest.raises(StreamError, match="start_depth failed"):
        cam.start()
    cam.close()


def test_emitter_cannot_be_switched_off():
    cam = FreenectCamera("freenect://0", library=FakeFreenect([]))
    cam.set_emitter(True)
    assert cam.emitter is True
    with pytest.raises(CaptureError, match="cannot switch the Kinect v1 projector off"):
        cam.set_emitter(False)


def test_live_queue_latest_wins():
    raw = np.full((480, 640), 800, dtype=np.uint16)
    events = [("depth", 10 * (i + 1), raw) for i in range(6)]
    lib = FakeFreenect(events)
    with FreenectCamera("freenect://0?streams=depth", library=lib) as cam:
        deadline = time.monotonic() + 2.0
        while lib.events and time.monotonic() < deadline:
            time.sleep(0.01)
        f = cam.read(2.0)
    assert f.extra["grabber_dropped"] >= 1 and f.extra["device_ticks"] > 10
    assert not any(t.name == "freenect-0" for t in threading.enumerate())  # grabber joined


def test_library_errors(monkeypatch, tmp_path):
    monkeypatch.delenv("FAKENECT_PATH", raising=False)
    monkeypatch.setattr(fn_mod, "REAL_LIBRARY", None)
    with pytest.raises(DeviceNotFound, match="libfreenect is not installed"):
        FreenectCamera("freenect://0").open()
    with pytest.raises(fn_mod.FreenectLibraryError, match="cannot load"):
        fn_mod.Freenect(str(tmp_path / "libnothing.so"), fake=False)
    monkeypatch.setattr(fn_mod, "REAL_LIBRARY", str(tmp_path / "libnothing.so"))
    with pytest.raises(DeviceNotFound, match="cannot load"):
        FreenectCamera("freenect://0").open()


def test_real_library_calls_fail_cleanly_without_a_kinect():
    if fn_mod.REAL_LIBRARY is None:
        pytest.skip("libfreenect not installed")
    lib = fn_mod.Freenect(fn_mod.REAL_LIBRARY, fake=False)
    try:
        assert lib.num_devices() == 0 and lib.serials() == []
        with pytest.raises(fn_mod.FreenectLibraryError, match=r"freenect_open_device\(0\) failed"):
            lib.open_device(0)
        with pytest.raises(fn_mod.FreenectLibraryError, match="no such depth mode"):
            lib.set_depth_mode(99)
    finally:
        lib.unload()
