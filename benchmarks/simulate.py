"""Simulator benchmark: render times and the realism figures against ground truth.

    .venv/bin/python benchmarks/simulate.py            # times + realism figures
    .venv/bin/python benchmarks/simulate.py --times    # times only (a few seconds)

Times (per VGA frame, median of ``--repeat`` runs, after one warm-up that builds the
pattern and the factory reference):

- ``ir_cold``: ray tracing + shading + optics + sensor noise of a new pose (no cache).
- ``ir_depth_cold``: the same plus block matching → depth (what a new pose costs).
- ``ir_depth_warm``: a static scene's next frame (cached noise-free render, fresh
  noise, fresh block matching).

Each figure is printed as wall-clock seconds and, in brackets, CPU seconds of the process.

Realism figures (simple least squares inside the truth masks; see tests/test_sim_realism.py):
white walls at 0.7 / 1.2 / 1.7 m for several units, sphere radius error, box dimension error.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from core.primitives import Plane  # noqa: E402
from drivers.sim import Simulator, load_scene, parse_scene  # noqa: E402

SCENES = REPO / "fixtures" / "scenes"


def _time(fn, repeat: int) -> tuple[float, float]:
    """Median wall-clock and CPU seconds (all threads) of ``fn``; on a shared machine the
    CPU time is the steadier figure."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def render_times(repeat: int) -> None:
    for scene_name in ("white_wall_1.2m", "box_on_floor", "sphere_on_wall"):
        sim = Simulator(load_scene(SCENES / f"{scene_name}.json"))
        sim.render(0)  # warm-up: pattern, reference image, engine

        def ir_cold(sim=sim):
            sim._cache.clear()
            sim.noise_free(None, True)

        def ir_depth_cold(sim=sim):
            sim._cache.clear()
            sim.render(1)

        def ir_depth_warm(sim=sim):
            sim.render(2)

        (t_ir, c_ir), (t_full, c_full), (t_warm, c_warm) = (
            _time(ir_cold, repeat), _time(ir_depth_cold, repeat), _time(ir_depth_warm, repeat))
        print(f"{scene_name:16s} wall (cpu) s: ir_cold {t_ir:5.2f} ({c_ir:5.2f})  ir_depth_cold "
              f"{t_full:5.2f} ({c_full:5.2f})  ir_depth_warm {t_warm:5.2f} ({c_warm:5.2f})  "
              f"cold/warm {t_full / t_warm:4.1f}")


def _points(frame, mask):
    d = frame.depth_m()
    sel = mask & np.isfinite(d)
    return frame.camera.ray_image()[sel] * d[sel][:, None]


def wall_figures(units: list[int], sensor: str) -> None:
    print(f"\nwhite walls ({sensor}): valid fraction (40 px border excluded), RMS after "
          "removing the LSQ plane, LSQ plane errors vs truth")
    for unit in units:
        for z in (0.7, 1.2, 1.7):
            scene = parse_scene({
                "format": "slcapture.scene/1", "sensor": sensor, "unit": {"seed": unit},
                "objects": [{"name": "wall", "type": "plane", "normal": [0, 0, 1],
                             "distance_m": z, "material": {"albedo": 0.9}}]}, "wall")
            sim = Simulator(scene)
            frame = sim.render(0)
            inner = np.zeros(frame.camera.shape, bool)
            inner[40:-40, 40:-40] = True
            valid = np.isfinite(frame.depth_m())[inner].mean()
            if valid < 0.5:
                lo, hi = sim.preset.range_m
                print(f"  unit {unit} z {z:.1f} m: valid {valid:.3f} (outside the {lo}-{hi} m "
                      "range: no depth)")
                continue
            pts = _points(frame, inner)
            fit = Plane.fit(pts)
            rms = 1000 * np.sqrt(np.mean(fit.signed_distance(pts) ** 2))
            ang = np.degrees(np.arccos(min(1.0, fit.normal[2])))
            dev = sim.unit.deviations
            tilt = np.hypot(*dev["reference_tilt_deg"])
            print(f"  unit {unit} z {z:.1f} m: valid {valid:.3f}  rms {rms:4.2f} mm  normal "
                  f"{ang:4.2f} deg  distance {1000 * (fit.distance_m - z):+6.1f} mm   "
                  f"(ref tilt {tilt:.2f} deg, ref dist "
                  f"{1000 * dev['reference_distance_error_m']:+.1f} mm, "
                  f"fb {100 * dev['fb_error']:+.2f} %)")


def _fit_sphere(p):
    a = np.c_[2 * p, np.ones(len(p))]
    x = np.linalg.lstsq(a, (p**2).sum(1), rcond=None)[0]
    c0 = x[:3]
    res = least_squares(lambda q: np.linalg.norm(p - q[:3], axis=1) - q[3],
                        np.r_[c0, np.sqrt(x[3] + c0 @ c0)])
    return res.x[:3], res.x[3]


def sphere_figures(seeds: list[int]) -> None:
    errs = []
    for seed in seeds:
        sim = Simulator(load_scene(SCENES / "sphere_on_wall.json"), seed=seed)
        frame = sim.render(0)
        mask = cv2.erode(sim.object_mask(0, "sphere").astype(np.uint8), np.ones((9, 9))) > 0
        _, r = _fit_sphere(_points(frame, mask))
        errs.append(1000 * (r - sim.truth(0)[1]["primitive"].radius_m))
    print(f"\nsphere r = 10.5 cm at 1.05 m, LSQ on depth (mask eroded 4 px), {len(seeds)} noise "
          f"seeds: radius error {np.mean(errs):+.2f} mm (|err| mean {np.mean(np.abs(errs)):.2f}"
          f" +- {np.std(np.abs(errs)):.2f} mm)")


def board_figures() -> None:
    sim = Simulator(load_scene(SCENES / "textured_board.json"))
    frame = sim.render(0)
    mask = cv2.erode(sim.object_mask(0, "board").astype(np.uint8), np.ones((9, 9))) > 0
    truth = sim.truth(0)[1]["primitive"]
    fit = Plane.fit(_points(frame, mask))
    ang = np.degrees(np.arccos(min(1.0, abs(fit.normal @ truth.normal))))
    print(f"textured board 0.6 x 0.45 m at 1.15 m, tilted 23 deg: LSQ plane normal {ang:.2f} deg,"
          f" distance {1000 * (fit.distance_m - truth.distance_m):+.1f} mm (paper, six boards: "
          "1.32 deg, 7.6 mm)")


def box_figures(seeds: list[int]) -> None:
    trimmed_sums, raw_sums = [], []
    for seed in seeds:
        sim = Simulator(load_scene(SCENES / "box_on_floor.json"), seed=seed)
        frame = sim.render(0)
        truth = sim.truth(0)[1]["primitive"].size_m
        near = cv2.dilate(sim.object_mask(0, "box").astype(np.uint8), np.ones((31, 31))) > 0
        floor = Plane.fit(_points(frame, sim.object_mask(0, "floor") & ~near))
        d = frame.depth_m()
        pts = frame.camera.ray_image() * d[..., None]
        ok = near & np.isfinite(d)
        height = np.where(ok, -floor.signed_distance(pts), np.nan)
        h_top = np.nanmedian(height[height > np.nanpercentile(height, 90)])
        top = ok & (np.abs(height - h_top) < 0.015)
        for _ in range(3):
            top = ok & (np.abs(Plane.fit(pts[top]).signed_distance(pts)) < 0.005)
        _, lab, stats, _ = cv2.connectedComponentsWithStats(top.astype(np.uint8), connectivity=4)
        top = lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        plane = Plane.fit(pts[top])
        h = float(np.median(-floor.signed_distance(pts[top])))
        e1 = np.cross(plane.normal, [1.0, 0, 0])
        e1 /= np.linalg.norm(e1)
        q = np.c_[pts[top] @ e1, pts[top] @ np.cross(plane.normal, e1)]
        _, (a, b), angle = cv2.minAreaRect(q.astype(np.float32))
        th = np.deg2rad(angle)
        r = q @ np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]]).T
        ext = (np.percentile(r, 99.5, axis=0) - np.percentile(r, 0.5, axis=0)) / 0.99
        trimmed_sums.append(1000 * np.abs(np.array([ext.max(), ext.min(), h]) - truth).sum())
        raw_sums.append(1000 * np.abs(np.array([max(a, b), min(a, b), h]) - truth).sum())
    print(f"box 32.4 x 26.4 x 10 cm, {len(seeds)} noise seeds, sum of |dimension errors|: "
          f"trimmed extents {np.mean(trimmed_sums):.1f} mm, raw min-area rectangle "
          f"{np.mean(raw_sums):.1f} mm")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--times", action="store_true", help="render times only")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    render_times(args.repeat)
    if not args.times:
        wall_figures([0, 1, 2], "astra")
        wall_figures([1], "kinect")
        sphere_figures([0, 1, 2])
        board_figures()
        box_figures([0, 1, 2])
    return 0


if __name__ == "__main__":
    sys.exit(main())
