"""``slcapture detect`` on recordings written from analytic scenes."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from test_detect_synth import VGA, box_scene, sphere_scene, wall_scene

from core.metrics import cuboid_errors, plane_errors, sphere_errors
from core.primitives import primitive_from_json
from drivers.base import Frame
from drivers.storage import RecordingWriter
from slcapture.cli import main


def _frame(depth_m: np.ndarray | None, ir: bool = True, i: int = 0) -> Frame:
    depth = None
    if depth_m is not None:
        depth = np.where(np.isfinite(depth_m), np.round(depth_m * 1000.0), 0).astype(np.uint16)
    return Frame(
        ir=np.full(VGA.shape, 100, np.uint16) if ir else None, depth=depth, depth_unit_m=0.001,
        device_timestamp_s=0.1 * i, host_monotonic_ns=0, sequence=i, emitter=True, camera=VGA,
    )


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """Frames: 0 wall, 1 sphere before a wall, 2 box on a floor, 3 IR only."""
    path = tmp_path_factory.mktemp("rec") / "scenes"
    wall_depth, wall = wall_scene(seed=21)
    sphere_depth, _, sphere = sphere_scene(seed=22)
    box_depth, _, box = box_scene(seed=23)
    with RecordingWriter(path, device={"model": "analytic"}) as w:
        for i, d in enumerate([wall_depth, sphere_depth, box_depth]):
            w.add(_frame(d, i=i))
        w.add(_frame(None, i=3))
    return path, {"plane": wall, "sphere": sphere, "cuboid": box}


def _run_json(capsys, *argv) -> dict:
    assert main(["detect", *map(str, argv), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("frame, kind", [(0, "plane"), (1, "sphere"), (2, "cuboid")])
def test_detect_prints_the_primitive_and_its_support(recording, capsys, frame, kind):
    path, truth = recording
    out = _run_json(capsys, path, "--frame", frame, "--primitive", kind)
    assert out["primitive"] == kind and out["frame"] == frame
    assert out["support"] > 1000 and out["elapsed_s"] > 0
    est = primitive_from_json(out["detected"], kind)
    if kind == "plane":
        ang, dist = plane_errors(est, truth["plane"])
        assert ang < 0.3 and dist < 0.003  # depth in whole millimetres
    elif kind == "sphere":
        assert sphere_errors(est, truth["sphere"]).radius_m < 0.0015
    else:
        assert cuboid_errors(est, truth["cuboid"]).dimension_m < 0.012
        assert set(out["extra"]) >= {"top_plane", "floor_plane"}


def test_mask_out_roundtrips_and_restricts_a_second_run(recording, capsys, tmp_path):
    path, _ = recording
    mask_png = tmp_path / "mask.png"
    out = _run_json(capsys, path, "--frame", 2, "--primitive", "cuboid", "--mask-out", mask_png)
    mask = cv2.imread(str(mask_png), cv2.IMREAD_UNCHANGED)
    assert mask.dtype == np.uint8 and mask.shape == VGA.shape
    assert set(np.unique(mask)) <= {0, 255}
    assert int((mask == 255).sum()) == out["support"]
    again = _run_json(capsys, path, "--frame", 2, "--primitive", "plane", "--mask", mask_png)
    assert again["support"] <= out["support"]


def test_human_readable_output(recording, capsys):
    path, _ = recording
    assert main(["detect", str(path), "--frame", "0", "--primitive", "plane",
                 "--method", "ransac", "--seed-pixel", "1,2"]) == 2  # ransac refuses seeds
    capsys.readouterr()
    assert main(["detect", str(path), "--frame", "0", "--primitive", "plane",
                 "--roi", "100,100,200,200"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("plane: {") and "support:" in text


@pytest.mark.parametrize("argv, message", [
    (["--frame", "9", "--primitive", "plane"], "out of range"),
    (["--frame", "3", "--primitive", "plane"], "no depth image"),
    (["--primitive", "plane", "--seed-pixel", "1"], "--seed-pixel expects 2"),
    (["--primitive", "plane", "--roi", "1,2,3,x"], "--roi expects 4"),
    (["--primitive", "plane", "--roi", "600,0,100,10"], "not inside"),
    (["--primitive", "sphere", "--frame", "1", "--seed-pixel", "1,2"], "not spheres"),
    (["--primitive", "sphere", "--frame", "1", "--method", "ransac"], "only applies"),
    (["--primitive", "plane", "--mask", "/nonexistent/mask.png"], "no such file"),
])
def test_errors_exit_2_with_a_message(recording, capsys, argv, message):
    path, _ = recording
    assert main(["detect", str(path), *argv]) == 2
    assert message in capsys.readouterr().err


def test_bad_mask_files(recording, capsys, tmp_path):
    path, _ = recording
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.full((10, 10), 255, np.uint8))
    assert main(["detect", str(path), "--primitive", "plane", "--mask", str(small)]) == 2
    assert "10x10" in capsys.readouterr().err
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png")
    assert main(["detect", str(path), "--primitive", "plane", "--mask", str(junk)]) == 2
    assert "not a readable image" in capsys.readouterr().err
    colour = tmp_path / "colour.png"
    img = np.zeros((*VGA.shape, 3), np.uint8)
    img[100:300, 100:300, 1] = 255
    cv2.imwrite(str(colour), img)
    assert main(["detect", str(path), "--primitive", "plane", "--mask", str(colour),
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["support"] <= 200 * 200


def test_write_mask_png_reports_an_encoder_failure(monkeypatch, tmp_path):
    from slcapture.cli import CliError, cmd_detect

    monkeypatch.setattr(cmd_detect.cv2, "imencode", lambda ext, img: (False, None))
    with pytest.raises(CliError, match="could not encode"):
        cmd_detect.write_mask_png(tmp_path / "m.png", np.ones((4, 4), bool))
    assert not (tmp_path / "m.png").exists()
