"""Dimensioning stations: boxes on a floor as a station sees them, detected and refined.

    .venv/bin/python benchmarks/stations.py [--quick] [--seed S] [--boxes N] [--oblique N]

**Overhead set** (a station): the camera 0–15° off vertical (any azimuth), 1.0–2.2 m
above the floor; boxes from 10 × 10 × 5 to 80 × 60 × 60 cm in three size classes (small:
longest side ≤ 25 cm, medium ≤ 50 cm, large), any yaw, albedo 0.2–0.9 (floor 0.5),
anywhere fully inside the view (every corner ≥ 12 px from the image border) with the box
top at least 0.75 m from the camera (the Astra's depth starts at 0.6 m). **Oblique set**:
the camera's optical axis 35–60° from the floor normal, 0.9–1.25 m above the floor, the
box centre 1.1–1.7 m from the camera. Units: four simulated Astra units (seeds 41–44;
``--quick``: 41 and 42), one per box in turn.

Two profiles of the same boxes:

- **realistic** (the headline): the realism effects of
  ``fixtures/scenes/realistic_box_on_floor.json`` (speckle, 15 K thermal drift, intrinsics
  error, cardboard with 1 mm subsurface scattering) and a calibration made by
  ``core.calibrate.calibrate`` — what ``slcapture calibrate`` runs — from 10 walls of the
  same unit at 0.8–2.2 m (``benchmarks/measure.py``; cached on disk per unit,
  ``$SLCAPTURE_BENCH_CACHE``);
- **ideal**: no realism effects and the simulator's exported true calibration.

Initial estimates: ``core.detect.detect_box`` on the device depth (the floor from the
detection), then ``benchmarks.measure.refine_primitive`` (the refiner on that floor).
Errors against the simulator's ground truth. Per size class, per distance band (the
camera's height above the floor; oblique: the box's distance) and over all: boxes, found,
the share of ALL boxes with every dimension within 5 mm (target ≥ 95 %; a box not found
fails), the median worst-dimension error (target ≤ 2 mm) and its 95th percentile over the
boxes found, the time per box — depth-only detection and refined side by side.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.measure import (
    INTRINSICS,
    REALISTIC,
    TEMPERATURES,
    BoxResult,
    box_on_floor,
    box_scene,
    measure_box,
    summary,
    unit_calibration,
)
from core.camera import CameraModel
from core.primitives import Cuboid, Plane
from core.transforms import rotvec_to_matrix
from drivers.sim import PRESETS

UNIT_SEEDS = (41, 42, 43, 44)
SIZE_CLASSES = {  # name → (length range, width range, height range) in metres
    "small": ((0.10, 0.25), (0.10, 0.25), (0.05, 0.20)),
    "medium": ((0.25, 0.50), (0.15, 0.45), (0.05, 0.40)),
    "large": ((0.50, 0.80), (0.25, 0.60), (0.10, 0.60)),
}
OVERHEAD_BANDS = ((1.0, 1.4), (1.4, 1.8), (1.8, 2.2))  # camera height above the floor
OBLIQUE_BANDS = ((1.1, 1.4), (1.4, 1.7))  # camera to box centre
MARGIN_PX = 12
MIN_TOP_M = 0.75


@dataclass(frozen=True)
class Station:
    """One box at one station: ``floor`` (normal away from the camera, distance = the
    camera's height above it), the true ``box``, its albedo, the unit seed, and the size
    class and distance of the table."""

    kind: str
    floor: Plane
    box: Cuboid
    box_albedo: float
    unit_seed: int
    size_class: str
    distance_m: float


def nominal_camera() -> CameraModel:
    return PRESETS["astra"].nominal_camera()


def in_view(box: Cuboid, camera: CameraModel, margin_px: float = MARGIN_PX) -> bool:
    """Every corner of ``box`` in front of the camera and ≥ ``margin_px`` inside the image."""
    corners = box.corners()
    if np.any(corners[:, 2] <= 0.1):
        return False
    uv = camera.project(corners)
    return bool(np.all((uv[:, 0] >= margin_px) & (uv[:, 0] <= camera.width - 1 - margin_px)
                       & (uv[:, 1] >= margin_px) & (uv[:, 1] <= camera.height - 1 - margin_px)))


def _size(rng: np.random.Generator, cls: str, max_height_m: float) -> np.ndarray | None:
    (l0, l1), (w0, w1), (h0, h1) = SIZE_CLASSES[cls]
    length = rng.uniform(l0, l1)
    width = rng.uniform(w0, min(w1, length))
    h1 = min(h1, max_height_m)
    if h1 < h0:
        return None
    return np.array([length, width, rng.uniform(h0, h1)])


def _place(rng: np.random.Generator, floor: Plane, size: np.ndarray, camera: CameraModel,
           distance_range: tuple[float, float] | None = None, tries: int = 300
           ) -> Cuboid | None:
    """A box of ``size`` at a random yaw, its foot at the floor point seen through a random
    pixel, fully in view (and its centre in ``distance_range`` from the camera)."""
    for _ in range(tries):
        uv = np.array([rng.uniform(0, camera.width - 1), rng.uniform(0, camera.height - 1)])
        ray = camera.unproject(uv)
        denom = ray @ floor.normal
        if denom <= 1e-6:
            continue
        foot = ray * floor.distance_m / denom
        box = box_on_floor(floor.normal, floor.distance_m, size, rng.uniform(0, np.pi), foot)
        if distance_range is not None and not (
                distance_range[0] <= np.linalg.norm(box.center_m) <= distance_range[1]):
            continue
        if in_view(box, camera):
            return box
    return None


def generate_stations(n: int, kind: str = "overhead", seed: int = 0,
                      camera: CameraModel | None = None,
                      units: tuple[int, ...] = UNIT_SEEDS) -> list[Station]:
    """``n`` boxes of the overhead or oblique set (module docstring), reproducible from
    ``seed``; size classes in turn (overhead: small, medium, large; oblique: small,
    medium), the unit seeds ``units`` in turn."""
    if kind not in ("overhead", "oblique"):
        raise ValueError(f"kind must be 'overhead' or 'oblique', got {kind!r}")
    camera = camera or nominal_camera()
    rng = np.random.default_rng([seed, 0x57A7, kind == "oblique"])
    classes = tuple(SIZE_CLASSES)
    out: list[Station] = []
    while len(out) < n:
        k = len(out)
        if kind == "overhead":
            tilt = np.deg2rad(rng.uniform(0.0, 15.0))
            height = rng.uniform(1.0, 2.2)
            cls = classes[k % len(classes)]
            distance_range = None
        else:
            tilt = np.deg2rad(rng.uniform(35.0, 60.0))
            height = rng.uniform(0.9, 1.25)
            cls = classes[k % 2]  # small and medium boxes: large ones do not fit at 1.1 m
            distance_range = (1.1, 1.7)
        azimuth = rng.uniform(0, 2 * np.pi) if kind == "overhead" else np.pi / 2
        axis = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
        # tilting the camera by +tilt turns the floor normal by -tilt in the camera frame;
        # oblique: about x, the floor normal [0, sin t, cos t] (the camera looks down)
        normal = (rotvec_to_matrix(-tilt * axis) @ np.array([0.0, 0.0, 1.0])
                  if kind == "overhead" else np.array([0.0, np.sin(tilt), np.cos(tilt)]))
        floor = Plane(normal, height)
        size = _size(rng, cls, height - MIN_TOP_M)
        if size is None:
            continue
        box = _place(rng, floor, size, camera, distance_range)
        if box is None:
            continue
        # the nearest point of the box top must be MIN_TOP_M from the camera
        if np.min(np.linalg.norm(box.corners(), axis=1)) < MIN_TOP_M:
            continue
        distance = height if kind == "overhead" else float(np.linalg.norm(box.center_m))
        out.append(Station(kind, floor, box, float(rng.uniform(0.2, 0.9)),
                           units[k % len(units)], cls, float(distance)))
    return out


def station_doc(st: Station, realistic: bool) -> dict:
    return box_scene(st.floor, st.box, unit={"seed": st.unit_seed}, box_albedo=st.box_albedo,
                     realistic=realistic, name=f"station_{st.kind}")


# the committed fixture scenes (fixtures/scenes/<name>.json, realistic profile):
# name → (kind, tilt off vertical / pitch [deg], tilt azimuth [deg], camera height [m],
#         size [m], yaw [deg], the pixel the box's foot is seen at, box albedo, unit seed)
FIXTURES = {
    "station_overhead": ("overhead", 6.0, 30.0, 1.6, (0.45, 0.35, 0.25), 20.0, (330, 250), 0.6,
                         41),
    "station_oblique": ("oblique", 45.0, 90.0, 1.1, (0.324, 0.264, 0.10), 30.0, (320, 270), 0.7,
                        42),
}
FIXTURE_DESCRIPTION = {
    "station_overhead": "A dimensioning station (benchmarks/stations.py, overhead set): the "
                        "camera 6° off vertical, 1.6 m above the floor, a 45 × 35 × 25 cm box; "
                        "the realistic profile (speckle, 15 K thermal drift, intrinsics error, "
                        "1 mm subsurface scattering in the box).",
    "station_oblique": "An oblique station (benchmarks/stations.py, oblique set): the optical "
                       "axis 45° from the floor normal, 1.1 m above the floor, a 32.4 × 26.4 × "
                       "10 cm box; the realistic profile (speckle, 15 K thermal drift, "
                       "intrinsics error, 1 mm subsurface scattering in the box).",
}


def fixture_station(name: str, camera: CameraModel | None = None) -> Station:
    """The station of fixture scene ``name`` (:data:`FIXTURES`)."""
    kind, tilt_deg, az_deg, height, size, yaw_deg, pixel, albedo, unit = FIXTURES[name]
    camera = camera or nominal_camera()
    tilt, az = np.deg2rad(tilt_deg), np.deg2rad(az_deg)
    normal = rotvec_to_matrix(-tilt * np.array([np.cos(az), np.sin(az), 0.0])
                              ) @ np.array([0.0, 0.0, 1.0])
    if kind == "oblique":
        normal = np.array([0.0, np.sin(tilt), np.cos(tilt)])
    floor = Plane(normal, height)
    ray = camera.unproject(np.asarray(pixel, dtype=np.float64))
    foot = ray * height / (ray @ floor.normal)
    box = box_on_floor(normal, height, size, np.deg2rad(yaw_deg), foot)
    distance = height if kind == "overhead" else float(np.linalg.norm(box.center_m))
    cls = next(c for c, (lr, _, _) in SIZE_CLASSES.items() if max(size) <= lr[1])
    return Station(kind, floor, box, albedo, unit, cls, distance)


def fixture_doc(name: str) -> dict:
    """The scene document of fixture ``name`` (what fixtures/scenes/<name>.json holds)."""
    doc = station_doc(fixture_station(name), realistic=True)
    return {"format": doc["format"], "name": name, "description": FIXTURE_DESCRIPTION[name]} \
        | {k: v for k, v in doc.items() if k not in ("format", "name")}


def run(stations: list[Station], realistic: bool, seed: int, log,
        intrinsics: str = "checkerboard", temperature: str = "cold") -> list[BoxResult]:
    results = []
    for k, st in enumerate(stations):
        cal = (unit_calibration({"seed": st.unit_seed} | REALISTIC, log=log,
                                intrinsics=intrinsics, temperature=temperature) if realistic
               else None)
        t0 = time.perf_counter()
        r = measure_box(station_doc(st, realistic), cal, seed=seed)
        results.append(r)
        size = "×".join(f"{100 * s:.0f}" for s in st.box.size_m)
        if r.found:
            log(f"  {'realistic' if realistic else 'ideal':9s} {st.kind} {k:2d} {size:>9s} cm "
                f"at {st.distance_m:.2f} m: detected {r.detected_worst_mm:5.1f} mm → refined "
                f"{r.refined_worst_mm:5.1f} mm ({r.stop_reason}, {time.perf_counter() - t0:.0f} s)")
        else:
            log(f"  {'realistic' if realistic else 'ideal':9s} {st.kind} {k:2d} {size:>9s} cm "
                f"at {st.distance_m:.2f} m: {r.reason}")
    return results


def _cells(s: dict) -> str:
    return (f"{100 * s['within5']:.0f} % | {s['median_mm']:.1f} | {s['p95_mm']:.1f} | "
            f"{1000 * s['time_s']:.0f}")


def table(stations: list[Station], results: list[BoxResult], bands) -> str:
    """Rows per size class, per distance band and over all; detected and refined columns."""
    head = ("| boxes | n | found | detected: all within 5 mm | median worst [mm] | p95 [mm] | "
            "ms | refined: all within 5 mm | median worst [mm] | p95 [mm] | ms |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    groups: list[tuple[str, list[int]]] = []
    for cls in SIZE_CLASSES:
        idx = [i for i, st in enumerate(stations) if st.size_class == cls]
        if idx:
            groups.append((cls, idx))
    for lo, hi in bands:
        idx = [i for i, st in enumerate(stations) if lo <= st.distance_m < hi
               or (hi == bands[-1][1] and st.distance_m == hi)]
        if idx:
            groups.append((f"{lo:.1f}–{hi:.1f} m", idx))
    groups.append(("all", list(range(len(stations)))))
    for name, idx in groups:
        sub = [results[i] for i in idx]
        d, r = summary(sub, "detected"), summary(sub, "refined")
        lines.append(f"| {name} | {d['n']} | {d['found']} | {_cells(d)} | {_cells(r)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="a handful of boxes (3 overhead, one per size class, and 1 oblique; "
                         "realistic and ideal)")
    ap.add_argument("--seed", type=int, default=0, help="scenario and noise seed (default 0)")
    ap.add_argument("--boxes", type=int, default=None, help="overhead boxes (default 24)")
    ap.add_argument("--oblique", type=int, default=None, help="oblique boxes (default 8)")
    ap.add_argument("--no-ideal", action="store_true", help="only the realistic profile")
    ap.add_argument("--intrinsics", choices=INTRINSICS, default="checkerboard",
                    help="the realistic profile's camera intrinsics: from slcapture "
                         "calibrate-camera on 16 emitter-off checkerboard frames (default, step "
                         "1 of the capture protocol), or the device's (off by the unit's "
                         "intrinsics error)")
    ap.add_argument("--calibrated", choices=TEMPERATURES, default="cold",
                    help="the realistic profile's calibration: made cold (default; the "
                         "stations' frames are 15 K warmer, so it is stale by that drift) or "
                         "warm (at the temperature of use, after the capture protocol's "
                         "warm-up)")
    ap.add_argument("--write-fixtures", type=Path, default=None, metavar="DIR",
                    help="write the fixture scenes (station_overhead, station_oblique) to DIR "
                         "and exit")
    args = ap.parse_args(argv)
    if args.write_fixtures is not None:
        for name in FIXTURES:
            path = args.write_fixtures / f"{name}.json"
            path.write_text(json.dumps(fixture_doc(name), indent=2, ensure_ascii=False) + "\n")
            print(path)
        return 0
    n_over = args.boxes if args.boxes is not None else (3 if args.quick else 24)
    n_obl = args.oblique if args.oblique is not None else (1 if args.quick else 8)
    print("$ " + " ".join(["python", "benchmarks/stations.py", *(argv or sys.argv[1:])]))
    t0 = time.perf_counter()

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    sets = (("overhead", n_over, OVERHEAD_BANDS), ("oblique", n_obl, OBLIQUE_BANDS))
    for kind, n, bands in sets:
        if n <= 0:
            continue
        stations = generate_stations(n, kind, args.seed,
                                     units=UNIT_SEEDS[:2] if args.quick else UNIT_SEEDS)
        for realistic in (True, False) if not args.no_ideal else (True,):
            results = run(stations, realistic, args.seed, log, args.intrinsics,
                          args.calibrated)
            profile = (f"realistic profile (realism effects on, self-calibrated {args.calibrated}"
                       f", {args.intrinsics} intrinsics)" if realistic
                       else "ideal simulator (no realism effects, true calibration)")
            print(f"\n{kind} set, {profile}:")
            print(table(stations, results, bands))
    print(f"\n{time.perf_counter() - t0:.0f} s in all (seed {args.seed}; targets: ≥ 95 % of "
          "boxes with every dimension within 5 mm, median worst dimension ≤ 2 mm; a box not "
          "found counts against the share; ms = detection, and refinement, per box).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
