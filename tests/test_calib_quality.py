"""Sensitivity analysis (second seed): perturbed board planes, re-calibration, table and plot."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from test_calib_cli import dot_recording  # noqa: F401  (module fixture, reused)
from test_calib_synth import true_calibration

from core.intrinsics import Checkerboard
from core.metrics import plane_errors
from core.primitives import Plane
from core.quality import perturbed_plane, sensitivity_analysis, summarize_sensitivity, virtual_board
from core.transforms import rotvec_to_matrix
from slcapture.cli import main
from slcapture.cli.cmd_sensitivity import plot_sensitivity

BOARD = Checkerboard(8, 6, 0.05)


def test_virtual_board_lies_on_the_plane():
    cam = true_calibration(seed=0, scale=0.5).camera
    plane = Plane(rotvec_to_matrix(np.radians([10.0, -20.0, 0.0])) @ [0, 0, 1.0], 1.1)
    pose, corners = virtual_board(cam, plane, BOARD)
    pts = pose.apply(BOARD.object_points())
    assert np.allclose(plane.signed_distance(pts), 0.0, atol=1e-12)
    assert corners.shape == (BOARD.n_corners, 2)
    with pytest.raises(ValueError, match="optical axis"):
        virtual_board(cam, Plane([1.0, 0, 0], 0.5), BOARD)


def test_perturbed_plane_error_grows_with_noise():
    cam = true_calibration(seed=0, scale=1.0).camera
    plane = Plane(rotvec_to_matrix(np.radians([5.0, 12.0, 0.0])) @ [0, 0, 1.0], 1.0)
    rng = np.random.default_rng(0)
    exact = perturbed_plane(cam, plane, BOARD, 0.0, rng)
    e0 = plane_errors(exact, plane)
    assert e0.angle_deg < 1e-6 and e0.distance_m < 1e-9
    means = []
    for noise in (0.1, 1.0):
        errs = [
            plane_errors(perturbed_plane(cam, plane, BOARD, noise, rng), plane).angle_deg
            for _ in range(20)
        ]
        means.append(np.mean(errs))
    assert 0 < means[0] < means[1]
    with pytest.raises(ValueError, match="noise"):
        perturbed_plane(cam, plane, BOARD, -1.0, rng)


def test_sensitivity_analysis_rows(dot_recording):  # noqa: F811
    from drivers.storage import load_recording
    from slcapture.cli.cmd_calibrate import gather_shots

    truth, rec_path = dot_recording
    rec = load_recording(rec_path)
    shots, sources = gather_shots(rec, [0, 2, 5], truth.camera)
    depths = [s.depth_m for s in sources]
    calls = []
    rows = sensitivity_analysis(
        truth,
        shots,
        depths,
        BOARD,
        noise_levels_px=(0.5,),
        trials=2,
        n_eval=2,
        progress=lambda *a: calls.append(a),
    )
    assert [(r.noise_px, r.trial) for r in rows] == [(0.0, 0), (0.5, 0), (0.5, 1)]
    assert rows[0].input_angle_deg == 0.0 and rows[1].input_angle_deg > 0
    assert len(calls) == 3
    summary = summarize_sensitivity(rows)
    assert [s["noise_px"] for s in summary] == [0.0, 0.5]
    assert summary[0]["center_rms_shift_mm"] == [0.0, 0.0, 0.0]
    assert summary[1]["trials"] == 2 and all(v >= 0 for v in summary[1]["center_std_mm"])
    img = plot_sensitivity(summary)
    assert img.shape == (400, 1200, 3) and img.dtype == np.uint8 and img.min() < 255
    with pytest.raises(ValueError, match="trials"):
        sensitivity_analysis(truth, shots, depths, BOARD, trials=0)
    with pytest.raises(ValueError, match="at least 2"):
        sensitivity_analysis(truth, shots[:1], depths[:1], BOARD)
    with pytest.raises(ValueError, match="depth images"):
        sensitivity_analysis(truth, shots, depths[:2], BOARD)
    with pytest.raises(ValueError, match="noise levels"):
        sensitivity_analysis(truth, shots, depths, BOARD, noise_levels_px=(-1.0,))
    with pytest.raises(ValueError, match="needs depth"):
        sensitivity_analysis(truth, shots, [None] * 3, BOARD)


def test_sensitivity_cli(dot_recording, tmp_path, capsys):  # noqa: F811
    _, rec = dot_recording
    cal_dir = tmp_path / "cal"
    assert (
        main(["calibrate", str(rec), "--out", str(cal_dir), "--no-progress", "--no-wall-quality"])
        == 0
    )
    capsys.readouterr()
    plot = tmp_path / "s.png"
    code = main(
        [
            "sensitivity",
            str(cal_dir),
            str(rec),
            "--noise",
            "0.2",
            "--trials",
            "1",
            "--frames",
            "0,3,5",
            "--eval",
            "2",
            "--plot",
            str(plot),
            "--json",
            "--no-progress",
        ]
    )
    assert code == 0
    doc = json.loads(capsys.readouterr().out)
    assert [s["noise_px"] for s in doc["summary"]] == [0.0, 0.2]
    assert cv2.imread(str(plot)).shape == (400, 1200, 3)
    assert main(["sensitivity", str(cal_dir), str(rec), "--frames", "0", "--no-progress"]) == 2
    assert "at least 2" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["sensitivity", str(cal_dir), str(rec), "--noise", "a,b"])


def test_sensitivity_cli_errors(dot_recording, tmp_path, capsys):  # noqa: F811
    from core.camera import CameraModel
    from core.sensor import Calibration, Projector
    from core.transforms import RigidTransform
    from drivers.storage import save_calibration

    _, rec = dot_recording
    small = Calibration(
        CameraModel(64, 48, 50, 50, 31.5, 23.5),
        Projector(10, 8, 10, 4.5, 3.5),
        RigidTransform(np.eye(3), [0.075, 0.0, 0.0]),  # a plausible baseline
        np.random.default_rng(0).random((8, 10)).astype(np.float32),  # and a pattern of dots
    )
    save_calibration(small, tmp_path / "small")
    assert main(["sensitivity", str(tmp_path / "small"), str(rec)]) == 2
    assert "64x48" in capsys.readouterr().err
    for bad in (["--noise", "-1"], ["--trials", "0"], ["--trials", "x"]):
        with pytest.raises(SystemExit):
            main(["sensitivity", str(tmp_path / "small"), str(rec), *bad])


def test_evaluation_needs_depth_points(dot_recording):  # noqa: F811
    from drivers.storage import load_recording
    from slcapture.cli.cmd_calibrate import gather_shots

    truth, rec_path = dot_recording
    shots, _ = gather_shots(load_recording(rec_path), [0, 5], truth.camera)
    empty = [np.full(truth.camera.shape, np.nan)] * 2
    with pytest.raises(ValueError, match="no evaluation shot has depth"):
        sensitivity_analysis(truth, shots, empty, BOARD, noise_levels_px=(0.1,), trials=1)
