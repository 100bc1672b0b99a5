"""drivers.storage: PNG16, atomic writes, recordings and calibrations on disk."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from core.camera import CameraModel, Distortion
from core.formats import FormatError
from core.primitives import Plane
from core.sensor import Calibration, Projector
from core.transforms import RigidTransform
from drivers import storage
from drivers.base import Frame
from drivers.storage import (
    RecordingWriter,
    atomic_write_bytes,
    atomic_write_text,
    load_calibration,
    load_recording,
    read_json,
    read_png16,
    save_calibration,
    write_png16,
    write_recording_meta,
)

CAM = CameraModel(16, 12, 14.0, 14.0, 7.5, 5.5, Distortion("brown", (0.01, 0.0, 0.0, 0.0)))


def make_frame(i: int, *, ir=True, depth=True, camera=CAM, unit=0.001, extra=None,
               plane=None) -> Frame:
    rng = np.random.default_rng(i)
    h, w = camera.shape
    return Frame(
        ir=rng.integers(0, 1024, (h, w), dtype=np.uint16) if ir else None,
        depth=rng.integers(0, 4000, (h, w), dtype=np.uint16) if depth else None,
        depth_unit_m=unit, device_timestamp_s=0.5 + i / 30.0, host_monotonic_ns=0, sequence=i,
        emitter=ir, camera=camera, reference_plane=plane,
        extra=extra if extra is not None else {"sim_truth": [{"name": "wall", "i": i}]},
    )


# -- PNG16 and atomic writes ----------------------------------------------------------------


@settings(max_examples=15, deadline=None)
@given(arrays(np.uint16, st.tuples(st.integers(1, 9), st.integers(1, 9))))
def test_png16_round_trip(tmp_path_factory, img):
    path = tmp_path_factory.mktemp("png") / "a.png"
    write_png16(path, img)
    out = read_png16(path, shape=img.shape)
    assert out.dtype == np.uint16
    np.testing.assert_array_equal(out, img)


def test_png16_missing(tmp_path):
    with pytest.raises(FormatError, match=r"nope\.png: missing"):
        read_png16(tmp_path / "nope.png")


def test_png16_directory(tmp_path):
    with pytest.raises(FormatError, match="cannot be read"):
        read_png16(tmp_path)


def test_png16_not_png(tmp_path):
    (tmp_path / "x.png").write_bytes(b"hello world")
    with pytest.raises(FormatError, match=r"x\.png: not a PNG"):
        read_png16(tmp_path / "x.png")


def test_png16_truncated(tmp_path):
    write_png16(tmp_path / "a.png", np.arange(400, dtype=np.uint16).reshape(20, 20))
    data = (tmp_path / "a.png").read_bytes()
    (tmp_path / "a.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match=r"a\.png: truncated PNG"):
        read_png16(tmp_path / "a.png")


def test_png16_corrupt(tmp_path):
    write_png16(tmp_path / "a.png", np.arange(400, dtype=np.uint16).reshape(20, 20))
    data = bytearray((tmp_path / "a.png").read_bytes())
    data[8:40] = b"\x00" * 32  # destroy the IHDR chunk, keep signature and IEND
    (tmp_path / "a.png").write_bytes(bytes(data))
    with pytest.raises(FormatError, match=r"a\.png: corrupt PNG"):
        read_png16(tmp_path / "a.png")


def test_png16_wrong_dtype_and_channels(tmp_path):
    cv2.imwrite(str(tmp_path / "u8.png"), np.zeros((4, 4), np.uint8))
    with pytest.raises(FormatError, match=r"u8\.png: expected a 16-bit single-channel PNG, got u"):
        read_png16(tmp_path / "u8.png")
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((4, 4, 3), np.uint16))
    with pytest.raises(FormatError, match=r"got uint16 with 3 channel"):
        read_png16(tmp_path / "rgb.png")


def test_png16_wrong_size(tmp_path):
    write_png16(tmp_path / "a.png", np.zeros((3, 5), np.uint16))
    with pytest.raises(FormatError, match=r"a\.png: image is 5x3 but the camera is 4x3"):
        read_png16(tmp_path / "a.png", shape=(3, 4))


def test_write_png16_refuses_other_dtypes(tmp_path):
    with pytest.raises(ValueError, match="2-D uint16"):
        write_png16(tmp_path / "a.png", np.zeros((3, 3), np.float32))
    with pytest.raises(ValueError, match="2-D uint16"):
        write_png16(tmp_path / "a.png", np.zeros((3, 3, 3), np.uint16))
    assert not (tmp_path / "a.png").exists()


def test_write_png16_encoder_failure(tmp_path, monkeypatch):
    monkeypatch.setattr(storage.cv2, "imencode", lambda *a: (False, None))
    with pytest.raises(OSError, match="could not encode"):
        write_png16(tmp_path / "a.png", np.zeros((3, 3), np.uint16))


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "sub" / "f.txt"
    atomic_write_text(p, "one")
    atomic_write_text(p, "two")
    assert p.read_text() == "two"
    assert sorted(os.listdir(p.parent)) == ["f.txt"]


def test_atomic_write_gives_the_usual_file_mode(tmp_path):
    mask = os.umask(0o022)
    os.umask(mask)
    p = atomic_write_bytes(tmp_path / "f.bin", b"x")
    assert (p.stat().st_mode & 0o777) == 0o666 & ~mask


def test_atomic_write_failure_keeps_old_file(tmp_path, monkeypatch):
    p = tmp_path / "f.bin"
    atomic_write_bytes(p, b"old")

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(storage.os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_bytes(p, b"new")
    assert p.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["f.bin"]


def test_read_json_errors(tmp_path):
    with pytest.raises(FormatError, match=r"x\.json: missing"):
        read_json(tmp_path / "x.json")
    (tmp_path / "x.json").write_text('{"a": 1,,}')
    with pytest.raises(FormatError, match=r"x\.json: not valid JSON \(line 1, column 9"):
        read_json(tmp_path / "x.json")
    (tmp_path / "b.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(FormatError, match=r"b\.json: cannot be read"):
        read_json(tmp_path / "b.json")


# -- recordings -----------------------------------------------------------------------------


def test_recording_round_trip(tmp_path):
    out = tmp_path / "rec"
    plane = Plane([0.0, 0.1, 1.0], 1.2)
    frames = [make_frame(0, plane=plane), make_frame(1), make_frame(2, depth=False)]
    with RecordingWriter(out, device={"vendor": "Sim", "model": "astra", "serial": "7"},
                         camera=CAM, depth_unit_m=0.001, extra={"scene": "wall.json"}) as w:
        for f in frames:
            w.add(f)
        assert len(w) == 3
    assert w.closed
    rec = load_recording(out)
    assert len(rec) == 3 and rec.camera == CAM and rec.depth_unit_m == 0.001
    assert rec.device == {"vendor": "Sim", "model": "astra", "serial": "7"}
    assert rec.meta.extra == {"scene": "wall.json"}
    assert rec.frames[0].ir == "frames/000000_ir.png"
    assert rec.frames[2].depth is None
    assert rec.duration_s == pytest.approx(2 / 30.0)
    for i, f in enumerate(frames):
        g = rec.load_frame(i)
        np.testing.assert_array_equal(g.ir, f.ir)
        if f.depth is None:
            assert g.depth is None
        else:
            np.testing.assert_array_equal(g.depth, f.depth)
        assert g.device_timestamp_s == f.device_timestamp_s
        assert g.emitter == f.emitter and g.sequence == i and g.camera == CAM
        assert g.extra == f.extra
    g0 = rec.load_frame(0)
    np.testing.assert_allclose(g0.reference_plane.normal, plane.normal)
    assert rec.load_frame(1).reference_plane is None
    assert rec.load_frame(-1).sequence == 2
    # the path of recording.json itself is accepted too
    assert len(load_recording(out / "recording.json")) == 3


def test_load_frame_out_of_range(tmp_path):
    with RecordingWriter(tmp_path / "r", camera=CAM) as w:
        w.add(make_frame(0))
    with pytest.raises(IndexError, match="frame 1 out of range"):
        load_recording(tmp_path / "r").load_frame(1)


def test_writer_defaults_from_first_frame_and_ir_only(tmp_path):
    with RecordingWriter(tmp_path / "r") as w:
        w.add(make_frame(0, depth=False))
        w.add(make_frame(1))
        with pytest.raises(ValueError, match="differs"):
            w.add(make_frame(2, unit=0.5))
    rec = load_recording(tmp_path / "r")
    assert rec.camera == CAM and rec.depth_unit_m == 0.001
    assert rec.frames[0].depth is None and rec.load_frame(0).depth is None


def test_writer_without_camera_or_frames_writes_nothing(tmp_path):
    w = RecordingWriter(tmp_path / "r")
    assert w.close() is None
    assert not (tmp_path / "r" / "recording.json").exists()
    with pytest.raises(ValueError, match="no camera"):
        w.meta()


def test_writer_zero_frames_with_camera(tmp_path):
    with RecordingWriter(tmp_path / "r", camera=CAM):
        pass
    assert len(load_recording(tmp_path / "r")) == 0


def test_writer_refuses_non_empty_directory_unless_overwrite(tmp_path):
    with RecordingWriter(tmp_path / "r", camera=CAM) as w:
        w.add(make_frame(0))
        w.add(make_frame(1))
    with pytest.raises(FileExistsError, match="not empty"):
        RecordingWriter(tmp_path / "r", camera=CAM)
    (tmp_path / "r" / "notes.txt").write_text("mine")
    with RecordingWriter(tmp_path / "r", camera=CAM, overwrite=True) as w:
        w.add(make_frame(5))
    rec = load_recording(tmp_path / "r")
    assert len(rec) == 1
    assert sorted(os.listdir(tmp_path / "r" / "frames")) == ["000000_depth.png", "000000_ir.png"]
    assert (tmp_path / "r" / "notes.txt").read_text() == "mine"


def test_writer_refuses_a_file(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(FileExistsError, match="not a directory"):
        RecordingWriter(tmp_path / "f")


def test_writer_argument_and_frame_checks(tmp_path):
    with pytest.raises(ValueError, match="depth_unit_m must be positive"):
        RecordingWriter(tmp_path / "a", depth_unit_m=0.0)
    w = RecordingWriter(tmp_path / "b", camera=CAM, depth_unit_m=0.001)
    other = CameraModel(8, 6, 7.0, 7.0, 3.5, 2.5)
    with pytest.raises(ValueError, match=r"frame ir is 8x6 but the recording's camera is 16x12"):
        w.add(make_frame(0, camera=other))
    with pytest.raises(ValueError, match=r"depth unit 0\.0001 m differs"):
        w.add(make_frame(0, unit=0.0001))
    with pytest.raises(ValueError, match="not JSON-serialisable"):
        w.add(make_frame(0, extra={"x": object()}))
    assert len(w) == 0
    w.close()
    with pytest.raises(ValueError, match=r"add\(\) after close\(\)"):
        w.add(make_frame(0))
    assert w.close() == tmp_path / "b" / "recording.json"


def test_writer_failing_midway_leaves_readable_recording(tmp_path, monkeypatch):
    real = storage.write_png16
    calls = {"n": 0}

    def flaky(path, arr, compression=3):
        calls["n"] += 1
        if calls["n"] == 4:  # the depth image of the second frame
            raise OSError("disk full")
        return real(path, arr, compression)

    monkeypatch.setattr(storage, "write_png16", flaky)
    writer = RecordingWriter(tmp_path / "r", camera=CAM)
    with pytest.raises(OSError, match="disk full"), writer as w:
        for i in range(3):
            w.add(make_frame(i))
    rec = load_recording(tmp_path / "r")
    assert len(rec) == 1
    np.testing.assert_array_equal(rec.load_frame(0).ir, make_frame(0).ir)


def test_flush_writes_a_readable_recording_midway(tmp_path):
    w = RecordingWriter(tmp_path / "r", camera=CAM)
    w.add(make_frame(0))
    assert w.flush() == tmp_path / "r" / "recording.json"
    w.add(make_frame(1))
    assert len(load_recording(tmp_path / "r")) == 1  # as of the flush
    w.close()
    assert len(load_recording(tmp_path / "r")) == 2
    with pytest.raises(ValueError, match=r"flush\(\) after close\(\)"):
        w.flush()
    with pytest.raises(ValueError, match="no camera"):
        RecordingWriter(tmp_path / "empty").flush()


def test_write_recording_meta_adds_a_plane(tmp_path):
    import dataclasses

    with RecordingWriter(tmp_path / "r", camera=CAM) as w:
        w.add(make_frame(0))
    rec = load_recording(tmp_path / "r")
    frames = (dataclasses.replace(rec.frames[0], reference_plane=Plane([0, 0, 1], 0.9)),)
    write_recording_meta(tmp_path / "r", dataclasses.replace(rec.meta, frames=frames))
    again = load_recording(tmp_path / "r")
    assert again.frames[0].reference_plane.distance_m == 0.9
    assert again.frames[0].extra == rec.frames[0].extra


def test_unknown_keys_survive_load_and_rewrite(tmp_path):
    with RecordingWriter(tmp_path / "r", camera=CAM) as w:
        w.add(make_frame(0))
    p = tmp_path / "r" / "recording.json"
    d = json.loads(p.read_text())
    d["future_top"] = {"x": [1, 2]}
    d["frames"][0]["future_frame"] = "y"
    p.write_text(json.dumps(d))
    rec = load_recording(tmp_path / "r")
    write_recording_meta(tmp_path / "r", rec.meta)
    d2 = json.loads(p.read_text())
    assert d2["future_top"] == {"x": [1, 2]} and d2["frames"][0]["future_frame"] == "y"
    assert rec.load_frame(0).extra["future_frame"] == "y"


def test_load_recording_errors(tmp_path):
    with pytest.raises(FormatError, match="no such directory"):
        load_recording(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FormatError, match=r"recording\.json: missing \(is .* a recording\?\)"):
        load_recording(tmp_path / "empty")


@pytest.mark.parametrize("kind", ["missing", "truncated", "size"])
def test_broken_frame_files_name_the_file(tmp_path, kind):
    with RecordingWriter(tmp_path / "r", camera=CAM) as w:
        w.add(make_frame(0))
        w.add(make_frame(1))
    target = tmp_path / "r" / "frames" / "000001_depth.png"
    if kind == "missing":
        target.unlink()
        pattern = r"000001_depth\.png: missing"
    elif kind == "truncated":
        target.write_bytes(target.read_bytes()[:100])
        pattern = r"000001_depth\.png: truncated PNG"
    else:
        write_png16(target, np.zeros((5, 5), np.uint16))
        pattern = r"000001_depth\.png: image is 5x5 but the camera is 16x12"
    rec = load_recording(tmp_path / "r")  # metadata is fine; frames are checked when loaded
    rec.load_frame(0)
    with pytest.raises(FormatError, match=pattern):
        rec.load_frame(1)


# -- calibrations ---------------------------------------------------------------------------


def make_calibration(pattern: np.ndarray) -> Calibration:
    proj = Projector(pattern.shape[1], pattern.shape[0], 30.0, 10.0, 7.0)
    return Calibration(CAM, proj, RigidTransform.from_rotvec([0.0, 0.01, 0.0], [0.075, 0, 0]),
                       pattern, quality={"rms": 0.5}, extra={"made_by": "test"})


@settings(max_examples=10, deadline=None)
@given(st.floats(1e-3, 1e3), st.integers(0, 2**31 - 1))
def test_calibration_round_trip_within_quantisation(tmp_path_factory, peak, seed):
    pattern = (np.random.default_rng(seed).random((14, 21)) * peak).astype(np.float32)
    cal = make_calibration(pattern)
    d = tmp_path_factory.mktemp("cal")
    path = save_calibration(cal, d)
    assert path == d / "calibration.json"
    back = load_calibration(path)
    step = float(pattern.max()) / 65535.0
    # half a quantisation step, plus the float32 rounding of the loaded value
    tol = 0.5 * step + float(np.finfo(np.float32).eps) * float(pattern.max())
    assert np.max(np.abs(back.pattern.astype(np.float64) - pattern)) <= tol
    assert back.pattern.dtype == np.float32
    assert back.camera == cal.camera and back.projector == cal.projector
    np.testing.assert_allclose(back.camera_to_projector.translation_m, [0.075, 0, 0])
    assert back.quality == {"rms": 0.5} and back.extra == {"made_by": "test"}
    # the PNG uses the full range
    assert read_png16(d / "pattern.png").max() == 65535
    assert load_calibration(d).projector == cal.projector  # a directory works as well


def test_calibration_zero_pattern_refused_and_default_scale(tmp_path):
    # an all-zero (or constant) pattern has no dots: refining against it measures nothing
    save_calibration(make_calibration(np.zeros((4, 5), np.float32)), tmp_path)
    with pytest.raises(FormatError, match=r"calibration\.json: pattern: the pattern image has "
                                          r"no dots \(every pixel is 0\)"):
        load_calibration(tmp_path)
    # a hand-made calibration without pattern_scale reads the PNG as value / 65535
    d = json.loads((tmp_path / "calibration.json").read_text())
    del d["pattern_scale"]
    (tmp_path / "calibration.json").write_text(json.dumps(d))
    png = np.full((4, 5), 65535, np.uint16)
    png[0, 0] = 0
    write_png16(tmp_path / "pattern.png", png)
    np.testing.assert_allclose(load_calibration(tmp_path).pattern, png / 65535.0, rtol=1e-6)


def test_save_calibration_refuses_negative_or_nan_pattern(tmp_path):
    for bad in (-1.0, np.nan):
        pattern = np.ones((4, 5), np.float32)
        pattern[1, 1] = bad
        with pytest.raises(ValueError, match="finite and non-negative"):
            save_calibration(make_calibration(pattern), tmp_path)
    assert not (tmp_path / "calibration.json").exists()


def test_load_calibration_errors(tmp_path):
    save_calibration(make_calibration(np.ones((4, 5), np.float32)), tmp_path)
    (tmp_path / "pattern.png").unlink()
    with pytest.raises(FormatError, match=r"pattern\.png: missing"):
        load_calibration(tmp_path / "calibration.json")
    write_png16(tmp_path / "pattern.png", np.ones((4, 6), np.uint16))
    with pytest.raises(FormatError, match=r"calibration\.json: pattern: the pattern image is 6x4"):
        load_calibration(tmp_path / "calibration.json")
    with pytest.raises(FormatError, match=r"nowhere: missing"):
        load_calibration(tmp_path / "nowhere")
