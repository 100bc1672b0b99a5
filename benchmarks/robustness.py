"""The model-mismatch sweep: every assumption the refiner's model does not share, one at a time.

    .venv/bin/python benchmarks/robustness.py [--quick] [--seed S] [--rows NAME,NAME…]
        [--poses N] [--only box|sphere]

The base condition is the ideal simulator (one Astra unit, seed 51) with the simulator's
exported true calibration: a 32.4 × 26.4 × 10 cm box (albedo 0.8) on a floor (0.5) seen
by a station camera 1.3–1.7 m above it, 3–8° off vertical (3 poses; 1 with ``--quick``),
and a sphere of r = 10.5 cm 0.8–1.2 m away before a wall 0.45 m behind it (3 positions;
1 with ``--quick``). Each row changes ONE thing (see ``ROWS``): the PSF's σ (0.3–1.2 px;
the preset's 0.6) and shape (pillbox, Gaussian + halo), defocus, dot size and density,
the pattern family (the real Kinect capture instead of the procedural pattern), sub-pixel
mixing at edges (supersampling 1 and 4 instead of 2), the box's (or sphere's) albedo
0.2 … 0.9, rounded box edges 0–5 mm and bulged tops 0–5 mm, the intrinsics error, a
calibration made by ``core.calibrate.calibrate`` from the unit's walls instead of the
truth, the exposure (×0.3 … ×1), a dark unit at 2 m, each realism effect alone, and the
realistic profile (all realism effects, self-calibrated).

Per row: the box's worst-dimension error (depth alone: ``core.detect.detect_box`` with
the floor from the detection; refined: ``benchmarks.measure.refine_primitive`` on that
floor) and the sphere's radius error (depth alone: ``core.detect.detect_sphere`` —
background plane removed, RANSAC 2.5 mm and a least-squares polish, as
``benchmarks/refine.py``; refined with the wall as background) and the sphere's centre
error, means over the poses. ``--only`` runs the boxes or the spheres alone (the other
columns then read —).
Flags: ``WORSE`` where refined is worse than depth alone (``WORSE sphere centre`` for the
centre), ``>5`` where depth alone is
within 10 mm on a box and refined is not within 5 mm (a refused refinement counts as
not within 5 mm), and poses where nothing was found or the refiner refused. Box errors are
against the nominal ``size_m`` (a bulged top's highest point is ``top_bulge_m`` above it).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.measure import (
    REALISTIC,
    SUBSURFACE_M,
    box_on_floor,
    box_scene,
    depth_m,
    floor_frame,
    measure_box,
    refine_primitive,
    unit_calibration,
)
from core.detect import DetectionError, detect_sphere
from core.metrics import sphere_errors
from core.primitives import Plane
from core.refine import RefineError
from core.transforms import rotvec_to_matrix
from drivers.sim import Simulator, parse_scene

UNIT_SEED = 51
BOX_SIZE_M = (0.324, 0.264, 0.1)
# (camera height above the floor [m], tilt off vertical [deg], tilt azimuth [deg], yaw [deg],
#  foot offset along the floor's axes [m])
BOX_POSES = [(1.5, 5.0, 30.0, 20.0, (0.03, -0.02)), (1.3, 8.0, 200.0, -35.0, (-0.05, 0.04)),
             (1.7, 3.0, 110.0, 60.0, (0.06, 0.05))]
SPHERE_POSES = [(0.02, -0.03, 1.0), (-0.08, 0.04, 0.8), (0.09, 0.05, 1.2)]
SPHERE_RADIUS_M = 0.105
WALL_BEHIND_M = 0.45
SPECKLE = REALISTIC["speckle"]
THERMAL = REALISTIC["thermal"]
INTRINSICS = REALISTIC["intrinsics_error"]
WAVELENGTH = {"delta_t_k": 2.0}
RESIDUAL = {"k1": 0.002, "p2": 0.0005}


@dataclass(frozen=True)
class Condition:
    """One row: what differs from the base (ideal unit, true calibration)."""

    optics: dict = field(default_factory=dict)
    unit: dict = field(default_factory=dict)  # realism effects of the unit
    cardboard: dict = field(default_factory=dict)  # box only
    subsurface_m: float = 0.0
    albedo: float | None = None  # of the box and of the sphere
    self_calibrated: bool = False
    distance_m: float | None = None  # camera height / sphere distance instead of the poses'
    box_only: bool = False


ROWS: dict[str, Condition] = {
    "base (ideal; true calibration)": Condition(),
    "PSF σ 0.3 px": Condition(optics={"psf_sigma_px": 0.3}),
    "PSF σ 0.9 px": Condition(optics={"psf_sigma_px": 0.9}),
    "PSF σ 1.2 px": Condition(optics={"psf_sigma_px": 1.2}),
    "PSF pillbox": Condition(optics={"psf_shape": "pillbox"}),
    "PSF Gaussian + 10 % halo (3 px)": Condition(optics={"psf_shape": "halo"}),
    "no defocus": Condition(optics={"defocus_px_m": 0.0}),
    "defocus ×3 (3.6 px·m)": Condition(optics={"defocus_px_m": 3.6}),
    "dots σ 0.2 px": Condition(optics={"dot_sigma_px": 0.2}),
    "dots σ 0.6 px": Condition(optics={"dot_sigma_px": 0.6}),
    "dot density 7 %": Condition(optics={"pattern_density": 0.07}),
    "dot density 16 %": Condition(optics={"pattern_density": 0.16}),
    "Kinect pattern": Condition(optics={"pattern": "kinect"}),
    "supersampling 1 (no edge mixing)": Condition(optics={"supersample": 1}),
    "supersampling 4": Condition(optics={"supersample": 4}),
    "dark box (albedo 0.2)": Condition(albedo=0.2),
    "white box (albedo 0.9)": Condition(albedo=0.9),
    "rounded edges 2 mm": Condition(cardboard={"edge_radius_m": 0.002}, box_only=True),
    "rounded edges 5 mm": Condition(cardboard={"edge_radius_m": 0.005}, box_only=True),
    "bulged top 2 mm": Condition(cardboard={"top_bulge_m": 0.002}, box_only=True),
    "bulged top 5 mm": Condition(cardboard={"top_bulge_m": 0.005}, box_only=True),
    "intrinsics error (0.3 %; 1 px)": Condition(unit={"intrinsics_error": INTRINSICS}),
    "self-calibrated": Condition(self_calibrated=True),
    "exposure ×0.6": Condition(optics={"exposure": 0.6}),
    "exposure ×0.3": Condition(optics={"exposure": 0.3}),
    "dark unit at 2 m (exposure ×0.3)": Condition(optics={"exposure": 0.3}, distance_m=2.0),
    "speckle": Condition(unit={"speckle": SPECKLE}),
    "thermal drift 15 K": Condition(unit={"thermal": THERMAL}),
    "subsurface 1 mm": Condition(subsurface_m=SUBSURFACE_M),
    "wavelength drift 2 K": Condition(unit={"wavelength_drift": WAVELENGTH}),
    "residual distortion": Condition(unit={"residual_distortion": RESIDUAL}),
    "realistic profile (all; self-calibrated)": Condition(unit=REALISTIC,
                                                          subsurface_m=SUBSURFACE_M,
                                                          self_calibrated=True),
}
QUICK_ROWS = ("base (ideal; true calibration)", "PSF σ 0.3 px", "PSF σ 1.2 px", "PSF pillbox",
              "Kinect pattern", "dark box (albedo 0.2)", "rounded edges 5 mm",
              "bulged top 5 mm", "self-calibrated", "exposure ×0.3",
              "realistic profile (all; self-calibrated)")


def _calibration(cond: Condition, log):
    """The row's calibration: None (the simulator's exported true calibration, per scene) or
    the unit calibrated from its walls (``unit_calibration``, cached)."""
    if not cond.self_calibrated:
        return None
    return unit_calibration({"seed": UNIT_SEED} | cond.unit, cond.optics or None, log=log)


def box_doc(cond: Condition, pose: tuple) -> dict:
    height, tilt_deg, az_deg, yaw_deg, shift = pose
    height = cond.distance_m or height
    az = np.deg2rad(az_deg)
    normal = rotvec_to_matrix(-np.deg2rad(tilt_deg) * np.array([np.cos(az), np.sin(az), 0.0])
                              ) @ np.array([0.0, 0.0, 1.0])
    floor = Plane(normal, height)
    foot = normal * height  # the floor point nearest the camera
    e1, e2, _ = floor_frame(normal)
    box = box_on_floor(normal, height, BOX_SIZE_M, np.deg2rad(yaw_deg),
                       foot + shift[0] * e1 + shift[1] * e2)
    doc = box_scene(floor, box, unit={"seed": UNIT_SEED} | cond.unit,
                    box_albedo=cond.albedo if cond.albedo is not None else 0.8,
                    realistic=False, optics=cond.optics or None,
                    cardboard=cond.cardboard or None, name="robustness box")
    if cond.subsurface_m:
        doc["objects"][1]["material"]["subsurface_sigma_m"] = cond.subsurface_m
    return doc


def sphere_doc(cond: Condition, pose: tuple) -> dict:
    x, y, z = pose
    if cond.distance_m:
        x, y, z = x * cond.distance_m / z, y * cond.distance_m / z, cond.distance_m
    material = {"albedo": cond.albedo if cond.albedo is not None else 0.9}
    if cond.subsurface_m:
        material["subsurface_sigma_m"] = cond.subsurface_m
    doc = {"format": "slcapture.scene/1", "name": "robustness sphere", "sensor": "astra",
           "unit": {"seed": UNIT_SEED} | cond.unit,
           "objects": [
               {"name": "wall", "type": "plane", "normal": [0, 0, 1],
                "distance_m": z + WALL_BEHIND_M, "material": {"albedo": 0.8}},
               {"name": "ball", "type": "sphere", "center_m": [x, y, z],
                "radius_m": SPHERE_RADIUS_M, "material": material}]}
    if cond.optics:
        doc["optics"] = cond.optics
    return doc


def measure_sphere(doc: dict, calibration, seed: int) -> tuple[float, float, float, float]:
    """(depth-alone radius error, refined radius error, depth-alone centre error, refined
    centre error) in mm; nan when not found or refused."""
    sim = Simulator(parse_scene(doc, doc["name"]), seed=seed)
    cal = calibration if calibration is not None else sim.true_calibration()
    frame = sim.render(0)
    truth = next(t for t in sim.truth(0) if t["kind"] == "sphere")["primitive"]
    try:
        det = detect_sphere(depth_m(frame), cal.camera)
    except DetectionError:
        return (float("nan"),) * 4
    e0 = sphere_errors(det.primitive, truth)
    try:
        res = refine_primitive(frame.ir, cal, det.primitive,
                               background=det.extra.get("background_plane"))
    except RefineError:
        return 1000 * e0.radius_m, float("nan"), 1000 * e0.center_m, float("nan")
    e1 = sphere_errors(res.refined, truth)
    return 1000 * e0.radius_m, 1000 * e1.radius_m, 1000 * e0.center_m, 1000 * e1.center_m


def run_row(name: str, cond: Condition, n_poses: int, seed: int, log,
            only: str | None = None) -> dict:
    t0 = time.perf_counter()
    box_rows, sphere_rows = [], []
    cal = _calibration(cond, log)
    for pose in BOX_POSES[:n_poses] if only != "sphere" else ():
        r = measure_box(box_doc(cond, pose), cal, seed=seed)
        box_rows.append((r.detected_worst_mm, r.refined_worst_mm))
    if not cond.box_only and only != "box":
        for pose in SPHERE_POSES[:n_poses]:
            sphere_rows.append(measure_sphere(sphere_doc(cond, pose), cal, seed))
    out = {"name": name, "box": np.array(box_rows, dtype=float).reshape(-1, 2),
           "sphere": np.array(sphere_rows, dtype=float).reshape(-1, 4),
           "elapsed_s": time.perf_counter() - t0}
    b, s, c = _means(out["box"]), _means(out["sphere"]), _means(out["sphere"][:, 2:])
    log(f"  {name:42s} box {b[0]:5.1f} → {b[1]:5.1f} mm, sphere radius {s[0]:5.2f} → "
        f"{s[1]:5.2f} mm, centre {c[0]:5.2f} → {c[1]:5.2f} mm ({out['elapsed_s']:.0f} s)")
    return out


def _means(a: np.ndarray) -> tuple[float, float]:
    """Means of depth alone and refined over the poses where both exist (a refused
    refinement or a miss leaves the pose out; ``flags`` reports it)."""
    if not len(a):
        return float("nan"), float("nan")
    ok = np.all(np.isfinite(a), axis=1)
    return (float(a[ok, 0].mean()), float(a[ok, 1].mean())) if ok.any() else (np.nan, np.nan)


def flags(row: dict) -> list[str]:
    """``WORSE box`` / ``WORSE sphere`` where refined is worse than depth alone (means),
    ``box >5`` where a box's depth alone is within 10 mm and refined is not within 5 mm."""
    out = []
    b, s = _means(row["box"]), _means(row["sphere"])
    if np.isfinite(b[1]) and b[1] > b[0]:
        out.append("WORSE box")
    if np.isfinite(s[1]) and s[1] > s[0]:
        out.append("WORSE sphere")
    c = _means(row["sphere"][:, 2:]) if row["sphere"].shape[1] >= 4 else (np.nan, np.nan)
    if np.isfinite(c[1]) and c[1] > c[0]:
        out.append("WORSE sphere centre")
    a = row["box"]
    if len(a) and np.any(np.isfinite(a[:, 0]) & (a[:, 0] <= 10.0) & ~(a[:, 1] <= 5.0)):
        out.append("box >5")
    missing = int(np.sum(~np.isfinite(a[:, 0]))) if len(a) else 0
    if missing:
        out.append(f"{missing} box(es) not found")
    for what, arr in (("box", a), ("sphere", row["sphere"])):
        refused = int(np.sum(np.isfinite(arr[:, 0]) & ~np.isfinite(arr[:, 1]))) if len(arr) \
            else 0
        if refused:
            out.append(f"{refused} {what} refinement(s) refused")
    return out


def table(rows: list[dict]) -> str:
    head = ("| condition | boxes | box worst dim, depth alone [mm] | refined [mm] | spheres | "
            "sphere radius, depth alone [mm] | refined [mm] | sphere centre, depth alone [mm] | "
            "refined [mm] | flags |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        b, s, c = _means(r["box"]), _means(r["sphere"]), _means(r["sphere"][:, 2:])
        sph = (f"{len(r['sphere'])} | {s[0]:.2f} | {s[1]:.2f} | {c[0]:.2f} | {c[1]:.2f}"
               if len(r["sphere"]) else "— | — | — | — | —")
        box = (f"{len(r['box'])} | {b[0]:.1f} | {b[1]:.1f}" if len(r["box"]) else "— | — | —")
        lines.append(f"| {r['name']} | {box} | {sph} | "
                     f"{', '.join(flags(r)) or ''} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help=f"{len(QUICK_ROWS)} rows, one box and one sphere each")
    ap.add_argument("--seed", type=int, default=0, help="simulator noise seed (default 0)")
    ap.add_argument("--rows", default=None, help="comma-separated row names (default: all)")
    ap.add_argument("--poses", type=int, default=None,
                    help="box and sphere poses per row (default 3, 1 with --quick)")
    ap.add_argument("--only", choices=("box", "sphere"), default=None,
                    help="run the boxes or the spheres alone")
    args = ap.parse_args(argv)
    print("$ " + " ".join(["python", "benchmarks/robustness.py", *(argv or sys.argv[1:])]))
    names = (args.rows.split(",") if args.rows else QUICK_ROWS if args.quick else tuple(ROWS))
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        ap.error(f"unknown rows: {', '.join(unknown)}; expected {', '.join(ROWS)}")
    n_poses = args.poses or (1 if args.quick else 3)
    t0 = time.perf_counter()

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    if args.only == "sphere":  # the rows without spheres
        names = [n for n in names if not ROWS[n].box_only]
    rows = [run_row(n, ROWS[n], n_poses, args.seed, log, args.only) for n in names]
    print(table(rows))
    print(f"\n{len(rows)} rows × {n_poses} box / sphere poses, "
          f"{time.perf_counter() - t0:.0f} s in all (seed {args.seed}); means over the poses; "
          "flags: WORSE = refined worse than depth alone, >5 = a box within 10 mm from depth "
          "alone that the refinement leaves beyond 5 mm.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
