"""Benchmark of the refiner on simulated frames: ``fast`` vs ``paper`` side by side.

    .venv/bin/python benchmarks/refine.py [--quick] [--seed S] [--cold]

Generates its set with the simulator (``drivers.sim``) — white walls at
several distances and tilts, noise-textured boards before a wall, spheres of
r = 10.5 cm at 0.75–1.3 m before a wall, 32.4 × 26.4 × 10 cm boxes on a floor
(10 poses: camera pitch 35–55° to the floor, floor at 0.7–1.0 m, yaws −70…75°)
— and refines each object from the same initial estimate, with the simulator's
exported true calibration, by three methods: ``paper`` (the paper's fixed-step gradient
descent), ``paper+Armijo`` (the same with our Armijo step search: a stronger baseline
than the paper's) and ``fast``:

- planes: the least-squares plane of the device depth inside the object's
  true pixels (eroded by 5 px), as the paper's baseline; the refinement mask
  is the same eroded set;
- spheres: ``core.detect.detect_sphere`` (background plane removed, RANSAC
  2.5 mm, as the paper); refined without a mask (the refiner's default), with
  the detector's background plane (``fast`` renders it; ``paper`` does not);
- boxes: ``core.detect.detect_box`` (top plane, floor with the top's normal,
  minimum-area rectangle, Horn); refined without a mask, with the detected floor.

Errors against the simulator's ground truth (``core.metrics``); times are
warm (the first refinement of a camera builds its ray and pattern caches and
is not counted). Besides the wall-time ratio, "at its accuracy" compares ``fast`` with
each baseline at equal accuracy: the sum of the baseline's times over the sum of the
times ``fast`` needs to first reach, in both errors, what the baseline ended with on that
frame (``refine(on_iterate=...)`` records every step; ``fast``'s whole time where it
never gets there), with how many frames each reached the other's final accuracy.
Prints two tables (errors; times and speed-ups); the full run takes about five
minutes, ``--quick`` about a minute and a half.

``--cold`` prints instead, per fixture recording (wall, sphere, box; true calibration), the
first refinement in a fresh process (cold) beside the mean of the next three (warm), each
without and with ``core.refine.prepare`` run first, as ``slcapture refine`` does in a
thread beside its detection: wall and CPU times and page faults (the fresh memory a first
call touches, which no cache keeps), side by side in the same child processes.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from core.cost import erode_mask
from core.detect import DetectionError, detect_box, detect_sphere
from core.metrics import cuboid_errors, plane_errors, sphere_errors
from core.primitives import Plane
from core.refine import refine
from core.transforms import rotvec_to_matrix
from drivers.sim import Simulator, parse_scene

UNIT = {"seed": 7}


def _wall_shots(quick: bool) -> list[dict]:
    rng = np.random.default_rng(1)
    dists = np.linspace(0.7, 1.7, 4 if quick else 11)
    shots = []
    for d in dists:
        tilt = np.deg2rad(rng.uniform(-15, 15, 2))
        n = rotvec_to_matrix([tilt[0], tilt[1], 0.0]) @ np.array([0.0, 0.0, 1.0])
        shots.append({"object": "wall", "normal": n.tolist(), "distance_m": float(d)})
    return shots


def _board_shots(quick: bool) -> list[dict]:
    poses = [([0.02, -0.03, 0.9], [6, -22, 0]), ([-0.05, 0.02, 1.2], [-10, 15, 0]),
             ([0.04, 0.05, 1.45], [12, 8, 0]), ([0.0, 0.0, 1.05], [-5, -10, 0])]
    return [{"object": "board", "center_m": c, "rotvec_deg": r}
            for c, r in poses[: 2 if quick else 4]]


def _scene(name: str, objects: list[dict], shots: list[dict] | None = None) -> dict:
    doc = {"format": "slcapture.scene/1", "name": name, "sensor": "astra", "unit": UNIT,
           "objects": objects}
    if shots:
        doc["shots"] = shots
    return doc


def _sphere_scenes(quick: bool) -> list[dict]:
    rng = np.random.default_rng(2)
    zs = np.linspace(0.75, 1.3, 3 if quick else 8)
    out = []
    for k, z in enumerate(zs):
        c = [float(rng.uniform(-0.12, 0.12) * z), float(rng.uniform(-0.08, 0.08) * z), float(z)]
        out.append(_scene(f"sphere_{k}", [
            {"name": "wall", "type": "plane", "normal": [0, 0, 1], "distance_m": z + 0.45,
             "material": {"albedo": 0.8}},
            {"name": "ball", "type": "sphere", "center_m": c, "radius_m": 0.105,
             "material": {"albedo": 0.9}}]))
    return out


def _box_scenes(quick: bool) -> list[dict]:
    # (camera pitch to the floor [deg], floor distance [m], yaw [deg], shift along the floor [m])
    poses = [(45, 0.85, 20, (0.0, 0.0)), (45, 0.85, -35, (0.06, -0.05)),
             (45, 0.85, 60, (-0.08, 0.04)), (45, 0.85, 5, (0.03, 0.08)),
             (45, 0.85, -70, (-0.04, -0.06)), (45, 0.85, 40, (0.1, 0.0)),
             (35, 0.75, 15, (0.02, 0.03)), (55, 0.95, -25, (-0.05, 0.02)),
             (40, 1.0, 75, (0.04, -0.04)), (50, 0.7, -50, (0.0, 0.05))]
    size = np.array([0.324, 0.264, 0.1])
    out = []
    for k, (pitch_deg, d, yaw, shift) in enumerate(poses[: 2 if quick else len(poses)]):
        pitch = np.deg2rad(pitch_deg)
        n = np.array([0.0, np.sin(pitch), np.cos(pitch)])  # floor normal, away from the camera
        up = -n
        e1 = np.array([1.0, 0.0, 0.0])
        e2 = np.cross(up, e1)
        a = np.deg2rad(yaw)
        a1 = np.cos(a) * e1 + np.sin(a) * e2
        a2 = np.cross(up, a1)
        foot = np.array([0.0, 0.0, d / n[2]]) + shift[0] * e1 + shift[1] * e2
        center = foot + up * size[2] / 2
        out.append(_scene(f"box_{k}", [
            {"name": "floor", "type": "plane", "normal": n.tolist(), "distance_m": d,
             "material": {"albedo": 0.55}},
            {"name": "box", "type": "box", "center_m": center.tolist(),
             "rotation": np.stack([a1, a2, up], axis=1).tolist(), "size_m": size.tolist(),
             "material": {"albedo": 0.8}}]))
    return out


@dataclass
class Case:
    category: str
    kind: str
    ir: np.ndarray
    calibration: object
    truth: object
    initial: object
    mask: np.ndarray | None
    background: Plane | None = None
    results: dict = field(default_factory=dict)
    traces: dict = field(default_factory=dict)  # method -> [(seconds since the call, primitive)]


def _frames(sim: Simulator):
    """(frame index, shot) of the emitter-on frames."""
    if sim.scene.shots:
        return [(2 * k + 1, k) for k in range(len(sim.scene.shots))]
    return [(0, None)]


def _depth_m(frame) -> np.ndarray:
    return np.where(frame.depth > 0, frame.depth * frame.depth_unit_m, np.nan)


def build_cases(quick: bool, seed: int) -> list[Case]:
    cases: list[Case] = []
    t0 = time.perf_counter()
    plane_scenes = [
        ("walls", _scene("walls", [{"name": "wall", "type": "plane", "normal": [0, 0, 1],
                                    "distance_m": 1.0, "material": {"albedo": 0.9}}],
                         _wall_shots(quick)), "wall"),
        ("textured boards", _scene("boards", [
            {"name": "wall", "type": "plane", "normal": [0, 0, 1], "distance_m": 1.9,
             "material": {"albedo": 0.6}},
            {"name": "board", "type": "board", "center_m": [0, 0, 1.0], "rotvec_deg": [0, 0, 0],
             "size_m": [0.6, 0.45],
             "material": {"albedo": 0.85, "texture": {"type": "noise", "scale_m": 0.03,
                                                      "contrast": 0.6, "seed": 11}}}],
            _board_shots(quick)), "board"),
    ]
    for category, doc, name in plane_scenes:
        sim = Simulator(parse_scene(doc, category), seed=seed)
        cal = sim.true_calibration()
        rays = cal.camera.ray_image()
        for index, shot in _frames(sim):
            frame = sim.render(index)
            truth = sim.truth(index)
            k = next(i for i, t in enumerate(truth) if t["name"] == name)
            labels = sim.noise_free(shot, True).labels
            mask = erode_mask(labels == k, 5)
            depth = _depth_m(frame)
            pts = (rays * depth[..., None])[mask & np.isfinite(depth)]
            cases.append(Case(category, "plane", frame.ir, cal, truth[k]["primitive"],
                              Plane.fit(pts), mask))
    for category, docs, kind in (("spheres", _sphere_scenes(quick), "sphere"),
                                 ("boxes", _box_scenes(quick), "cuboid")):
        for doc in docs:
            sim = Simulator(parse_scene(doc, doc["name"]), seed=seed)
            cal = sim.true_calibration()
            frame = sim.render(0)
            truth = next(t for t in sim.truth(0) if t["kind"] == kind)["primitive"]
            try:
                det = (detect_sphere if kind == "sphere" else detect_box)(_depth_m(frame),
                                                                          cal.camera)
            except DetectionError as exc:
                print(f"  {doc['name']}: detection failed ({exc}); skipped", file=sys.stderr)
                continue
            background = det.extra.get("background_plane", det.extra.get("floor_plane"))
            cases.append(Case(category, kind, frame.ir, cal, truth, det.primitive, None,
                              background))
    print(f"# {len(cases)} frames simulated in {time.perf_counter() - t0:.0f} s",
          file=sys.stderr)
    return cases


def _errors(case: Case, primitive) -> tuple[float, float]:
    if case.kind == "plane":
        e = plane_errors(primitive, case.truth)
        return e.angle_deg, abs(e.distance_m) * 1000
    if case.kind == "sphere":
        e = sphere_errors(primitive, case.truth)
        return abs(e.radius_m) * 1000, e.center_m * 1000
    e = cuboid_errors(primitive, case.truth)
    return e.dimension_m * 1000, e.center_m * 1000


METHODS = {
    "paper": {"method": "paper"},
    "paper+Armijo": {"method": "paper", "paper_line_search": True},
    "fast": {"method": "fast"},
}
"""The columns: the paper's fixed-step gradient descent, the same with our Armijo step
search (a stronger baseline than the paper's), and ``fast``."""


def time_to_accuracy(case: Case, method: str, target: tuple[float, float]) -> float | None:
    """Seconds until ``method``'s first step whose estimate is at least as accurate as
    ``target`` in both errors (``None`` if none is: the estimate never got there)."""
    for t, primitive in case.traces[method]:
        if all(e <= g for e, g in zip(_errors(case, primitive), target, strict=True)):
            return t
    return None


def equal_accuracy(group: list[Case], baseline: str) -> tuple[float, int, int]:
    """(Σ ``baseline`` time / Σ fast time to ``baseline``'s final accuracy, frames where
    fast got there, frames where ``baseline`` got to fast's final accuracy). Where fast
    never gets there its whole time counts."""
    t_fast, reached, base_reached = 0.0, 0, 0
    for case in group:
        t = time_to_accuracy(case, "fast", _errors(case, case.results[baseline].refined))
        reached += t is not None
        t_fast += case.results["fast"].elapsed_s if t is None else t
        base_reached += time_to_accuracy(
            case, baseline, _errors(case, case.results["fast"].refined)) is not None
    t_base = sum(c.results[baseline].elapsed_s for c in group)
    return t_base / t_fast, reached, base_reached


METRICS = {"plane": ("normal [deg]", "distance [mm]"), "sphere": ("radius [mm]", "centre [mm]"),
           "cuboid": ("dims sum [mm]", "centre [mm]")}


def run(cases: list[Case], methods: tuple[str, ...]) -> None:
    # warm the per-camera caches (rays, pattern lookups) once per calibration
    warmed = set()
    for case in cases:
        if id(case.calibration) not in warmed:
            refine(case.ir, case.calibration, case.initial, case.mask, "fast",
                   background=case.background)
            warmed.add(id(case.calibration))
        for method in methods:
            trace: list = []
            t0 = time.perf_counter()
            r = refine(case.ir, case.calibration, case.initial, case.mask,
                       background=case.background,
                       on_iterate=lambda p, _c, t0=t0, trace=trace: trace.append(
                           (time.perf_counter() - t0, p)), **METHODS[method])
            case.results[method] = r
            case.traces[method] = trace
        print(f"  {case.category:16s} " + "  ".join(
            f"{m}: {_errors(case, case.results[m].refined)[0]:.3f}/"
            f"{_errors(case, case.results[m].refined)[1]:.3f} "
            f"({case.results[m].elapsed_s * 1000:.0f} ms, {case.results[m].iterations} it)"
            for m in methods)
            + f"  initial {_errors(case, case.initial)[0]:.3f}/"
              f"{_errors(case, case.initial)[1]:.3f}", file=sys.stderr)


def _groups(cases: list[Case]) -> list[list[Case]]:
    return [[c for c in cases if c.category == category]
            for category in dict.fromkeys(c.category for c in cases)]


def accuracy_table(cases: list[Case], methods: tuple[str, ...]) -> str:
    """Mean errors per set and method, with the change from the initial estimates."""
    head = "| set | n | error | initial | " + " | ".join(methods) + " |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for group in _groups(cases):
        init = np.array([_errors(c, c.initial) for c in group])
        for j, metric in enumerate(METRICS[group[0].kind]):
            b = init[:, j].mean()
            cells = []
            for m in methods:
                a = np.mean([_errors(c, c.results[m].refined)[j] for c in group])
                cells.append(f"{a:.3f} ({(a - b) / b * 100:+.0f} %)")
            lines.append(f"| {group[0].category if j == 0 else ''} | "
                         f"{len(group) if j == 0 else ''} | {metric} | {b:.3f} | "
                         + " | ".join(cells) + " |")
    return "\n".join(lines)


def speed_table(cases: list[Case], methods: tuple[str, ...]) -> str:
    """Mean time and iterations per set and method, and fast's speed-up over each baseline:
    in wall time, and at the baseline's final accuracy (``equal_accuracy``)."""
    bases = [m for m in methods if m != "fast"]
    head = ("| set | " + " | ".join(f"{m} ms (iterations)" for m in methods) + " | "
            + " | ".join(f"fast vs {m}: wall time / at its accuracy" for m in bases) + " |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for group in _groups(cases):
        t = {m: np.mean([c.results[m].elapsed_s for c in group]) * 1000 for m in methods}
        it = {m: np.mean([c.results[m].iterations for c in group]) for m in methods}
        cells = [f"{t[m]:.0f} ({it[m]:.0f})" for m in methods]
        for m in bases:
            speedup, reached, base_reached = equal_accuracy(group, m)
            cells.append(f"{t[m] / t['fast']:.1f}× / {speedup:.0f}× (fast there "
                         f"{reached}/{len(group)}, {m} at fast's {base_reached}/{len(group)})")
        lines.append(f"| {group[0].category} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


_COLD_CHILD = """
import json, resource, sys, time
sys.path.insert(0, {root!r})
from core.detect import detect_primitive
from core.refine import prepare, refine
from drivers.storage import load_calibration, load_recording
frame = load_recording({rec!r}).load_frame(0)
cal = load_calibration({cal!r})
det = detect_primitive({kind!r}, frame.depth_m(), cal.camera, None)
extra = det.extra
bg = None if {kind!r} == "plane" else extra.get("background_plane", extra.get("floor_plane"))
prep = 0.0
if {prepare}:
    c0 = time.process_time()
    prepare(cal, {kind!r}, bg is not None)
    prep = time.process_time() - c0
rows = []
for _ in range(4):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    t0, c0 = time.perf_counter(), time.process_time()
    refine(frame.ir, cal, det.primitive, background=bg)
    rows.append((time.perf_counter() - t0, time.process_time() - c0,
                 resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0))
print(json.dumps({{"rows": rows, "prepare_cpu_s": prep}}))
"""


def cold_table() -> str:
    """Cold (first in a fresh process) vs warm refinements of the fixture recordings."""
    import json
    import subprocess

    root = Path(__file__).resolve().parent.parent
    fx = root / "fixtures" / "recordings"
    cal = str(fx / "true_calibration" / "calibration.json")
    lines = ["| recording | prepare | cold wall / CPU ms | warm wall / CPU ms | cold/warm CPU "
             "| page faults cold / warm | prepare CPU ms |", "|---|---|---|---|---|---|---|"]
    for name, kind in (("wall", "plane"), ("sphere", "sphere"), ("box", "cuboid")):
        for prep in (False, True):
            code = _COLD_CHILD.format(root=str(root), rec=str(fx / name), cal=cal, kind=kind,
                                      prepare=prep)
            out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                                 text=True).stdout
            res = json.loads(out.strip().splitlines()[-1])
            rows = np.array(res["rows"])
            cold, warm = rows[0], rows[1:].mean(axis=0)
            lines.append(f"| {name} | {'yes' if prep else 'no'} | {cold[0] * 1e3:.0f} / "
                         f"{cold[1] * 1e3:.0f} | {warm[0] * 1e3:.0f} / {warm[1] * 1e3:.0f} | "
                         f"{cold[1] / warm[1]:.2f}x | {cold[2]:.0f} / {warm[2]:.0f} | "
                         f"{res['prepare_cpu_s'] * 1e3:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a small set (about a minute)")
    ap.add_argument("--seed", type=int, default=0, help="simulator noise seed (default 0)")
    ap.add_argument("--cold", action="store_true",
                    help="cold vs warm refinements of the fixture recordings, with and without "
                    "core.refine.prepare (fresh processes)")
    args = ap.parse_args(argv)
    if args.cold:
        print(cold_table())
        return 0
    methods = tuple(METHODS)
    t0 = time.perf_counter()
    cases = build_cases(args.quick, args.seed)
    run(cases, methods)
    print(accuracy_table(cases, methods))
    print()
    print(speed_table(cases, methods))
    print(f"\n{len(cases)} frames, {time.perf_counter() - t0:.0f} s in all "
          f"({'quick' if args.quick else 'full'} set, seed {args.seed}); errors are means "
          "against the simulator's ground truth, times are warm means per refinement.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
