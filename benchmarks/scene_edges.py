"""The box scene levels' anti-aliased edges against one ray per pixel, side by side.

    .venv/bin/python benchmarks/scene_edges.py [--boxes N] [--repeats R]

Two things, each for ``core.refine.SCENE_SUPERSAMPLE`` = 1 (one ray per pixel, the
baseline) and the current value (k × k rays on the pixels a region border crosses), run in
the same process on the same frames:

- **smoothness**: the sharp scene level's cost along a box's length, ±1 mm around where
  the refinement from the truth ends, at 0.05 mm steps (the basin benchmark's first box:
  ideal simulator, true calibration) — the largest jump between neighbouring steps and the
  number of local minima. A staircase stops finite-difference steps short of the minimum.
- **time and accuracy**: ``N`` overhead station boxes (``benchmarks/stations.py``'s set,
  realistic profile, self-calibrated cold, checkerboard intrinsics) detected and refined on
  their floor with either setting, alternately, ``R`` times: median CPU ms per box, the
  ratio to the baseline, and the worst-dimension error of each.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import core.refine as R
from benchmarks import basin
from benchmarks import stations as S
from benchmarks.measure import REALISTIC, depth_m, refine_primitive, unit_calibration
from core.detect import detect_box
from core.metrics import cuboid_errors
from drivers.sim import Simulator, parse_scene

CURRENT = R.SCENE_SUPERSAMPLE


def cost_profile(supersample: int) -> np.ndarray:
    """The sharp scene level's cost at length offsets −1…+1 mm (0.05 mm steps)."""
    R.SCENE_SUPERSAMPLE = supersample
    fr = basin._box_frames(1, 0)[0]
    cal = fr.calibration
    end = refine_primitive(fr.ir, cal, fr.truth, fr.background).refined
    floor = R._refine_floor(fr.ir, cal, fr.truth, fr.background, 11, 3)
    on_floor = R._OnFloor(floor)
    box = on_floor.canonical(end)
    region = R._auto_region(cal, fr.truth) & R._edge_band(cal, box, R.SCENE_BAND_PX)
    scale, sigma, image_sigma, _ = next(lv for lv in reversed(R.ON_FLOOR_LEVELS) if lv[2] > 0)
    level = R._Level(cal, fr.ir, region, scale, sigma, 11, 3, R.MIN_PIXELS, floor, image_sigma,
                     per_face=True, gain_window=R.GAIN_WINDOW, scene=True,
                     psf_sigma_px=cal.psf_sigma_px)
    footprint = R._Footprint(on_floor)
    costs = []
    for d_mm in np.arange(-1.0, 1.0001, 0.05):
        step = np.zeros(5)
        step[0] = d_mm / 1000
        costs.append(level.evaluate(footprint.step(box, step), jacobian=False).cost)
    return np.array(costs)


def station_cases(n: int) -> list:
    cases = []
    for st in S.generate_stations(24, "overhead", seed=0)[:n]:
        cal = unit_calibration({"seed": st.unit_seed} | REALISTIC, intrinsics="checkerboard")
        sim = Simulator(parse_scene(S.station_doc(st, True), "station"), seed=0)
        frame = sim.render(0)
        truth = next(t for t in sim.truth(0) if t["kind"] == "cuboid")["primitive"]
        det = detect_box(depth_m(frame), cal.camera)
        cases.append((frame.ir, cal, det.primitive, det.extra["floor_plane"], truth))
    return cases


def timed(cases: list, supersample: int) -> tuple[list[float], list[float]]:
    R.SCENE_SUPERSAMPLE = supersample
    cpu, worst = [], []
    for ir, cal, start, floor, truth in cases:
        t0 = time.process_time()
        res = R.refine(ir, cal, start, background=floor)
        cpu.append(time.process_time() - t0)
        worst.append(1000 * float(np.max(np.abs(cuboid_errors(res.refined, truth).dims_m))))
    return cpu, worst


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--boxes", type=int, default=6, help="station boxes timed (default 6)")
    ap.add_argument("--repeats", type=int, default=3, help="alternating runs (default 3)")
    args = ap.parse_args(argv)
    settings = [("one ray per pixel (baseline)", 1),
                (f"{CURRENT} × {CURRENT} rays at edges (current)", CURRENT)]
    print("$ python benchmarks/scene_edges.py " + " ".join(argv or sys.argv[1:]))
    print("\nthe sharp scene level's cost along a box's length, ±1 mm at 0.05 mm steps:")
    print("| rays | largest jump between neighbouring steps | local minima |")
    print("|---|---|---|")
    for name, k in settings:
        c = cost_profile(k)
        jump = float(np.max(np.abs(np.diff(c))) / np.min(c))
        minima = int(np.sum((c[1:-1] < c[:-2]) & (c[1:-1] < c[2:])))
        print(f"| {name} | {100 * jump:.2f} % of the cost | {minima} |")
    cases = station_cases(args.boxes)
    timed(cases, CURRENT)  # warm: ray images, patterns
    runs = {k: [] for _, k in settings}
    worst = {}
    for _ in range(args.repeats):
        for _, k in settings:
            cpu, worst[k] = timed(cases, k)
            runs[k].append(cpu)
    base = np.median(runs[1], axis=0)
    print(f"\n{len(cases)} overhead station boxes (realistic, self-calibrated cold), median of "
          f"{args.repeats} runs:")
    print("| rays | CPU ms per box (median over boxes) | ratio to the baseline (median, range) | "
          "worst dimension, median / max [mm] |")
    print("|---|---|---|---|")
    for name, k in settings:
        m = np.median(runs[k], axis=0)
        ratio = m / base
        print(f"| {name} | {1000 * np.median(m):.0f} | {np.median(ratio):.2f}× "
              f"({ratio.min():.2f}–{ratio.max():.2f}) | {np.median(worst[k]):.1f} / "
              f"{np.max(worst[k]):.1f} |")
    R.SCENE_SUPERSAMPLE = CURRENT
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
