"""``slcapture calibrate`` and ``calibrate-camera`` on small synthetic recordings (round trips)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from test_calib_intrinsics import BOARD, random_poses, render_board
from test_calib_synth import shot, true_calibration, walls

from core.camera import CameraModel, Distortion
from drivers.base import Frame
from drivers.storage import RecordingWriter, load_calibration
from slcapture.cli import main


def _frame(ir, depth_m, camera, emitter, plane, seq):
    depth = None
    if depth_m is not None:
        depth = np.clip(np.rint(depth_m * 1000), 0, 65535).astype(np.uint16)
    return Frame(
        ir=ir,
        depth=depth,
        depth_unit_m=0.001,
        device_timestamp_s=seq / 30,
        host_monotonic_ns=time.monotonic_ns(),
        sequence=seq,
        emitter=emitter,
        camera=camera,
        reference_plane=plane,
    )


@pytest.fixture(scope="module")
def dot_recording(tmp_path_factory):
    """Six emitter-on shots of known planes (with depth), one frame without a plane."""
    truth = true_calibration(seed=4, scale=0.5)
    rng = np.random.default_rng(8)
    path = tmp_path_factory.mktemp("rec") / "dots"
    rays = truth.camera.ray_image()
    with RecordingWriter(path, device={"vendor": "test"}, camera=truth.camera) as w:
        for i, p in enumerate(walls(6, 0.7, 1.7, seed=6)):
            t, _ = p.intersect(np.zeros(3), rays)
            w.add(_frame(shot(truth, p, rng), t * rays[..., 2], truth.camera, True, p, i))
        w.add(_frame(shot(truth, walls(1, 1.0, 1.0)[0], rng), None, truth.camera, True, None, 6))
    return truth, path


def test_calibrate_writes_calibration(dot_recording, tmp_path, capsys):
    truth, rec = dot_recording
    out = tmp_path / "cal"
    code = main(["calibrate", str(rec), "--out", str(out), "--json", "--no-progress"])
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    cal = load_calibration(out / "calibration.json")
    assert (out / "pattern.png").exists()
    assert np.linalg.norm(cal.projector_center_c - truth.projector_center_c) < 1e-3
    assert cal.quality["images_used"] == 6
    assert cal.quality["frames"] == [0, 1, 2, 3, 4, 5]
    assert cal.quality["plane_source"] == ["reference_plane"]
    assert len(cal.quality["walls"]) == 6
    assert printed["quality"]["images_used"] == 6
    assert cal.pattern.shape == (cal.projector.height, cal.projector.width)


def test_calibrate_frame_selection_and_errors(dot_recording, tmp_path, capsys):
    _, rec = dot_recording
    out = str(tmp_path / "c")
    assert main(["calibrate", str(rec), "--out", out, "--frames", "0", "--no-progress"]) == 2
    assert "at least 2 planes" in capsys.readouterr().err
    assert main(["calibrate", str(rec), "--out", out, "--frames", "0-99"]) == 2
    assert "outside the recording" in capsys.readouterr().err
    assert main(["calibrate", str(rec), "--out", out, "--frames", "1,x"]) == 2
    assert "expected positions" in capsys.readouterr().err
    assert main(["calibrate", str(rec), "--out", out, "--checkerboard", "8x6"]) == 2
    assert "go together" in capsys.readouterr().err
    assert (
        main(["calibrate", str(rec), "--out", out, "--checkerboard", "8by6", "--square-m", "0.04"])
        == 2
    )
    assert "COLSxROWS" in capsys.readouterr().err
    # with a checkerboard the dot frames need emitter-off frames before them: none here
    assert (
        main(
            [
                "calibrate",
                str(rec),
                "--out",
                out,
                "--checkerboard",
                "8x6",
                "--square-m",
                "0.04",
                "--no-progress",
            ]
        )
        == 2
    )
    assert "checkerboard" in capsys.readouterr().err
    assert main(["calibrate", str(rec), "--out", out, "--alternation", "-1"]) == 2
    assert "--alternation" in capsys.readouterr().err


@pytest.fixture(scope="module")
def board_recording(tmp_path_factory):
    truth = CameraModel(
        320, 240, 290.0, 291.0, 158.4, 121.9, Distortion("brown", (-0.1, 0.04, 0.0, 0.0))
    )
    rng = np.random.default_rng(21)
    path = tmp_path_factory.mktemp("rec") / "boards"
    nominal = CameraModel(320, 240, 285.0, 285.0, 159.5, 119.5)
    with RecordingWriter(path, camera=nominal) as w:
        for i, pose in enumerate(random_poses(rng, 10)):
            w.add(_frame(render_board(truth, pose, BOARD, rng), None, nominal, False, None, i))
        w.add(_frame(np.zeros((240, 320), np.uint16), None, nominal, True, None, 10))
    return truth, path


def test_calibrate_camera_round_trip(board_recording, tmp_path, capsys):
    truth, rec = board_recording
    out = tmp_path / "camera.json"
    code = main(
        [
            "calibrate-camera",
            str(rec),
            "--checkerboard",
            "8x6",
            "--square-m",
            "0.04",
            "--model",
            "brown",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    assert "reprojection RMS" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["format"] == "slcapture.camera/1" and doc["model"] == "brown"
    assert abs(doc["camera"]["fx"] / truth.fx - 1) < 0.005
    assert abs(doc["camera"]["cx"] - truth.cx) < 1.0
    assert doc["rms_px"] < 0.3 and len(doc["per_image_rms_px"]) == len(doc["frames"]) >= 8
    from slcapture.cli.cmd_calibrate import load_camera_file

    cam = load_camera_file(out)
    assert cam.distortion.model == "brown" and cam.fx == doc["camera"]["fx"]


def test_calibrate_camera_errors(board_recording, dot_recording, tmp_path, capsys):
    _, rec = board_recording
    out = str(tmp_path / "c.json")
    assert (
        main(
            [
                "calibrate-camera",
                str(rec),
                "--checkerboard",
                "11x9",
                "--square-m",
                "0.04",
                "--out",
                out,
            ]
        )
        == 2
    )
    assert "at least 3 views" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "other"}))
    _, dots = dot_recording
    assert main(["calibrate", str(dots), "--out", str(tmp_path / "x"), "--camera", str(bad)]) == 2
    assert "slcapture.camera/1" in capsys.readouterr().err
    small = tmp_path / "small.json"
    small.write_text(
        json.dumps(
            {
                "format": "slcapture.camera/1",
                "camera": CameraModel(64, 48, 50, 50, 31.5, 23.5).to_dict(),
            }
        )
    )
    assert main(["calibrate", str(dots), "--out", str(tmp_path / "x"), "--camera", str(small)]) == 2
    assert "--camera is 64x48" in capsys.readouterr().err
    nocam = tmp_path / "nocam.json"
    nocam.write_text(json.dumps({"format": "slcapture.camera/1"}))
    assert main(["calibrate", str(dots), "--out", str(tmp_path / "x"), "--camera", str(nocam)]) == 2
    assert "'camera'" in capsys.readouterr().err


def test_calibrate_argument_errors(dot_recording, tmp_path):
    _, rec = dot_recording
    for bad in (
        ["--square-m", "-1", "--checkerboard", "8x6"],
        ["--free", "roll"],
        ["--pattern-scale", "x"],
    ):
        with pytest.raises(SystemExit):
            main(["calibrate", str(rec), "--out", str(tmp_path / "o"), *bad])


def test_calibrate_with_camera_file(dot_recording, tmp_path):
    truth, rec = dot_recording
    cam_file = tmp_path / "camera.json"
    cam_file.write_text(
        json.dumps({"format": "slcapture.camera/1", "camera": truth.camera.to_dict()})
    )
    out = tmp_path / "cal"
    assert (
        main(
            [
                "calibrate",
                str(rec),
                "--out",
                str(out),
                "--camera",
                str(cam_file),
                "--frames",
                "0,2,5",
                "--no-wall-quality",
                "--no-progress",
            ]
        )
        == 0
    )
    cal = load_calibration(out)
    assert cal.quality["camera_file"] == str(cam_file)
    assert cal.quality["frames"] == [0, 2, 5] and "walls" not in cal.quality
    assert cal.camera == truth.camera


@pytest.mark.parametrize("fmt", ["opencv", "ros"])
def test_calibrate_camera_writes_opencv_and_ros(board_recording, tmp_path, capsys, fmt):
    from drivers.camera_files import load_camera_file

    _, rec = board_recording
    args = ["calibrate-camera", str(rec), "--checkerboard", "8x6", "--square-m", "0.04",
            "--model", "brown"]
    assert main([*args, "--out", str(tmp_path / "c.json"), "--json"]) == 0
    want = json.loads(capsys.readouterr().out)["camera"]
    out = tmp_path / "c.yaml"
    assert main([*args, "--out", str(out), "--format", fmt]) == 0
    capsys.readouterr()
    head = out.read_text()
    assert head.startswith("%YAML") if fmt == "opencv" else head.startswith("image_width: 320")
    cam = load_camera_file(out)
    assert cam.to_dict()["distortion"]["model"] == "brown"
    assert cam.fx == want["fx"] and cam.cy == want["cy"]
    assert cam.distortion.coeffs[:4] == tuple(want["distortion"]["coeffs"][:4])
    assert main([*args, "--out", str(tmp_path / "c.json"), "--format", fmt]) == 2
    assert "ending in .yaml or .yml" in capsys.readouterr().err
