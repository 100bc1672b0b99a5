"""The figures behind the refusal thresholds of ``core.trust`` (README "Refusals").

    .venv/bin/python benchmarks/trust.py [--boxes N] [--realistic N]

For the single boxes of ``benchmarks/detect.py``'s ``STATION_BOXES`` (simulated Astra units
41–44, true calibrations): the box detected, refined on its floor and checked — the final
cost, the stop, the dots per pixel of the box's pixels, the refined height's change from the
depth's — on the frame as rendered and, for three of them, with its IR replaced by zeros,
saturation, uniform noise, Gaussian noise, a 40 × darker copy and another frame's IR (shifted
by 97 px); then the checkerboards of ``fixtures/scenes/calibration_sequence.json`` (no
floor). ``--realistic N``: N overhead and N oblique boxes of ``benchmarks/stations.py`` in its
realistic profile (realism effects, calibrations made by ``core.calibrate`` of the unit:
their ``quality.cost_mean`` is the reference), the first of each with uniform-noise and
another frame's IR too, with the worst-dimension error against the truth. Each row ends with
the codes of the checks that failed (``-``: none).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.detect import STATION_BOXES, station_scene
from benchmarks.measure import REALISTIC, unit_calibration
from benchmarks.stations import generate_stations, station_doc
from core.detect import DetectionError, detect_box
from core.feedback import canonical_box
from core.metrics import cuboid_errors
from core.refine import refine
from core.trust import box_checks, cost_reference, dot_density, refusal_from_detection
from drivers.sim import Simulator, load_scene, parse_scene

REPO = Path(__file__).resolve().parent.parent


def row(label: str, frame, cal, ir=None, truth=None) -> None:
    try:
        det = detect_box(frame.depth_m(), frame.camera)
    except DetectionError as exc:
        print(f"{label:26s} {'':>6s} {'':>6s} {'':14s} {'':>7s} {'':>6s} "
              f"{refusal_from_detection(exc).code}")
        return
    ir = frame.ir if ir is None else ir
    res = refine(ir, cal, canonical_box(det.primitive), background=det.extra["floor_plane"])
    checks = box_checks(ir, det, res, cost_reference(cal.quality)[0])
    dh = abs(float(res.refined.size_m[2] - det.primitive.size_m[2]))
    failed = ",".join(c.code for c in checks if not c.passed) or "-"
    err = "" if truth is None else (
        f" (worst error {1e3 * np.abs(cuboid_errors(res.refined, truth).dims_m).max():.1f} mm,"
        f" cost / reference {res.cost_final / cost_reference(cal.quality)[0]:.2f})")
    print(f"{label:26s} {res.cost_initial:6.3f} {res.cost_final:6.3f} {res.stop_reason:14s} "
          f"{dot_density(ir, det.mask)[1]:7.4f} {dh * 100:6.1f} {failed}{err}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--boxes", type=int, default=len(STATION_BOXES))
    ap.add_argument("--realistic", type=int, default=0, metavar="N")
    args = ap.parse_args()
    print(f"{'frame':26s} {'c0':>6s} {'cost':>6s} {'stop':14s} {'dots/px':>7s} {'dh cm':>6s} "
          "refused by")
    for i, (tilt, floor, size, yaw) in enumerate(STATION_BOXES[:args.boxes]):
        sim = Simulator(parse_scene(station_scene(41 + i % 4, tilt, floor,
                                                  [(size, yaw, (0.0, 0.0))])), seed=i)
        frame, cal = sim.render(0), sim.true_calibration()
        row(f"box {i} {floor:.1f} m h {size[2] * 100:.0f} cm", frame, cal)
        if i in (0, 12, 14):
            rng = np.random.default_rng(i)
            dtype = frame.ir.dtype
            bad = {"zeros": np.zeros_like(frame.ir), "saturated": np.full_like(frame.ir, 1023),
                   "uniform noise": rng.uniform(0, 1023, frame.ir.shape).astype(dtype),
                   "gaussian noise": np.clip(rng.normal(300, 30, frame.ir.shape), 0,
                                             1023).astype(dtype),
                   "40x darker": (frame.ir // 40).astype(dtype),
                   "another frame's IR": np.roll(frame.ir, 97, axis=1)}
            for name, ir in bad.items():
                row(f"  {name}", frame, cal, ir)
    sim = Simulator(load_scene(REPO / "fixtures" / "scenes" / "calibration_sequence.json"),
                    seed=0)
    for i in range(1, 12, 2):  # the emitter-on frame of each shot
        row(f"checkerboard shot {i // 2}", sim.render(i), sim.true_calibration())
    for kind in ("overhead", "oblique") if args.realistic else ():
        for k, st in enumerate(generate_stations(args.realistic, kind, seed=0)):
            cal = unit_calibration({"seed": st.unit_seed} | REALISTIC)
            sim = Simulator(parse_scene(station_doc(st, True), "box"), seed=0)
            frame = sim.render(0)
            truth = next(t for t in sim.truth(0) if t["kind"] == "cuboid")["primitive"]
            row(f"realistic {kind} {k} {st.distance_m:.1f} m", frame, cal, truth=truth)
            if k == 0:
                rng = np.random.default_rng(k)
                row("  uniform noise", frame, cal,
                    rng.uniform(0, 1023, frame.ir.shape).astype(frame.ir.dtype))
                row("  another frame's IR", frame, cal, np.roll(frame.ir, 97, axis=1))


if __name__ == "__main__":
    main()
