"""One conformance suite for every device backend (issue 6).

The same tests run over:

- ``sim://``      — the simulator (drivers/sim), a white wall;
- ``replay://``   — a small recording written here;
- ``openni2://Dummy`` — Debian's real libOpenNI2 with its Dummy device;
- ``freenect://0`` — Debian's real libfreenect API (fakenect) playing a dump
  written here (``FAKENECT_PATH``).

They check frame shapes and dtypes, the camera model, monotonic clocks and
sequence numbers, clean stop/close, re-open, lifecycle errors, bad time-outs,
unknown devices, the emitter contract and, for finite sources, the end of
the stream. Read time-outs and unplugging mid-stream cannot be provoked on
these sources, so they run over the real driver classes with fakes of their
native layers (OpenNI2 bindings, libfreenect, cv2.VideoCapture).

A backend is skipped only where the machine cannot provide it (library not
installed); the terminal summary lists what was exercised. A real camera
joins the same tests with ``SLCAPTURE_TEST_DEVICE=openni2://`` (or any URI;
marker ``hardware``).
"""

from __future__ import annotations

import itertools
import math
import os
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest

from core.camera import CameraModel
from drivers.base import (
    CaptureError,
    DeviceNotFound,
    EndOfStream,
    Frame,
    StreamError,
    StreamTimeout,
)
from drivers.registry import open_device, unavailable_backends

N_READ = 3  # frames per stream test (sim renders ~0.5–3 s each: keep it small)


@dataclass
class Source:
    name: str
    uri: str
    bad_uri: str
    finite: int | None = None  # frames before EndOfStream, None = endless
    env: dict | None = None


def _record(config, name: str, state: str) -> None:
    store = getattr(config, "_slcapture_backends", None)
    if store is None:
        store = config._slcapture_backends = {}
    # "exercised" wins over a skip recorded by another test of the same backend
    if store.get(name, "").startswith("exercised") and not state.startswith("exercised"):
        return
    store[name] = state


def _available(scheme: str) -> str | None:
    """None when the backend loaded, else why not."""
    return unavailable_backends().get(scheme)


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    """Everything needed to open each backend, built once for the module."""
    from test_drivers_freenect import ramp, write_fakenect_dump

    root = tmp_path_factory.mktemp("conformance")
    out: dict[str, Source | str] = {}
    # replay: a recording of 4 small frames
    from drivers.storage import RecordingWriter

    cam = CameraModel(64, 48, 60.0, 60.0, 31.5, 23.5)
    rec = root / "rec"
    with RecordingWriter(rec, device={"vendor": "V", "model": "M", "serial": "S"}, camera=cam,
                         depth_unit_m=0.001) as w:
        for i in range(4):
            rng = np.random.default_rng(i)
            w.add(Frame(ir=rng.integers(0, 1023, cam.shape, dtype=np.uint16),
                        depth=rng.integers(500, 3000, cam.shape, dtype=np.uint16),
                        depth_unit_m=0.001, device_timestamp_s=i / 30.0, host_monotonic_ns=0,
                        sequence=i, emitter=True, camera=cam))
    out["replay"] = Source("replay", f"replay://{rec}", f"replay://{root / 'missing'}", finite=4)
    out["sim"] = Source("sim", "sim://astra", "sim://no-such-sensor")
    out["openni2"] = Source("openni2", "openni2://Dummy", "openni2://no-such-device")
    from drivers import _freenect_ctypes as fn

    if os.path.isfile(fn.FAKENECT_LIBRARY):
        dump = write_fakenect_dump(root / "dump", [ramp(800 + 10 * i) for i in range(4)])
        out["freenect"] = Source("freenect", "freenect://0", "freenect://5", finite=4,
                                 env={"FAKENECT_PATH": str(dump)})
    else:
        out["freenect"] = f"fakenect is not installed ({fn.FAKENECT_LIBRARY}; apt libfreenect0.5)"
    return out


#: a real camera joins the suite when SLCAPTURE_TEST_DEVICE=URI is set (marker: hardware)
HARDWARE_URI = os.environ.get("SLCAPTURE_TEST_DEVICE", "")
_BAD = {"openni2": "openni2://no-such-device", "freenect": "freenect://99",
        "uvc": "uvc:///dev/no-such-video", "sim": "sim://no-such-sensor"}
BACKENDS = ["sim", "replay", "openni2", "freenect",
            pytest.param("hardware", marks=pytest.mark.hardware)]


@pytest.fixture(params=BACKENDS)
def source(request, sources, monkeypatch) -> Source:
    name = request.param
    if name == "hardware":
        if not HARDWARE_URI:
            pytest.skip("no camera attached for the suite: set SLCAPTURE_TEST_DEVICE=URI")
        scheme = HARDWARE_URI.split("://", 1)[0]
        _record(request.config, f"hardware {scheme}", f"exercised ({HARDWARE_URI})")
        return Source(scheme, HARDWARE_URI, _BAD.get(scheme, f"{scheme}://no-such-device"))
    why = _available(name)
    if why is None and isinstance(sources[name], str):
        why = sources[name]
    if why is not None:
        _record(request.config, name, f"skipped: {why}")
        pytest.skip(f"{name} backend unavailable on this machine: {why}")
    src = sources[name]
    monkeypatch.delenv("FAKENECT_PATH", raising=False)
    for k, v in (src.env or {}).items():
        monkeypatch.setenv(k, v)
    _record(request.config, name, f"exercised ({src.uri})")
    return src


def _check_frame(f: Frame, cam: CameraModel) -> None:
    assert isinstance(f, Frame)
    assert isinstance(f.camera, CameraModel) and f.camera == cam
    assert f.ir is not None or f.depth is not None
    for img in (f.ir, f.depth):
        if img is not None:
            assert img.dtype == np.uint16 and img.ndim == 2
            assert img.shape == cam.shape
            assert img.flags.owndata or img.base is not None  # an array, not a live buffer view
    assert math.isfinite(f.device_timestamp_s)
    assert f.depth_unit_m > 0 and isinstance(f.emitter, bool)
    assert isinstance(f.extra, dict)


# -- the suite --------------------------------------------------------------------------------


def test_stream_stop_close_reopen(source):
    cam = open_device(source.uri)
    assert not cam.is_open and not cam.is_streaming
    with cam:
        assert cam.is_open and cam.is_streaming
        model = cam.camera_model
        info = cam.info
        assert info.backend == source.name and info.uri == source.uri
        frames = [cam.read(5.0) for _ in range(N_READ)]
    assert not cam.is_open and not cam.is_streaming
    for f in frames:
        _check_frame(f, model)
        if source.name in ("openni2", "freenect"):  # real drivers say where intrinsics came from
            assert f.extra["intrinsics_source"].startswith(("device:", "preset:"))
    assert [f.sequence for f in frames] == list(range(N_READ))
    for a, b in itertools.pairwise(frames):
        assert b.device_timestamp_s > a.device_timestamp_s
        assert b.host_monotonic_ns >= a.host_monotonic_ns
    cam.close()  # closing twice is harmless
    # re-open the same object: a new stream starts at sequence 0
    cam.open()
    cam.start()
    again = cam.read(5.0)
    _check_frame(again, cam.camera_model)
    assert again.sequence == 0
    cam.stop()
    assert cam.is_open and not cam.is_streaming
    with pytest.raises(StreamError, match="not streaming"):
        cam.read(1.0)
    cam.stop()  # stopping twice is harmless
    cam.close()
    assert not cam.is_open


def test_lifecycle_errors(source):
    cam = open_device(source.uri)
    with pytest.raises(StreamError, match="before open"):
        cam.start()
    with pytest.raises(StreamError, match="not streaming"):
        cam.read(1.0)
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="timeout_s"):
            cam.read(bad)
    cam.close()  # closing a never-opened camera is harmless


def test_unknown_device_is_device_not_found(source):
    with pytest.raises(DeviceNotFound):
        open_device(source.bad_uri).open()


def test_emitter_contract(source):
    with open_device(source.uri) as cam:
        state = cam.emitter
        assert isinstance(state, bool)
        try:
            cam.set_emitter(state)
        except CaptureError as exc:  # a device that cannot switch says so with CaptureError
            assert str(exc)
        else:
            assert cam.emitter == state


@pytest.mark.parametrize("source", ["replay", "freenect"], indirect=True)
def test_finite_sources_end_cleanly(source):
    assert source.finite is not None
    with open_device(source.uri) as cam:
        for _ in range(source.finite):
            cam.read(5.0)
        with pytest.raises(EndOfStream):
            cam.read(2.0)
        with pytest.raises(EndOfStream):  # and stays ended
            cam.read(0.5)


# -- time-outs and unplugging, over the real drivers with fakes of their native layers --------


def _fake_openni2(kind: str):
    try:
        from test_drivers_openni2 import FakeApi, astra
    except (ImportError, pytest.skip.Exception):
        return None
    from test_drivers_openni2 import err

    from drivers.openni2 import OpenNI2Camera

    dev = astra()
    if kind == "silent":
        return OpenNI2Camera("openni2://", api=FakeApi(dev, silent=True)), None
    cam = OpenNI2Camera("openni2://", api=FakeApi(dev))

    def unplug():
        dev.streams["depth"].read_error = err(msg=b"device disconnected")

    return cam, unplug


def _fake_freenect(kind: str):
    from test_drivers_freenect import FakeFreenect

    try:  # drivers.freenect refuses to import where libfreenect is not installed
        from drivers.freenect import FreenectCamera
    except ImportError:
        return None

    raw = np.full((480, 640), 800, dtype=np.uint16)
    if kind == "silent":
        return FreenectCamera("freenect://0?streams=depth", library=FakeFreenect([("idle",)])), None
    lib = FakeFreenect([("depth", 1, raw), ("idle",)])

    def unplug():
        lib.events[:] = [("fail",)]

    return FreenectCamera("freenect://0?streams=depth", library=lib), unplug


def _fake_uvc(kind: str):
    from test_drivers_uvc import FakeCapture, y16

    from drivers.uvc import UvcCamera

    gate = threading.Semaphore(0)
    cap = FakeCapture([y16()], gate=gate)
    cam = UvcCamera("uvc:///dev/video2", capture_factory=lambda p: cap)
    if kind == "silent":
        return cam, lambda: gate.release(10)
    gate.release()
    return cam, lambda: gate.release(10)


FAKES = {"openni2": _fake_openni2, "freenect": _fake_freenect, "uvc": _fake_uvc}


@pytest.mark.parametrize("driver", sorted(FAKES))
def test_read_timeout_with_fake_native_layer(driver, request):
    made = FAKES[driver]("silent")
    if made is None:
        pytest.skip(f"{driver} backend unavailable on this machine (its module cannot be imported)")
    cam, release = made
    _record(request.config, f"{driver} (fake)", "exercised (time-out, unplug)")
    with cam:
        t0 = time.monotonic()
        with pytest.raises(StreamTimeout):
            cam.read(0.15)
        elapsed = time.monotonic() - t0
        assert 0.1 <= elapsed < 1.5
        if release:
            release()


@pytest.mark.parametrize("driver", sorted(FAKES))
def test_unplug_mid_stream_with_fake_native_layer(driver):
    made = FAKES[driver]("unplug")
    if made is None:
        pytest.skip(f"{driver} backend unavailable on this machine (its module cannot be imported)")
    cam, unplug = made
    with cam:
        _check_frame(cam.read(2.0), cam.camera_model)
        unplug()
        with pytest.raises(StreamError) as exc:
            for _ in range(3):  # a frame already in flight may still arrive
                cam.read(2.0)
        assert not isinstance(exc.value, (StreamTimeout, EndOfStream))
        assert "unplugged" in str(exc.value)
    assert not cam.is_open  # and it still closes cleanly
