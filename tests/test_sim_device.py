"""The sim:// backend through the registry, the simulate CLI and the calibration export."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drivers.base import DeviceNotFound
from drivers.registry import list_devices, open_device
from drivers.sim import Simulator, load_scene
from drivers.sim.camera import SCENES_DIR, resolve_scene
from drivers.storage import load_calibration, load_recording
from slcapture.cli import main


def test_list_devices_shows_both_presets():
    uris = {d.uri for d in list_devices() if d.backend == "sim"}
    assert {"sim://astra", "sim://kinect"} <= uris


def test_sim_camera_streams_frames_with_truth_and_emitter_control():
    with open_device("sim://astra?scene=sphere_on_wall&seed=2&fps=15") as cam:
        assert cam.info.model == "Astra" and cam.info.backend == "sim"
        f0, f1 = cam.read(), cam.read()
        assert (f0.sequence, f1.sequence) == (0, 1)
        assert (f0.device_timestamp_s, f1.device_timestamp_s) == (0.0, 1 / 15)
        assert f0.camera == cam.camera_model
        assert f0.extra["sim"]["seed"] == 2 and f0.extra["sim"]["preset"] == "astra"
        names = [t["name"] for t in f0.extra["sim_truth"]]
        assert names == ["wall", "sphere"]
        assert f0.extra["sim_truth"][1]["primitive"]["radius_m"] == pytest.approx(0.105)
        json.dumps(f0.extra)  # recordings keep it: must be JSON
        assert not np.array_equal(f0.ir, f1.ir)  # fresh noise per frame
        assert cam.emitter
        cam.set_emitter(False)
        off = cam.read()
        assert not off.emitter and not cam.emitter
        assert np.percentile(off.ir, 99) < 0.25 * np.percentile(f0.ir, 99)
        assert (off.depth > 0).mean() < 0.05  # no dots, no depth
    assert not cam.is_open


def test_sim_camera_delivers_no_faster_than_fps():
    from drivers.base import StreamTimeout

    with open_device("sim://astra?fps=0.05") as cam:
        first = cam.read(timeout_s=5.0)
        assert first.sequence == 0
        with pytest.raises(StreamTimeout, match="due in"):
            cam.read(timeout_s=0.05)  # the next frame is 20 s after the first


def test_sim_camera_default_scene_and_kinect_preset():
    cam = open_device("sim://kinect")
    cam.open()
    try:
        assert cam.simulator.scene.name == "default_wall"
        assert cam.simulator.preset.name == "kinect"
        assert cam.camera_model.fx == pytest.approx(580, rel=0.01)
    finally:
        cam.close()
    with pytest.raises(DeviceNotFound, match="not open"):
        _ = cam.simulator


@pytest.mark.parametrize(("uri", "words"), [
    ("sim://realsense", "unknown simulated sensor"),
    ("sim://astra?colour=red", "unknown parameter"),
    ("sim://astra?seed=abc", "seed must be an integer"),
    ("sim://astra?fps=0", "fps: expected a value between 0.01 and 1000 frames/s, got 0"),
])
def test_bad_sim_uris(uri, words):
    with pytest.raises(DeviceNotFound, match=words):
        open_device(uri)


def test_missing_scene_fails_on_open(tmp_path):
    cam = open_device(f"sim://astra?scene={tmp_path / 'nope.json'}")
    with pytest.raises(DeviceNotFound, match="not found"):
        cam.open()


def test_sim_camera_rejects_other_schemes():
    from drivers.sim import SimCamera

    with pytest.raises(DeviceNotFound, match="not a sim"):
        SimCamera("replay://x")


def test_scene_names_resolve_to_fixtures():
    assert resolve_scene("box_on_floor") == SCENES_DIR / "box_on_floor.json"
    assert resolve_scene("some/dir/x.json").name == "x.json"


def test_simulator_argument_errors():
    scene = load_scene(SCENES_DIR / "white_wall_1.2m.json")
    with pytest.raises(ValueError, match="unknown sensor preset"):
        Simulator(scene, preset="realsense")
    with pytest.raises(ValueError, match="non-negative integer"):
        Simulator(scene, seed=-1)
    sim = Simulator(scene)
    with pytest.raises(ValueError, match="frame index"):
        sim.render_arrays(-1)
    with pytest.raises(KeyError, match="no object 'ball'"):
        sim.object_mask(0, "ball")


def test_simulate_cli_writes_recording_with_truth_and_true_calibration(simulate, tmp_path, capsys):
    rec, cal_dir = tmp_path / "rec", tmp_path / "cal"
    code = main(["simulate", "white_wall_1.2m", "--out", str(rec), "--frames", "1",
                 "--export-calibration", str(cal_dir), "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 1 and summary["recording"] == str(rec)
    frames, cal, sim = simulate("white_wall_1.2m")
    recording = load_recording(rec)
    assert len(recording) == 1
    frame = recording.load_frame(0)
    # the same scene and seed render the same frame, bit for bit
    np.testing.assert_array_equal(frame.ir, frames[0].ir)
    np.testing.assert_array_equal(frame.depth, frames[0].depth)
    assert frame.extra["sim_truth"] == frames[0].extra["sim_truth"]
    assert frame.reference_plane is not None
    assert recording.camera == sim.camera
    # the exported calibration round-trips through drivers.storage
    loaded = load_calibration(cal_dir / "calibration.json")
    assert loaded.camera == cal.camera and loaded.projector == cal.projector
    np.testing.assert_allclose(loaded.camera_to_projector.rotation,
                               cal.camera_to_projector.rotation, atol=1e-12)
    np.testing.assert_allclose(loaded.camera_to_projector.translation_m,
                               cal.camera_to_projector.translation_m, atol=1e-12)
    np.testing.assert_allclose(loaded.pattern, cal.pattern, atol=float(cal.pattern.max()) / 65535)
    assert loaded.baseline_m == pytest.approx(0.075, abs=0.001)


def test_simulate_cli_errors(tmp_path, capsys):
    assert main(["simulate", "white_wall_1.2m"]) == 2
    assert "nothing to do" in capsys.readouterr().err
    assert main(["simulate", str(tmp_path / "missing.json"), "--out", str(tmp_path / "r")]) == 2
    assert "scene file not found" in capsys.readouterr().err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    assert main(["simulate", "white_wall_1.2m", "--out", str(tmp_path / "full")]) == 2
    assert "not empty" in capsys.readouterr().err
    for bad in (["--seed=-3"], ["--seed", "x"], ["--frames", "0"], ["--frames", "many"]):
        with pytest.raises(SystemExit):
            main(["simulate", "white_wall_1.2m", "--out", "r", *bad])
        assert "expected a" in capsys.readouterr().err


def test_emitter_switch_during_a_render_never_mislabels_a_frame(monkeypatch):
    """A frame is labelled with the emitter state it was rendered in, and a switch made while a
    frame renders applies to the next frame (set_emitter waits for the render)."""
    import threading
    import time

    with open_device("sim://astra?fps=1000") as cam:
        sim = cam.simulator
        real = sim.render_arrays
        started = threading.Event()
        rendered_with: list[bool] = []

        def slow_render(i, emitter=True):
            rendered_with.append(emitter)
            started.set()
            time.sleep(0.2)
            return real(i, emitter=emitter)

        monkeypatch.setattr(sim, "render_arrays", slow_render)
        frames = []
        reader = threading.Thread(target=lambda: frames.append(cam.read(timeout_s=5.0)))
        reader.start()
        assert started.wait(5.0)
        cam.set_emitter(False)  # blocks until the running render has finished
        reader.join(10.0)
        second = cam.read(timeout_s=5.0)
    assert rendered_with == [True, False]
    assert frames[0].emitter is True and second.emitter is False
    # the labels agree with the images: the dots make the emitter-on frame far more contrasted
    # (emitter-off frames are a flat wall under ambient IR and noise)
    assert frames[0].ir.std() > 3 * second.ir.std()
