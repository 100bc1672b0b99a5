"""``make demo`` (``python -m slcapture.demo [--out DIR] [--keep-going]``).

At this stage: simulate a calibration sequence and a box on a floor with the
simulated Astra, write both as recordings (plus the unit's true calibration)
into a temporary folder, read them back, and print

- frames, emitter states and depth statistics of each recording;
- for every plane in the truth (the calibration board at each pose, the
  floor, the box's top face): the least-squares plane fitted to the depth
  points on it, and its normal-angle and distance errors against the truth —
  the baseline error that the refinement of later issues is to remove;

and write ``box_ir_depth.png``: the box frame's IR beside its colour-mapped
depth. Later issues grow this into the calibrate → dimension workflow.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from core.camera import CameraModel
from core.metrics import plane_errors
from core.pointcloud import cached_ray_image, points_from_depth
from core.primitives import Cuboid, Plane, primitive_from_json
from drivers.storage import RecordingWriter, atomic_write_bytes, load_recording, save_calibration
from slcapture.cli.cmd_info import summarize_recording

__all__ = ["fit_truth_planes", "ir_depth_side_by_side", "main", "truth_labels", "write_png_bgr"]

SCENES = Path(__file__).resolve().parent.parent / "fixtures" / "scenes"
DEMO_SCENES = (("calibration", "calibration_sequence", None), ("box", "box_on_floor", 2))
#: pixels kept this far from an object's outline (and from invalid depth) for the plane fit
ERODE_PX = 5
MIN_FIT_PIXELS = 500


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


def _simulate(scene_name: str, frames: int | None, out: Path):
    from drivers.sim import Simulator, load_scene

    scene = load_scene(SCENES / f"{scene_name}.json")
    sim = Simulator(scene, seed=0)
    n = frames or sim.n_frames
    p = sim.preset
    device = {"vendor": p.vendor, "model": p.model, "serial": f"SIM-{p.name.upper()}-"
              f"{sim.unit.seed}", "backend": "sim"}
    with RecordingWriter(out, device=device, camera=sim.camera, depth_unit_m=0.001,
                         extra={"sim_scene": scene.name}) as writer, \
            tqdm(total=n, unit="frame", desc=scene_name, file=sys.stderr, leave=False,
                 disable=None) as bar:
        for i in range(n):
            writer.add(sim.render(i))
            bar.update(1)
    save_calibration(sim.true_calibration(), out.parent / f"{out.name}_true_calibration")
    return sim


def _print_summary(name: str, s: dict) -> None:
    d = s.get("depth") or {}
    print(f"\n{name}: {s['n_frames']} frames ({s['emitter']['on']} emitter on, "
          f"{s['emitter']['off']} off), {s['camera']['width']}x{s['camera']['height']}, "
          f"{s['device']['vendor']} {s['device']['model']}")
    if d.get("median_m") is not None:
        print(f"  depth: valid {100 * d['valid_fraction']:.1f} %, min {d['min_m']:.3f} m, "
              f"median {d['median_m']:.3f} m, max {d['max_m']:.3f} m")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m slcapture.demo",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, help="folder to write into (default: a new temporary one)")
    args = ap.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="slcapture-demo-"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"slcapture demo: writing into {out}")
    t0 = time.monotonic()
    all_fits = []
    for name, scene_name, frames in DEMO_SCENES:
        _simulate(scene_name, frames, out / name)
        rec = load_recording(out / name)  # everything below reads the files back
        _print_summary(f"{name} ({scene_name})", summarize_recording(rec))
        print(f"  least-squares planes on the depth vs the truth "
              f"(points ≥ {ERODE_PX} px inside each surface):")
        for i, entry in enumerate(rec.frames):
            if entry.depth is None or not entry.emitter:
                continue
            frame = rec.load_frame(i)
            for fit in fit_truth_planes(frame.depth_m(), rec.camera, entry.extra["sim_truth"]):
                all_fits.append(fit)
                print(f"    frame {i:2d} {fit['name']:<10s} at {fit['truth'].distance_m:5.3f} m: "
                      f"normal {fit['angle_deg']:5.2f}°, distance {1000 * fit['distance_m']:5.1f}"
                      f" mm  ({fit['n_points']} points)")
    box = load_recording(out / "box")
    frame = box.load_frame(0)
    png = out / "box_ir_depth.png"
    write_png_bgr(png, ir_depth_side_by_side(frame.ir, frame.depth_m()))
    if all_fits:
        angles = np.array([f["angle_deg"] for f in all_fits])
        dists = np.array([f["distance_m"] for f in all_fits]) * 1000
        print(f"\nleast-squares plane error over {len(all_fits)} surfaces: normal mean "
              f"{angles.mean():.2f}° (max {angles.max():.2f}°), distance mean "
              f"{dists.mean():.1f} mm (max {dists.max():.1f} mm)")
    print(f"IR | depth of the box frame: {png}")
    cals = ", ".join(str(out / f"{name}_true_calibration") for name, _, _ in DEMO_SCENES)
    print(f"true calibrations: {cals}")
    print(f"done in {time.monotonic() - t0:.1f} s; inspect with: slcapture info {out / 'box'}")
    summary = {"out": str(out), "png": str(png), "planes": [
        {"name": f["name"], "angle_deg": f["angle_deg"], "distance_m": f["distance_m"]}
        for f in all_fits]}
    atomic_write_bytes(out / "demo_summary.json", (json.dumps(summary, indent=1) + "\n").encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
