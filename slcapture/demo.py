"""``make demo`` (``python -m slcapture.demo [--out DIR] [--poses N] [--box-frames N]``).

The calibrate → dimension workflow on one simulated Astra unit, end to end,
in a folder it names (a new temporary one unless ``--out``):

1. simulate the calibration sequence (``fixtures/scenes/calibration_sequence.json``:
   a checkerboard at six poses 0.7–1.7 m, an emitter-off and an emitter-on frame
   each) as a recording, calibrate the projector and its dot pattern from the
   frames' reference planes (``core.calibrate``, the code of ``slcapture
   calibrate``; a tqdm bar on stderr), save the calibration, read it back and
   print its projector-centre error against the simulator's true calibration;
2. simulate the box on the floor (``fixtures/scenes/box_on_floor.json``) with
   the SAME unit — the calibration sequence's ``unit`` block replaces the
   box scene's, as ``fixtures/regenerate.py`` does for the fixtures — detect
   the box in the depth (``core.detect``), refine it against the IR image with
   the new calibration (``core.refine``, as ``slcapture refine`` does without
   ``--init``), and print the initial and refined dimensions against the truth
   (sum of absolute errors and centre error, in mm; the refinement with the
   true calibration beside it for reference);
3. print the least-squares planes of the depth against the truth (the
   baseline error the refinement removes) and write two PNGs: the box frame's
   IR beside its colour-mapped depth, and the IR with the initial (blue) and
   refined (green) box;
4. print where everything is and the commands to go on with.

``--poses N`` simulates only N of the six calibration poses (spread over the
distances; at least 2) and ``--box-frames`` the box frames: the test runs the
same code with fewer of both. Everything printed is also in
``demo_summary.json``. ``--out`` must be a new or empty folder, or one an
earlier demo wrote (its recordings and calibrations are then replaced).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from core.calibrate import CalibrationOptions, calibrate
from core.camera import CameraModel
from core.detect import detect_primitive
from core.metrics import cuboid_errors, plane_errors
from core.overlay import BLUE, GREEN, draw_overlay
from core.pointcloud import cached_ray_image, points_from_depth
from core.primitives import Cuboid, Plane, primitive_from_json
from core.refine import refine
from core.sensor import Calibration
from drivers.storage import (
    RecordingWriter,
    atomic_write_bytes,
    load_calibration,
    load_recording,
    save_calibration,
)
from slcapture.cli.cmd_calibrate import StageBar, gather_shots
from slcapture.cli.cmd_info import summarize_recording

__all__ = [
    "box_result",
    "fit_truth_planes",
    "ir_depth_side_by_side",
    "main",
    "pose_selection",
    "scene_with_unit",
    "truth_labels",
    "write_png_bgr",
]

SCENES = Path(__file__).resolve().parent.parent / "fixtures" / "scenes"
#: the scene whose unit records everything (as in fixtures/regenerate.py)
UNIT_SCENE = "calibration_sequence"
BOX_SCENE = "box_on_floor"
BOX_FRAMES = 2
#: pixels kept this far from an object's outline (and from invalid depth) for the plane fit
ERODE_PX = 5
MIN_FIT_PIXELS = 500
CHECKERBOARD = "8x6"  # inner corners of the calibration scene's 9 x 7 squares of 5 cm
SQUARE_M = 0.05
#: the demo's summary file; a folder holding one may be written into again (--out)
SUMMARY_JSON = "demo_summary.json"


def truth_labels(camera: CameraModel, truth: list[dict]) -> tuple[np.ndarray, list[dict]]:
    """Label every pixel with the truth object its ray hits first.

    ``truth`` is a frame's ``extra["sim_truth"]``. Returns labels ``(H, W)``
    int (−1 = no object) and per label a dict with ``name``, ``primitive``
    (core) and ``normals`` ``(H, W, 3)`` at the hits. Boards are clipped to
    their rectangle (``board`` block of the truth).
    """
    rays = cached_ray_image(camera)
    best_t = np.full(camera.shape, np.inf)
    labels = np.full(camera.shape, -1, dtype=np.int64)
    objects = []
    for k, obj in enumerate(truth):
        prim = primitive_from_json(obj["primitive"])
        t, normals = prim.intersect(np.zeros(3), rays)
        board = obj.get("board")
        if board is not None:
            local = (rays * np.where(np.isfinite(t), t, 0.0)[..., None]
                     - np.asarray(board["center_m"])) @ np.asarray(board["rotation"])
            half = np.asarray(board["size_m"], dtype=np.float64)[:2] / 2.0
            inside = np.all(np.abs(local[..., :2]) <= half, axis=-1)
            t = np.where(inside, t, np.inf)
        nearer = t < best_t
        best_t = np.where(nearer, t, best_t)
        labels[nearer] = k
        objects.append({"name": obj.get("name", f"object {k}"), "primitive": prim,
                        "normals": normals})
    return labels, objects


def fit_truth_planes(depth_m: np.ndarray, camera: CameraModel, truth: list[dict]) -> list[dict]:
    """Least-squares planes on the depth points of every planar truth surface, with errors.

    Planes are the truth's planes (and boards) and the face of each cuboid
    that faces the camera most squarely (a box's top). Pixels within
    ``ERODE_PX`` of an outline or of invalid depth are left out. Returns one
    dict per surface: ``name``, ``n_points``, ``fit`` and ``truth`` (core
    Plane), ``angle_deg``, ``distance_m``.
    """
    points, valid = points_from_depth(depth_m, camera)
    labels, objects = truth_labels(camera, truth)
    kernel = np.ones((2 * ERODE_PX + 1, 2 * ERODE_PX + 1), np.uint8)
    results = []
    for k, obj in enumerate(objects):
        prim = obj["primitive"]
        surfaces: list[tuple[str, np.ndarray, Plane]] = []
        if isinstance(prim, Plane):
            surfaces.append((obj["name"], labels == k, prim))
        elif isinstance(prim, Cuboid):
            mine = labels == k
            if np.any(mine):
                normals = obj["normals"]
                # the face the most pixels see: compare hit normals with the box axes
                best = None
                for axis in range(3):
                    for sign in (1.0, -1.0):
                        n = sign * prim.rotation[:, axis]
                        on = mine & (np.nan_to_num(normals @ n) > 0.999)
                        if best is None or on.sum() > best[1].sum():
                            best = (n, on, axis)
                n, on, axis = best
                face_point = prim.center_m + n * prim.half_extents[axis]
                surfaces.append((f"{obj['name']} face", on, Plane(n, float(n @ face_point))))
        for name, mask, true_plane in surfaces:
            keep = cv2.erode((mask & valid).astype(np.uint8), kernel).astype(bool)
            n_points = int(keep.sum())
            if n_points < MIN_FIT_PIXELS:
                continue
            fit = Plane.fit(points[keep])
            err = plane_errors(fit, true_plane)
            results.append({"name": name, "n_points": n_points, "fit": fit, "truth": true_plane,
                            "angle_deg": err.angle_deg, "distance_m": err.distance_m})
    return results


def ir_depth_side_by_side(ir: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """IR (uint16) beside colour-mapped depth (metres, NaN invalid) → BGR uint8 ``(H, 2W, 3)``.

    IR is stretched to its 0.5–99.5 % range; depth uses the turbo colour map
    over its 1–99 % range (near = blue... far = red); invalid depth is black.
    """
    ir = ir.astype(np.float64)
    lo, hi = np.percentile(ir, [0.5, 99.5])
    grey = np.clip((ir - lo) / max(hi - lo, 1e-9) * 255.0, 0, 255).astype(np.uint8)
    valid = np.isfinite(depth_m)
    colour = np.zeros((*depth_m.shape, 3), np.uint8)
    if np.any(valid):
        dlo, dhi = np.percentile(depth_m[valid], [1, 99])
        scaled = np.clip((depth_m - dlo) / max(dhi - dlo, 1e-9) * 255.0, 0, 255)
        mapped = cv2.applyColorMap(np.nan_to_num(scaled).astype(np.uint8), cv2.COLORMAP_TURBO)
        colour[valid] = mapped[valid]
    return np.concatenate([cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), colour], axis=1)


def write_png_bgr(path: Path, image: np.ndarray) -> Path:
    """Write an 8-bit BGR image as PNG, atomically."""
    ok, buf = cv2.imencode(".png", image)
    if not ok:  # OpenCV fails to encode only on exhausted memory
        raise OSError(f"{path}: could not encode the PNG")
    return atomic_write_bytes(path, buf.tobytes())




def scene_with_unit(name: str, unit_scene: str = UNIT_SCENE):
    """Scene ``name`` of ``fixtures/scenes`` recorded by ``unit_scene``'s simulated unit.

    The ``unit`` block of ``unit_scene`` replaces ``name``'s (the mechanism of
    ``fixtures/regenerate.py``), so that every recording of the demo comes from
    the one device its calibration sequence calibrates.
    """
    from drivers.sim import parse_scene

    unit = json.loads((SCENES / f"{unit_scene}.json").read_text()).get("unit", {})
    path = SCENES / f"{name}.json"
    data = json.loads(path.read_text())
    data["unit"] = unit
    return parse_scene(data, str(path))


def pose_selection(n_shots: int, n_poses: int) -> list[int]:
    """``n_poses`` of ``n_shots`` calibration poses, spread evenly over the sequence (which
    runs from near to far): the first and the last always, so the planes stay far apart."""
    if not 2 <= n_poses <= n_shots:
        raise ValueError(f"--poses: expected 2 to {n_shots} calibration poses, got {n_poses}")
    return sorted({round(float(x)) for x in np.linspace(0, n_shots - 1, n_poses)})


def _simulate(scene, indices: list[int], out: Path):
    """Render frames ``indices`` of ``scene`` into the recording ``out``; returns the Simulator."""
    from drivers.sim import Simulator

    sim = Simulator(scene, seed=0)
    p = sim.preset
    device = {"vendor": p.vendor, "model": p.model, "serial": f"SIM-{p.name.upper()}-"
              f"{sim.unit.seed}", "backend": "sim"}
    with RecordingWriter(out, device=device, camera=sim.camera, depth_unit_m=0.001,
                         overwrite=True,  # main() admits only new, empty or demo folders
                         extra={"sim_scene": scene.name, "sim_preset": p.name}) as writer, \
            tqdm(total=len(indices), unit="frame", desc=f"simulate {scene.name}",
                 file=sys.stderr, leave=False, disable=None) as bar:
        for i in indices:
            writer.add(sim.render(i))
            bar.update(1)
    return sim


def _calibrate(rec_path: Path, out: Path) -> tuple[Calibration, Path]:
    """Calibrate from the reference planes of a recording, as ``slcapture calibrate REC --out
    DIR`` does (default options, wall quality included); the calibration is saved into
    ``out`` and returned as read back."""
    rec = load_recording(rec_path)
    shots, sources = gather_shots(rec, list(range(len(rec))), rec.camera)
    bar = StageBar(None, prefix="calibrate: ", leave=False)
    try:
        cal = calibrate(rec.camera, shots, CalibrationOptions(), progress=bar,
                        depths_m=[s.depth_m for s in sources])  # the walls' flatness, as the CLI
    finally:
        bar.close()
    quality = {**cal.quality, "recording": str(rec_path),
               "frames": [s.position for s in sources],
               "plane_source": sorted({s.plane_from for s in sources})}
    cal = replace(cal, quality=quality,
                  device={k: str(rec.device.get(k, "")) for k in ("vendor", "model", "serial")})
    path = save_calibration(cal, out)
    return load_calibration(path), path


def box_result(frame, calibration: Calibration, truth: Cuboid,
               reference: Calibration | None = None) -> dict:
    """Detect the box on the floor in ``frame``'s depth and refine it with ``calibration``
    (and, for reference, with ``reference``), as ``slcapture refine --primitive cuboid`` does
    without ``--init``: the detector's floor is the background plane.

    Returns ``detection``, ``refined`` (``RefineResult``), ``reference`` (or None), and the
    ``core.metrics.CuboidErrors`` of each against ``truth``: ``initial_errors``,
    ``refined_errors``, ``reference_errors``.
    """
    det = detect_primitive("cuboid", frame.depth_m(), calibration.camera, None)
    floor = det.extra.get("floor_plane")
    res = refine(frame.ir, calibration, det.primitive, method="fast", background=floor)
    ref = None
    if reference is not None:
        ref = refine(frame.ir, reference, det.primitive, method="fast", background=floor)
    return {"detection": det, "refined": res, "reference": ref,
            "initial_errors": cuboid_errors(det.primitive, truth),
            "refined_errors": cuboid_errors(res.refined, truth),
            "reference_errors": None if ref is None else cuboid_errors(ref.refined, truth)}


def _truth_cuboid(frame) -> Cuboid:
    for obj in frame.extra["sim_truth"]:
        if obj.get("kind") == "cuboid":
            return primitive_from_json(obj["primitive"], kind="cuboid")
    raise ValueError("the box frame's sim_truth holds no cuboid")


def _print_summary(name: str, s: dict) -> None:
    d = s.get("depth") or {}
    n = s["n_frames"]
    print(f"{name}: {n} frame{'' if n == 1 else 's'} ({s['emitter']['on']} emitter on, "
          f"{s['emitter']['off']} off), {s['camera']['width']}x{s['camera']['height']}, "
          f"{s['device']['vendor']} {s['device']['model']} {s['device']['serial']}")
    if d.get("median_m") is not None:
        print(f"  depth: valid {100 * d['valid_fraction']:.1f} %, min {d['min_m']:.3f} m, "
              f"median {d['median_m']:.3f} m, max {d['max_m']:.3f} m")


def _plane_fits(rec) -> list[dict]:
    """``fit_truth_planes`` of every emitter-on frame with depth of a recording."""
    fits = []
    for i, entry in enumerate(rec.frames):
        if entry.depth is None or not entry.emitter:
            continue
        frame = rec.load_frame(i)
        for fit in fit_truth_planes(frame.depth_m(), rec.camera, entry.extra["sim_truth"]):
            fits.append({**fit, "frame": i})
    return fits


def _mm(v) -> str:
    return ", ".join(f"{1000 * x:.1f}" for x in v)


def _box_line(label: str, box: Cuboid, err) -> str:
    return (f"  {label:<28s} {_mm(box.size_m)} mm: dimension error {1000 * err.dimension_m:5.1f}"
            f" mm (|Δl|,|Δw|,|Δh| = {_mm(err.dims_m)}), centre {1000 * err.center_m:4.1f} mm")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m slcapture.demo",
                                 description=__doc__.split("\n\n")[1])
    ap.add_argument("--out", type=Path, help="folder to write into (default: a new temporary one)")
    ap.add_argument("--poses", type=int, default=None, metavar="N",
                    help="calibration poses to simulate (default: all six)")
    ap.add_argument("--box-frames", type=int, default=BOX_FRAMES, metavar="N",
                    help=f"box frames to simulate (default {BOX_FRAMES}; the first is refined)")
    args = ap.parse_args(argv)
    cal_scene = scene_with_unit(UNIT_SCENE)
    box_scene = scene_with_unit(BOX_SCENE)
    n_shots = len(cal_scene.shots)
    try:
        poses = pose_selection(n_shots, n_shots if args.poses is None else args.poses)
    except ValueError as exc:
        ap.error(str(exc))
    if args.box_frames < 1:
        ap.error(f"--box-frames: expected at least 1, got {args.box_frames}")
    if args.out is not None and args.out.exists():
        if not args.out.is_dir():
            ap.error(f"--out {args.out}: exists and is not a folder")
        if any(args.out.iterdir()) and not (args.out / SUMMARY_JSON).is_file():
            ap.error(f"--out {args.out}: not empty and not a folder of an earlier demo "
                     f"(no {SUMMARY_JSON}); give a new or empty folder")
    out = args.out or Path(tempfile.mkdtemp(prefix="slcapture-demo-"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"slcapture demo: writing into {out}")
    t0 = time.monotonic()

    # 1. the calibration sequence, and its calibration
    print(f"\n1. calibration: {len(poses)} checkerboard poses "
          f"({', '.join(cal_scene.shots[k].name for k in poses)})")
    cal_rec_path = out / "calibration_recording"
    t_sim = time.monotonic()
    sim = _simulate(cal_scene, [2 * k + e for k in poses for e in (0, 1)], cal_rec_path)
    t_sim = time.monotonic() - t_sim
    true_cal = sim.true_calibration()
    true_path = save_calibration(true_cal, out / "true_calibration")
    cal_rec = load_recording(cal_rec_path)  # everything below reads the files back
    _print_summary(f"  recording (simulated in {t_sim:.1f} s)", summarize_recording(cal_rec))
    t_cal = time.monotonic()
    cal, cal_path = _calibrate(cal_rec_path, out / "calibration")
    t_cal = time.monotonic() - t_cal
    c_true = true_cal.projector_center_c
    c_err = cal.projector_center_c - c_true
    q = cal.quality
    print(f"  calibrated from {q['images_used']} reference planes in {t_cal:.1f} s: {cal_path}")
    print(f"  projector centre [{_mm(cal.projector_center_c)}] mm, true [{_mm(c_true)}] mm: "
          f"error [{_mm(c_err)}] mm ({1000 * np.linalg.norm(c_err):.2f} mm)")
    print(f"  baseline {1000 * cal.baseline_m:.2f} mm (true {1000 * true_cal.baseline_m:.2f});"
          f" cost per image mean {q['cost_mean']:.4f}; pattern {cal.projector.width}x"
          f"{cal.projector.height}, coverage {100 * q['pattern_coverage']:.0f} %")

    # 2. the box on the floor, with the same unit
    print(f"\n2. dimensioning: {box_scene.name}, recorded by the same unit")
    box_path = out / "box"
    t_sim = time.monotonic()
    _simulate(box_scene, list(range(args.box_frames)), box_path)
    t_sim = time.monotonic() - t_sim
    box = load_recording(box_path)
    _print_summary(f"  recording (simulated in {t_sim:.1f} s)", summarize_recording(box))
    frame = box.load_frame(0)
    truth = _truth_cuboid(frame)
    t_box = time.monotonic()
    result = box_result(frame, cal, truth, reference=true_cal)
    t_box = time.monotonic() - t_box
    det, res = result["detection"], result["refined"]
    print(f"  frame 0, true box {_mm(truth.size_m)} mm (l, w, h):")
    print(_box_line("detected from depth", det.primitive, result["initial_errors"]))
    print(_box_line("refined (this calibration)", res.refined, result["refined_errors"]))
    print(_box_line("refined (true calibration)", result["reference"].refined,
                    result["reference_errors"]))
    print(f"  refinement: {res.iterations} iterations, {res.elapsed_s:.2f} s ({res.stop_reason}),"
          f" cost {res.cost_initial:.4f} -> {res.cost_final:.4f}; detection + both refinements "
          f"{t_box:.1f} s")

    # 3. least-squares planes and pictures
    fits = {"calibration scene": _plane_fits(cal_rec), "box scene": _plane_fits(box)}
    print(f"\n3. least-squares planes on the depth vs the truth (points ≥ {ERODE_PX} px inside "
          "each surface): the factory error the refinement removes")
    for label, group in fits.items():
        if not group:
            continue
        angles = np.array([f["angle_deg"] for f in group])
        dists = np.array([f["distance_m"] for f in group]) * 1000
        print(f"  {label + ':':<20s} {len(group):2d} surfaces, normal mean {angles.mean():.2f}° "
              f"(max {angles.max():.2f}°), distance mean {dists.mean():.1f} mm "
              f"(max {dists.max():.1f} mm)")
    side_png = write_png_bgr(out / "box_ir_depth.png", ir_depth_side_by_side(frame.ir,
                                                                             frame.depth_m()))
    overlay_png = write_png_bgr(out / "box_overlay.png", draw_overlay(
        frame.ir, cal.camera, [(det.primitive, BLUE), (res.refined, GREEN)]))

    # 4. where everything is, and what to type next
    cal_json = cal_path
    print(f"\n4. files in {out}:")
    for label, path in (("calibration recording", cal_rec_path), ("calibration", cal_json),
                        ("true calibration", true_path), ("box recording", box_path),
                        ("IR | depth", side_png), ("overlay (blue initial, green refined)",
                                                   overlay_png),
                        ("summary", out / SUMMARY_JSON)):
        print(f"  {label + ':':<40s} {path}")
    exe = shutil.which("slcapture")
    local = Path(sys.executable).parent / "slcapture"
    where = "" if exe or not local.exists() else f" (slcapture is {local})"
    print(f"next{where}:")
    for cmd in (f"slcapture info {box_path}",
                f"slcapture refine {box_path} --frame 0 --calibration {cal_json} "
                f"--primitive cuboid --overlay box.png",
                f"slcapture calibrate {cal_rec_path} --out cal2 --checkerboard {CHECKERBOARD} "
                f"--square-m {SQUARE_M}",
                "slcapture serve    # REST service and workbench page on http://127.0.0.1:8000"):
        print(f"  {cmd}")
    elapsed = time.monotonic() - t0
    print(f"done in {elapsed:.1f} s")

    def box_json(prim: Cuboid, err) -> dict:
        return {"size_m": prim.size_m.tolist(), "center_m": prim.center_m.tolist(),
                "dimension_error_m": err.dimension_m, "center_error_m": err.center_m}

    summary = {
        "out": str(out), "elapsed_s": elapsed, "poses": [cal_scene.shots[k].name for k in poses],
        "calibration": str(cal_json), "true_calibration": str(true_path),
        "calibration_recording": str(cal_rec_path), "box_recording": str(box_path),
        "projector_center_error_m": c_err.tolist(),
        "box": {"truth_size_m": truth.size_m.tolist(),
                "initial": box_json(det.primitive, result["initial_errors"]),
                "refined": box_json(res.refined, result["refined_errors"]),
                "refined_true_calibration": box_json(result["reference"].refined,
                                                     result["reference_errors"])},
        "png": str(side_png), "overlay_png": str(overlay_png),
        "planes": [{"recording": label, "name": f["name"], "frame": f["frame"],
                    "angle_deg": f["angle_deg"], "distance_m": f["distance_m"]}
                   for label, group in fits.items() for f in group],
    }
    atomic_write_bytes(out / SUMMARY_JSON, (json.dumps(summary, indent=1) + "\n").encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
