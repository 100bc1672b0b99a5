"""drivers.recorder.record: any Camera → a recording; replay ∘ record is the identity on frames."""

from __future__ import annotations

import numpy as np
import pytest
from test_replay import CAM, write_recording

from core.camera import CameraModel
from drivers.base import Camera, CaptureError, DeviceInfo, Frame, StreamTimeout
from drivers.recorder import record
from drivers.registry import open_device
from drivers.storage import load_recording


class CountingCamera(Camera):
    """A minimal in-memory device: frame k has IR = k everywhere; fails after ``fail_after``."""

    def __init__(self, fail_after: int | None = None, emitter_switchable: bool = True) -> None:
        super().__init__("test://counting")
        self.fail_after = fail_after
        self.switchable = emitter_switchable
        self._emitter = True
        self._k = 0
        self.closed_count = 0

    @property
    def info(self) -> DeviceInfo:
        return DeviceInfo(uri=self.uri, backend="test", vendor="T", model="Counter", serial="42")

    @property
    def camera_model(self) -> CameraModel:
        return CAM

    @property
    def emitter(self) -> bool:
        return self._emitter

    def set_emitter(self, on: bool) -> None:
        if not self.switchable:
            raise CaptureError("this device has a fixed emitter")
        self._emitter = bool(on)

    def _open(self) -> None:
        pass

    def _start(self) -> None:
        self._k = 0

    def _read(self, timeout_s: float) -> Frame:
        if self.fail_after is not None and self._k >= self.fail_after:
            raise StreamTimeout(f"{self.uri}: no frame within {timeout_s} s")
        k = self._k
        self._k += 1
        return self._stamp(
            ir=np.full(CAM.shape, k, np.uint16), depth=np.full(CAM.shape, 1000 + k, np.uint16),
            depth_unit_m=0.0005, device_timestamp_s=k * 0.1, emitter=self._emitter, camera=CAM,
            extra={"k": k},
        )

    def _stop(self) -> None:
        pass

    def _close(self) -> None:
        self.closed_count += 1


def test_records_any_camera(tmp_path):
    cam = CountingCamera()
    seen = []
    out = record(cam, tmp_path / "r", 4, progress=lambda d, t: seen.append((d, t)), emitter=False)
    assert out == tmp_path / "r"
    assert seen == [(1, 4), (2, 4), (3, 4), (4, 4)]
    assert not cam.is_open and cam.closed_count == 1  # opened and closed by record()
    rec = load_recording(out)
    assert len(rec) == 4 and rec.depth_unit_m == 0.0005 and rec.camera == CAM
    assert rec.device == {"vendor": "T", "model": "Counter", "serial": "42", "backend": "test",
                          "uri": "test://counting"}
    for i in range(4):
        f = rec.load_frame(i)
        assert np.all(f.ir == i) and np.all(f.depth == 1000 + i)
        assert f.emitter is False and f.extra == {"k": i}
        assert f.device_timestamp_s == pytest.approx(i * 0.1)


def test_streaming_camera_is_left_streaming(tmp_path):
    cam = CountingCamera()
    cam.open()
    cam.start()
    cam.read()
    record(cam, tmp_path / "r", 2)
    assert cam.is_streaming
    assert [int(load_recording(tmp_path / "r").load_frame(i).ir[0, 0]) for i in (0, 1)] == [1, 2]
    cam.close()


def test_open_camera_is_left_open_and_stopped(tmp_path):
    cam = CountingCamera()
    cam.open()
    record(cam, tmp_path / "r", 1)
    assert cam.is_open and not cam.is_streaming and cam.closed_count == 0
    cam.close()


def test_timeout_leaves_the_frames_written(tmp_path):
    cam = CountingCamera(fail_after=2)
    with pytest.raises(StreamTimeout):
        record(cam, tmp_path / "r", 5)
    assert len(load_recording(tmp_path / "r")) == 2
    assert not cam.is_open


def test_emitter_refused_by_device(tmp_path):
    cam = CountingCamera(emitter_switchable=False)
    with pytest.raises(CaptureError, match="fixed emitter"):
        record(cam, tmp_path / "r", 1, emitter=False)
    assert not cam.is_open


def test_replay_round_trip_and_early_end(tmp_path, caplog):
    frames = write_recording(tmp_path / "src", n=3)
    cam = open_device(f"replay://{tmp_path / 'src'}")
    record(cam, tmp_path / "copy", 5)
    assert "ended after 3 of 5 frames" in caplog.text
    rec = load_recording(tmp_path / "copy")
    assert len(rec) == 3
    for i, f in enumerate(frames):
        g = rec.load_frame(i)
        np.testing.assert_array_equal(g.ir, f.ir)
        assert (g.depth is None) == (f.depth is None)
        assert g.extra == f.extra and g.device_timestamp_s == f.device_timestamp_s
    assert rec.frames[0].reference_plane is not None


@pytest.mark.parametrize(("kwargs", "pattern"), [
    ({"frames": 0}, "positive integer"), ({"frames": True}, "positive integer"),
    ({"frames": 1, "timeout_s": 0.0}, "timeout_s must be positive"),
])
def test_argument_checks(tmp_path, kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        record(CountingCamera(), tmp_path / "r", **kwargs)


def test_existing_recording_refused_then_overwritten(tmp_path):
    record(CountingCamera(), tmp_path / "r", 2)
    with pytest.raises(FileExistsError):
        record(CountingCamera(), tmp_path / "r", 1)
    record(CountingCamera(), tmp_path / "r", 1, overwrite=True)
    assert len(load_recording(tmp_path / "r")) == 1
