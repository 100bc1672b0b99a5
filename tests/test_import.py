"""``slcapture import``: TUM RGB-D and ir_*/depth_*.png sequences into recordings, with the
pixel values, timestamps and units checked, and every refusal naming the file."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.camera import CameraModel
from core.formats import FormatError
from drivers.camera_files import write_opencv, write_ros
from drivers.sequence import scan_sequence
from drivers.storage import load_recording
from slcapture.cli import main

CAM = CameraModel(32, 24, 30.0, 30.0, 15.5, 11.5)


def _png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


def _images(n: int, seed: int = 0, shape=CAM.shape):
    rng = np.random.default_rng(seed)
    return [(rng.integers(0, 1024, shape).astype(np.uint16),
             rng.integers(0, 6000, shape).astype(np.uint16)) for _ in range(n)]


@pytest.fixture
def camera_yaml(tmp_path):
    return str(write_ros(tmp_path / "cam.yaml", CAM)[0])


def _import(src, out, camera, *extra):
    return main(["import", str(src), "--out", str(out), "--camera", str(camera),
                 "--no-progress", *extra])


def test_numbered_names(tmp_path, camera_yaml, capsys):
    src = tmp_path / "seq"
    imgs = _images(3)
    for i, (ir, depth) in enumerate(imgs):
        _png(src / f"ir_{i:05d}.png", ir)
        _png(src / f"depth_{i:05d}.png", depth)
    out = tmp_path / "rec"
    assert _import(src, out, camera_yaml, "--fps", "10", "--json") == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["frames"] == doc["ir"] == doc["depth"] == 3 and doc["layout"] == "prefixed"
    rec = load_recording(out)
    assert rec.camera == CAM and rec.depth_unit_m == 0.001
    assert [f.timestamp_s for f in rec.frames] == [0.0, 0.1, 0.2]
    for i, (ir, depth) in enumerate(imgs):
        assert np.array_equal(rec.load_ir(i), ir) and np.array_equal(rec.load_depth(i), depth)
        assert rec.frames[i].emitter
        assert rec.frames[i].extra == {"source_ir": f"ir_{i:05d}.png",
                                       "source_depth": f"depth_{i:05d}.png"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cam.yaml", "rec", "seq"]


def test_tum_layout_with_depth_txt_and_ir(tmp_path, capsys):
    src = tmp_path / "tum"
    imgs = _images(3)
    t0 = 1305031102.160407
    lines = ["# depth maps", "# file: 'rgbd_dataset_freiburg1_xyz.bag'", "# timestamp filename"]
    for i, (ir, depth) in enumerate(imgs):
        t = t0 + i / 30
        _png(src / "depth" / f"{t:.6f}.png", depth)
        _png(src / "ir" / f"{t + 0.004:.6f}.png", ir)  # 4 ms later: paired by nearest time
        lines.append(f"{t:.6f} depth/{t:.6f}.png")
    _png(src / "depth" / "9999999999.000000.png", imgs[0][1])  # not listed: not imported
    (src / "depth.txt").write_text("\n".join(lines) + "\n")
    camera = write_opencv(tmp_path / "cv.yaml", CAM)
    out = tmp_path / "rec"
    assert _import(src, out, camera) == 0
    assert "imported 3 frames (IR 3, depth 3, tum layout)" in capsys.readouterr().out
    rec = load_recording(out)
    assert rec.depth_unit_m == pytest.approx(1 / 5000)
    assert rec.meta.extra["import_layout"] == "tum"
    for i, (ir, depth) in enumerate(imgs):
        assert rec.frames[i].timestamp_s == pytest.approx(t0 + i / 30 + 0.004, abs=1e-6)
        assert np.array_equal(rec.load_ir(i), ir) and np.array_equal(rec.load_depth(i), depth)
        assert rec.frames[i].extra["source_depth"].startswith("depth/")
    # the depth unit option; depth alone (no ir/, no listing: the names are the timestamps)
    (src / "depth" / "9999999999.000000.png").unlink()
    for p in (src / "ir").iterdir():
        p.unlink()
    (src / "ir").rmdir()
    (src / "depth.txt").unlink()
    assert _import(src, tmp_path / "rec2", camera, "--depth-unit-m", "0.001",
                   "--emitter", "off") == 0
    rec = load_recording(tmp_path / "rec2")
    assert rec.depth_unit_m == 0.001 and len(rec) == 3
    assert all(f.ir is None and not f.emitter for f in rec.frames)


def test_timestamp_names_pair_by_nearest_time(tmp_path, camera_yaml):
    src = tmp_path / "seq"
    imgs = _images(2)
    for i, (ir, depth) in enumerate(imgs):
        _png(src / f"ir_{100 + i * 0.5:.4f}.png", ir)
        _png(src / f"depth_{100 + i * 0.5 + 0.01:.4f}.png", depth)
    scan = scan_sequence(src)
    assert [f.timestamp_s for f in scan.frames] == [100.0, 100.5]
    assert [f.depth.name for f in scan.frames] == ["depth_100.0100.png", "depth_100.5100.png"]
    with pytest.raises(FormatError, match=r"ir_100\.0000\.png: has no depth image within 0\.005 s"):
        scan_sequence(src, max_dt_s=0.005)
    assert _import(src, tmp_path / "rec", camera_yaml) == 0


def test_refusals_name_the_file(tmp_path, camera_yaml, capsys):
    imgs = _images(2)

    def seq(name, files):
        d = tmp_path / name
        d.mkdir()
        for fname, img in files.items():
            _png(d / fname, img)
        return d

    cases = [
        (seq("count", {"ir_0.png": imgs[0][0], "depth_0.png": imgs[0][1],
                       "ir_1.png": imgs[1][0]}),
         "count/ir_1.png: has no depth image of the same frame number (2 IR, 1 depth"),
        (seq("size", {"ir_0.png": imgs[0][0], "depth_0.png": imgs[0][1],
                      "ir_1.png": np.zeros((20, 30), np.uint16), "depth_1.png": imgs[1][1]}),
         "size/ir_1.png: image is 30x20 but the camera is 32x24"),
        (seq("bits", {"depth_0.png": imgs[0][1].astype(np.uint8)}),
         "bits/depth_0.png: expected a 16-bit single-channel PNG"),
        (seq("mixed", {"ir_0.png": imgs[0][0], "ir_1.5.png": imgs[1][0]}),
         "mixed/ir_1.5.png: a timestamp name, but ir_0.png is a frame number"),
        (seq("key", {"ir_a.png": imgs[0][0]}), "key/ir_a.png: expected ir_<frame number>.png"),
        (seq("dup", {"depth_1.png": imgs[0][1], "depth_01.png": imgs[1][1]}),
         "has the same timestamp"),
        (seq("empty", {"rgb_0.png": imgs[0][0]}), "empty: no images found"),
    ]
    for src, message in cases:
        out = tmp_path / f"out_{src.name}"
        assert _import(src, out, camera_yaml) == 2, src
        err = capsys.readouterr().err
        assert err.startswith("slcapture import: error: ") and message in err, err
        assert not out.exists()                              # atomic: nothing written
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left
    tum = tmp_path / "tum"
    (tum / "depth").mkdir(parents=True)
    (tum / "depth.txt").write_text("1.0 depth/1.0.png\n")
    assert _import(tum, tmp_path / "o", camera_yaml) == 2
    assert "tum/depth.txt: line 1:" in capsys.readouterr().err
    (tum / "depth.txt").write_text("1.0\n")
    assert _import(tum, tmp_path / "o", camera_yaml) == 2
    assert "line 1: expected 'timestamp filename'" in capsys.readouterr().err
    assert _import(tmp_path / "nope", tmp_path / "o", camera_yaml) == 2
    assert "nope: not a directory" in capsys.readouterr().err


def test_existing_output_and_overwrite(tmp_path, camera_yaml, capsys):
    src = tmp_path / "seq"
    for i, (ir, depth) in enumerate(_images(2)):
        _png(src / f"ir_{i}.png", ir)
        _png(src / f"depth_{i}.png", depth)
    out = tmp_path / "rec"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert _import(src, out, camera_yaml) == 2
    assert "directory exists and is not empty" in capsys.readouterr().err
    assert (out / "keep.txt").exists()
    assert _import(src, out, camera_yaml, "--overwrite") == 0
    assert len(load_recording(out)) == 2 and not (out / "keep.txt").exists()
    assert _import(src, src / "inside", camera_yaml) == 2
    assert "may not be written inside the sequence" in capsys.readouterr().err
    assert _import(src, tmp_path / "r2", tmp_path / "missing.yaml") == 2
    assert "missing.yaml: missing" in capsys.readouterr().err
