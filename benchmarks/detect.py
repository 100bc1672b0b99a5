"""Benchmark of detection on simulated frames: success rates, errors against ground truth, times.

    .venv/bin/python benchmarks/detect.py [--quick] [--shots N] [--units 7,11] [--seed S]
    .venv/bin/python benchmarks/detect.py --timing     # times only, on the fixture frames
    .venv/bin/python benchmarks/detect.py --stations   # box detection at dimensioning stations

For each simulated unit (``--units``: unit seeds, i.e. different factory
calibration errors) it simulates ``--shots`` poses of each scene type with
the simulator (``drivers.sim``):

- walls: a white wall at 0.7–1.8 m, tilted up to ±20° about x and y;
- spheres: r = 10.5 cm at 0.75–1.3 m, up to ±12 % of the distance off-axis,
  0.3–0.6 m before a wall;
- boxes: 32.4 × 26.4 × 10 cm on a floor 0.75–0.95 m below a camera pitched
  down 40–50°, any yaw, shifted up to 8 cm on the floor;

and runs ``detect_plane`` / ``detect_sphere`` / ``detect_box`` on the device
depth of each emitter-on frame. Then hole robustness, on the scene sets of
``benchmarks/refine.py`` (unit seed 7: 11 walls at 0.7–1.7 m, 8 spheres, the
10 box poses of ``_box_scenes``) rendered clean and with laser speckle of
contrast 0.8 (boxes also 0.5; ``unit.speckle``, grain 1.5 mm), which leaves
scattered holes and noisier depth (valid pixels of the box frames 0.96 → 0.95
→ 0.85); the ratio column of those rows is the mean error 1 over that of the
same set clean for boxes, the true-mask least-squares ratio (below) for walls
and spheres. ``--no-speckle`` skips these rows (about 70 frames). Per
scene type it prints the number of frames, the success rate (the detector
returned a primitive with no gross error: plane < 5° and < 5 cm, sphere
radius < 1 cm and centre < 3 cm, box dimensions < 5 cm and centre < 5 cm),
the share within the issue's figures
(planes ≤ 1° and ≤ 1 cm, spheres ≤ 1 mm in radius, boxes ≤ 1 cm in the sum
of dimension errors), mean ± std of the errors, and median / max times.

``--stations`` (instead of the above): a dimensioning station, camera looking down (floor
normal 0–12° off the optical axis) at a floor 1.0–2.2 m below, per unit: 12 parcels
(10 × 10 × 5 and 12 × 10 × 6 cm, any yaw) and three boxes (32.4 × 26.4 × 10 to
60 × 40 × 30 cm); then four scenes that must be refused (a box cut by the image border,
two boxes touching side by side at one height and at two heights) and one with two boxes
10 cm apart that must be measured. It prints, per size group, how many were found, the
dimension error sum (mean, median, max) and the centre error, and per refusal scene the
code returned.

Baseline in the same run (the ratio column): the least-squares fit of the
device depth inside the object's TRUE pixels eroded by 5 px (planes,
spheres) — the best a depth-based initialisation can do with perfect
segmentation; a ratio near 1 means detection loses nothing to it. The
segmentation time of a full VGA frame (wall clock and process CPU time, the
latter less sensitive to other jobs on the machine) and its ratio to one
least-squares plane fit of all valid points are printed too.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from core.detect import DetectionError, detect_box, detect_plane, detect_sphere
from core.metrics import cuboid_errors, plane_errors, sphere_errors
from core.pointcloud import points_from_depth
from core.primitives import Plane
from core.ransac import fit_sphere
from core.segment import segment_planes
from core.transforms import rotvec_to_matrix
from drivers.sim import Simulator, parse_scene

sys.path.insert(0, str(Path(__file__).resolve().parent))
# benchmarks/refine.py: the refiner's scene sets
from refine import _box_scenes, _sphere_scenes, _wall_shots
from refine import _scene as _refine_scene

# (label, kind, speckle contrast or None) of the hole-robustness rows
SPECKLE_CONDITIONS = (
    ("walls, clean", "plane", None), ("walls, speckle 0.8", "plane", 0.8),
    ("spheres, clean", "sphere", None), ("spheres, speckle 0.8", "sphere", 0.8),
    ("boxes, clean", "cuboid", None), ("boxes, speckle 0.5", "cuboid", 0.5),
    ("boxes, speckle 0.8", "cuboid", 0.8),
)


def _scene(name: str, unit: int, objects: list[dict], shots: list[dict]) -> dict:
    return {"format": "slcapture.scene/1", "name": name, "sensor": "astra",
            "unit": {"seed": unit}, "objects": objects, "shots": shots}


def wall_scene(unit: int, n: int, rng) -> dict:
    shots = []
    for d in np.linspace(0.7, 1.8, n):
        t = np.deg2rad(rng.uniform(-20, 20, 2))
        normal = rotvec_to_matrix([t[0], t[1], 0.0]) @ [0.0, 0.0, 1.0]
        shots.append({"object": "wall", "normal": normal.tolist(), "distance_m": float(d)})
    return _scene("bench_walls", unit, [
        {"name": "wall", "type": "plane", "normal": [0, 0, 1], "distance_m": 1.0,
         "material": {"albedo": 0.9}}], shots)


def sphere_scenes(unit: int, n: int, rng) -> list[dict]:
    """One scene per sphere pose (shots move only planes and boards)."""
    out = []
    for k, z in enumerate(np.linspace(0.75, 1.3, n)):
        c = [float(rng.uniform(-0.12, 0.12) * z), float(rng.uniform(-0.1, 0.1) * z), float(z)]
        out.append({"format": "slcapture.scene/1", "name": f"bench_sphere_{k}",
                    "sensor": "astra", "unit": {"seed": unit}, "objects": [
                        {"name": "wall", "type": "plane", "normal": [0, 0, 1],
                         "distance_m": float(z + rng.uniform(0.3, 0.6)),
                         "material": {"albedo": 0.8}},
                        {"name": "ball", "type": "sphere", "center_m": c, "radius_m": 0.105,
                         "material": {"albedo": 0.9}}]})
    return out


def box_scenes(unit: int, n: int, rng) -> list[dict]:
    """One scene per floor pose (the floor and the box move together)."""
    size = np.array([0.324, 0.264, 0.10])
    out = []
    for k in range(n):
        pitch = np.deg2rad(rng.uniform(40, 50))
        normal = np.array([0.0, np.sin(pitch), np.cos(pitch)])  # floor, away from the camera
        d = float(rng.uniform(0.75, 0.95))
        up = -normal
        e1 = np.array([1.0, 0.0, 0.0])
        e2 = np.cross(up, e1)
        yaw = rng.uniform(-np.pi / 2, np.pi / 2)
        a1 = np.cos(yaw) * e1 + np.sin(yaw) * e2
        a2 = np.cross(up, a1)
        shift = rng.uniform(-0.08, 0.08, 2)
        foot = np.array([0.0, 0.0, d / normal[2]]) + shift[0] * e1 + shift[1] * e2
        out.append({"format": "slcapture.scene/1", "name": f"bench_box_{k}", "sensor": "astra",
                    "unit": {"seed": unit}, "objects": [
                        {"name": "floor", "type": "plane", "normal": normal.tolist(),
                         "distance_m": d, "material": {"albedo": 0.55}},
                        {"name": "box", "type": "box", "center_m": (foot + up * 0.05).tolist(),
                         "rotation": np.stack([a1, a2, up], axis=1).tolist(),
                         "size_m": size.tolist(), "material": {"albedo": 0.8}}]})
    return out


def _frames(sim: Simulator):
    if sim.scene.shots:
        return [2 * k + 1 for k in range(len(sim.scene.shots))]  # the emitter-on frames
    return [0]


def _truth(sim: Simulator, index: int, kind: str) -> tuple[int, dict]:
    """Index (into ``sim.truth``, as in ``sim.labels``) and truth of the object of ``kind``."""
    return next((i, t) for i, t in enumerate(sim.truth(index)) if t["kind"] == kind)


def _eroded(mask: np.ndarray, px: int) -> np.ndarray:
    return cv2.erode(mask.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)) > 0


class Stats:
    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.n = 0
        self.ok = 0
        self.within = 0
        self.e1: list[float] = []
        self.e2: list[float] = []
        self.base1: list[float] = []
        self.times: list[float] = []

    def add(self, e1, e2, gross_ok: bool, within: bool, elapsed: float, base1=None) -> None:
        self.n += 1
        self.times.append(elapsed)
        if e1 is None:
            return
        self.ok += gross_ok
        self.within += within
        if gross_ok:
            self.e1.append(e1)
            self.e2.append(e2)
            if base1 is not None:
                self.base1.append(base1)


def _ms(s: list[float]) -> str:
    return f"{statistics.mean(s):.2f} ± {statistics.pstdev(s):.2f}" if s else "-"


def with_speckle(docs: list[dict], contrast: float | None) -> list[dict]:
    """Scene documents with laser speckle of ``contrast`` (grain 1.5 mm) on the unit, or as
    they are for ``None``."""
    if contrast is None:
        return docs
    return [dict(doc, unit=dict(doc["unit"], speckle={"contrast": contrast, "grain_m": 0.0015}))
            for doc in docs]


def _refiner_sets(kind: str, quick: bool) -> list[dict]:
    """``benchmarks/refine.py``'s scenes of ``kind``: 11 walls (one scene with shots),
    8 spheres, 10 boxes (``quick``: 4, 3, 2)."""
    if kind == "plane":
        return [_refine_scene("walls", [{"name": "wall", "type": "plane", "normal": [0, 0, 1],
                                         "distance_m": 1.0, "material": {"albedo": 0.9}}],
                              _wall_shots(quick))]
    return _sphere_scenes(quick) if kind == "sphere" else _box_scenes(quick)


def _detect_and_score(kind: str, depth, cam, truth):
    """(error 1, error 2, no gross error, within the figures) of one detection, or None."""
    if kind == "plane":
        ang, dist = plane_errors(detect_plane(depth, cam).primitive, truth)
        return ang, dist * 1000, ang < 5 and dist < 0.05, ang <= 1.0 and dist <= 0.01
    if kind == "sphere":
        e = sphere_errors(detect_sphere(depth, cam).primitive, truth)
        return (e.radius_m * 1000, e.center_m * 1000, e.radius_m < 0.01 and e.center_m < 0.03,
                e.radius_m <= 0.001)
    e = cuboid_errors(detect_box(depth, cam).primitive, truth)
    return (e.dimension_m * 1000, e.center_m * 1000, e.dimension_m < 0.05 and e.center_m < 0.05,
            e.dimension_m <= 0.01)


def run_speckle(seed: int, quick: bool = False) -> dict[str, Stats]:
    """The detectors on the refiner's scenes, clean and with speckle (SPECKLE_CONDITIONS)."""
    out = {}
    for label, kind, contrast in SPECKLE_CONDITIONS:
        st = out[label] = Stats(kind)
        for doc in with_speckle(_refiner_sets(kind, quick), contrast):
            sim = Simulator(parse_scene(doc, doc["name"]), seed)
            for index in _frames(sim):
                frame = sim.render(index)
                label_px, truth = _truth(sim, index, kind)
                t0 = time.perf_counter()
                try:
                    scores = _detect_and_score(kind, frame.depth_m(), frame.camera,
                                               truth["primitive"])
                except DetectionError as exc:
                    st.add(None, None, False, False, time.perf_counter() - t0)
                    print(f"  {label} {doc['name']} frame {index}: {exc}", file=sys.stderr)
                    continue
                elapsed = time.perf_counter() - t0
                base = None  # the least-squares fit inside the true pixels, as in run()
                if kind != "cuboid":
                    points, valid = points_from_depth(frame.depth_m(), frame.camera)
                    pts = points[_eroded(sim.labels(index) == label_px, 5) & valid]
                    base = (plane_errors(Plane.fit(pts), truth["primitive"]).angle_deg
                            if kind == "plane" else
                            sphere_errors(fit_sphere(pts), truth["primitive"]).radius_m * 1000)
                st.add(*scores, elapsed, base)
    return out


def run(units: list[int], shots: int, seed: int, speckle: bool = True,
        quick: bool = False) -> dict[str, Stats]:
    rng = np.random.default_rng(seed)
    stats = {k: Stats(k) for k in ("plane", "sphere", "cuboid")}
    seg_times, lsq_times, seg_cpu = [], [], []
    t_start = time.perf_counter()
    for unit in units:
        sims = [("plane", Simulator(parse_scene(wall_scene(unit, shots, rng), "walls"), seed))]
        sims += [("sphere", Simulator(parse_scene(doc, doc["name"]), seed))
                 for doc in sphere_scenes(unit, shots, rng)]
        sims += [("cuboid", Simulator(parse_scene(doc, doc["name"]), seed))
                 for doc in box_scenes(unit, shots, rng)]
        for kind, sim in sims:
            for index in _frames(sim):
                frame = sim.render(index)
                depth, cam = frame.depth_m(), frame.camera
                label, truth = _truth(sim, index, kind)
                points, valid = points_from_depth(depth, cam)
                true_px = _eroded(sim.labels(index) == label, 5) & valid
                t0 = time.perf_counter()
                try:
                    if kind == "plane":
                        det = detect_plane(depth, cam)
                    elif kind == "sphere":
                        det = detect_sphere(depth, cam)
                    else:
                        det = detect_box(depth, cam)
                except DetectionError as exc:
                    stats[kind].add(None, None, False, False, time.perf_counter() - t0)
                    print(f"  unit {unit} {sim.scene.name} frame {index}: {exc}", file=sys.stderr)
                    continue
                elapsed = time.perf_counter() - t0
                est, tr = det.primitive, truth["primitive"]
                if kind == "plane":
                    ang, dist = plane_errors(est, tr)
                    base = plane_errors(Plane.fit(points[true_px]), tr).angle_deg
                    stats[kind].add(ang, dist * 1000, ang < 5 and dist < 0.05,
                                    ang <= 1.0 and dist <= 0.01, elapsed, base)
                    t1, c1 = time.perf_counter(), time.process_time()
                    segment_planes(points, valid)
                    seg_times.append(time.perf_counter() - t1)
                    seg_cpu.append(time.process_time() - c1)
                    t1 = time.perf_counter()
                    Plane.fit(points[valid])
                    lsq_times.append(time.perf_counter() - t1)
                elif kind == "sphere":
                    e = sphere_errors(est, tr)
                    base = sphere_errors(fit_sphere(points[true_px]), tr).radius_m * 1000
                    stats[kind].add(e.radius_m * 1000, e.center_m * 1000,
                                    e.radius_m < 0.01 and e.center_m < 0.03,
                                    e.radius_m <= 0.001, elapsed, base)
                else:
                    e = cuboid_errors(est, tr)
                    stats[kind].add(e.dimension_m * 1000, e.center_m * 1000,
                                    e.dimension_m < 0.05 and e.center_m < 0.05,
                                    e.dimension_m <= 0.01, elapsed)
    rows = {"walls": stats["plane"], "spheres": stats["sphere"], "boxes": stats["cuboid"]}
    if speckle:
        rows.update(run_speckle(seed, quick))
    wall_s = time.perf_counter() - t_start
    metrics = {"plane": ("normal [deg]", "distance [mm]"),
               "sphere": ("radius [mm]", "centre [mm]"),
               "cuboid": ("dims sum [mm]", "centre [mm]")}
    print(f"# detection on {sum(s.n for s in rows.values())} simulated frames, "
          f"units {units}, seed {seed} ({wall_s:.0f} s)")
    print(f"{'scene':20} {'n':>3} {'success':>8} {'in fig.':>8}  {'error 1':>24}  "
          f"{'error 2':>22}  {'vs true-mask LSQ':>16}  {'time med/max [ms]':>18}")
    for label, s in rows.items():
        m1, m2 = metrics[s.kind]
        clean = rows.get(label.split(",")[0] + ", clean")
        if s.base1 and statistics.mean(s.base1) > 0:
            ratio = f"{statistics.mean(s.e1) / statistics.mean(s.base1):.2f}x"
        elif "speckle" in label and clean and clean.e1 and s.e1:
            ratio = f"{statistics.mean(s.e1) / statistics.mean(clean.e1):.2f}x clean"
        else:
            ratio = "-"
        times = (f"{1000 * statistics.median(s.times):.0f} / {1000 * max(s.times):.0f}"
                 if s.times else "-")
        print(f"{label:20} {s.n:>3} {100 * s.ok / max(s.n, 1):>7.0f}% "
              f"{100 * s.within / max(s.n, 1):>7.0f}%  {m1 + ' ' + _ms(s.e1):>24}  "
              f"{m2 + ' ' + _ms(s.e2):>22}  {ratio:>16}  {times:>18}")
    if seg_times:
        seg, lsq = statistics.median(seg_times), statistics.median(lsq_times)
        print(f"segmentation of a VGA frame: median {1000 * seg:.0f} ms, max "
              f"{1000 * max(seg_times):.0f} ms, CPU median {1000 * statistics.median(seg_cpu):.0f}"
              f" ms ({seg / lsq:.1f}x one least-squares plane fit of all valid points, "
              f"{1000 * lsq:.0f} ms)")
    return stats


def _station_box(floor_n, floor_m: float, size, yaw_deg: float, offset, name: str) -> dict:
    up = -np.asarray(floor_n)
    e1 = np.cross(up, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    yaw = np.deg2rad(yaw_deg)
    l1 = np.cos(yaw) * e1 + np.sin(yaw) * e2
    centre = (np.array([0.0, 0.0, floor_m / floor_n[2]]) + offset[0] * e1 + offset[1] * e2
              + up * size[2] / 2)
    return {"name": name, "type": "box", "center_m": centre.tolist(),
            "rotation": np.stack([l1, np.cross(up, l1), up], axis=1).tolist(),
            "size_m": list(size), "material": {"albedo": 0.8}}


def station_scene(unit: int, tilt_deg: float, floor_m: float, boxes) -> dict:
    """A floor ``floor_m`` below a camera ``tilt_deg`` off looking straight down, with boxes
    ``(size_m, yaw_deg, (offset along the floor's two axes, m))`` resting on it."""
    a = np.deg2rad(tilt_deg)
    n = [0.0, float(np.sin(a)), float(np.cos(a))]
    objects = [{"name": "floor", "type": "plane", "normal": n, "distance_m": floor_m,
                "material": {"albedo": 0.6}}]
    objects += [_station_box(n, floor_m, size, yaw, off, f"box{i}")
                for i, (size, yaw, off) in enumerate(boxes)]
    return {"format": "slcapture.scene/1", "name": "station", "sensor": "astra",
            "unit": {"seed": unit}, "objects": objects}


# (tilt deg, floor m, size m, yaw deg) of the single boxes of --stations
STATION_BOXES = (
    (0, 2.0, (0.10, 0.10, 0.05), 0), (0, 2.0, (0.10, 0.10, 0.05), 30),
    (8, 2.0, (0.10, 0.10, 0.05), 10), (12, 2.2, (0.10, 0.10, 0.05), 40),
    (0, 2.2, (0.10, 0.10, 0.05), 55), (4, 1.8, (0.10, 0.10, 0.05), 5),
    (12, 1.0, (0.10, 0.10, 0.05), 15), (5, 1.2, (0.12, 0.10, 0.06), 20),
    (10, 1.5, (0.12, 0.10, 0.06), 60), (3, 1.9, (0.12, 0.10, 0.06), 35),
    (6, 1.7, (0.12, 0.10, 0.06), 80), (9, 1.4, (0.12, 0.10, 0.06), 45),
    (5, 1.5, (0.324, 0.264, 0.10), 20), (10, 1.8, (0.45, 0.35, 0.25), 50),
    (0, 2.2, (0.60, 0.40, 0.30), 70),
)
# (label, expected refusal code or None, tilt, floor m, boxes) of the other scenes
STATION_PAIRS = (
    ("cut by the image border", "box_touches_border", 5, 1.4,
     [((0.4, 0.3, 0.15), 10, (0.0, 0.7))]),
    ("touching, one height", "several_boxes", 5, 1.6,
     [((0.3, 0.2, 0.15), 0, (0.0, -0.1)), ((0.3, 0.2, 0.15), 0, (0.1, 0.1))]),
    ("touching, one height, turned", "several_boxes", 5, 1.6,
     [((0.3, 0.2, 0.15), 10, (0.0, -0.1)), ((0.3, 0.2, 0.15), 25, (0.05, 0.105))]),
    ("touching, two heights", "several_boxes", 5, 1.6,
     [((0.3, 0.2, 0.15), 0, (0.0, -0.1)), ((0.3, 0.2, 0.10), 0, (0.0, 0.1))]),
    ("10 cm apart", None, 5, 1.6,
     [((0.3, 0.2, 0.15), 0, (0.0, -0.15)), ((0.3, 0.2, 0.10), 0, (0.0, 0.15))]),
)


def run_stations(units: list[int], seed: int) -> None:
    """Box detection at dimensioning stations (see the module docstring, ``--stations``)."""
    from core.detect import BoxRefused

    t_start = time.perf_counter()
    groups: dict[str, list] = {}
    for unit in units:
        for tilt, floor_m, size, yaw in STATION_BOXES:
            label = ("parcel " if size[0] < 0.2 else "box ") + "x".join(
                f"{100 * v:.4g}" for v in size) + " cm"
            sim = Simulator(parse_scene(station_scene(unit, tilt, floor_m,
                                                      [(size, yaw, (0.0, 0.0))])), seed)
            frame = sim.render(0)
            truth = _truth(sim, 0, "cuboid")[1]["primitive"]
            t0 = time.perf_counter()
            try:
                e = cuboid_errors(detect_box(frame.depth_m(), frame.camera).primitive, truth)
                groups.setdefault(label, []).append((e, time.perf_counter() - t0, floor_m))
            except DetectionError as exc:
                groups.setdefault(label, []).append((None, time.perf_counter() - t0, floor_m))
                print(f"  unit {unit} {label} at {floor_m} m, tilt {tilt}: {exc}",
                      file=sys.stderr)
    refusals = []
    for unit in units:
        for label, code, tilt, floor_m, boxes in STATION_PAIRS:
            sim = Simulator(parse_scene(station_scene(unit, tilt, floor_m, boxes)), seed)
            frame = sim.render(0)
            try:
                detect_box(frame.depth_m(), frame.camera)
                got = None
            except BoxRefused as exc:
                got = exc.reason
            except DetectionError as exc:
                got = f"not found ({exc})"
            refusals.append((unit, label, code, got))
    print(f"# box detection at dimensioning stations, units {units}, seed {seed} "
          f"({time.perf_counter() - t_start:.0f} s)")
    print(f"{'boxes':30} {'n':>3} {'found':>6}  {'floor [m]':>9}  "
          f"{'dims sum mean / median / max [mm]':>34}  {'centre [mm]':>12}  {'time med [ms]':>13}")
    for label, rows in groups.items():
        errs = [e for e, _, _ in rows if e is not None]
        dims = [1000 * e.dimension_m for e in errs]
        dist = f"{min(r[2] for r in rows):.1f}-{max(r[2] for r in rows):.1f}"
        figs = (f"{statistics.mean(dims):.1f} / {statistics.median(dims):.1f} / {max(dims):.1f}"
                if dims else "-")
        centre = f"{statistics.mean(1000 * e.center_m for e in errs):.1f}" if errs else "-"
        print(f"{label:30} {len(rows):>3} {len(errs):>6}  {dist:>9}  {figs:>34}  {centre:>12}  "
              f"{1000 * statistics.median(t for _, t, _ in rows):>13.0f}")
    print(f"{'scene':30} {'unit':>4}  {'expected':>18}  {'got':>18}")
    for unit, label, code, got in refusals:
        mark = "" if got == code else "  <- differs"
        print(f"{label:30} {unit:>4}  {code or 'measured':>18}  {got or 'measured':>18}{mark}")


def timing(runs: int = 7) -> None:
    """Wall and CPU (process) time of segmentation and of each detector on the fixture frames."""
    from drivers.storage import load_recording

    root = Path(__file__).resolve().parent.parent / "fixtures" / "recordings"
    detectors = {"wall": detect_plane, "box": detect_box, "sphere": detect_sphere}
    print(f"# times on fixtures/recordings/*/ frame 0, median of {runs} runs (warm)")
    for name, fn in detectors.items():
        frame = load_recording(root / name).load_frame(0)
        depth, cam = frame.depth_m(), frame.camera
        points, valid = points_from_depth(depth, cam)
        fn(depth, cam)  # warm the ray cache
        rows = {}
        calls = ((segment_planes, (points, valid)), (fn, (depth, cam)),
                 (Plane.fit, (points[valid],)))
        for (func, args), label in zip(calls, ("segment_planes", fn.__name__,
                                               "Plane.fit (baseline)"), strict=True):
            wall, cpu = [], []
            for _ in range(runs):
                t, c = time.perf_counter(), time.process_time()
                func(*args)
                wall.append(time.perf_counter() - t)
                cpu.append(time.process_time() - c)
            rows[label] = (statistics.median(wall), statistics.median(cpu))
        base = rows["Plane.fit (baseline)"][0]
        print(f"{name:7} " + "  ".join(
            f"{k}: {1000 * w:.0f} ms wall, {1000 * c:.0f} ms CPU ({w / base:.1f}x)"
            for k, (w, c) in rows.items()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="one unit, 2 shots per scene type")
    p.add_argument("--shots", type=int, default=4, help="poses per scene type and unit")
    p.add_argument("--units", default="7,11", help="comma-separated unit seeds")
    p.add_argument("--seed", type=int, default=0, help="noise and pose seed")
    p.add_argument("--no-speckle", action="store_true",
                   help="skip the boxes-with-speckle rows (the refiner's 10 box poses x 3)")
    p.add_argument("--timing", action="store_true",
                   help="only time segmentation and the detectors on the fixture recordings")
    p.add_argument("--stations", action="store_true",
                   help="only box detection at dimensioning stations (camera looking down, "
                        "parcels to large boxes, boxes touching each other or the border)")
    args = p.parse_args(argv)
    if args.timing:
        timing()
        return 0
    units = [int(u) for u in args.units.split(",")]
    if args.stations:
        run_stations(units, args.seed)
        return 0
    shots = args.shots
    if args.quick:
        units, shots = units[:1], 2
    run(units, shots, args.seed, speckle=not args.no_speckle, quick=args.quick)
    return 0


if __name__ == "__main__":
    sys.exit(main())
