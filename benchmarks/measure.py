"""What the issue-11 benchmarks share: the one refine call, units and their calibrations,
boxes on a floor, and the figures of a set of boxes.

- :func:`refine_primitive` is the only place ``core.refine.refine`` is called from
  ``benchmarks/stations.py``, ``robustness.py`` and ``basin.py``: swapping the refiner's
  options (a new cost, a PSF, ``erode_px`` …) is one line here.
- :func:`unit_calibration` calibrates a simulated unit the way ``slcapture calibrate``
  does (``core.calibrate.calibrate`` on emitter-on frames of walls at known poses, masks
  from ``core.calibrate.shot_mask``, the intrinsics the recording reports), from walls of
  the same unit rendered with its realism effects except the temperature effects (a
  calibration is made at calibration time), and caches it on disk keyed by everything the
  walls depend on, so that reruns are quick.
- :func:`box_scene` builds a box on a floor (any camera pose) as a scene document.
- :func:`measure_box` detects a box in the device depth (``core.detect.detect_box``, the
  floor from the detection) and refines it on that floor.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from core.calib_refine import CalibrationShot
from core.calibrate import CalibrationOptions, calibrate, shot_mask
from core.detect import DetectionError, detect_box
from core.intrinsics import Checkerboard, calibrate_intrinsics, find_checkerboard
from core.metrics import cuboid_errors
from core.primitives import Cuboid, Plane
from core.refine import RefineError, refine
from core.transforms import rotvec_to_matrix
from drivers.sim import Simulator, parse_scene
from drivers.storage import load_calibration, save_calibration

__all__ = ["INTRINSICS", "REALISTIC", "TEMPERATURES", "BoxResult", "board_shots", "box_on_floor",
           "box_scene", "cache_dir", "calibration_key", "checkerboard_camera",
           "checkerboard_intrinsics", "depth_m", "floor_frame", "measure_box",
           "refine_primitive", "summary", "unit_calibration", "wall_shots"]

# the realistic profile: the effects of fixtures/scenes/realistic_box_on_floor.json
# (magnitudes justified in README, "Realism effects (opt-in)"); the box's cardboard
# scatters light under its surface (subsurface_sigma_m), the floor does not
REALISTIC = {"speckle": {"contrast": 0.5, "grain_m": 0.0015},
             "thermal": {"delta_t_k": 15.0},
             "intrinsics_error": {"fx_rel": 0.003, "cxy_px": 1.0}}
SUBSURFACE_M = 0.001
TEMPERATURE_EFFECTS = ("thermal", "wavelength_drift")
TEMPERATURES = ("cold", "warm")
CACHE_VERSION = 2  # bump when the calibration walls or the calibration itself change


def refine_primitive(ir: np.ndarray, calibration, initial, background: Plane | None = None,
                     mask: np.ndarray | None = None):
    """THE refine call of the issue-11 benchmarks (``fast``, no mask: the refiner's default
    region; a background plane — the floor under a box, the wall behind a sphere — when
    given). Returns the ``RefineResult``."""
    return refine(ir, calibration, initial, mask, "fast", background=background)


def cache_dir() -> Path:
    """``$SLCAPTURE_BENCH_CACHE`` or ``<tmp>/slcapture-bench-cache``."""
    return Path(os.environ.get("SLCAPTURE_BENCH_CACHE",
                               Path(tempfile.gettempdir()) / "slcapture-bench-cache"))


def wall_shots(n: int, near_m: float = 0.8, far_m: float = 2.2, seed: int = 11) -> list[dict]:
    """``n`` wall poses from ``near_m`` to ``far_m``, tilted up to ±15° about x and y."""
    rng = np.random.default_rng(seed)
    shots = []
    for d in np.linspace(near_m, far_m, n):
        tilt = np.deg2rad(rng.uniform(-15, 15, 2))
        normal = rotvec_to_matrix([tilt[0], tilt[1], 0.0]) @ np.array([0.0, 0.0, 1.0])
        shots.append({"object": "wall", "normal": normal.tolist(), "distance_m": float(d)})
    return shots


def _plain(x):
    """JSON for numpy values inside a unit block."""
    return np.asarray(x).tolist()


def _calibration_unit(unit: dict, temperature: str) -> dict:
    """The unit as the calibration walls see it: ``cold`` without its temperature effects
    (calibrated before the drift the scene's frames are rendered with), ``warm`` with them
    (calibrated at the temperature of use)."""
    if temperature not in TEMPERATURES:
        raise ValueError(f"temperature must be one of {', '.join(TEMPERATURES)}, "
                         f"got {temperature!r}")
    if temperature == "warm":
        return dict(unit)
    return {k: v for k, v in unit.items() if k not in TEMPERATURE_EFFECTS}


def _key_doc(unit: dict, optics: dict | None, sensor: str, n_walls: int, seed: int,
             intrinsics: str = "device", temperature: str = "cold") -> dict:
    cal_unit = _calibration_unit(unit, temperature)
    return {"v": CACHE_VERSION, "sensor": sensor, "unit": cal_unit, "optics": optics or {},
            "walls": n_walls, "seed": seed} | (
        {} if intrinsics == "device" else {"intrinsics": intrinsics, "boards": N_BOARDS}) | (
        {} if temperature == "cold" else {"temperature": temperature})


def calibration_key(unit: dict, optics: dict | None = None, sensor: str = "astra",
                    n_walls: int = 10, seed: int = 0, intrinsics: str = "device",
                    temperature: str = "cold") -> str:
    """The cache key of :func:`unit_calibration`: a hash of everything its walls depend on
    (the unit, without its temperature effects when calibrated ``cold``, the optics, the
    sensor, walls, seed and where the intrinsics come from)."""
    text = json.dumps(_key_doc(unit, optics, sensor, n_walls, seed, intrinsics, temperature),
                      sort_keys=True, default=_plain)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


INTRINSICS = ("device", "checkerboard")
N_BOARDS = 16
BOARD = Checkerboard(8, 6, 0.04)  # inner corners of the simulator's 9 × 7-square board


def board_shots(n: int = N_BOARDS, seed: int = 5) -> list[dict]:
    """``n`` poses of a 9 × 7-square board 0.55–0.95 m away, tilted up to ±30°: step 1 of
    README's capture protocol (emitter off, reaching the image's corners)."""
    rng = np.random.default_rng(seed)
    return [{"object": "board",
             "center_m": [rng.uniform(-0.12, 0.12), rng.uniform(-0.08, 0.08),
                          rng.uniform(0.55, 0.95)],
             "rotvec_deg": (rng.uniform(-30, 30, 3) * [1, 1, 0.3]).tolist()}
            for _ in range(n)]


def checkerboard_intrinsics(cal_unit: dict, optics: dict | None, sensor: str, seed: int,
                            n_boards: int = N_BOARDS):
    """What ``slcapture calibrate-camera`` finds for the unit (Brown model) from
    :func:`board_shots`' emitter-off frames of the unit (its realism effects, without the
    temperature ones): ``(IntrinsicsResult, views the board was found in, the camera the
    device reports)``."""
    board = {"name": "board", "type": "board", "center_m": [0, 0, 0.7], "size_m": [0.5, 0.4],
             "material": {"albedo": 0.9, "texture": {"type": "checker", "square_m": 0.04,
                                                      "squares": [9, 7], "dark_albedo": 0.05}}}
    back = {"name": "wall", "type": "plane", "normal": [0, 0, 1], "distance_m": 2.5,
            "material": {"albedo": 0.5}}
    doc = {"format": "slcapture.scene/1", "name": "checkerboard", "sensor": sensor,
           "unit": cal_unit, "objects": [back, board], "shots": board_shots(n_boards)}
    if optics:
        doc["optics"] = optics
    sim = Simulator(parse_scene(doc, "checkerboard"), seed=seed)
    corners = [find_checkerboard(sim.render(2 * k).ir, BOARD) for k in range(n_boards)]
    found = [c for c in corners if c is not None]
    cam = sim.camera
    result = calibrate_intrinsics(found, BOARD, (cam.width, cam.height), model="brown")
    return result, len(found), cam


def checkerboard_camera(cal_unit: dict, optics: dict | None, sensor: str, seed: int,
                        n_boards: int = N_BOARDS):
    """The camera of :func:`checkerboard_intrinsics`: what a user has who does not trust the
    device's intrinsics."""
    return checkerboard_intrinsics(cal_unit, optics, sensor, seed, n_boards)[0].camera


def unit_calibration(unit: dict, optics: dict | None = None, sensor: str = "astra",
                     n_walls: int = 10, seed: int = 0, directory: Path | None = None,
                     log=None, intrinsics: str = "device", temperature: str = "cold"):
    """The calibration ``slcapture calibrate`` makes of the unit ``unit`` (a scene's
    ``unit`` block: seed, deviations, realism effects) from ``n_walls`` white walls at
    0.8–2.2 m (reference planes at checkerboard accuracy), rendered with the unit's
    realism effects except thermal and wavelength drift, and the scene's ``optics``;
    ``intrinsics`` ``device``: with the intrinsics the recording reports (off by the
    unit's ``intrinsics_error``), ``checkerboard``: with those ``slcapture calibrate-camera``
    finds first (:func:`checkerboard_camera`). ``temperature`` ``cold``: the walls without the
    unit's thermal and wavelength drift (the calibration is stale by the drift of the
    scene's frames), ``warm``: with them (calibrated at the temperature of use, after the
    warm-up README's capture protocol asks for). Cached under ``directory`` (default
    :func:`cache_dir`) by a hash of all of that."""
    if intrinsics not in INTRINSICS:
        raise ValueError(f"intrinsics must be one of {', '.join(INTRINSICS)}, got {intrinsics!r}")
    cal_unit = _calibration_unit(unit, temperature)
    key_doc = _key_doc(unit, optics, sensor, n_walls, seed, intrinsics, temperature)
    key = calibration_key(unit, optics, sensor, n_walls, seed, intrinsics, temperature)
    where = (directory or cache_dir()) / f"unit-{key}"
    if (where / "calibration.json").exists():
        return load_calibration(where)
    t0 = time.perf_counter()
    doc = {"format": "slcapture.scene/1", "name": "calibration walls", "sensor": sensor,
           "unit": cal_unit,
           "objects": [{"name": "wall", "type": "plane", "normal": [0, 0, 1], "distance_m": 1.0,
                        "material": {"albedo": 0.9}}],
           "shots": wall_shots(n_walls)}
    if optics:
        doc["optics"] = optics
    sim = Simulator(parse_scene(doc, "calibration walls"), seed=seed)
    camera = (sim.camera if intrinsics == "device"  # (temperature leaves the camera alone)
              else checkerboard_camera(_calibration_unit(unit, "cold"), optics, sensor, seed))
    shots = []
    for k in range(n_walls):
        f = sim.render(2 * k + 1)
        depth = np.where(f.depth > 0, f.depth * f.depth_unit_m, np.nan)
        mask = shot_mask(f.ir, camera, f.reference_plane, depth)
        shots.append(CalibrationShot(f.ir, f.reference_plane, mask, name=f"wall {k}"))
    cal = calibrate(camera, shots, CalibrationOptions())
    where.mkdir(parents=True, exist_ok=True)
    tmp = where.with_name(where.name + f".tmp{os.getpid()}")
    tmp.mkdir(parents=True, exist_ok=True)
    save_calibration(cal, tmp)
    for name in os.listdir(tmp):
        os.replace(tmp / name, where / name)
    tmp.rmdir()
    (where / "key.json").write_text(json.dumps(key_doc, indent=1, default=_plain))
    if log is not None:
        log(f"  calibrated unit {unit.get('seed')} ({n_walls} walls, "
            f"{time.perf_counter() - t0:.0f} s, baseline {cal.baseline_m * 1000:.2f} mm) → {where}")
    return load_calibration(where)


def floor_frame(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(e1, e2, up)``: two in-floor axes and the floor's up (towards the camera) for a
    floor normal pointing away from the camera."""
    up = -np.asarray(normal, dtype=np.float64)
    ref = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = ref - up * (ref @ up)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1), up


def box_on_floor(normal: np.ndarray, distance_m: float, size_m, yaw_rad: float,
                 foot_m: np.ndarray) -> Cuboid:
    """A box standing on the floor ``normal · x = distance_m`` (normal away from the camera)
    with its bottom centre at ``foot_m`` (a point of the floor) and its length axis at
    ``yaw_rad`` from the floor's e1 axis (:func:`floor_frame`)."""
    e1, e2, up = floor_frame(normal)
    a1 = np.cos(yaw_rad) * e1 + np.sin(yaw_rad) * e2
    a2 = np.cross(up, a1)
    size = np.asarray(size_m, dtype=np.float64)
    return Cuboid(np.asarray(foot_m) + up * size[2] / 2, np.stack([a1, a2, up], axis=1), size)


def box_scene(floor: Plane, box: Cuboid, *, unit: dict, box_albedo: float = 0.8,
              floor_albedo: float = 0.5, realistic: bool = True, optics: dict | None = None,
              cardboard: dict | None = None, sensor: str = "astra", name: str = "station"
              ) -> dict:
    """A scene document: ``box`` on ``floor``; ``realistic`` adds :data:`REALISTIC` to the
    unit and subsurface scattering to the box; ``cardboard`` (``edge_radius_m``,
    ``top_bulge_m``) goes on the box, ``optics`` into the scene."""
    material = {"albedo": float(box_albedo)}
    if realistic:
        material["subsurface_sigma_m"] = SUBSURFACE_M
    doc = {"format": "slcapture.scene/1", "name": name, "sensor": sensor,
           "unit": dict(unit) | (REALISTIC if realistic else {}),
           "reference": "floor",
           "objects": [
               {"name": "floor", "type": "plane", "normal": floor.normal.tolist(),
                "distance_m": float(floor.distance_m), "material": {"albedo": floor_albedo}},
               {"name": "box", "type": "box", "center_m": box.center_m.tolist(),
                "rotation": box.rotation.tolist(), "size_m": box.size_m.tolist(),
                "material": material, **(cardboard or {})}]}
    if optics:
        doc["optics"] = optics
    return doc


@dataclass(frozen=True)
class BoxResult:
    """One box: ``detected`` / ``refined`` per-dimension errors ``(|Δl|, |Δw|, |Δh|)`` mm
    (``nan`` when not found; refined ``nan`` when the refiner refused the detected box:
    ``stop_reason`` then starts with "refused"); ``detect_s`` / ``refine_s`` seconds;
    ``reason`` why it was not found (empty when it was)."""

    detected_mm: tuple[float, float, float]
    refined_mm: tuple[float, float, float]
    detect_s: float
    refine_s: float
    reason: str = ""
    stop_reason: str = ""

    @property
    def found(self) -> bool:
        return not self.reason

    @property
    def detected_worst_mm(self) -> float:
        return max(self.detected_mm) if self.found else float("nan")

    @property
    def refined_worst_mm(self) -> float:
        """``nan`` when not found, or when the refiner refused the detected box."""
        return max(self.refined_mm) if self.found else float("nan")


def depth_m(frame) -> np.ndarray:
    return np.where(frame.depth > 0, frame.depth * frame.depth_unit_m, np.nan)


def measure_box(doc: dict, calibration=None, seed: int = 0, frame_index: int = 0) -> BoxResult:
    """Render ``doc`` (:func:`box_scene`), detect the box in its depth with the
    calibration's camera, refine it on the detected floor (:func:`refine_primitive`);
    errors against the simulator's ground truth (nominal size). ``calibration`` None:
    the simulator's exported true calibration."""
    sim = Simulator(parse_scene(doc, doc.get("name", "box")), seed=seed)
    cal = sim.true_calibration() if calibration is None else calibration
    frame = sim.render(frame_index)
    truth = next(t for t in sim.truth(frame_index) if t["kind"] == "cuboid")["primitive"]
    t0 = time.perf_counter()
    try:
        det = detect_box(depth_m(frame), cal.camera)
    except DetectionError as exc:
        return BoxResult((np.nan,) * 3, (np.nan,) * 3, time.perf_counter() - t0, 0.0,
                         reason=f"not found: {exc}")
    t1 = time.perf_counter()
    e0 = cuboid_errors(det.primitive, truth)
    try:
        res = refine_primitive(frame.ir, cal, det.primitive,
                               background=det.extra.get("floor_plane"))
    except RefineError as exc:  # measured in depth, refused by the refiner: a failure
        return BoxResult(tuple(1000 * np.asarray(e0.dims_m)), (np.nan,) * 3, t1 - t0,
                         time.perf_counter() - t1, stop_reason=f"refused: {exc}")
    t2 = time.perf_counter()
    e1 = cuboid_errors(res.refined, truth)
    return BoxResult(tuple(1000 * np.asarray(e0.dims_m)), tuple(1000 * np.asarray(e1.dims_m)),
                     t1 - t0, t2 - t1, stop_reason=res.stop_reason)


def summary(results: list[BoxResult], which: str) -> dict:
    """Figures of ``which`` (``detected`` or ``refined``) over boxes: ``n``, ``found``,
    ``within5`` (share of ALL boxes with every dimension within 5 mm; a box not found
    counts as a failure), ``median_mm`` and ``p95_mm`` of the worst-dimension error over
    the boxes found (and, refined, not refused), ``time_s`` the mean time per box
    (detection, or refinement)."""
    worst = np.array([getattr(r, f"{which}_worst_mm") for r in results])
    found = np.isfinite(worst)  # refined: a refused refinement is a failure too
    t = [r.detect_s if which == "detected" else r.refine_s for r in results if r.found]
    return {"n": len(results), "found": int(found.sum()),
            "within5": float(np.mean(np.where(found, worst <= 5.0, False))) if len(results)
            else float("nan"),
            "median_mm": float(np.median(worst[found])) if found.any() else float("nan"),
            "p95_mm": float(np.percentile(worst[found], 95)) if found.any() else float("nan"),
            "time_s": float(np.mean(t)) if t else float("nan")}
