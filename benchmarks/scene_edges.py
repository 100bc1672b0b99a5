"""The box scene levels' anti-aliased edges against one ray per pixel, side by side.

    .venv/bin/python benchmarks/scene_edges.py [--boxes N] [--repeats R]

Two things, each for ``core.refine.SCENE_SUPERSAMPLE`` = 1 (one ray per pixel, the
baseline), k × k rays on the pixels a region border crosses on every scene level
(``SCENE_SUPERSAMPLE_WIDE`` = ``SCENE_SUPERSAMPLE``), and the current values (the wide level
with ``SCENE_SUPERSAMPLE_WIDE``), run in the same process on the same frames:

- **smoothness**: the sharp and the wide scene level's cost along a box's length, ±1 mm
  around where the refinement from the truth ends, at 0.05 mm steps (the basin benchmark's
  first box: ideal simulator, true calibration) — the largest jump between neighbouring
  steps and the number of local minima. A staircase stops finite-difference steps short of
  the minimum.
- **time and accuracy**: ``N`` overhead station boxes (``benchmarks/stations.py``'s set,
  realistic profile, self-calibrated cold, checkerboard intrinsics) detected and refined on
  their floor with each setting, alternately, ``R`` times: median CPU ms per box, the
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
CURRENT_WIDE = R.SCENE_SUPERSAMPLE_WIDE


def _use(supersample: int, wide: int) -> None:
    R.SCENE_SUPERSAMPLE, R.SCENE_SUPERSAMPLE_WIDE = supersample, wide


def cost_profile(supersample: int, wide: int | None = None, level: str = "sharp") -> np.ndarray:
    """The sharp (or wide) scene level's cost at length offsets −1…+1 mm (0.05 mm steps)."""
    wide = supersample if wide is None else wide
    _use(supersample, wide)
    fr = basin._box_frames(1, 0)[0]
    cal = fr.calibration
    end = refine_primitive(fr.ir, cal, fr.truth, fr.background).refined
    floor = R._refine_floor(fr.ir, cal, fr.truth, fr.background, 11, 3)
    on_floor = R._OnFloor(floor)
    box = on_floor.canonical(end)
    region = R._auto_region(cal, fr.truth) & R._edge_band(cal, box, R.SCENE_BAND_PX)
    scene = [lv for lv in R.ON_FLOOR_LEVELS if lv[2] > 0]
    scale, sigma, image_sigma, _ = scene[-1] if level == "sharp" else next(
        lv for lv in scene if lv[0] == 1.0 and lv[2] >= 1.0)
    lev = R._Level(cal, fr.ir, region, scale, sigma, 11, 3, R.MIN_PIXELS, floor, image_sigma,
                   per_face=True, gain_window=R.GAIN_WINDOW, scene=True,
                   psf_sigma_px=cal.psf_sigma_px,
                   supersample=R.SCENE_SUPERSAMPLE_WIDE if level == "wide" else None)
    footprint = R._Footprint(on_floor)
    costs = []
    for d_mm in np.arange(-1.0, 1.0001, 0.05):
        step = np.zeros(5)
        step[0] = d_mm / 1000
        costs.append(lev.evaluate(footprint.step(box, step), jacobian=False).cost)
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


def timed(cases: list, supersample: int, wide: int) -> tuple[list[float], list[float]]:
    _use(supersample, wide)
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
    settings = [("one ray per pixel (baseline)", (1, 1)),
                (f"{CURRENT} × {CURRENT} rays at edges on every scene level", (CURRENT, CURRENT)),
                (f"{CURRENT} × {CURRENT}, the wide level {CURRENT_WIDE} × {CURRENT_WIDE} (current)",
                 (CURRENT, CURRENT_WIDE))]
    print("$ python benchmarks/scene_edges.py " + " ".join(argv or sys.argv[1:]))
    print("\nthe scene levels' cost along a box's length, ±1 mm at 0.05 mm steps:")
    print("| rays | sharp level: largest jump between neighbouring steps | local minima | "
          "wide level: largest jump | local minima |")
    print("|---|---|---|---|---|")
    for name, ks in settings:
        cells = []
        for level in ("sharp", "wide"):
            c = cost_profile(*ks, level=level)
            jump = float(np.max(np.abs(np.diff(c))) / np.min(c))
            minima = int(np.sum((c[1:-1] < c[:-2]) & (c[1:-1] < c[2:])))
            cells += [f"{100 * jump:.2f} % of the cost", str(minima)]
        print(f"| {name} | " + " | ".join(cells) + " |")
    cases = station_cases(args.boxes)
    timed(cases, CURRENT, CURRENT_WIDE)  # warm: ray images, patterns
    runs = {ks: [] for _, ks in settings}
    worst = {}
    for _ in range(args.repeats):
        for _, ks in settings:
            cpu, worst[ks] = timed(cases, *ks)
            runs[ks].append(cpu)
    base = np.median(runs[(1, 1)], axis=0)
    print(f"\n{len(cases)} overhead station boxes (realistic, self-calibrated cold), median of "
          f"{args.repeats} runs:")
    print("| rays | CPU ms per box (median over boxes) | ratio to the baseline (median, range) | "
          "worst dimension, median / max [mm] |")
    print("|---|---|---|---|")
    for name, ks in settings:
        m = np.median(runs[ks], axis=0)
        ratio = m / base
        print(f"| {name} | {1000 * np.median(m):.0f} | {np.median(ratio):.2f}× "
              f"({ratio.min():.2f}–{ratio.max():.2f}) | {np.median(worst[ks]):.1f} / "
              f"{np.max(worst[ks]):.1f} |")
    _use(CURRENT, CURRENT_WIDE)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
