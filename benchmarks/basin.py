"""Convergence basin: refine from the truth perturbed by realistic initial errors.

    .venv/bin/python benchmarks/basin.py [--quick] [--seed S] [--trials N] [--png PATH]
        [--only box|sphere|plane]

Frames of the ideal simulator (one Astra unit, seed 61, the exported true calibration):
boxes of 32.4 × 26.4 × 10 cm on a floor seen by a station camera (1.4 and 1.7 m above it,
a few degrees off vertical), spheres of r = 10.5 cm at 0.9 and 1.15 m before a wall, and
white walls at 1.0 and 1.6 m tilted by about 10° (one frame of each with ``--quick``).
Each frame is refined (``benchmarks.measure.refine_primitive``; boxes on the floor
detected in the frame's depth, spheres before the detected wall, planes inside the wall's
true pixels eroded by 5 px) once from the truth — its end is the reference — and from the
truth perturbed at fractions 0.25, 0.5, 0.75 and 1 of realistic initial errors:

- boxes: the centre moved along the floor by 40 mm (random direction), each dimension
  by ±20 mm (random signs; the box keeps standing on the floor), the yaw by ±5°;
- spheres: the centre by 10 mm (random direction), the radius by ±3 mm;
- planes: the normal tilted by 2° (random axis), the distance by ±30 mm.

A run succeeds when it ends within 1 mm (every centre coordinate, dimension, radius,
distance) and 0.1° (yaw, normal) of the reference end. It ended worse than it started
when its largest deviation from the reference, in units of those thresholds, grew by more
than half a threshold (noise); "limited by" names the component that was largest in the
failed runs at the full magnitude. The boxes' runs are judged a second time with the yaw
left out ("box, yaw aside").
Prints the success rate per primitive and magnitude (target ≥ 95 %) and the count of
runs that ended worse, and draws success against the perturbation's size into a PNG
(``docs/basin.png``; matplotlib when installed, else OpenCV drawing).
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.measure import box_on_floor, box_scene, depth_m, floor_frame, refine_primitive
from core.cost import erode_mask
from core.detect import DetectionError, detect_box, detect_sphere
from core.primitives import Cuboid, Plane, Sphere
from core.refine import RefineError
from core.transforms import rotvec_to_matrix
from drivers.sim import Simulator, parse_scene

UNIT_SEED = 61
FRACTIONS = (0.25, 0.5, 0.75, 1.0)
# full magnitudes of the initial errors (metres, radians)
BOX_CENTER_M, BOX_DIM_M, BOX_YAW = 0.040, 0.020, np.deg2rad(5.0)
SPHERE_CENTER_M, SPHERE_RADIUS_M = 0.010, 0.003
PLANE_TILT, PLANE_DISTANCE_M = np.deg2rad(2.0), 0.030
# success: within these of where the refinement from the truth ends
TOL_M, TOL_RAD = 0.001, np.deg2rad(0.1)
DEFAULT_PNG = Path(__file__).resolve().parent.parent / "docs" / "basin.png"


@dataclass
class Frame:
    """One rendered frame to refine: its IR, calibration, truth, background and mask."""

    kind: str
    name: str
    ir: np.ndarray
    calibration: object
    truth: object
    background: Plane | None
    mask: np.ndarray | None


def _box_frames(n: int, seed: int) -> list[Frame]:
    out = []
    for height, tilt_deg, yaw_deg in [(1.4, 4.0, 25.0), (1.7, 7.0, -40.0)][:n]:
        normal = rotvec_to_matrix([np.deg2rad(tilt_deg), 0.0, 0.0]) @ np.array([0.0, 0.0, 1.0])
        floor = Plane(normal, height)
        box = box_on_floor(normal, height, (0.324, 0.264, 0.1), np.deg2rad(yaw_deg),
                           normal * height)
        doc = box_scene(floor, box, unit={"seed": UNIT_SEED}, realistic=False, name="basin box")
        sim = Simulator(parse_scene(doc, "basin box"), seed=seed)
        f = sim.render(0)
        cal = sim.true_calibration()
        try:
            det = detect_box(depth_m(f), cal.camera)
        except DetectionError as exc:
            print(f"  box at {height} m: no floor detected ({exc}); skipped", file=sys.stderr)
            continue
        truth = next(t for t in sim.truth(0) if t["kind"] == "cuboid")["primitive"]
        out.append(Frame("box", f"box at {height} m", f.ir, cal, truth,
                         det.extra["floor_plane"], None))
    return out


def _sphere_frames(n: int, seed: int) -> list[Frame]:
    out = []
    for center in [(0.03, -0.02, 0.9), (-0.06, 0.04, 1.15)][:n]:
        doc = {"format": "slcapture.scene/1", "name": "basin sphere", "sensor": "astra",
               "unit": {"seed": UNIT_SEED},
               "objects": [{"name": "wall", "type": "plane", "normal": [0, 0, 1],
                            "distance_m": center[2] + 0.45, "material": {"albedo": 0.8}},
                           {"name": "ball", "type": "sphere", "center_m": list(center),
                            "radius_m": 0.105, "material": {"albedo": 0.9}}]}
        sim = Simulator(parse_scene(doc, "basin sphere"), seed=seed)
        f = sim.render(0)
        cal = sim.true_calibration()
        try:
            det = detect_sphere(depth_m(f), cal.camera)
        except DetectionError as exc:
            print(f"  sphere at {center[2]} m: not detected ({exc}); skipped", file=sys.stderr)
            continue
        truth = next(t for t in sim.truth(0) if t["kind"] == "sphere")["primitive"]
        out.append(Frame("sphere", f"sphere at {center[2]} m", f.ir, cal, truth,
                         det.extra.get("background_plane"), None))
    return out


def _plane_frames(n: int, seed: int) -> list[Frame]:
    out = []
    for distance, tilt in [(1.0, (8.0, -6.0)), (1.6, (-5.0, 9.0))][:n]:
        normal = rotvec_to_matrix(np.deg2rad([tilt[0], tilt[1], 0.0])) @ np.array([0, 0, 1.0])
        doc = {"format": "slcapture.scene/1", "name": "basin wall", "sensor": "astra",
               "unit": {"seed": UNIT_SEED},
               "objects": [{"name": "wall", "type": "plane", "normal": normal.tolist(),
                            "distance_m": distance, "material": {"albedo": 0.9}}]}
        sim = Simulator(parse_scene(doc, "basin wall"), seed=seed)
        f = sim.render(0)
        mask = erode_mask(sim.labels(0) == 0, 5)
        out.append(Frame("plane", f"wall at {distance} m", f.ir, sim.true_calibration(),
                         sim.truth(0)[0]["primitive"], None, mask))
    return out


def _unit(rng: np.random.Generator, n: int = 3) -> np.ndarray:
    v = rng.normal(size=n)
    return v / np.linalg.norm(v)


def perturb(truth, fraction: float, rng: np.random.Generator):
    """``truth`` moved by ``fraction`` of the realistic initial errors (module docstring)."""
    if isinstance(truth, Cuboid):
        up = truth.rotation[:, 2]
        floor_n = -up
        e1, e2, _ = floor_frame(floor_n)
        a = rng.uniform(0, 2 * np.pi)
        shift = fraction * BOX_CENTER_M * (np.cos(a) * e1 + np.sin(a) * e2)
        dsize = fraction * BOX_DIM_M * rng.choice([-1.0, 1.0], 3)
        size = truth.size_m + dsize
        turn = rotvec_to_matrix(up * fraction * BOX_YAW * rng.choice([-1.0, 1.0]))
        center = truth.center_m + shift + up * dsize[2] / 2  # the bottom stays on the floor
        return Cuboid(center, turn @ truth.rotation, size)
    if isinstance(truth, Sphere):
        return Sphere(truth.center_m + fraction * SPHERE_CENTER_M * _unit(rng),
                      truth.radius_m + fraction * SPHERE_RADIUS_M * rng.choice([-1.0, 1.0]))
    axis = np.cross(truth.normal, _unit(rng))
    axis /= np.linalg.norm(axis)
    normal = rotvec_to_matrix(axis * fraction * PLANE_TILT) @ truth.normal
    return Plane(normal, truth.distance_m + fraction * PLANE_DISTANCE_M
                 * rng.choice([-1.0, 1.0]))


def _long_axis_angle(a: Cuboid, b: Cuboid) -> float:
    """Angle (radians, mod π) between the longer horizontal axes of two boxes."""
    def long_axis(box: Cuboid) -> np.ndarray:
        return box.rotation[:, int(np.argmax(box.size_m[:2]))]
    c = abs(float(long_axis(a) @ long_axis(b)))
    return float(np.arccos(min(c, 1.0)))


def deviation_parts(estimate, reference) -> dict[str, float]:
    """Deviations of ``estimate`` from ``reference`` per component, in units of the success
    thresholds (1 mm for lengths, 0.1° for angles)."""
    if isinstance(reference, Cuboid):
        dims = np.abs(np.sort(estimate.size_m[:2]) - np.sort(reference.size_m[:2]))
        d = np.abs(estimate.center_m - reference.center_m) / TOL_M
        return {"centre": float(d.max()), "length/width": float(dims.max() / TOL_M),
                "height": abs(estimate.size_m[2] - reference.size_m[2]) / TOL_M,
                "yaw": _long_axis_angle(estimate, reference) / TOL_RAD}
    if isinstance(reference, Sphere):
        return {"centre": float(np.abs(estimate.center_m - reference.center_m).max() / TOL_M),
                "radius": abs(estimate.radius_m - reference.radius_m) / TOL_M}
    angle = float(np.arccos(np.clip(estimate.normal @ reference.normal, -1.0, 1.0)))
    return {"normal": angle / TOL_RAD,
            "distance": abs(estimate.distance_m - reference.distance_m) / TOL_M}


def deviation(estimate, reference) -> float:
    """The largest of :func:`deviation_parts`; success is ≤ 1."""
    return float(max(deviation_parts(estimate, reference).values()))


def limiting(estimate, reference) -> str:
    """The component with the largest deviation."""
    parts = deviation_parts(estimate, reference)
    return max(parts, key=parts.get)


def run(frames: list[Frame], trials: int, seed: int, log) -> dict:
    """``{kind: {fraction: [(deviation at start, deviation at end), …]}}`` and the
    reference ends' drift from the truth."""
    out: dict = {}
    for fr in frames:
        ref = refine_primitive(fr.ir, fr.calibration, fr.truth, fr.background, fr.mask).refined
        log(f"  {fr.name}: from the truth it ends {deviation(ref, fr.truth):.2f} thresholds "
            "away from it")
        rng = np.random.default_rng([seed, zlib.crc32(fr.name.encode())])
        for f in FRACTIONS:
            for _ in range(trials):
                start = perturb(fr.truth, f, rng)
                try:
                    end = refine_primitive(fr.ir, fr.calibration, start, fr.background,
                                           fr.mask).refined
                    run_ = (deviation(start, ref), deviation(end, ref), limiting(end, ref))
                    ends = deviation_parts(end, ref)
                except RefineError:  # refused: a failure, not worse than the start
                    run_ = (deviation(start, ref), deviation(start, ref), "refused")
                    ends = deviation_parts(start, ref)
                out.setdefault(fr.kind, {}).setdefault(f, []).append(run_)
                if fr.kind == "box":  # the same runs judged without the yaw
                    starts = deviation_parts(start, ref)
                    aside = [k for k in ends if k != "yaw"]
                    end_wo = max(ends[k] for k in aside)
                    out.setdefault("box, yaw aside", {}).setdefault(f, []).append(
                        (max(starts[k] for k in aside), end_wo,
                         max(aside, key=ends.get) if run_[2] != "refused" else "refused"))
        log(f"  {fr.name}: " + ", ".join(
            f"{f:g}: {np.mean([r[1] <= 1.0 for r in out[fr.kind][f][-trials:]]) * 100:.0f} %"
            for f in FRACTIONS))
    return out


WORSE_MARGIN = 0.5  # thresholds: a run ended worse when it grew by more than this (noise)


def table(results: dict) -> str:
    head = ("| primitive | runs per size | " + " | ".join(f"success at {f:g}" for f in FRACTIONS)
            + " | ended worse than started | median end deviation at 1 | limited by (at 1) |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for kind, by_f in results.items():
        cells = [f"{100 * np.mean([r[1] <= 1.0 for r in by_f[f]]):.0f} %" for f in FRACTIONS]
        runs = [r for f in FRACTIONS for r in by_f[f]]
        worse = sum(r[1] > r[0] + WORSE_MARGIN for r in runs)
        med = np.median([r[1] for r in by_f[1.0]])
        names = [r[2] for r in by_f[1.0] if r[1] > 1.0]
        limit = ", ".join(f"{n} {names.count(n)}" for n in dict.fromkeys(names)) or "—"
        lines.append(f"| {kind} | {len(by_f[FRACTIONS[0]])} | " + " | ".join(cells)
                     + f" | {worse} of {len(runs)} | {med:.2f} thresholds | {limit} |")
    return "\n".join(lines)


COLOURS = {"box": (40, 40, 200), "box, yaw aside": (160, 40, 160), "sphere": (40, 160, 40),
           "plane": (200, 90, 20)}  # BGR


def draw_png(results: dict, path: Path, title: str) -> Path:
    """Success rate against the perturbation (fraction of the realistic initial errors)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rates = {k: [100 * np.mean([r[1] <= 1.0 for r in by_f[f]]) for f in FRACTIONS]
             for k, by_f in results.items()}
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        plt = None
    if plt is not None:
        fig, ax = plt.subplots(figsize=(6, 4))
        for k, r in rates.items():
            ax.plot(FRACTIONS, r, "o-", label=k)
        ax.axhline(95, ls="--", c="grey")
        ax.set(xlabel="perturbation (fraction of the realistic initial error)",
               ylabel="success [%]", ylim=(0, 105), title=title)
        ax.legend()
        fig.savefig(path, dpi=100)
        plt.close(fig)
        return path
    w, h, left, right, top, bottom = 680, 420, 70, 170, 40, 60
    img = np.full((h, w, 3), 255, np.uint8)

    def xy(f: float, r: float) -> tuple[int, int]:
        return (int(left + f / 1.0 * (w - left - right)),
                int(top + (1 - r / 100.0) * (h - top - bottom)))

    cv2.rectangle(img, xy(0, 100), xy(1.0, 0), (0, 0, 0), 1)
    for r in (0, 25, 50, 75, 100):
        cv2.putText(img, f"{r}", (xy(0, r)[0] - 35, xy(0, r)[1] + 5), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for f in (0, *FRACTIONS):
        cv2.putText(img, f"{f:g}", (xy(f, 0)[0] - 12, xy(f, 0)[1] + 20),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    a, b = xy(0, 95), xy(1.0, 95)
    for x in range(a[0], b[0], 12):
        cv2.line(img, (x, a[1]), (min(x + 6, b[0]), a[1]), (150, 150, 150), 1)
    for i, (k, r) in enumerate(rates.items()):
        pts = [xy(f, v) for f, v in zip(FRACTIONS, r, strict=True)]
        for p, q in itertools.pairwise(pts):
            cv2.line(img, p, q, COLOURS.get(k, (0, 0, 0)), 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 4, COLOURS.get(k, (0, 0, 0)), -1, cv2.LINE_AA)
        cv2.putText(img, k, (w - right + 12, top + 20 + 22 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    COLOURS.get(k, (0, 0, 0)), 2, cv2.LINE_AA)
    cv2.putText(img, title, (left + 90, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.putText(img, "perturbation (fraction of the realistic initial error)",
                (left + 40, h - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "success %", (5, top - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cannot write {path}")
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="one frame per primitive, 3 runs per size (default 2 frames, 6 runs)")
    ap.add_argument("--seed", type=int, default=0, help="noise and perturbation seed")
    ap.add_argument("--trials", type=int, default=None, help="runs per frame and size")
    ap.add_argument("--png", type=Path, default=DEFAULT_PNG, help=f"default {DEFAULT_PNG}")
    ap.add_argument("--only", choices=("box", "sphere", "plane"), default=None,
                    help="one primitive's frames alone")
    args = ap.parse_args(argv)
    print("$ " + " ".join(["python", "benchmarks/basin.py", *(argv or sys.argv[1:])]))
    n = 1 if args.quick else 2
    trials = args.trials or (3 if args.quick else 6)
    t0 = time.perf_counter()

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    make = {"box": _box_frames, "sphere": _sphere_frames, "plane": _plane_frames}
    frames = [f for kind, frames_of in make.items() if args.only in (None, kind)
              for f in frames_of(n, args.seed)]
    results = run(frames, trials, args.seed, log)
    print(table(results))
    png = draw_png(results, args.png, f"convergence basin ({'quick' if args.quick else 'full'},"
                                      f" seed {args.seed})")
    print(f"\n{len(frames)} frames × {len(FRACTIONS)} sizes × {trials} runs, "
          f"{time.perf_counter() - t0:.0f} s in all (seed {args.seed}); success = within 1 mm "
          f"and 0.1° of where the refinement from the truth ends; PNG: {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
