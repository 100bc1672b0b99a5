"""Benchmark of the calibration (paper §4) on the simulator, side by side with its true calibration.

    .venv/bin/python benchmarks/calibrate.py [--quick] [--seed S]

One simulated unit (the refiner benchmark's, unit seed 7), factory-wrong
depth, reference planes at checkerboard accuracy (≈ 0.05°, 0.5 mm, the
simulator's ``reference_plane``):

1. calibrations from white walls: 20 walls at 0.7–1.7 m (±15° tilts); 5 of
   them sampled uniformly over the distances (paper §7.6); 10 walls at
   0.7–1.0 m only (paper §7.7);
2. the projector centre of each against the truth, and the time of the
   20-wall calibration;
3. the refiner issue's plane set — walls at 0.7–1.7 m with ±15° tilts and
   noise-textured boards before a wall, as in ``benchmarks/refine.py`` —
   refined (``core.refine``, ``fast``) from the least-squares plane of the
   depth inside the object's true pixels (eroded 5 px) with each
   calibration and with the simulator's exported true calibration; mean
   normal and distance errors, their reduction against the least-squares
   baseline, and the share of the true calibration's reduction kept; for
   the 0.7–1.0 m calibration also on the planes at 1.2–1.7 m alone;
4. camera intrinsics from 15 emitter-off checkerboard shots against the
   unit's true intrinsics.

``--quick`` (one to two minutes here) uses 6 / 5 / 4 calibration walls, 5
evaluation planes and 8 checkerboard shots; the full run takes under ten
minutes on two shared cores (2½ when they are quiet).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.measure import checkerboard_intrinsics, wall_shots
from core.calib_refine import CalibrationShot
from core.calibrate import CalibrationOptions, calibrate, shot_mask
from core.cost import erode_mask
from core.metrics import plane_errors
from core.primitives import Plane
from core.refine import refine
from drivers.sim import Simulator, parse_scene

UNIT = {"seed": 7}


def _scene(name: str, objects: list[dict], shots: list[dict]) -> dict:
    return {
        "format": "slcapture.scene/1",
        "name": name,
        "sensor": "astra",
        "unit": UNIT,
        "objects": objects,
        "shots": shots,
    }


WALL = {
    "name": "wall",
    "type": "plane",
    "normal": [0, 0, 1],
    "distance_m": 1.0,
    "material": {"albedo": 0.9},
}


def _walls(n: int, near: float, far: float, rng_seed: int) -> list[dict]:
    return wall_shots(n, near, far, rng_seed)


def _depth_m(frame) -> np.ndarray:
    return np.where(frame.depth > 0, frame.depth * frame.depth_unit_m, np.nan)


def calibration_shots(n: int, near: float, far: float, seed: int, rng_seed: int):
    """Emitter-on wall shots with the simulator's reference planes (checkerboard accuracy)."""
    sim = Simulator(parse_scene(_scene("cal", [WALL], _walls(n, near, far, rng_seed))), seed=seed)
    shots = []
    for k in range(n):
        f = sim.render(2 * k + 1)
        mask = shot_mask(f.ir, f.camera, f.reference_plane, _depth_m(f))
        shots.append(CalibrationShot(f.ir, f.reference_plane, mask, name=f"wall {k}"))
    return sim, shots


def evaluation_set(quick: bool, seed: int) -> list[dict]:
    """The refiner issue's plane set: walls and textured boards, LS initial planes, true masks."""
    board = {
        "name": "board",
        "type": "board",
        "center_m": [0, 0, 1.0],
        "rotvec_deg": [0, 0, 0],
        "size_m": [0.6, 0.45],
        "material": {
            "albedo": 0.85,
            "texture": {"type": "noise", "scale_m": 0.03, "contrast": 0.6, "seed": 11},
        },
    }
    poses = [
        ([0.02, -0.03, 0.9], [6, -22, 0]),
        ([-0.05, 0.02, 1.2], [-10, 15, 0]),
        ([0.04, 0.05, 1.45], [12, 8, 0]),
        ([0.0, 0.0, 1.05], [-5, -10, 0]),
    ]
    board_shots = [
        {"object": "board", "center_m": c, "rotvec_deg": r} for c, r in poses[: 1 if quick else 4]
    ]
    back = {
        "name": "wall",
        "type": "plane",
        "normal": [0, 0, 1],
        "distance_m": 1.9,
        "material": {"albedo": 0.6},
    }
    sets = [
        ("wall", _scene("walls", [WALL], _walls(4 if quick else 11, 0.7, 1.7, 1))),
        ("board", _scene("boards", [back, board], board_shots)),
    ]
    cases = []
    for name, doc in sets:
        sim = Simulator(parse_scene(doc), seed=seed)
        rays = sim.camera.ray_image()
        for k in range(len(doc["shots"])):
            f = sim.render(2 * k + 1)
            truth = sim.truth(2 * k + 1)
            j = next(i for i, t in enumerate(truth) if t["name"] == name)
            mask = erode_mask(sim.noise_free(k, True).labels == j, 5)
            depth = _depth_m(f)
            pts = (rays * depth[..., None])[mask & np.isfinite(depth)]
            cases.append(
                {
                    "kind": name,
                    "ir": f.ir,
                    "mask": mask,
                    "truth": truth[j]["primitive"],
                    "initial": Plane.fit(pts),
                }
            )
    return cases


def evaluate(cases: list[dict], cal) -> list[tuple[float, float]]:
    out = []
    for c in cases:
        r = refine(c["ir"], cal, c["initial"], mask=c["mask"])
        e = plane_errors(r.refined, c["truth"])
        out.append((e.angle_deg, 1e3 * e.distance_m))
    return out


def intrinsics(n: int, seed: int) -> dict:
    """Camera intrinsics from ``n`` emitter-off shots of the simulator's 9×7-square board
    (``benchmarks.measure.checkerboard_intrinsics``)."""
    res, found, truth = checkerboard_intrinsics(UNIT, None, "astra", seed, n)
    cam = res.camera
    return {
        "views": found,
        "of": n,
        "fx_rel": cam.fx / truth.fx - 1,
        "fy_rel": cam.fy / truth.fy - 1,
        "cx_px": cam.cx - truth.cx,
        "cy_px": cam.cy - truth.cy,
        "rms_px": res.rms_px,
    }


def _summary(errs: list[tuple[float, float]], base: list[tuple[float, float]]) -> tuple:
    a, d = np.mean([e[0] for e in errs]), np.mean([e[1] for e in errs])
    a0, d0 = np.mean([e[0] for e in base]), np.mean([e[1] for e in base])
    return a, d, 100 * (1 - a / a0), 100 * (1 - d / d0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a smaller set (about two minutes)")
    ap.add_argument("--seed", type=int, default=0, help="simulator noise seed (default 0)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    n_all, n_near = (6, 4) if args.quick else (20, 10)
    sim, shots_all = calibration_shots(n_all, 0.7, 1.7, args.seed, 11)
    _, shots_near = calibration_shots(n_near, 0.7, 1.0, args.seed, 12)
    pick5 = np.unique(np.round(np.linspace(0, n_all - 1, 5)).astype(int))
    shots_5 = [shots_all[i] for i in pick5]
    cases = evaluation_set(args.quick, args.seed)
    print(
        f"# {n_all + n_near + len(cases)} frames simulated in {time.perf_counter() - t0:.0f} s",
        file=sys.stderr,
    )
    true_cal = sim.true_calibration()
    cam = true_cal.camera
    opts = CalibrationOptions()
    cals = {}
    for name, shots in (
        (f"{n_all} walls 0.7-1.7 m", shots_all),
        ("5 walls 0.7-1.7 m", shots_5),
        (f"{n_near} walls 0.7-1.0 m", shots_near),
    ):
        t = time.perf_counter()
        cals[name] = (calibrate(cam, shots, opts), time.perf_counter() - t)
    base = [
        (
            plane_errors(c["initial"], c["truth"]).angle_deg,
            1e3 * plane_errors(c["initial"], c["truth"]).distance_m,
        )
        for c in cases
    ]
    results = {"true calibration": evaluate(cases, true_cal)}
    for name, (cal, _) in cals.items():
        results[name] = evaluate(cases, cal)
    far = [i for i, c in enumerate(cases) if c["truth"].distance_m >= 1.2]

    print(
        f"\nslcapture calibration benchmark ({'quick' if args.quick else 'full'} set, "
        f"seed {args.seed}, unit seed {UNIT['seed']}); {len(cases)} evaluation planes "
        f"({sum(c['kind'] == 'wall' for c in cases)} walls, "
        f"{sum(c['kind'] == 'board' for c in cases)} textured boards)\n"
    )
    c_true = true_cal.projector_center_c
    print("| calibration | shots | time [s] | centre error [mm] (x, y, z) | |error| [mm] |")
    print("|---|---|---|---|---|")
    for name, (cal, dt) in cals.items():
        e = (cal.projector_center_c - c_true) * 1e3
        print(
            f"| {name} | {cal.quality['images_used']} | {dt:.0f} | "
            f"{e[0]:+.2f}, {e[1]:+.2f}, {e[2]:+.2f} | {np.linalg.norm(e):.2f} |"
        )
    a0, d0 = np.mean([b[0] for b in base]), np.mean([b[1] for b in base])
    _, _, tga, tgd = _summary(results["true calibration"], base)
    print(f"\nplanes: least-squares baseline normal {a0:.3f} deg, distance {d0:.2f} mm\n")
    print(
        "| refined with | normal [deg] | gain | distance [mm] | gain | "
        "share of the true gain (normal, distance) |"
    )
    print("|---|---|---|---|---|---|")
    for name, errs in results.items():
        a, d, ga, gd = _summary(errs, base)
        share = (
            "—" if name == "true calibration" else f"{100 * ga / tga:.0f} %, {100 * gd / tgd:.0f} %"
        )
        print(f"| {name} | {a:.3f} | {ga:.0f} % | {d:.2f} | {gd:.0f} % | {share} |")
    if far:
        fb = [base[i] for i in far]
        print(
            f"\nplanes at 1.2-1.7 m only ({len(far)}): baseline normal "
            f"{np.mean([b[0] for b in fb]):.3f} deg, distance {np.mean([b[1] for b in fb]):.2f} mm"
        )
        print("| refined with | normal [deg] | gain | distance [mm] | gain |")
        print("|---|---|---|---|---|")
        for name, errs in results.items():
            a, d, ga, gd = _summary([errs[i] for i in far], fb)
            print(f"| {name} | {a:.3f} | {ga:.0f} % | {d:.2f} | {gd:.0f} % |")
    intr = intrinsics(8 if args.quick else 15, args.seed)
    print(
        f"\ncamera intrinsics from {intr['views']} of {intr['of']} checkerboard shots (brown): "
        f"fx {100 * intr['fx_rel']:+.3f} %, fy {100 * intr['fy_rel']:+.3f} %, "
        f"cx {intr['cx_px']:+.2f} px, cy {intr['cy_px']:+.2f} px, RMS {intr['rms_px']:.3f} px"
    )
    print(f"\n# total {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
