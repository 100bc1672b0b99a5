"""Coverage of the refiner's σ on simulated frames, and several frames of one box.

    .venv/bin/python benchmarks/uncertainty.py [--quick] [--seed S] [--frames]

**Coverage** (default): per primitive — a wall (0.8–2.0 m, tilted up to 20°, albedo
0.5–0.9), a sphere (r 8–13 cm at 0.8–1.3 m before a wall), a box standing on a floor (the
overhead station set of ``benchmarks/stations.py``) — ``POSES`` scenes of the ideal
simulator (its true calibration), each rendered once noise-free and read out with
``DRAWS`` independent sensor-noise draws (shot and read noise, quantisation), so
``POSES × DRAWS`` refinements per primitive (default 25 × 8 = 200; ``--quick`` 4 × 3). The
initial estimate is the truth moved by a few millimetres and a fraction of a degree (the
refiner's basin, not the detector, is not under test). Per quantity (``refine --json``'s
``"sigma"``): the share of errors within ±1σ and ±2σ of the truth, the same about the
mean of the pose's draws (the noise alone: a bias of the model cancels), the RMS of the
error over σ (1 if σ is right) and the mean bias over σ. Plane normals are checked along
the two principal axes of their σ (``normal_deg`` is the larger). Sizes and centres are
checked per axis.

**Frames** (``--frames``): station boxes of ``benchmarks/stations.py`` (the realistic
profile, self-calibrated units) measured from N = 1, 2, 4, 8 frames of the same scene —
jointly (the refinement of the frames' mean image: the least-squares cost over N frames of
a static scene is N times that of their mean, to the normalisation's first order) and by
combining the N single-frame results by their covariances
(``core.uncertainty.combine``): the worst-dimension error, σ and time per N.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from core.primitives import Cuboid, Plane, Sphere
from core.refine import RefineError, refine
from core.transforms import rotvec_to_matrix
from core.uncertainty import plane_tilt_axes
from drivers.sim import Simulator, parse_scene
from drivers.sim.optics import sensor_readout

POSES, DRAWS = 25, 8
QUICK_POSES, QUICK_DRAWS = 4, 3


def _doc(name: str, unit_seed: int, objects: list[dict], reference: str | None = None
         ) -> dict:
    doc = {"format": "slcapture.scene/1", "name": name, "sensor": "astra",
           "unit": {"seed": int(unit_seed)}, "objects": objects}
    if reference:
        doc["reference"] = reference
    return doc


def wall_case(rng: np.random.Generator, k: int):
    """``(scene doc, truth, initial, background)`` of a wall pose."""
    tilt = np.deg2rad(rng.uniform(-20, 20, 2))
    n = rotvec_to_matrix([tilt[0], tilt[1], 0.0]) @ np.array([0.0, 0.0, 1.0])
    truth = Plane(n, rng.uniform(0.8, 2.0))
    doc = _doc(f"wall_{k}", 100 + k % 4, [
        {"name": "wall", "type": "plane", "normal": truth.normal.tolist(),
         "distance_m": truth.distance_m, "material": {"albedo": float(rng.uniform(0.5, 0.9))}}])
    initial = Plane(rotvec_to_matrix(np.deg2rad(0.4) * rng.normal(size=3)) @ truth.normal,
                    truth.distance_m + 0.004 * rng.normal())
    return doc, truth, initial, None


def sphere_case(rng: np.random.Generator, k: int):
    z = rng.uniform(0.8, 1.3)
    c = np.array([rng.uniform(-0.1, 0.1) * z, rng.uniform(-0.07, 0.07) * z, z])
    truth = Sphere(c, rng.uniform(0.08, 0.13))
    wall = Plane([0.0, 0.0, 1.0], z + 0.45)
    doc = _doc(f"sphere_{k}", 100 + k % 4, [
        {"name": "wall", "type": "plane", "normal": [0, 0, 1], "distance_m": wall.distance_m,
         "material": {"albedo": 0.8}},
        {"name": "ball", "type": "sphere", "center_m": c.tolist(), "radius_m": truth.radius_m,
         "material": {"albedo": float(rng.uniform(0.6, 0.9))}}])
    initial = Sphere(c + 0.002 * rng.normal(size=3), truth.radius_m + 0.0015 * rng.normal())
    return doc, truth, initial, wall


def box_case(rng: np.random.Generator, k: int):
    from benchmarks.stations import generate_stations, station_doc

    st = generate_stations(1, "overhead", seed=1000 * rng.integers(1, 1000) + k,
                           units=(100 + k % 4,))[0]
    doc = station_doc(st, realistic=False)
    truth = st.box
    initial = Cuboid(truth.center_m + 0.002 * rng.normal(size=3),
                     rotvec_to_matrix(np.deg2rad(0.5) * rng.normal(size=3)) @ truth.rotation,
                     truth.size_m + 0.003 * rng.normal(size=3))
    return doc, truth, initial, st.floor


CASES = {"plane": wall_case, "sphere": sphere_case, "box": box_case}


def errors_and_sigmas(kind: str, result, truth) -> list[tuple[str, float, tuple]]:
    """``(quantity, error, (σ, noise σ))`` rows of one refinement (errors signed, in metres
    or degrees; σ the total, noise σ without the model's floor)."""
    est, unc = result.refined, result.uncertainty
    sig, noise = unc.sigma, unc.noise
    if kind == "plane":
        s, axes = plane_tilt_axes(est, unc.covariance)
        s = np.rad2deg(s)
        floor = unc.model["normal_deg"]
        tilt = truth.normal - est.normal
        return [("normal tilt, axis 1 [deg]", float(np.rad2deg(axes[0] @ tilt)),
                 (float(np.hypot(s[0], floor)), float(s[0]))),
                ("normal tilt, axis 2 [deg]", float(np.rad2deg(axes[1] @ tilt)),
                 (float(np.hypot(s[1], floor)), float(s[1]))),
                ("distance [m]", est.distance_m - truth.distance_m,
                 (sig["distance_m"], noise["distance_m"]))]
    if kind == "sphere":
        return ([(f"center {a} [m]", float(est.center_m[i] - truth.center_m[i]),
                  (sig["center_m"][i], noise["center_m"][i])) for i, a in enumerate("xyz")]
                + [("radius [m]", est.radius_m - truth.radius_m,
                    (sig["radius_m"], noise["radius_m"]))])
    from core.uncertainty import match_axes

    order = match_axes(est, truth)  # est axis i is truth axis order[i]
    rows = [(f"size {a} [m]", float(est.size_m[i] - truth.size_m[order[i]]),
             (sig["size_m"][i], noise["size_m"][i])) for i, a in enumerate(("l", "w", "h"))]
    return rows + [(f"center {a} [m]", float(est.center_m[i] - truth.center_m[i]),
                    (sig["center_m"][i], noise["center_m"][i])) for i, a in enumerate("xyz")]


def _noise_draw(sim: Simulator, rend, seed: int, pose: int, draw: int) -> np.ndarray:
    p = sim.preset
    rng = np.random.default_rng([seed, pose, draw, 0x51])
    return sensor_readout(rend.signal_dn, rng, p.electrons_per_dn, p.read_noise_dn,
                          p.saturation_dn)


def _distance(primitive) -> float:
    return float(primitive.distance_m if isinstance(primitive, Plane)
                 else np.linalg.norm(primitive.center_m))


def coverage_rows(kind: str, poses: int, draws: int, seed: int, log) -> dict:
    """``{quantity: (errors (poses, draws), σ (poses, draws), distance (poses, 1), noise σ
    (poses, draws))}`` (NaN where refused)."""
    rng = np.random.default_rng([seed, list(CASES).index(kind)])
    out: dict[str, list] = {}
    dist = np.zeros((poses, 1))
    for k in range(poses):
        doc, truth, initial, background = CASES[kind](rng, k)
        dist[k] = _distance(truth)
        sim = Simulator(parse_scene(doc, doc["name"]), seed=seed)
        cal = sim.true_calibration()
        rend = sim.noise_free(None, True)
        t0 = time.perf_counter()
        for j in range(draws):
            ir = _noise_draw(sim, rend, seed, k, j)
            try:
                res = refine(ir, cal, initial, background=background)
            except RefineError as exc:
                log(f"  {kind} pose {k} draw {j}: refused ({exc})")
                continue
            if res.uncertainty is None:
                log(f"  {kind} pose {k} draw {j}: no σ")
                continue
            for name, err, sig in errors_and_sigmas(kind, res, truth):
                out.setdefault(name, [[np.nan] * draws for _ in range(poses)])
                out[name][k][j] = (err, sig)
        log(f"  {kind} pose {k}: {draws} draws, {time.perf_counter() - t0:.1f} s")
    table = {}
    for name, grid in out.items():
        def part(f, grid=grid):
            return np.array([[f(c) if isinstance(c, tuple) else np.nan for c in row]
                             for row in grid])
        table[name] = (part(lambda c: c[0]), part(lambda c: c[1][0]), dist,
                       part(lambda c: c[1][1]))
    return table


def coverage(e: np.ndarray, s: np.ndarray, noise: np.ndarray | None = None) -> dict:
    """Figures of errors ``e`` and σ ``s`` ``(poses, draws)``: about the truth with ``s``,
    about each pose's mean with ``noise`` (the σ without the model's floor; default ``s``)."""
    noise = s if noise is None else noise
    ok = np.isfinite(e) & np.isfinite(s) & (s > 0) & (noise > 0)
    z = np.where(ok, e / np.where(ok, s, 1.0), np.nan)
    mean = np.nanmean(np.where(ok, e, np.nan), axis=1, keepdims=True)
    n_pose = np.sum(ok, axis=1, keepdims=True)
    # about the pose's mean: the draws' spread; scaled by √(n/(n−1)) (the mean is estimated)
    zm = np.where(ok & (n_pose > 1), (e - mean) / np.where(ok, noise, 1.0)
                  * np.sqrt(n_pose / np.maximum(n_pose - 1, 1)), np.nan)
    zs, zms = z[ok], zm[np.isfinite(zm)]
    return {"n": int(ok.sum()),
            "truth1": float(np.mean(np.abs(zs) <= 1)), "truth2": float(np.mean(np.abs(zs) <= 2)),
            "mean1": float(np.mean(np.abs(zms) <= 1)) if zms.size else np.nan,
            "mean2": float(np.mean(np.abs(zms) <= 2)) if zms.size else np.nan,
            "rms_z": float(np.sqrt(np.mean(zs**2))),
            "rms_zm": float(np.sqrt(np.mean(zms**2))) if zms.size else np.nan,
            "bias_z": float(np.mean(zs)),
            "sigma_med": float(np.median(s[ok])), "noise_med": float(np.median(noise[ok]))}


def _unit(name: str) -> tuple[float, str]:
    return (1.0, "°") if "[deg]" in name else (1000.0, "mm")


def print_coverage(kind: str, table: dict) -> None:
    print(f"\n{kind}:")
    print("| quantity | n | median σ | of which noise | within 1σ of truth | 2σ | "
          "within 1σ (noise) of mean | 2σ | rms(err/σ) truth | mean | bias/σ |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, (e, s, _, noise) in table.items():
        c = coverage(e, s, noise)
        f, u = _unit(name)
        label = name.split(" [")[0]
        print(f"| {label} | {c['n']} | {f * c['sigma_med']:.3g} {u} | "
              f"{f * c['noise_med']:.3g} {u} | {100 * c['truth1']:.0f} % "
              f"| {100 * c['truth2']:.0f} % | {100 * c['mean1']:.0f} % | "
              f"{100 * c['mean2']:.0f} % | {c['rms_z']:.2f} | {c['rms_zm']:.2f} | "
              f"{c['bias_z']:+.2f} |")


FRAME_COUNTS = (1, 2, 4, 8)
FRAME_STATIONS, QUICK_FRAME_STATIONS = 12, 3


def _box_errors_mm(box: Cuboid, truth: Cuboid) -> np.ndarray:
    from core.uncertainty import match_axes

    return 1000 * np.abs(box.size_m - truth.size_m[match_axes(box, truth)])


def frames_rows(n_stations: int, seed: int, log, realistic: bool = True) -> dict:
    """Per N of ``FRAME_COUNTS``: ``{"joint" | "combined": [(worst error mm, worst σ mm,
    worst noise σ mm, refine s)]}`` over ``n_stations`` overhead stations (``realistic``:
    the realistic profile and self-made calibrations, else the ideal simulator and the
    true calibration)."""
    from benchmarks.measure import REALISTIC, depth_m, unit_calibration
    from benchmarks.stations import UNIT_SEEDS, generate_stations, station_doc
    from core.detect import DetectionError, detect_box
    from core.uncertainty import combine, match_axes, model_floor, named_sigma, total_sigma

    out: dict = {n: {"joint": [], "combined": []} for n in FRAME_COUNTS}
    stations = generate_stations(n_stations, "overhead", seed, units=UNIT_SEEDS)
    for i, st in enumerate(stations):
        sim = Simulator(parse_scene(station_doc(st, realistic), "station"), seed=seed)
        cal = (unit_calibration({"seed": st.unit_seed} | REALISTIC, log=log) if realistic
               else sim.true_calibration())
        first = sim.render(0)
        try:
            det = detect_box(depth_m(first), cal.camera)
        except DetectionError as exc:
            log(f"  station {i}: not found ({exc})")
            continue
        floor = det.extra.get("floor_plane")
        rend = sim.noise_free(None, True)
        p = sim.preset
        irs = [first.ir] + [
            sensor_readout(rend.signal_dn, np.random.default_rng([seed, k, 1]),
                           p.electrons_per_dn, p.read_noise_dn, p.saturation_dn)
            for k in range(1, max(FRAME_COUNTS))]
        singles = []
        for ir in irs:
            t0 = time.perf_counter()
            try:
                singles.append((refine(ir, cal, det.primitive, background=floor),
                                time.perf_counter() - t0))
            except RefineError:
                singles.append((None, time.perf_counter() - t0))
        for n in FRAME_COUNTS:
            t0 = time.perf_counter()
            mean = np.mean(np.stack(irs[:n]).astype(np.float64), axis=0).astype(np.float32)
            try:
                res = refine(mean, cal, det.primitive, background=floor)
            except RefineError:
                res = None
            dt = time.perf_counter() - t0
            if res is not None and res.uncertainty is not None:
                out[n]["joint"].append((float(np.max(_box_errors_mm(res.refined, st.box))),
                                        1000 * max(res.sigma["size_m"]),
                                        1000 * max(res.uncertainty.noise["size_m"]), dt))
            ok = [(r, t) for r, t in singles[:n] if r is not None and r.uncertainty is not None]
            if ok:
                ref = ok[0][0].refined
                boxes, covs = [], []
                for r, _ in ok:  # the same axis labels as the first
                    order = match_axes(ref, r.refined)
                    b = r.refined
                    rot = b.rotation[:, order]
                    rot = rot * np.sign(np.diag(ref.rotation.T @ rot))  # the same signs
                    if np.linalg.det(rot) < 0:
                        continue
                    boxes.append(Cuboid(b.center_m, rot, b.size_m[order]))
                    idx = np.r_[order, 3, 4, 5, 6, 7, 8]
                    covs.append(r.uncertainty.covariance[np.ix_(idx, idx)])
                box, cov = combine(boxes, covs)
                noise = named_sigma(box, cov)
                sig = total_sigma(noise, model_floor(box))
                out[n]["combined"].append((float(np.max(_box_errors_mm(box, st.box))),
                                           1000 * max(sig["size_m"]),
                                           1000 * max(noise["size_m"]),
                                           sum(t for _, t in singles[:n])))
        j = out[1]["joint"][-1] if out[1]["joint"] else None
        log(f"  station {i} ({st.size_class}, {st.distance_m:.2f} m): 1 frame "
            f"{'–' if j is None else f'{j[0]:.2f} mm, σ {j[1]:.2f} mm'}")
    return out


def print_frames(rows: dict, realistic: bool) -> None:
    what = ("realistic overhead stations, self-calibrated units" if realistic
            else "ideal simulator, true calibration")
    print(f"\nseveral frames of one box ({what}):")
    print("| frames | way | boxes | median worst error [mm] | p90 [mm] | median σ [mm] | "
          "median noise σ [mm] | error ≤ 2σ | refine s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for n, ways in rows.items():
        for way, vals in ways.items():
            if not vals:
                continue
            a = np.array(vals)
            print(f"| {n} | {way} | {len(a)} | {np.median(a[:, 0]):.2f} | "
                  f"{np.percentile(a[:, 0], 90):.2f} | {np.median(a[:, 1]):.2f} | "
                  f"{np.median(a[:, 2]):.3f} | {100 * np.mean(a[:, 0] <= 2 * a[:, 1]):.0f} % | "
                  f"{np.mean(a[:, 3]):.2f} |")


# which σ each quantity's noise part comes from (core.uncertainty.NOISE_FACTOR) and which
# floor it gets (core.uncertainty.MODEL_FLOOR)
SOURCES = {"plane": lambda q: "plane", "sphere": lambda q: "sphere",
           "box": lambda q: "faces" if q.startswith(("size h", "center z")) else "scene"}
FLOORS = {"plane": lambda q: ("plane", "normal_deg" if "normal" in q else "distance_m"),
          "sphere": lambda q: ("sphere", "radius_m" if "radius" in q else "center_m"),
          "box": lambda q: ("cuboid", "size_h_m" if q.startswith("size h")
                            else "size_lw_m" if q.startswith("size") else "center_m")}


def _floor_for(e: np.ndarray, s: np.ndarray, scale: np.ndarray) -> float:
    """The ``c ≥ 0`` whose σ ``√(s² + (c·scale)²)`` brings the shares of ``|e|`` within ±1σ
    and ±2σ nearest 68 % and 95 % (least squares of the two misses, over a grid)."""
    ok = np.isfinite(e) & np.isfinite(s)
    e, s, scale = np.abs(e[ok]), s[ok], scale[ok]
    top = max(float(np.max(e / scale)), 1e-12)
    grid = np.concatenate([[0.0], np.geomspace(top * 1e-4, top, 400)])

    def miss(c):
        sig = np.hypot(s, c * scale)
        return (np.mean(e <= sig) - 0.68) ** 2 + (np.mean(e <= 2 * sig) - 0.95) ** 2

    return float(min(grid, key=miss))


def calibrate(kinds: list[str], poses: int, draws: int, seed: int, log) -> None:
    """Measure ``NOISE_FACTOR`` and ``MODEL_FLOOR`` on this seed's set and print them."""
    from core import uncertainty as unc

    for k in unc.NOISE_FACTOR:
        unc.NOISE_FACTOR[k] = 1.0
    for group in unc.MODEL_FLOOR.values():
        for k in group:
            group[k] = 0.0
    factors: dict[str, list] = {}
    tables = {kind: coverage_rows(kind, poses, draws, seed, log) for kind in kinds}
    for kind, table in tables.items():
        print_coverage(f"{kind} (raw sandwich, no floor)", table)
        for name, (e, s, _, _) in table.items():
            c = coverage(e, s)
            factors.setdefault(SOURCES[kind](name), []).append(c["rms_zm"] ** 2)
    f = {k: float(np.sqrt(np.mean(v))) for k, v in factors.items()}
    print("\nNOISE_FACTOR (RMS of (estimate − mean of the draws) / σ, pooled per source):")
    print({k: round(v, 2) for k, v in f.items()})
    floors: dict[tuple, list] = {}
    for kind, table in tables.items():
        for name, (e, s, dist, _) in table.items():
            group, key = FLOORS[kind](name)
            scale = np.ones_like(e) if key == "normal_deg" else np.broadcast_to(dist, e.shape)
            floors.setdefault((group, key), []).append(
                (e, s * f[SOURCES[kind](name)], scale))
    print("\nMODEL_FLOOR (per metre of distance; normal_deg in degrees):")
    for (group, key), parts in floors.items():
        e = np.concatenate([p[0].ravel() for p in parts])
        s = np.concatenate([p[1].ravel() for p in parts])
        sc = np.concatenate([np.asarray(p[2]).ravel() for p in parts])
        print(f"  {group}.{key}: {_floor_for(e, s, sc):.3g}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help=f"{QUICK_POSES} poses × {QUICK_DRAWS} draws per primitive")
    ap.add_argument("--seed", type=int, default=0, help="scene and noise seed (default 0)")
    ap.add_argument("--kinds", default="plane,sphere,box",
                    help="primitives, comma-separated (default plane,sphere,box)")
    ap.add_argument("--frames", action="store_true",
                    help=f"several frames of one box, N = {FRAME_COUNTS} ({FRAME_STATIONS} "
                         f"stations; --quick {QUICK_FRAME_STATIONS})")
    ap.add_argument("--calibrate", action="store_true",
                    help="measure core.uncertainty's NOISE_FACTOR and MODEL_FLOOR on this "
                         "seed's set (use another seed than the validation run: --seed 1)")
    args = ap.parse_args(argv)
    poses, draws = (QUICK_POSES, QUICK_DRAWS) if args.quick else (POSES, DRAWS)
    print("$ " + " ".join(["python", "benchmarks/uncertainty.py", *(argv or sys.argv[1:])]))
    t0 = time.perf_counter()

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    kinds = args.kinds.split(",")
    for kind in kinds:
        if kind not in CASES:
            ap.error(f"--kinds: unknown primitive {kind!r} (plane, sphere, box)")
    if args.frames:
        for realistic in (True, False):
            print_frames(frames_rows(QUICK_FRAME_STATIONS if args.quick else FRAME_STATIONS,
                                     args.seed, log, realistic), realistic)
        print(f"\n{time.perf_counter() - t0:.0f} s in all (seed {args.seed}).")
        return 0
    if args.calibrate:
        calibrate(kinds, poses, draws, args.seed, log)
    else:
        for kind in kinds:
            print_coverage(kind, coverage_rows(kind, poses, draws, args.seed, log))
    print(f"\n{time.perf_counter() - t0:.0f} s in all ({poses} poses × {draws} noise draws per "
          f"primitive, seed {args.seed}; ideal simulator, true calibration).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
