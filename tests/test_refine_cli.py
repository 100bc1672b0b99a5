"""``slcapture refine`` on recordings of simulated frames with the exported true calibration."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.metrics import plane_errors, sphere_errors
from core.primitives import Plane, Sphere
from drivers.base import Frame
from drivers.storage import RecordingWriter, save_calibration
from slcapture.cli import main


def _record(tmp_path, frame, cal, name, depth=True):
    rec = tmp_path / name
    if not depth:
        frame = Frame(ir=frame.ir, depth=None, depth_unit_m=frame.depth_unit_m,
                      device_timestamp_s=0.0, host_monotonic_ns=0, sequence=0, emitter=True,
                      camera=frame.camera, extra=frame.extra)
    with RecordingWriter(rec, device={"vendor": "sim"}, camera=cal.camera,
                         depth_unit_m=frame.depth_unit_m) as w:
        w.add(frame)
    cal_json = save_calibration(cal, tmp_path / f"cal_{name}")
    return str(rec), str(cal_json)


@pytest.fixture(scope="module")
def wall_recording(simulate, tmp_path_factory):
    frames, cal, _ = simulate("white_wall_1.2m")
    tmp = tmp_path_factory.mktemp("refine_cli")
    rec, cal_json = _record(tmp, frames[0], cal, "wall")
    truth = frames[0].extra["sim_truth"][0]["primitive"]
    return tmp, rec, cal_json, Plane(truth["normal"], truth["distance_m"]), frames[0]


def test_plane_json_and_overlay(wall_recording, capsys):
    tmp, rec, cal_json, truth, _ = wall_recording
    overlay = tmp / "wall.png"
    code = main(["refine", rec, "--frame", "0", "--calibration", cal_json, "--primitive",
                 "plane", "--json", "--overlay", str(overlay)])
    out = capsys.readouterr()
    assert code == 0
    result = json.loads(out.out)  # exactly one JSON object on stdout
    assert {"primitive", "initial", "refined", "cost", "iterations", "elapsed_s",
            "method"} <= set(result)
    assert result["primitive"] == "plane" and result["method"] == "fast"
    init, refined = Plane(**result["initial"]), Plane(**result["refined"])
    assert plane_errors(refined, truth).angle_deg < 0.5 * plane_errors(init, truth).angle_deg
    img = cv2.imread(str(overlay), cv2.IMREAD_COLOR)
    assert img.shape == (480, 640, 3)
    # blue and green outlines were drawn
    assert np.any((img[..., 0] > 200) & (img[..., 1] < 120))
    assert np.any((img[..., 1] > 180) & (img[..., 0] < 80))


def test_progress_counts_the_steps_on_stderr(wall_recording, capsys):
    _, rec, cal_json, _, _ = wall_recording
    args = ["refine", rec, "--frame", "0", "--calibration", cal_json, "--primitive", "plane",
            "--json"]
    assert main([*args, "--progress"]) == 0
    out = capsys.readouterr()
    iterations = json.loads(out.out)["iterations"]
    assert "refine (fast)" in out.err and "nan" not in out.err
    steps = int(re.findall(r" (\d+)step \[", out.err)[-1])  # the counter's last value
    assert 1 <= steps <= iterations  # accepted steps; an iteration may end in no step
    assert main([*args, "--no-progress"]) == 0
    out = capsys.readouterr()
    assert "refine (" not in out.err and json.loads(out.out)["iterations"] == iterations
    assert main(args) == 0  # by default only when stderr is a terminal (here it is not)
    out = capsys.readouterr()
    assert "refine (" not in out.err and json.loads(out.out)["iterations"] == iterations


def test_refine_projector_f_reports_the_focal_length(wall_recording, capsys):
    _, rec, cal_json, truth, _ = wall_recording
    args = ["refine", rec, "--frame", "0", "--calibration", cal_json, "--primitive", "plane",
            "--no-progress", "--refine-projector-f"]
    assert main([*args, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    f0 = json.loads((Path(cal_json)).read_text())["projector"]["f"]
    # no drift in this recording: the focal length stays within 2e-4 of the calibration's
    assert out["projector_f"] == pytest.approx(f0, rel=2e-4)
    assert plane_errors(Plane(**out["refined"]), truth).angle_deg < 0.1
    assert main(args) == 0
    assert "projector f" in capsys.readouterr().out
    assert main([*args, "--method", "paper"]) == 2
    assert "refine_projector_f is for planes refined with method 'fast'" in \
        capsys.readouterr().err


def test_init_file_mask_and_paper_method(wall_recording, capsys):
    tmp, rec, cal_json, truth, _ = wall_recording
    init = tmp / "init.json"
    init.write_text(json.dumps({"normal": [0.01, 0.0, 1.0], "distance_m": 1.21}))
    mask = np.zeros((480, 640), np.uint8)
    mask[100:380, 150:500] = 255
    cv2.imwrite(str(tmp / "mask.png"), mask)
    code = main(["refine", rec, "--frame", "0", "--calibration", cal_json, "--primitive",
                 "plane", "--init", str(init), "--mask", str(tmp / "mask.png"), "--method",
                 "paper", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["method"] == "paper"
    assert out["n_pixels"] < 280 * 350
    assert abs(Plane(**out["refined"]).distance_m - truth.distance_m) < 0.005


def test_human_readable_output(wall_recording, capsys):
    _, rec, cal_json, _, _ = wall_recording
    assert main(["refine", rec, "--frame", "0", "--calibration", cal_json,
                 "--primitive", "plane"]) == 0
    text = capsys.readouterr().out
    assert "plane refined with fast" in text and "refined  {" in text


def test_sphere_from_depth_detection(simulate, tmp_path, capsys):
    frames, cal, sim = simulate("sphere_on_wall")
    rec, cal_json = _record(tmp_path, frames[0], cal, "sphere")
    truth = next(t["primitive"] for t in sim.truth(0) if t["kind"] == "sphere")
    assert main(["refine", rec, "--frame", "0", "--calibration", cal_json, "--primitive",
                 "sphere", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    e0 = sphere_errors(Sphere(**out["initial"]), truth)
    e1 = sphere_errors(Sphere(**out["refined"]), truth)
    assert e1.center_m < e0.center_m


@pytest.mark.parametrize(
    ("extra_args", "message"),
    [
        (["--frame", "3"], "out of range"),
        (["--init", "missing.json"], "no such file"),
        (["--mask", "missing.png"], "no such file"),
    ],
)
def test_bad_arguments_exit_2_with_a_message(wall_recording, capsys, extra_args, message):
    _, rec, cal_json, _, _ = wall_recording
    args = ["refine", rec, "--calibration", cal_json, "--primitive", "plane", "--frame", "0"]
    code = main(args + extra_args)
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err


def test_bad_init_files(wall_recording, capsys):
    tmp, rec, cal_json, _, _ = wall_recording
    cases = {
        "nan.json": ('{"normal": [0, 0, 1], "distance_m": NaN}', "invalid plane"),
        "sphere.json": ('{"center_m": [0, 0, 1], "radius_m": 0.1}', "expected a plane"),
        "broken.json": ("{not json", "not valid JSON"),
        "behind.json": ('{"normal": [0, 0, -1], "distance_m": 1.0}', "behind the camera"),
    }
    for name, (text, message) in cases.items():
        (tmp / name).write_text(text)
        code = main(["refine", rec, "--frame", "0", "--calibration", cal_json,
                     "--primitive", "plane", "--init", str(tmp / name), "--json"])
        captured = capsys.readouterr()
        assert code == 2, name
        assert message in captured.err, (name, captured.err)
        assert captured.out == ""


def test_empty_and_misshapen_masks(wall_recording, capsys):
    tmp, rec, cal_json, _, _ = wall_recording
    cv2.imwrite(str(tmp / "empty.png"), np.zeros((480, 640), np.uint8))
    cv2.imwrite(str(tmp / "small.png"), np.full((10, 10), 255, np.uint8))
    for name, message in (("empty.png", "no pixel is non-zero"), ("small.png", "10x10")):
        code = main(["refine", rec, "--frame", "0", "--calibration", cal_json,
                     "--primitive", "plane", "--mask", str(tmp / name)])
        assert code == 2 and message in capsys.readouterr().err


def test_image_size_disagreeing_with_the_calibration(wall_recording, simulate, tmp_path,
                                                     capsys):
    _, rec, _, _, _ = wall_recording
    _, cal, _ = simulate("white_wall_1.2m")
    from core.sensor import Calibration

    small = Calibration(cal.camera.scaled(0.5), cal.projector, cal.camera_to_projector,
                        cal.pattern)
    cal_json = save_calibration(small, tmp_path / "small_cal")
    code = main(["refine", rec, "--frame", "0", "--calibration", str(cal_json),
                 "--primitive", "plane"])
    assert code == 2 and "calibration's camera is 320x240" in capsys.readouterr().err


def test_frame_without_depth_needs_init(wall_recording, tmp_path, capsys):
    _, _, cal_json, _, frame = wall_recording
    from drivers.storage import load_calibration

    rec, _ = _record(tmp_path, frame, load_calibration(cal_json), "nodepth", depth=False)
    code = main(["refine", rec, "--frame", "0", "--calibration", cal_json,
                 "--primitive", "plane"])
    assert code == 2 and "no depth image" in capsys.readouterr().err


def test_detection_failure_and_frames_without_ir(wall_recording, tmp_path, capsys):
    _, rec, cal_json, _, frame = wall_recording
    # a bare wall has no box on it
    code = main(["refine", rec, "--frame", "0", "--calibration", cal_json,
                 "--primitive", "cuboid"])
    assert code == 3 and "box refused (no_box)" in capsys.readouterr().err
    no_ir = Frame(ir=None, depth=frame.depth, depth_unit_m=frame.depth_unit_m,
                  device_timestamp_s=0.0, host_monotonic_ns=0, sequence=0, emitter=True,
                  camera=frame.camera)
    from drivers.storage import load_calibration

    rec2, _ = _record(tmp_path, no_ir, load_calibration(cal_json), "noir")
    code = main(["refine", rec2, "--frame", "0", "--calibration", cal_json,
                 "--primitive", "plane"])
    assert code == 2 and "has no IR image" in capsys.readouterr().err


def test_unencodable_overlay_and_non_finite_output(wall_recording, monkeypatch, capsys):
    from slcapture.cli import CliError, cmd_refine

    with pytest.raises(CliError, match="non-finite"):
        cmd_refine._finite_json({"cost": {"final": float("nan")}})
    assert cmd_refine._finite_json({"a": [1.0, 2]}) == {"a": [1.0, 2]}
    tmp, rec, cal_json, _, _ = wall_recording
    monkeypatch.setattr(cmd_refine.cv2, "imencode", lambda *a, **k: (False, None))
    code = main(["refine", rec, "--frame", "0", "--calibration", cal_json, "--primitive",
                 "plane", "--overlay", str(tmp / "x.png")])
    assert code == 2 and "could not encode the overlay" in capsys.readouterr().err


def test_sigma_and_several_frames(simulate, tmp_path, capsys):
    """``"sigma"`` in the JSON, against the truth; ``--frames 2`` refines against two frames
    (a noise σ no larger), ``--frames`` beyond the recording exits 2."""
    frames, cal, _ = simulate("white_wall_1.2m", frames=2)
    rec = tmp_path / "wall2"
    with RecordingWriter(rec, device={"vendor": "sim"}, camera=cal.camera,
                         depth_unit_m=frames[0].depth_unit_m) as w:
        for f in frames:
            w.add(f)
    cal_json = str(save_calibration(cal, tmp_path / "cal"))
    truth = frames[0].extra["sim_truth"][0]["primitive"]
    args = ["refine", str(rec), "--frame", "0", "--calibration", cal_json, "--primitive",
            "plane", "--json"]
    outs = []
    for extra in ([], ["--frames", "2"]):
        assert main(args + extra) == 0
        outs.append(json.loads(capsys.readouterr().out))
    for out in outs:
        sig = out["sigma"]
        assert set(sig) == {"normal_deg", "distance_m"} and 0 < sig["distance_m"] < 0.005
        err = abs(out["refined"]["distance_m"] - truth["distance_m"])
        assert err <= 4 * sig["distance_m"], (err, sig)
    assert outs[1]["sigma"]["distance_m"] <= 1.05 * outs[0]["sigma"]["distance_m"]
    assert main([*args, "--frames", "3"]) == 2
    assert "are not all in" in capsys.readouterr().err
