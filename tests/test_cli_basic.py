"""slcapture info / record: output, --json, errors (stderr, non-zero exit, no traceback)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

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
    assert code == 2 and "cannot be written" in err and "Traceback" not in err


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

