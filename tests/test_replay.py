"""replay:// plays recordings through the camera interface: loops, paces, ends, fails clearly."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from core.camera import CameraModel
from core.formats import FormatError
from core.primitives import Plane
from drivers.base import (
    CaptureError,
    DeviceNotFound,
    EndOfStream,
    Frame,
    StreamError,
    StreamTimeout,
)
from drivers.registry import list_devices, open_device, registered_backends
from drivers.replay import RecordingBroken, ReplayCamera
from drivers.storage import RecordingWriter, write_png16

CAM = CameraModel(12, 8, 10.0, 10.0, 5.5, 3.5)
PERIOD_S = 0.05


def write_recording(path: Path, n: int = 3, emitters=None) -> list[Frame]:
    frames = []
    with RecordingWriter(path, device={"vendor": "V", "model": "M", "serial": "S1"},
                         camera=CAM, depth_unit_m=0.001) as w:
        for i in range(n):
            rng = np.random.default_rng(i)
            f = Frame(
                ir=rng.integers(0, 1023, CAM.shape, dtype=np.uint16),
                depth=None if i == 1 else rng.integers(1, 3000, CAM.shape, dtype=np.uint16),
                depth_unit_m=0.001, device_timestamp_s=10.0 + i * PERIOD_S, host_monotonic_ns=0,
                sequence=i, emitter=True if emitters is None else emitters[i], camera=CAM,
                reference_plane=Plane([0, 0, 1], 1.0 + i) if i == 0 else None,
                extra={"sim_truth": [{"name": "wall", "kind": "plane", "i": i}]},
            )
            w.add(f)
            frames.append(f)
    return frames


def test_plays_frames_then_ends(tmp_path):
    frames = write_recording(tmp_path / "r")
    with open_device(f"replay://{tmp_path / 'r'}") as cam:
        assert isinstance(cam, ReplayCamera)
        assert cam.camera_model == CAM
        assert cam.info.backend == "replay" and cam.info.serial == "S1"
        assert "3 frames" in cam.info.note
        got = [cam.read() for _ in range(3)]
        with pytest.raises(EndOfStream, match="end of the recording"):
            cam.read()
    for f, g in zip(frames, got, strict=True):
        np.testing.assert_array_equal(g.ir, f.ir)
        if f.depth is None:
            assert g.depth is None
        else:
            np.testing.assert_array_equal(g.depth, f.depth)
        assert g.device_timestamp_s == f.device_timestamp_s
        assert g.extra == f.extra
    assert [g.sequence for g in got] == [0, 1, 2]
    assert got[0].reference_plane.distance_m == 1.0 and got[1].reference_plane is None
    assert issubclass(EndOfStream, StreamError)


def test_frames_do_not_share_extra_with_the_recording(tmp_path):
    write_recording(tmp_path / "r", n=1)
    with open_device(f"replay://{tmp_path / 'r'}?loop=1") as cam:
        cam.read().extra["sim_truth"][0]["name"] = "changed"
        assert cam.read().extra["sim_truth"][0]["name"] == "wall"


def test_restart_begins_again(tmp_path):
    write_recording(tmp_path / "r")
    cam = open_device(f"replay://{tmp_path / 'r'}")
    cam.open()
    cam.start()
    first = cam.read()
    cam.stop()
    cam.start()
    assert cam.position == 0
    np.testing.assert_array_equal(cam.read().ir, first.ir)
    cam.close()


def test_loop_keeps_timestamps_increasing(tmp_path):
    write_recording(tmp_path / "r")
    with open_device(f"replay://{tmp_path / 'r'}?loop=1") as cam:
        got = [cam.read() for _ in range(8)]
    ts = np.array([g.device_timestamp_s for g in got])
    assert np.all(np.diff(ts) > 0)
    span = 2 * PERIOD_S
    np.testing.assert_allclose(ts[3], 10.0 + span + PERIOD_S)
    np.testing.assert_allclose(np.diff(ts), PERIOD_S, rtol=1e-9)
    np.testing.assert_array_equal(got[3].ir, got[0].ir)
    assert cam.dropped_frames == 0


def test_loop_of_single_frame_uses_nominal_period(tmp_path):
    write_recording(tmp_path / "r", n=1)
    with open_device(f"replay://{tmp_path / 'r'}?loop=true") as cam:
        ts = [cam.read().device_timestamp_s for _ in range(3)]
    np.testing.assert_allclose(np.diff(ts), 1 / 30)


class FakeClock:
    """Stands in for ``time`` in drivers.replay: ``sleep`` advances ``monotonic``."""

    def __init__(self) -> None:
        self.now = 100.0
        self.sleeps: list[float] = []

    def monotonic(self) -> float:
        return self.now

    def sleep(self, dt: float) -> None:
        self.sleeps.append(dt)
        self.now += dt


def test_realtime_paces_by_timestamps(tmp_path, monkeypatch):
    import drivers.replay

    clock = FakeClock()
    monkeypatch.setattr(drivers.replay, "time", clock)
    write_recording(tmp_path / "r", n=3)
    with open_device(f"replay://{tmp_path / 'r'}?realtime=1&loop=1") as cam:
        for _ in range(4):
            cam.read()
    # the first frame at once, then one recorded period per frame, across the loop too
    np.testing.assert_allclose(clock.sleeps, [PERIOD_S] * 3)


def test_realtime_timeout_keeps_the_frame(tmp_path, monkeypatch):
    import drivers.replay

    clock = FakeClock()
    monkeypatch.setattr(drivers.replay, "time", clock)
    write_recording(tmp_path / "r", n=2)
    with open_device(f"replay://{tmp_path / 'r'}?realtime=1") as cam:
        cam.read()
        with pytest.raises(StreamTimeout, match=r"due in 0\.050 s, after the 0\.0[12]\d s"):
            cam.read(timeout_s=0.02)
        # (the base class hands _read the time left of the 0.02 s, by the real clock: less
        # than 0.02 s on a busy machine)
        assert cam.position == 1 and len(clock.sleeps) == 1 and 0 < clock.sleeps[0] <= 0.021
        assert cam.read(timeout_s=1.0).sequence == 1
        assert sum(clock.sleeps) == pytest.approx(PERIOD_S)


def test_realtime_really_waits(tmp_path):
    """One check with the real clock: the second frame is not handed out early."""
    write_recording(tmp_path / "r", n=2)
    with open_device(f"replay://{tmp_path / 'r'}?realtime=1") as cam:
        t0 = time.monotonic()
        cam.read()
        cam.read()
        assert time.monotonic() - t0 >= PERIOD_S * 0.95


def test_empty_recording_ends_at_once(tmp_path):
    with RecordingWriter(tmp_path / "r", camera=CAM):
        pass
    with open_device(f"replay://{tmp_path / 'r'}?loop=1") as cam:
        assert cam.emitter is False
        with pytest.raises(EndOfStream):
            cam.read()


def test_set_emitter_only_to_the_recorded_state(tmp_path):
    write_recording(tmp_path / "r", emitters=[True, False, True])
    with open_device(f"replay://{tmp_path / 'r'}") as cam:
        cam.set_emitter(True)
        assert cam.emitter is True
        with pytest.raises(CaptureError, match="cannot switch its emitter"):
            cam.set_emitter(False)
        cam.read()
        assert cam.emitter is False
        cam.set_emitter(False)
        assert cam.read().emitter is False


def test_not_discoverable_but_described():
    assert not [d for d in list_devices() if d.backend == "replay"]
    assert "replay://PATH" in registered_backends()["replay"].description


@pytest.mark.parametrize(
    ("query", "pattern"),
    [("?speed=2", "unknown parameter"), ("?loop=maybe", r"loop='maybe': expected 0 or 1")],
)
def test_bad_parameters(tmp_path, query, pattern):
    write_recording(tmp_path / "r", n=1)
    with pytest.raises(DeviceNotFound, match=pattern):
        open_device(f"replay://{tmp_path / 'r'}{query}")


def test_missing_path_and_directory(tmp_path):
    with pytest.raises(DeviceNotFound, match="no recording path"):
        open_device("replay://")
    with pytest.raises(DeviceNotFound, match="no recording directory"):
        open_device(f"replay://{tmp_path / 'absent'}")


def test_opener_refuses_other_schemes():
    from drivers.replay import open_replay

    with pytest.raises(DeviceNotFound, match="not a replay"):
        open_replay("sim://astra")


def test_directory_removed_before_open(tmp_path):
    import shutil

    write_recording(tmp_path / "r", n=1)
    cam = open_device(f"replay://{tmp_path / 'r'}")
    shutil.rmtree(tmp_path / "r")
    with pytest.raises(DeviceNotFound, match="has gone"):
        cam.open()


def test_broken_metadata(tmp_path):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "recording.json").write_text('{"format": "slcapture.recording/9"}')
    with pytest.raises(RecordingBroken, match=r"recording\.json: format: unsupported") as info:
        open_device(f"replay://{tmp_path / 'r'}")
    assert isinstance(info.value, FormatError) and isinstance(info.value, StreamError)
    assert info.value.field == "format"


@pytest.mark.parametrize("kind", ["missing", "truncated", "size"])
def test_broken_frames_raise_naming_the_file(tmp_path, kind):
    write_recording(tmp_path / "r", n=3)
    target = tmp_path / "r" / "frames" / "000002_ir.png"
    if kind == "missing":
        target.unlink()
        pattern = r"000002_ir\.png: missing"
    elif kind == "truncated":
        target.write_bytes(target.read_bytes()[:60])
        pattern = r"000002_ir\.png: truncated"
    else:
        write_png16(target, np.zeros((8, 13), np.uint16))
        pattern = r"000002_ir\.png: image is 13x8 but the camera is 12x8"
    with open_device(f"replay://{tmp_path / 'r'}") as cam:
        cam.read()
        cam.read()
        with pytest.raises(RecordingBroken, match=pattern) as info:
            cam.read()
    assert info.value.source.endswith("000002_ir.png")


def test_relative_path(tmp_path, monkeypatch):
    write_recording(tmp_path / "r", n=1)
    monkeypatch.chdir(tmp_path)
    with open_device("replay://r") as cam:
        assert cam.read().sequence == 0


# -- the fixture recordings ---------------------------------------------------------------

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures"
BROKEN = json.loads((FIXTURES / "broken" / "expected.json").read_text())


@pytest.mark.parametrize("name", ["wall", "sphere", "box", "calibration"])
def test_fixture_recordings_play_with_truth(name):
    from drivers.storage import load_calibration

    path = FIXTURES / "recordings" / name
    true_cal = load_calibration(path / "../true_calibration/calibration.json")
    with open_device(f"replay://{path}") as cam:
        assert cam.camera_model == true_cal.camera
        frames = []
        while True:
            try:
                frames.append(cam.read())
            except EndOfStream:
                break
    assert len(frames) == len(cam.recording) >= 1
    for f in frames:
        assert f.ir.shape == true_cal.camera.shape and f.ir.max() <= 1023
        truth = f.extra["sim_truth"]
        assert truth and {"name", "kind", "primitive"} <= set(truth[0])
    if name == "calibration":
        assert [f.emitter for f in frames] == [False, True] * 4
        assert all(f.reference_plane is not None for f in frames)
        assert all(np.count_nonzero(f.depth) > 0.5 * f.depth.size for f in frames[1::2])


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_broken_fixtures_fail_clearly(name):
    uri = f"replay://{FIXTURES / 'broken' / name}"
    with pytest.raises(RecordingBroken) as info:
        with open_device(uri) as cam:
            for _ in range(3):
                cam.read()
    assert BROKEN[name] in str(info.value)
