"""``make demo`` (slcapture/demo.py): its helpers against analytic truths, its argument
errors, and a reduced end-to-end run (2 calibration poses, 1 box frame) checked against the
simulator's scene files and true calibration."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from slcapture.cli import main as cli_main

SCENES = Path(__file__).resolve().parent.parent / "fixtures" / "scenes"


def run(capsys, *argv):
    code = cli_main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def small_camera():
    from core.camera import CameraModel

    return CameraModel(160, 120, 140.0, 140.0, 79.5, 59.5)


def test_demo_plane_fit_is_exact_on_noise_free_depth():
    from core.pointcloud import depth_from_primitives
    from core.primitives import Cuboid, Plane
    from core.transforms import rotvec_to_matrix
    from slcapture.demo import fit_truth_planes

    cam = small_camera()
    floor = Plane([0.0, -0.6, 0.8], 0.85)
    box = Cuboid([0.02, 0.05, 1.0], rotvec_to_matrix([0.4, 0.2, 0.1]), [0.45, 0.4, 0.12])
    truth = [{"name": "floor", "kind": "plane", "primitive": floor.to_json()},
             {"name": "box", "kind": "cuboid", "primitive": box.to_json()}]
    depth = depth_from_primitives(cam, [floor, box])
    fits = {f["name"]: f for f in fit_truth_planes(depth, cam, truth)}
    assert set(fits) == {"floor", "box face"}
    for f in fits.values():
        assert f["angle_deg"] < 1e-6 and f["distance_m"] < 1e-9
    # the box face found is the one that faces the camera: its normal points towards it
    face = fits["box face"]["truth"]
    assert face.normal @ box.center_m > 0  # Hesse form: n away from the camera, d > 0
    # a tilted depth (1 % scale error) shows up as a distance error of about 1 %
    fits = {f["name"]: f for f in fit_truth_planes(depth * 1.01, cam, truth)}
    assert fits["floor"]["distance_m"] == pytest.approx(0.0085, rel=0.05)


def test_demo_board_is_clipped_to_its_rectangle():
    from core.primitives import Plane
    from slcapture.demo import truth_labels

    cam = small_camera()
    board = {"center_m": [0.0, 0.0, 1.0], "rotation": np.eye(3).tolist(), "size_m": [0.4, 0.3]}
    truth = [{"name": "wall", "primitive": Plane([0, 0, 1], 2.0).to_json()},
             {"name": "board", "primitive": Plane([0, 0, 1], 1.0).to_json(), "board": board}]
    labels, objects = truth_labels(cam, truth)
    assert [o["name"] for o in objects] == ["wall", "board"]
    # a fronto-parallel 0.4 × 0.3 m board at 1 m covers (0.4·140) × (0.3·140) pixels
    assert int((labels == 1).sum()) == pytest.approx(56 * 42, rel=0.06)
    assert int((labels == 0).sum()) == cam.width * cam.height - int((labels == 1).sum())


def test_demo_side_by_side_image():
    from slcapture.demo import ir_depth_side_by_side

    ir = np.arange(12, dtype=np.uint16).reshape(3, 4) * 80
    depth = np.full((3, 4), 1.0)
    depth[0, 0] = np.nan
    depth[2] = 2.0
    img = ir_depth_side_by_side(ir, depth)
    assert img.shape == (3, 8, 3) and img.dtype == np.uint8
    assert np.all(img[0, 4] == 0)  # invalid depth is black
    assert not np.array_equal(img[1, 5], img[2, 5])  # near and far differ in colour
    assert img[2, 3, 0] == 255 and img[0, 0, 0] == 0  # IR stretched to the full range


def test_demo_png_writer(tmp_path, monkeypatch):
    import slcapture.demo as demo

    img = np.zeros((2, 3, 3), np.uint8)
    img[1, 2] = (10, 20, 30)
    demo.write_png_bgr(tmp_path / "a.png", img)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "a.png")), img)
    monkeypatch.setattr(demo.cv2, "imencode", lambda *a: (False, None))
    with pytest.raises(OSError, match="could not encode"):
        demo.write_png_bgr(tmp_path / "b.png", img)


@given(st.integers(2, 12).flatmap(lambda n: st.tuples(st.just(n), st.integers(2, n))))
def test_demo_pose_selection(case):
    from slcapture.demo import pose_selection

    n_shots, n_poses = case
    poses = pose_selection(n_shots, n_poses)
    assert len(poses) == n_poses and poses == sorted(set(poses))
    assert poses[0] == 0 and poses[-1] == n_shots - 1  # nearest and farthest planes kept
    gaps = np.diff(poses)
    assert gaps.max() - gaps.min() <= 1  # evenly spread


@pytest.mark.parametrize("n_poses", [1, 7])
def test_demo_pose_selection_refuses(n_poses):
    from slcapture.demo import pose_selection

    with pytest.raises(ValueError, match="--poses: expected 2 to 6 calibration poses"):
        pose_selection(6, n_poses)


@pytest.mark.parametrize(("argv", "message"), [
    (["--poses", "1"], "--poses: expected 2 to 6 calibration poses, got 1"),
    (["--box-frames", "0"], "--box-frames: expected at least 1, got 0"),
    (["--out", "{tmp}/file"], "--out {tmp}/file: exists and is not a folder"),
    (["--out", "{tmp}/other"], "--out {tmp}/other: not empty and not a folder of an earlier "
                               "demo (no demo_summary.json); give a new or empty folder"),
])
def test_demo_argument_errors(tmp_path, capsys, argv, message):
    import slcapture.demo as demo

    (tmp_path / "file").write_text("x")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("a user's file")
    argv = [a.format(tmp=tmp_path) for a in argv]
    with pytest.raises(SystemExit) as exc:
        demo.main(["--out", str(tmp_path / "d"), *argv])
    assert exc.value.code == 2 and message.format(tmp=tmp_path) in capsys.readouterr().err
    # refused before anything is written
    assert not (tmp_path / "d").exists() and os.listdir(tmp_path / "other") == ["notes.txt"]


def test_demo_box_scene_uses_the_calibration_unit():
    from slcapture.demo import BOX_SCENE, UNIT_SCENE, scene_with_unit

    own = json.loads((SCENES / f"{BOX_SCENE}.json").read_text())
    unit = json.loads((SCENES / f"{UNIT_SCENE}.json").read_text())["unit"]
    assert own["unit"]["seed"] != unit["seed"]  # else this test proves nothing
    scene = scene_with_unit(BOX_SCENE)
    assert scene.unit_seed == unit["seed"] and scene.name == own["name"]
    assert [o.name for o in scene.objects] == [o["name"] for o in own["objects"]]


def test_demo_truth_cuboid_refuses_a_frame_without_a_box():
    from types import SimpleNamespace

    from slcapture.demo import _truth_cuboid

    frame = SimpleNamespace(extra={"sim_truth": [{"name": "wall", "kind": "plane",
                                                  "primitive": {"normal": [0, 0, 1],
                                                                "distance_m": 1.0}}]})
    with pytest.raises(ValueError, match="holds no cuboid"):
        _truth_cuboid(frame)


def _sorted_lw(size):
    size = np.asarray(size, dtype=np.float64)
    return np.array([max(size[:2]), min(size[:2]), size[2]])


def test_demo_runs_end_to_end(tmp_path, capsys):
    """The calibrate → dimension workflow with 2 of the 6 poses and 1 box frame (``make demo``
    runs all of them through the same code), checked against independent truths: the
    simulator's true calibration of the unit, the box of the scene file, the PNG files."""
    import slcapture.demo as demo
    from core.overlay import BLUE, GREEN
    from drivers.sim import Simulator, load_scene
    from drivers.storage import load_calibration, load_recording

    out_dir = tmp_path / "demo"
    assert demo.main(["--out", str(out_dir), "--poses", "2", "--box-frames", "1"]) == 0
    out = capsys.readouterr().out
    assert f"writing into {out_dir}" in out
    for words in ("1. calibration: 2 checkerboard poses (board_0.7m, board_1.7m)",
                  "projector centre", "refined (this calibration)", "least-squares planes",
                  "slcapture refine", "slcapture serve"):
        assert words in out
    summary = json.loads((out_dir / "demo_summary.json").read_text())

    # the calibration: written, loadable, and near the unit's true projector centre
    cal = load_calibration(summary["calibration"])
    assert cal.camera.shape == (480, 640)
    assert cal.pattern.shape == (cal.projector.height, cal.projector.width)
    assert cal.quality["images_used"] == 2 and cal.quality["frames"] == [1, 3]
    assert len(cal.quality["walls"]) == 2 and cal.quality["fd_refined_mean_fd_mm"] > 0
    truth_cal = Simulator(load_scene(SCENES / "calibration_sequence.json")).true_calibration()
    err_m = np.linalg.norm(cal.projector_center_c - truth_cal.projector_center_c)
    assert err_m < 0.002  # 0.4 mm measured; docs/readme/calibration.md: within 1.5 mm
    assert np.linalg.norm(summary["projector_center_error_m"]) == pytest.approx(err_m, abs=1e-9)

    # the box was recorded by the same unit as the calibration sequence
    cal_rec = load_recording(summary["calibration_recording"])
    box_rec = load_recording(summary["box_recording"])
    assert box_rec.device == cal_rec.device and len(box_rec) == 1
    np.testing.assert_allclose(box_rec.camera.K, truth_cal.camera.K)

    # dimensions against the scene file's box (32.4 x 26.4 x 10 cm)
    scene_box = next(o for o in json.loads((SCENES / "box_on_floor.json").read_text())["objects"]
                     if o["type"] == "box")
    true_size = _sorted_lw(scene_box["size_m"])
    true_center = np.asarray(scene_box["center_m"])
    box = summary["box"]
    for key, dim_tol_m, centre_tol_m in (("initial", 0.03, 0.015), ("refined", 0.02, 0.01)):
        size_err = np.abs(_sorted_lw(box[key]["size_m"]) - true_size)
        assert size_err.sum() < dim_tol_m, (key, size_err)
        assert box[key]["dimension_error_m"] == pytest.approx(size_err.sum(), abs=1e-9)
        assert np.linalg.norm(np.asarray(box[key]["center_m"]) - true_center) < centre_tol_m
    assert box["refined"]["size_m"] != box["initial"]["size_m"]  # the refinement moved it

    # the pictures
    side = cv2.imread(summary["png"])
    assert side is not None and side.shape == (480, 1280, 3)
    overlay = cv2.imread(summary["overlay_png"])
    assert overlay is not None and overlay.shape == (480, 640, 3)
    # both outlines drawn on the grey IR: pixels dominated by blue (initial) and green (refined)
    b, g, r = (overlay[..., k].astype(int) for k in range(3))
    assert BLUE[0] > 200 and GREEN[1] > 200
    assert np.count_nonzero((b - g > 80) & (b - r > 80)) > 100  # 393 measured (overdrawn)
    assert np.count_nonzero((g - b > 80) & (g - r > 80)) > 500  # 1143 measured

    # the recordings are ones `slcapture info` reads and replay:// plays
    code, text, err = run(capsys, "info", summary["box_recording"], "--json")
    assert code == 0 and json.loads(text)["truth_frames"] == [0], err
    code, text, err = run(capsys, "record", "--device", f"replay://{summary['box_recording']}",
                          "--out", str(tmp_path / "copy"), "--frames", "1")
    assert code == 0 and "recorded 1 frames" in text, err
