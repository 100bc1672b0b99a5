"""slcapture info / record: output, --json, errors (stderr, non-zero exit, no traceback)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_replay import write_recording

from slcapture.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_info_text_and_json(tmp_path, capsys):
    frames = write_recording(tmp_path / "r", n=3, emitters=[True, False, True])
    code, out, err = run(capsys, "info", str(tmp_path / "r"))
    assert code == 0, err
    assert "frames      3 over 0.100 s  (IR 3, depth 2)" in out
    assert "emitter     on 2, off 1" in out
    assert "reference plane in frames 0" in out
    assert "ground truth in frames 0-2  (wall: plane)" in out
    code, out, err = run(capsys, "info", str(tmp_path / "r"), "--json")
    assert code == 0
    s = json.loads(out)
    assert s["n_frames"] == 3 and s["device"]["serial"] == "S1"
    assert s["emitter"] == {"on": 2, "off": 1}
    assert s["reference_plane_frames"] == [0] and s["truth_frames"] == [0, 1, 2]
    # depth statistics against numpy on the same frames
    depths = np.concatenate([f.depth.ravel() for f in frames if f.depth is not None])
    valid = np.sort(depths[depths > 0]).astype(np.float64) * 0.001
    assert s["depth"]["valid_fraction"] == pytest.approx(valid.size / depths.size)
    assert s["depth"]["min_m"] == pytest.approx(valid[0])
    assert s["depth"]["max_m"] == pytest.approx(valid[-1])
    assert s["depth"]["median_m"] == pytest.approx(valid[(valid.size - 1) // 2])
    assert s["frames"][1]["depth"] is None and "depth_valid_fraction" not in s["frames"][1]


def test_info_metadata_only_skips_images(tmp_path, capsys):
    write_recording(tmp_path / "r", n=2)
    (tmp_path / "r" / "frames" / "000000_ir.png").unlink()
    code, out, _ = run(capsys, "info", str(tmp_path / "r"), "--metadata-only", "--json")
    assert code == 0 and "depth" not in json.loads(out)
    code, _, err = run(capsys, "info", str(tmp_path / "r"))
    assert code == 2 and "000000_ir.png: missing" in err


def test_info_all_invalid_depth(tmp_path, capsys):
    from core.camera import CameraModel
    from drivers.base import Frame
    from drivers.storage import RecordingWriter

    cam = CameraModel(4, 3, 4.0, 4.0, 1.5, 1.0)
    with RecordingWriter(tmp_path / "r", camera=cam) as w:
        w.add(Frame(None, np.zeros((3, 4), np.uint16), 0.001, 0.0, 0, 0, True, cam))
    code, out, _ = run(capsys, "info", str(tmp_path / "r"))
    assert code == 0 and "depth       valid 0.0 %" in out and "median" not in out


def test_record_from_replay(tmp_path, capsys):
    write_recording(tmp_path / "src", n=3)
    code, out, err = run(capsys, "record", "--device", f"replay://{tmp_path / 'src'}",
                         "--out", str(tmp_path / "copy"), "--frames", "2", "--json")
    assert code == 0, err
    assert json.loads(out) == {"path": str(tmp_path / "copy"), "frames": 2,
                               "device": {"vendor": "V", "model": "M", "serial": "S1",
                                          "backend": "replay",
                                          "uri": f"replay://{tmp_path / 'src'}"}}
    code, out, err = run(capsys, "record", "--device", f"replay://{tmp_path / 'src'}",
                         "--out", str(tmp_path / "copy"), "--frames", "1")
    assert code == 2 and "not empty" in err and "--overwrite" in err
    code, out, err = run(capsys, "record", "--device", f"replay://{tmp_path / 'src'}",
                         "--out", str(tmp_path / "copy"), "--frames", "3", "--overwrite",
                         "--emitter", "on")
    assert code == 0 and "recorded 3 frames" in out


def test_record_short_source_is_an_error_but_keeps_frames(tmp_path, capsys):
    write_recording(tmp_path / "src", n=2)
    code, out, err = run(capsys, "record", "--device", f"replay://{tmp_path / 'src'}",
                         "--out", str(tmp_path / "c"), "--frames", "5")
    assert code == 1 and "ended after 2 of 5 frames" in err
    assert "recorded 2 frames" in out


@pytest.mark.parametrize(("argv", "message"), [
    (["info", "{tmp}/absent"], "no such directory"),
    (["info", "{tmp}/broken"], "recording.json: format: unsupported format"),
    (["record", "--device", "nosuch://x", "--out", "{tmp}/o", "--frames", "1"],
     "unknown scheme 'nosuch'"),
    (["record", "--device", "replay://{tmp}/absent", "--out", "{tmp}/o", "--frames", "1"],
     "no recording directory"),
    (["record", "--device", "replay://{tmp}/src", "--out", "{tmp}/o", "--frames", "1",
      "--emitter", "off"], "cannot switch its emitter"),
])
def test_errors_go_to_stderr(tmp_path, capsys, argv, message):
    write_recording(tmp_path / "src", n=1)
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "recording.json").write_text('{"format": "x/2"}')
    code, out, err = run(capsys, *[a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert code == 2
    assert message in err and err.startswith(f"slcapture {argv[0]}: error: ")
    assert "Traceback" not in err and out == ""


def test_record_into_unwritable_place(tmp_path, capsys):
    write_recording(tmp_path / "src", n=1)
    (tmp_path / "file").write_text("x")
    code, _, err = run(capsys, "record", "--device", f"replay://{tmp_path / 'src'}",
                         "--out", str(tmp_path / "file" / "rec"), "--frames", "1")
    assert code == 2 and "cannot write the recording" in err and "Traceback" not in err


@pytest.mark.parametrize("bad", [["--frames", "0"], ["--frames", "x"], ["--timeout", "-1"],
                                 ["--timeout", "x"], ["--emitter", "maybe"]])
def test_record_argument_errors(tmp_path, capsys, bad):
    argv = ["record", "--device", "replay://x", "--out", str(tmp_path / "o"), "--frames", "1"]
    with pytest.raises(SystemExit) as info:
        main(argv + bad)
    assert info.value.code == 2
    assert "error: argument" in capsys.readouterr().err


def test_entry_point_subprocess(tmp_path):
    """The real ``python -m slcapture`` on a truncated frame: exit 2, one line, no traceback."""
    write_recording(tmp_path / "r", n=1)
    p = tmp_path / "r" / "frames" / "000000_depth.png"
    p.write_bytes(p.read_bytes()[:50])
    res = subprocess.run([sys.executable, "-m", "slcapture", "info", str(tmp_path / "r")],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "000000_depth.png: truncated PNG" in res.stderr
    assert "Traceback" not in res.stderr and res.stdout == ""


FIXTURES = Path(__file__).resolve().parent.parent / "fixtures"


def test_fixtures_are_small_and_complete():
    total = sum(f.stat().st_size for d in ("recordings", "broken")
                for f in (FIXTURES / d).rglob("*") if f.is_file())
    assert total < 5_000_000
    assert (FIXTURES / "regenerate.py").is_file()


@pytest.mark.parametrize("name", ["wall", "sphere", "box", "calibration"])
def test_info_on_fixture_recordings(capsys, name):
    code, out, err = run(capsys, "info", str(FIXTURES / "recordings" / name), "--json")
    assert code == 0, err
    s = json.loads(out)
    assert s["truth_frames"] == list(range(s["n_frames"]))
    assert s["camera"]["width"] == 640 and s["depth"]["valid_fraction"] > 0.3


def test_info_on_broken_fixtures(capsys):
    expected = json.loads((FIXTURES / "broken" / "expected.json").read_text())
    assert len(expected) >= 5
    for name, message in expected.items():
        code, out, err = run(capsys, "info", str(FIXTURES / "broken" / name))
        assert code == 2 and message in err and out == "", (name, err)


# -- make demo ------------------------------------------------------------------------------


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


def test_demo_runs_end_to_end(tmp_path, monkeypatch, capsys):
    import slcapture.demo as demo

    # one box frame keeps this within the test budget; `make demo` renders all 14 frames
    monkeypatch.setattr(demo, "DEMO_SCENES", (("box", "box_on_floor", 1),))
    assert demo.main(["--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert f"writing into {tmp_path}" in out and "least-squares plane error over" in out
    summary = json.loads((tmp_path / "demo_summary.json").read_text())
    names = {p["name"] for p in summary["planes"]}
    assert names == {"floor", "box face"}
    for p in summary["planes"]:  # the simulated factory error: about a degree and a centimetre
        assert 0.0 < p["angle_deg"] < 5.0 and 0.0 < p["distance_m"] < 0.05
    img = cv2.imread(summary["png"])
    assert img.shape == (480, 1280, 3)
    from drivers.storage import load_calibration

    assert load_calibration(tmp_path / "box_true_calibration").camera.width == 640
    # the simulator's recording is one that `slcapture info` reads and replay:// plays
    code, out, err = run(capsys, "info", str(tmp_path / "box"), "--json")
    assert code == 0 and json.loads(out)["truth_frames"] == [0], err
    code, out, err = run(capsys, "record", "--device", f"replay://{tmp_path / 'box'}", "--out",
                         str(tmp_path / "copy"), "--frames", "1")
    assert code == 0 and "recorded 1 frames" in out, err
