"""Bad input never loses data or shows a traceback: the CLI and the file formats under a fuzz.

A tiny world (a 32×24 recording of two frames, a calibration of a 40×30
projector, a scene file, an initial plane) is copied into a fresh directory
for every case, mutated, and the CLI's ``main()`` is run on it in-process.
Each case asserts the exit status, exactly one line on stderr of the form
``slcapture COMMAND: error: …`` naming the file or field, no traceback, and
that the directory tree is byte for byte what it was before the run: no
input changed and no output (nor a staged temporary) left behind.

The table covers every case of issue 13; the hypothesis tests mutate a
numeric field of each of the three formats (recording, calibration, scene)
with a value that must be refused, and cut or rewrite frame PNGs.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.camera import CameraModel
from core.primitives import Plane
from core.render import render_virtual_view
from core.sensor import Calibration, Projector
from core.transforms import RigidTransform
from drivers.base import Frame
from drivers.storage import RecordingWriter, save_calibration, write_png16
from slcapture.cli import main

REPO = Path(__file__).resolve().parent.parent
CAM = CameraModel(32, 24, 30.0, 30.0, 15.5, 11.5)
ROOT_USER = hasattr(os, "geteuid") and os.geteuid() == 0


# -- the tiny world ---------------------------------------------------------------------------


def _calibration() -> Calibration:
    rng = np.random.default_rng(3)
    pattern = np.where(rng.random((30, 40)) > 0.75, 1.0, 0.05).astype(np.float32)
    return Calibration(CAM, Projector(40, 30, 36.0, 19.5, 14.5),
                       RigidTransform.from_rotvec([0.0, 0.0, 0.0], [0.075, 0.0, 0.0]), pattern)


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    """The good world, written once: ``rec/``, ``cal/``, ``scene.json``, ``init.json``."""
    root = tmp_path_factory.mktemp("world")
    cal = _calibration()
    save_calibration(cal, root / "cal")
    plane = Plane([0.0, 0.0, 1.0], 1.0)
    view, valid = render_virtual_view(cal, plane)
    ir = np.where(valid, 100 + 800 * view, 30).astype(np.uint16)
    with RecordingWriter(root / "rec", device={"vendor": "V", "model": "M", "serial": "S"},
                         camera=CAM, depth_unit_m=0.001) as w:
        for i in range(2):
            w.add(Frame(ir=ir, depth=np.full(CAM.shape, 1000, np.uint16), depth_unit_m=0.001,
                        device_timestamp_s=0.1 * i, host_monotonic_ns=0, sequence=i,
                        emitter=True, camera=CAM,
                        reference_plane=Plane([0, 0, 1], 1.0) if i == 0 else None))
    shutil.copy(REPO / "fixtures" / "scenes" / "white_wall_1.2m.json", root / "scene.json")
    (root / "init.json").write_text(json.dumps(plane.to_json()))
    return root


@pytest.fixture
def world(template, tmp_path) -> Path:
    dest = tmp_path / "w"
    shutil.copytree(template, dest, symlinks=True)
    return dest


def snapshot(root: Path) -> dict[str, str]:
    """Every entry under ``root`` (hidden ones too) → a hash of its content or its kind."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = "link:" + os.readlink(p)
            elif p.is_dir():
                out[rel] = "dir"
            elif p.is_file():
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
            else:
                out[rel] = "special"
    return out


@contextlib.contextmanager
def deadline(seconds: int):
    """A case that blocks (a FIFO read) fails instead of hanging the suite."""
    def _raise(*_):
        raise TimeoutError(f"the command did not finish within {seconds} s")
    old = signal.signal(signal.SIGALRM, _raise)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def run_cli(capsys, argv: list[str]) -> tuple[int, str, str]:
    capsys.readouterr()
    with deadline(20):
        code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def assert_refused(code: int, err: str, command: str, words, expected_code: int = 2) -> None:
    assert code == expected_code, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got {err!r}"
    assert lines[0].startswith(f"slcapture {command}: error: "), lines[0]
    for w in words:
        assert w in lines[0], f"{w!r} not in {lines[0]!r}"


# -- mutations --------------------------------------------------------------------------------


def edit_json(path: Path, fn) -> None:
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))


def raw_json(path: Path, key_path: list, token: str) -> None:
    """Set the value at ``key_path`` to the raw JSON ``token`` (numbers JSON can hold but
    Python would not write: 400 digits, 1e400)."""
    d = json.loads(path.read_text())
    node = d
    for k in key_path[:-1]:
        node = node[k]
    node[key_path[-1]] = "@@TOKEN@@"
    path.write_text(json.dumps(d).replace('"@@TOKEN@@"', token))


def setter(*key_path, value):
    def fn(d):
        node = d
        for k in key_path[:-1]:
            node = node[k]
        node[key_path[-1]] = value
    return fn


DEEP = "[" * 100_000 + "]" * 100_000


def png_header_size(path: Path, width: int, height: int) -> None:
    data = bytearray(path.read_bytes())
    data[16:24] = width.to_bytes(4, "big") + height.to_bytes(4, "big")
    path.write_bytes(bytes(data) + b"\0" * (1 << 20))  # a 1 MB file declaring a huge image


def cv2_write(path: Path, n_pixels: int) -> None:
    import cv2

    mask = np.zeros(CAM.shape, np.uint8)
    mask.ravel()[:n_pixels] = 255
    cv2.imwrite(str(path), mask)


def fifo(path: Path) -> None:
    path.unlink()
    os.mkfifo(path)


# each case: (id, mutate(world), argv(world), exit code, words the one line must hold)
REC = "rec"
CASES = [
    # -- recordings ---------------------------------------------------------------------------
    ("rec-not-json", lambda w: (w / REC / "recording.json").write_text("{"),
     lambda w: ["info", str(w / REC)], 2, ["recording.json", "not valid JSON"]),
    ("rec-nested-100000", lambda w: (w / REC / "recording.json").write_text(DEEP),
     lambda w: ["info", str(w / REC)], 2, ["recording.json", "nested deeper"]),
    ("rec-5000-digit-width", lambda w: raw_json(w / REC / "recording.json",
                                                ["camera", "width"], "9" * 5000),
     lambda w: ["info", str(w / REC)], 2, ["recording.json", "camera.width", "5000-digit"]),
    ("rec-400-digit-fx", lambda w: raw_json(w / REC / "recording.json",
                                            ["camera", "fx"], "1" * 400),
     lambda w: ["info", str(w / REC)], 2, ["recording.json", "camera.fx", "400-digit"]),
    ("rec-1e400-fx", lambda w: raw_json(w / REC / "recording.json", ["camera", "fx"], "1e400"),
     lambda w: ["info", str(w / REC)], 2, ["recording.json", "camera.fx", "finite"]),
    ("rec-fx-1e-6", lambda w: edit_json(w / REC / "recording.json",
                                        setter("camera", "fx", value=1e-6)),
     lambda w: ["info", str(w / REC)], 2, ["recording.json", "camera.fx", "focal length"]),
    ("rec-fy-1e300", lambda w: edit_json(w / REC / "recording.json",
                                         setter("camera", "fy", value=1e300)),
     lambda w: ["info", str(w / REC)], 2, ["recording.json", "camera.fy", "focal length"]),
    ("rec-cx-absurd", lambda w: edit_json(w / REC / "recording.json",
                                          setter("camera", "cx", value=-1e9)),
     lambda w: ["info", str(w / REC)], 2, ["recording.json", "camera.cx", "principal point"]),
    ("rec-width-string", lambda w: edit_json(w / REC / "recording.json",
                                             setter("camera", "width", value="wide")),
     lambda w: ["info", str(w / REC)], 2, ["recording.json", "camera.width", "integer"]),
    ("rec-depth-unit-1e300", lambda w: edit_json(w / REC / "recording.json",
                                                 setter("depth_unit_m", value=1e300)),
     lambda w: ["info", str(w / REC)], 2, ["recording.json", "depth_unit_m", "between"]),
    ("rec-reference-plane-far", lambda w: edit_json(
        w / REC / "recording.json", setter("frames", 0, "reference_plane", "distance_m",
                                           value=1e300)),
     lambda w: ["info", str(w / REC)], 2,
     ["recording.json", "frames[0].reference_plane.distance_m"]),
    ("rec-nul-in-frame-name", lambda w: edit_json(
        w / REC / "recording.json", setter("frames", 0, "ir", value="frames/a\u0000.png")),
     lambda w: ["info", str(w / REC)], 2, ["recording.json", "frames[0].ir", "NUL"]),
    ("rec-frame-symlink-outside", lambda w: (
        (w / REC / "frames" / "000000_ir.png").unlink(),
        (w / REC / "frames" / "000000_ir.png").symlink_to(w / "cal" / "pattern.png")),
     lambda w: ["info", str(w / REC)], 2, ["frames[0].ir", "outside the recording"]),
    ("rec-json-fifo", lambda w: fifo(w / REC / "recording.json"),
     lambda w: ["info", str(w / REC)], 2, ["recording.json", "FIFO"]),
    ("rec-frame-fifo", lambda w: fifo(w / REC / "frames" / "000001_depth.png"),
     lambda w: ["info", str(w / REC)], 2, ["000001_depth.png", "FIFO"]),
    ("rec-png-declares-20000x20000", lambda w: png_header_size(
        w / REC / "frames" / "000000_ir.png", 20000, 20000),
     lambda w: ["info", str(w / REC)], 2, ["000000_ir.png", "20000x20000", "camera is 32x24"]),
    ("rec-truncated-png", lambda w: (w / REC / "frames" / "000000_depth.png").write_bytes(
        (w / REC / "frames" / "000000_depth.png").read_bytes()[:60]),
     lambda w: ["info", str(w / REC)], 2, ["000000_depth.png", "truncated"]),
    ("rec-json-symlink-loop", lambda w: (
        (w / REC / "recording.json").unlink(),
        (w / REC / "recording.json").symlink_to("recording.json")),
     lambda w: ["info", str(w / REC)], 2, ["recording.json", "symbolic links"]),
    ("rec-json-is-directory", lambda w: (
        (w / REC / "recording.json").unlink(), (w / REC / "recording.json").mkdir()),
     lambda w: ["info", str(w / REC)], 2, ["recording.json", "directory"]),
    ("rec-path-under-a-file", lambda w: None,
     lambda w: ["info", str(w / REC / "recording.json" / "x")], 2, ["x", "not a recording"]),
    # -- calibrations (refine loads them) -----------------------------------------------------
    ("cal-all-zero-pattern", lambda w: write_png16(w / "cal" / "pattern.png",
                                                   np.zeros((30, 40), np.uint16)),
     lambda w: refine_argv(w), 2, ["calibration.json", "pattern", "no dots"]),
    ("cal-pattern-scale-1e300", lambda w: edit_json(w / "cal" / "calibration.json",
                                                    setter("pattern_scale", value=1e300)),
     lambda w: refine_argv(w), 2, ["calibration.json", "pattern_scale"]),
    ("cal-projector-f-1e-300", lambda w: edit_json(w / "cal" / "calibration.json",
                                                   setter("projector", "f", value=1e-300)),
     lambda w: refine_argv(w), 2, ["calibration.json", "projector.f", "focal length"]),
    ("cal-zero-baseline", lambda w: edit_json(
        w / "cal" / "calibration.json",
        setter("camera_to_projector", "translation_m", value=[0, 0, 0])),
     lambda w: refine_argv(w), 2, ["calibration.json", "translation_m", "baseline"]),
    ("cal-400-digit-width", lambda w: raw_json(w / "cal" / "calibration.json",
                                               ["projector", "width"], "4" * 400),
     lambda w: refine_argv(w), 2, ["calibration.json", "projector.width", "400-digit"]),
    ("cal-nested", lambda w: (w / "cal" / "calibration.json").write_text(
        '{"format": "slcapture.calibration/1", "quality": ' + DEEP + "}"),
     lambda w: refine_argv(w), 2, ["calibration.json", "nested deeper"]),
    ("cal-pattern-fifo", lambda w: fifo(w / "cal" / "pattern.png"),
     lambda w: refine_argv(w), 2, ["pattern.png", "FIFO"]),
    ("cal-pattern-declares-huge", lambda w: png_header_size(w / "cal" / "pattern.png",
                                                            20000, 20000),
     lambda w: refine_argv(w), 2, ["calibration.json", "20000x20000", "projector is 40x30"]),
    # -- arguments ----------------------------------------------------------------------------
    ("init-plane-at-1e300-m", lambda w: (w / "init.json").write_text(
        json.dumps({"normal": [0, 0, 1], "distance_m": 1e300})),
     lambda w: refine_argv(w), 2, ["not in view", "distance_m"]),
    ("init-string-for-number", lambda w: (w / "init.json").write_text(
        json.dumps({"normal": [0, 0, 1], "distance_m": "far"})),
     lambda w: refine_argv(w), 2, ["init.json", "distance_m", "finite number"]),
    ("init-5000-digits", lambda w: (w / "init.json").write_text(
        '{"normal": [0, 0, 1], "distance_m": ' + "7" * 5000 + "}"),
     lambda w: refine_argv(w), 2, ["init.json", "distance_m", "5000-digit"]),
    ("init-nested", lambda w: (w / "init.json").write_text(DEEP),
     lambda w: refine_argv(w), 2, ["init.json", "nested deeper"]),
    ("init-fifo", lambda w: fifo(w / "init.json"),
     lambda w: refine_argv(w), 2, ["init.json", "FIFO"]),
    ("checkerboard-99999999999x2", lambda w: None,
     lambda w: ["calibrate-camera", str(w / REC), "--checkerboard", "99999999999x2",
                "--square-m", "0.03", "--out", str(w / "cam.json")], 2,
     ["--checkerboard", "inner corners"]),
    ("frames-0-99999999999", lambda w: None,
     lambda w: ["calibrate", str(w / REC), "--out", str(w / "c2"), "--frames", "0-99999999999"],
     2, ["--frames", "outside the recording"]),
    ("sim-fps-inf", lambda w: None,
     lambda w: ["record", "--device", "sim://astra?fps=inf", "--out", str(w / "r2"),
                "--frames", "1"], 2, ["fps", "between 0.01 and 1000"]),
    ("sim-fps-1e300", lambda w: None,
     lambda w: ["record", "--device", "sim://astra?fps=1e300", "--out", str(w / "r2"),
                "--frames", "1"], 2, ["fps"]),
    ("refine-9-pixel-mask", lambda w: cv2_write(w / "m.png", 9),
     lambda w: [*refine_argv(w), "--mask", str(w / "m.png")], 2,
     ["only 9 valid pixels", "at least 100"]),
    ("refine-sphere-around-the-camera", lambda w: (w / "init.json").write_text(
        json.dumps({"center_m": [0, 0, 0.5], "radius_m": 2.0})),
     lambda w: [*refine_argv(w)[:-5], "sphere", *refine_argv(w)[-4:]], 2,
     ["contains the camera"]),
    # -- outputs that would clobber inputs ----------------------------------------------------
    ("record-replay-onto-itself", lambda w: None,
     lambda w: ["record", "--device", f"replay://{w / REC}", "--out", str(w / REC),
                "--frames", "1", "--overwrite"], 2, ["--out", "refused", "replay"]),
    ("record-into-its-source", lambda w: None,
     lambda w: ["record", "--device", f"replay://{w / REC}", "--out", str(w / REC / "sub"),
                "--frames", "1"], 2, ["--out", "refused"]),
    ("record-onto-its-scene-dir", lambda w: None,
     lambda w: ["record", "--device", f"sim://astra?scene={w / 'scene.json'}",
                "--out", str(w / "scene.json"), "--frames", "1", "--overwrite"], 2,
     ["--out", "refused", "scene"]),
    ("refine-overlay-onto-a-frame", lambda w: None,
     lambda w: [*refine_argv(w), "--overlay", str(w / REC / "frames" / "000000_ir.png"),
                "--overwrite"], 2, ["--overlay", "refused", "REC"]),
    ("refine-mesh-onto-a-frame", lambda w: None,
     lambda w: [*refine_argv(w), "--mesh", str(w / REC / "frames" / "000000_ir.ply"),
                "--overwrite"], 2, ["--mesh", "refused", "REC"]),
    ("export-ply-onto-a-frame", lambda w: (w / REC / "frames" / "000000_ir.ply").write_bytes(b"x"),
     lambda w: ["export", str(w / REC), "--frame", "0", "--ply",
                str(w / REC / "frames" / "000000_ir.ply"), "--overwrite"], 2,
     ["--ply", "refused", "REC"]),
    ("export-ply-exists", lambda w: (w / "cloud.ply").write_bytes(b"mine"),
     lambda w: ["export", str(w / REC), "--frame", "0", "--ply", str(w / "cloud.ply")], 2,
     ["--ply", "exists", "--overwrite"]),
    ("refine-overlay-onto-the-pattern", lambda w: None,
     lambda w: [*refine_argv(w), "--overlay", str(w / "cal" / "pattern.png"), "--overwrite"],
     2, ["--overlay", "refused", "pattern"]),
    ("refine-overlay-symlink-to-input", lambda w: (w / "o.png").symlink_to(w / "init.json"),
     lambda w: [*refine_argv(w), "--overlay", str(w / "o.png"), "--overwrite"], 2,
     ["--overlay", "refused", "--init"]),
    ("refine-overlay-exists", lambda w: (w / "o.png").write_bytes(b"mine"),
     lambda w: [*refine_argv(w), "--overlay", str(w / "o.png")], 2,
     ["--overlay", "exists", "--overwrite"]),
    ("refine-overlay-is-a-directory", lambda w: (w / "o.png").mkdir(),
     lambda w: [*refine_argv(w), "--overlay", str(w / "o.png"), "--overwrite"], 2,
     ["--overlay", "is a directory"]),
    ("refine-fails-after-staging", lambda w: (w / "init.json").write_text(
        json.dumps({"normal": [0, 0, -1], "distance_m": 1.0})),  # a plane behind the camera
     lambda w: [*refine_argv(w), "--overlay", str(w / "new" / "o.png")], 2, ["behind"]),
    ("detect-mask-out-onto-a-frame", lambda w: None,
     lambda w: ["detect", str(w / REC), "--primitive", "plane", "--mask-out",
                str(w / REC / "frames" / "000000_depth.png"), "--overwrite"], 2,
     ["--mask-out", "refused"]),
    ("calibrate-camera-out-onto-recording-json", lambda w: None,
     lambda w: ["calibrate-camera", str(w / REC), "--checkerboard", "8x6", "--square-m", "0.03",
                "--out", str(w / REC / "recording.json"), "--overwrite"], 2,
     ["--out", "refused"]),
    ("calibrate-out-existing-calibration", lambda w: None,
     lambda w: ["calibrate", str(w / REC), "--out", str(w / "cal"), "--no-progress"], 2,
     ["--out", "already holds", "--overwrite"]),
    ("calibrate-out-inside-recording", lambda w: None,
     lambda w: ["calibrate", str(w / REC), "--out", str(w / REC), "--overwrite"], 2,
     ["--out", "refused"]),
    ("calibrate-overwrite-not-a-calibration", lambda w: (
        (w / "c3").mkdir(), (w / "c3" / "pattern.png").write_bytes(b"my photo")),
     lambda w: ["calibrate", str(w / REC), "--out", str(w / "c3"), "--overwrite"], 2,
     ["--out", "not written by slcapture"]),
    ("simulate-out-and-calibration-same-dir", lambda w: None,
     lambda w: ["simulate", str(w / "scene.json"), "--out", str(w / "d"),
                "--export-calibration", str(w / "d")], 2, ["--export-calibration", "refused"]),
    ("simulate-existing-out-keeps-calibration", lambda w: None,
     lambda w: ["simulate", str(w / "scene.json"), "--out", str(w / REC),
                "--export-calibration", str(w / "cal")], 2, ["--out", "not empty"]),
    ("simulate-export-calibration-needs-overwrite", lambda w: None,
     lambda w: ["simulate", str(w / "scene.json"), "--export-calibration", str(w / "cal")], 2,
     ["--export-calibration", "already holds", "--overwrite"]),
    ("overwrite-refuses-a-non-recording", lambda w: (
        (w / "notes").mkdir(), (w / "notes" / "todo.txt").write_text("keep me"),
        (w / "notes" / "frames").mkdir()),
     lambda w: ["record", "--device", f"replay://{w / REC}", "--out", str(w / "notes"),
                "--frames", "1", "--overwrite"], 2, ["--out", "not a recording"]),
    ("overwrite-refuses-foreign-files-in-a-recording", lambda w: (
        shutil.copytree(w / REC, w / "r3"), (w / "r3" / "notes.txt").write_text("keep me")),
     lambda w: ["record", "--device", f"replay://{w / REC}", "--out", str(w / "r3"),
                "--frames", "1", "--overwrite"], 2, ["--out", "did not write", "notes.txt"]),
    ("calibrate-out-is-a-file", lambda w: None,
     lambda w: ["calibrate", str(w / REC), "--out", str(w / "init.json"), "--overwrite"], 2,
     ["--out", "not a directory"]),
    ("calibrate-camera-out-is-a-directory", lambda w: None,
     lambda w: ["calibrate-camera", str(w / REC), "--checkerboard", "8x6", "--square-m", "0.03",
                "--out", str(w / "cal"), "--overwrite"], 2, ["--out", "is a directory"]),
    ("record-out-is-a-file", lambda w: None,
     lambda w: ["record", "--device", f"replay://{w / REC}", "--out", str(w / "init.json"),
                "--frames", "1", "--overwrite"], 2, ["--out", "not a directory"]),
    ("out-under-dev-null", lambda w: None,
     lambda w: ["record", "--device", f"replay://{w / REC}", "--out", "/dev/null/x",
                "--frames", "1"], 2, ["/dev/null/x", "cannot be written"]),
    ("out-under-a-regular-file", lambda w: None,
     lambda w: ["detect", str(w / REC), "--primitive", "plane", "--mask-out",
                str(w / "init.json" / "m.png")], 2, ["--mask-out", "not a directory"]),
    # -- scenes -------------------------------------------------------------------------------
    ("scene-fx-1e-6", lambda w: edit_json(w / "scene.json", setter("unit", "fx", value=1e-6)),
     lambda w: sim_argv(w), 2, ["scene.json", "unit.fx", "focal length"]),
    ("scene-baseline-0", lambda w: edit_json(w / "scene.json",
                                             setter("unit", "baseline_m", value=0)),
     lambda w: sim_argv(w), 2, ["scene.json", "unit.baseline_m", "between"]),
    ("scene-negative-baseline", lambda w: edit_json(w / "scene.json",
                                                    setter("unit", "baseline_m", value=-0.05)),
     lambda w: sim_argv(w), 2, ["scene.json", "unit.baseline_m"]),
    ("scene-400-digit-fx", lambda w: raw_json(w / "scene.json", ["unit", "fx"], "5" * 400),
     lambda w: sim_argv(w), 2, ["scene.json", "unit.fx", "400-digit"]),
    ("scene-40-digit-fy", lambda w: raw_json(w / "scene.json", ["unit", "fy"], "5" * 39),
     lambda w: sim_argv(w), 2, ["scene.json", "unit.fy"]),
    ("scene-string-projector-f", lambda w: edit_json(
        w / "scene.json", setter("unit", "projector_f", value="long")),
     lambda w: sim_argv(w), 2, ["scene.json", "unit.projector_f", "finite number"]),
    ("scene-cx-1e300", lambda w: edit_json(w / "scene.json", setter("unit", "cx", value=1e300)),
     lambda w: sim_argv(w), 2, ["scene.json", "unit.cx", "principal point"]),
    ("scene-nested", lambda w: (w / "scene.json").write_text(DEEP),
     lambda w: sim_argv(w), 2, ["scene.json", "nested deeper"]),
    ("scene-fifo", lambda w: fifo(w / "scene.json"),
     lambda w: sim_argv(w), 2, ["scene.json", "FIFO"]),
]


def refine_argv(w: Path) -> list[str]:
    return ["refine", str(w / REC), "--frame", "0", "--calibration",
            str(w / "cal" / "calibration.json"), "--primitive", "plane",
            "--init", str(w / "init.json"), "--no-progress", "--json"]


def sim_argv(w: Path) -> list[str]:
    return ["simulate", str(w / "scene.json"), "--out", str(w / "out"), "--frames", "1"]


@pytest.mark.parametrize(("mutate", "argv", "code", "words"),
                         [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_refused_and_changes_nothing(world, capsys, mutate, argv, code, words):
    mutate(world)
    before = snapshot(world)
    args = argv(world)
    got, out, err = run_cli(capsys, args)
    assert_refused(got, err, args[0], words, code)
    assert out == ""
    assert snapshot(world) == before  # no input changed, no output or staged file left


@pytest.mark.skipif(ROOT_USER, reason="root writes into read-only directories")
def test_read_only_output_directory(world, capsys):
    (world / "ro").mkdir()
    (world / "ro").chmod(0o555)
    try:
        before = snapshot(world)
        code, _, err = run_cli(capsys, ["detect", str(world / REC), "--primitive", "plane",
                                        "--mask-out", str(world / "ro" / "m.png")])
        assert_refused(code, err, "detect", ["--mask-out", "cannot be written"])
        assert snapshot(world) == before
    finally:
        (world / "ro").chmod(0o755)


def test_unwritable_output_directory_is_refused_before_the_work(world, capsys, monkeypatch):
    """As a read-only directory does for a user who is not root: creating the staged file fails."""
    import tempfile

    import slcapture.cli._outputs as outputs_mod

    def denied(*_a, dir=None, **_k):
        raise PermissionError(13, "Permission denied", str(dir))

    monkeypatch.setattr(outputs_mod.tempfile, "mkstemp", denied)
    monkeypatch.setattr(outputs_mod.tempfile, "mkdtemp", denied)
    before = snapshot(world)
    for argv in (["detect", str(world / REC), "--primitive", "plane", "--mask-out",
                  str(world / "new" / "m.png")],
                 ["record", "--device", f"replay://{world / REC}", "--out",
                  str(world / "new" / "r"), "--frames", "1"],
                 ["calibrate", str(world / REC), "--out", str(world / "new" / "c")]):
        code, _, err = run_cli(capsys, argv)
        assert_refused(code, err, argv[0], ["cannot be written", "Permission denied"])
        assert snapshot(world) == before  # and the parent "new" it created is gone again
    assert tempfile.mkstemp is denied


# -- the good world works (so that the refusals above are not the only outcome) ---------------


def test_the_good_world_is_accepted(world, capsys):
    code, out, err = run_cli(capsys, ["info", str(world / REC), "--json"])
    assert code == 0, err
    assert json.loads(out)["n_frames"] == 2
    code, out, err = run_cli(capsys, [*refine_argv(world), "--overlay", str(world / "o.png")])
    assert code == 0, err
    assert json.loads(out)["refined"]["distance_m"] == pytest.approx(1.0, abs=0.05)
    assert (world / "o.png").stat().st_size > 0
    assert not [p for p in world.rglob(".slcapture-staged-*")]
    # again: the overlay exists now, --overwrite replaces it
    assert run_cli(capsys, [*refine_argv(world), "--overlay", str(world / "o.png")])[0] == 2
    assert run_cli(capsys, [*refine_argv(world), "--overlay", str(world / "o.png"),
                            "--overwrite"])[0] == 0


def test_overwrite_replaces_only_a_recording_it_wrote(world, capsys):
    src = f"replay://{world / REC}"
    args = ["record", "--device", src, "--out", str(world / "copy"), "--frames", "2"]
    assert run_cli(capsys, args)[0] == 0
    assert run_cli(capsys, args)[0] == 2  # exists
    code, _, err = run_cli(capsys, [*args[:-1], "1", "--overwrite"])
    assert code == 0, err
    assert json.loads((world / "copy" / "recording.json").read_text())["frames"][0]["index"] == 0
    assert len(json.loads((world / "copy" / "recording.json").read_text())["frames"]) == 1
    assert sorted(p.name for p in (world / "copy" / "frames").iterdir()) == [
        "000000_depth.png", "000000_ir.png"]
    assert not [p for p in world.iterdir() if p.name.startswith(".slcapture-staged-")]


def test_a_device_that_fails_mid_recording_leaves_nothing(world, capsys, monkeypatch):
    from drivers.base import StreamTimeout
    from drivers.replay import ReplayCamera

    calls = {"n": 0}
    real_read = ReplayCamera._read

    def flaky(self, timeout_s):
        if self.path != world / REC:  # another test's grabber still reading in this worker
            return real_read(self, timeout_s)
        calls["n"] += 1
        if calls["n"] == 2:
            raise StreamTimeout("no new frame within 2 s")
        return real_read(self, timeout_s)

    monkeypatch.setattr(ReplayCamera, "_read", flaky)
    before = snapshot(world)
    code, _, err = run_cli(capsys, ["record", "--device", f"replay://{world / REC}",
                                    "--out", str(world / "new" / "rec"), "--frames", "2"])
    assert_refused(code, err, "record", ["no new frame"])
    assert snapshot(world) == before  # neither the recording nor the parent "new" is left


def test_simulate_writes_both_outputs_only_on_success(world, capsys, monkeypatch):
    from drivers.sim import Simulator

    def broken(self, i):
        raise ValueError("render failed on purpose")

    monkeypatch.setattr(Simulator, "render", broken)
    before = snapshot(world)
    code, _, err = run_cli(capsys, ["simulate", str(world / "scene.json"), "--out",
                                    str(world / "r"), "--export-calibration", str(world / "c")])
    assert_refused(code, err, "simulate", ["render failed on purpose"])
    assert snapshot(world) == before  # the calibration (written first) is gone too


def test_a_device_without_frames_leaves_no_empty_recording(world, capsys):
    with RecordingWriter(world / "empty", camera=CAM, depth_unit_m=0.001):
        pass
    before = snapshot(world)
    code, _, err = run_cli(capsys, ["record", "--device", f"replay://{world / 'empty'}",
                                    "--out", str(world / "r"), "--frames", "2"])
    assert_refused(code, err, "record", ["gave no frame"], expected_code=1)
    assert snapshot(world) == before


def test_a_failed_rename_keeps_the_finished_output(world, capsys, monkeypatch):
    import slcapture.cli._outputs as outputs_mod

    real_replace = os.replace

    def no_rename(src, dst):  # the final rename into place fails (the staged writes do not)
        if Path(dst).name == "m.png":
            raise OSError(18, "Invalid cross-device link", str(src), None, str(dst))
        real_replace(src, dst)

    monkeypatch.setattr(outputs_mod.os, "replace", no_rename)
    code, _, err = run_cli(capsys, ["detect", str(world / REC), "--primitive", "plane",
                                    "--mask-out", str(world / "m.png")])
    assert_refused(code, err, "detect", ["m.png", "cannot be put in place", "kept at"])
    kept = [p for p in world.iterdir() if p.name.startswith(".slcapture-staged-m.png")]
    assert len(kept) == 1 and kept[0].stat().st_size > 0 and not (world / "m.png").exists()


# -- the error boundary -----------------------------------------------------------------------


def test_internal_error_is_one_line_with_the_log(world, capsys, monkeypatch, tmp_path):
    import slcapture.cli.cmd_info as cmd_info

    def boom(*_a, **_k):
        raise TypeError("an internal bug")

    monkeypatch.setattr(cmd_info, "summarize_recording", boom)
    monkeypatch.setenv("SLCAPTURE_LOG_DIR", str(tmp_path / "logs"))
    code, _, err = run_cli(capsys, ["info", str(world / REC)])
    assert_refused(code, err, "info", ["internal error", "TypeError: an internal bug",
                                       str(tmp_path / "logs")], expected_code=1)
    logs = list((tmp_path / "logs").iterdir())
    assert len(logs) == 1 and "Traceback" in logs[0].read_text()
    code, _, err = run_cli(capsys, ["-v", "info", str(world / REC)])
    assert code == 1 and "Traceback" in err  # -v shows it


@pytest.mark.parametrize("exc", [
    RecursionError("maximum recursion depth exceeded"),
    OverflowError("int too large to convert to float"),
    PermissionError(13, "Permission denied", "/some/file"),
    IsADirectoryError(21, "Is a directory", "/some/dir"),
])
def test_boundary_maps_library_errors_to_exit_2(world, capsys, monkeypatch, exc):
    import slcapture.cli.cmd_info as cmd_info

    def raise_it(*_a, **_k):
        raise exc

    monkeypatch.setattr(cmd_info, "summarize_recording", raise_it)
    code, _, err = run_cli(capsys, ["info", str(world / REC)])
    words = [exc.filename] if isinstance(exc, OSError) else []
    assert_refused(code, err, "info", words)


def test_cv2_error_is_one_line(world, capsys, monkeypatch):
    import cv2

    import slcapture.cli.cmd_info as cmd_info

    def raise_it(*_a, **_k):
        cv2.resize(np.zeros((0, 0), np.uint8), (0, 0))  # an OpenCV assertion

    monkeypatch.setattr(cmd_info, "summarize_recording", raise_it)
    code, _, err = run_cli(capsys, ["info", str(world / REC)])
    assert_refused(code, err, "info", ["OpenCV refused the input"])


def _cli(*args, **kwargs):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "slcapture", *args], env=env, cwd=REPO,
                          timeout=60, **kwargs)


def test_closed_stdout_pipe_exits_0(world):
    r, w = os.pipe()
    os.close(r)  # the reader is gone before the first byte (| head -c 0)
    try:
        proc = _cli("info", "--json", str(world / REC), stdout=w, stderr=subprocess.PIPE)
    finally:
        os.close(w)
    assert proc.returncode == 0, proc.stderr
    assert b"Traceback" not in proc.stderr and b"Exception ignored" not in proc.stderr


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full")
def test_full_stdout_is_one_line_exit_2(world):
    with open("/dev/full", "w") as full:
        proc = _cli("info", "--json", str(world / REC), stdout=full, stderr=subprocess.PIPE)
    err = proc.stderr.decode()
    assert proc.returncode == 2, err
    assert err.strip().splitlines() == [
        "slcapture info: error: cannot write the output: No space left on device"]


# -- hypothesis: one refused value at a field of each format ----------------------------------

BAD_VALUES = ['"text"', "null", "[]", "{}", "true", "1" * 400, "1e400", "-1e400", "1e300",
              "-1e300", "[" * 200 + "]" * 200]

RECORDING_FIELDS = [("camera", "width"), ("camera", "height"), ("camera", "fx"),
                    ("camera", "fy"), ("camera", "cx"), ("camera", "cy"), ("depth_unit_m",),
                    ("frames", 0, "reference_plane", "distance_m")]
CALIBRATION_FIELDS = [("projector", "width"), ("projector", "height"), ("projector", "f"),
                      ("projector", "cx"), ("projector", "cy"), ("camera", "fx"),
                      ("camera", "width"), ("pattern_scale",)]
SCENE_FIELDS = [("unit", "fx"), ("unit", "fy"), ("unit", "cx"), ("unit", "cy"),
                ("unit", "baseline_m"), ("unit", "projector_f"), ("unit", "fb_error"),
                ("unit", "reference_distance_error_m")]
FORMATS = {
    "recording": ("rec/recording.json", RECORDING_FIELDS, lambda w: ["info", str(w / REC)]),
    "calibration": ("cal/calibration.json", CALIBRATION_FIELDS, refine_argv),
    "scene": ("scene.json", SCENE_FIELDS, lambda w: ["simulate", str(w / "scene.json"),
                                                     "--export-calibration", str(w / "c")]),
}


def _field_name(key_path: tuple) -> str:
    out = ""
    for k in key_path:
        out += f"[{k}]" if isinstance(k, int) else (f".{k}" if out else k)
    return out


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.sampled_from(sorted(FORMATS)).flatmap(
    lambda fmt: st.tuples(st.just(fmt), st.sampled_from(FORMATS[fmt][1]),
                          st.sampled_from(BAD_VALUES), st.booleans())))
def test_hypothesis_refused_value_in_each_format(template, tmp_path_factory, capsys, case):
    fmt, key_path, token, extra_key = case
    world = tmp_path_factory.mktemp("h") / "w"
    shutil.copytree(template, world, symlinks=True)
    rel, _, argv = FORMATS[fmt]
    path = world / rel
    raw_json(path, list(key_path), token)
    if extra_key:  # an unknown key beside it changes nothing (kept, or refused by name)
        text = path.read_text()
        path.write_text(text[:-1] + ', "x_note": "hello"}' if fmt != "scene" else text)
    before = snapshot(world)
    args = argv(world)
    code, _, err = run_cli(capsys, args)
    name = "nested deeper" if token.startswith("[[") else _field_name(key_path)
    assert_refused(code, err, args[0], [Path(rel).name, name])
    assert snapshot(world) == before


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.sampled_from(["rec/frames/000000_ir.png", "rec/frames/000001_depth.png",
                        "cal/pattern.png"]),
       st.one_of(st.tuples(st.just("cut"), st.integers(0, 200)),
                 st.tuples(st.just("size"), st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1)),
                 st.tuples(st.just("depth"), st.sampled_from([1, 2, 4, 8])),
                 st.tuples(st.just("colour"), st.sampled_from([2, 3, 4, 6]))))
def test_hypothesis_broken_pngs(template, tmp_path_factory, capsys, rel, how):
    world = tmp_path_factory.mktemp("p") / "w"
    shutil.copytree(template, world, symlinks=True)
    path = world / rel
    data = bytearray(path.read_bytes())
    if how[0] == "cut":
        data = data[: min(how[1], len(data) - 1)]
    elif how[0] == "size":
        if (how[1], how[2]) in ((32, 24), (40, 30)):
            return  # the true size
        data[16:24] = how[1].to_bytes(4, "big") + how[2].to_bytes(4, "big")
    elif how[0] == "depth":
        data[24] = how[1]
    else:
        data[25] = how[1]
    path.write_bytes(bytes(data))
    before = snapshot(world)
    args = refine_argv(world) if rel.startswith("cal") else ["info", str(world / REC)]
    code, _, err = run_cli(capsys, args)
    assert_refused(code, err, args[0], [Path(rel).name])
    assert snapshot(world) == before


ARG_TEXT = st.text(alphabet="0123456789x,-.e+ abc\u0000", max_size=24)


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.sampled_from(["--roi", "--seed-pixel", "--checkerboard", "--frames", "--frame"]),
       ARG_TEXT)
def test_hypothesis_arguments(template, tmp_path_factory, capsys, option, text):
    """Any text for an option: a result or one line with exit 2 (argparse's usage for a type
    error), never a traceback, and nothing written."""
    world = tmp_path_factory.mktemp("a") / "w"
    shutil.copytree(template, world, symlinks=True)
    if option in ("--roi", "--seed-pixel", "--frame"):
        argv = ["detect", str(world / REC), "--primitive", "plane", option, text]
    elif option == "--checkerboard":
        argv = ["calibrate-camera", str(world / REC), "--checkerboard", text, "--square-m",
                "0.03", "--out", str(world / "cam.json")]
    else:
        argv = ["calibrate", str(world / REC), "--out", str(world / "c"), "--frames", text]
    before = snapshot(world)
    capsys.readouterr()
    try:
        with deadline(20):
            code = main(argv)
    except SystemExit as exc:  # argparse: usage and one error line, exit 2
        code, err = exc.code, capsys.readouterr().err
        assert code == 2 and "Traceback" not in err and "error:" in err
    else:
        err = capsys.readouterr().err
        assert code in (0, 2), err
        assert "Traceback" not in err
        if code == 2:
            assert_refused(code, err, argv[0], [])
    assert snapshot(world) == before


# -- the freenect conformance cases skip without libfreenect ----------------------------------


def test_fake_freenect_skips_without_libfreenect(monkeypatch):
    import test_conformance

    monkeypatch.setitem(sys.modules, "drivers.freenect", None)  # import raises ImportError
    assert test_conformance._fake_freenect("silent") is None
