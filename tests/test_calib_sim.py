"""End to end on the simulator: a checkerboard calibration sequence → ``slcapture calibrate``.

The simulator's truth (its exported calibration and the per-frame ground
truth) is independent of the calibration code; tolerances are conservative
versions of the figures the benchmark prints (``benchmarks/calibrate.py``).
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.storage import RecordingWriter, load_calibration
from slcapture.cli import main


@pytest.mark.slow
def test_checkerboard_sequence_calibrates(simulate, tmp_path):
    frames, truth, _ = simulate("calibration_sequence", frames=8)
    rec = tmp_path / "rec"
    with RecordingWriter(rec) as w:
        for f in frames:
            w.add(f)
    out = tmp_path / "cal"
    code = main(
        [
            "calibrate",
            str(rec),
            "--out",
            str(out),
            "--checkerboard",
            "8x6",
            "--square-m",
            "0.05",
            "--no-progress",
        ]
    )
    assert code == 0
    cal = load_calibration(out)
    q = cal.quality
    assert q["images_used"] == 4 and q["plane_source"] == ["checkerboard"]
    # checkerboard planes from the dim emitter-off frames are good to ~0.3 deg / 2 mm here
    assert np.linalg.norm(cal.projector_center_c - truth.projector_center_c) < 1.5e-3
    walls = q["walls"]
    ls = np.mean([w["least_squares_error"]["distance_mm"] for w in walls])
    refined = np.mean([w["refined_error"]["distance_mm"] for w in walls])
    assert refined < 0.5 * ls, (ls, refined)
    for w in walls:
        fd = w["fd_least_squares"]
        assert fd["e_pos_mm"] >= 0 >= fd["e_neg_mm"]
        assert fd["fd_p99_mm"] <= fd["fd_mm"]
