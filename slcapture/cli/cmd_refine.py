"""``slcapture refine`` — refine a plane, sphere or cuboid against one recorded IR frame.

::

    slcapture refine REC --frame N --calibration CAL.json --primitive plane|sphere|cuboid
                     [--mask MASK.png] [--init INIT.json] [--method fast|paper]
                     [--json] [--overlay OUT.png] [--progress|--no-progress]
                     [--refine-projector-f] [--mesh OUT.ply|OUT.obj] [--force-calibration]

Without ``--init`` the initial estimate comes from the frame's depth image
(``core.detect``, inside ``--mask`` where given; for a cuboid the mask marks the box: its
top is sought inside, the floor outside): plane segmentation and a least-squares fit,
sphere RANSAC, box on a floor. A box the detector refuses (no box, no floor, touching the
image border, several boxes: ``core.trust.Refused``) exits 3 with the reason, and so does a
result that fails a check of ``core.trust`` (too few dots, no better than its start, not
converged, a cost far above the calibration's, an implausible height); ``--json`` then prints
``{"primitive", "frame", "refused": {"code", "message"}, "checks"}``, and a result carries its
``"checks"``. For spheres and cuboids the
background plane (the detector's, or with ``--init`` the largest plane of the
depth outside the primitive) is rendered too, so that the silhouette counts
(``fast`` only; ``paper`` renders the primitive alone). ``--json`` prints exactly
``RefineResult.to_json()`` on stdout; logs go to stderr. ``--overlay`` writes
the IR image with the initial (blue) and refined (green) outline as a PNG.
``--progress`` (the default when stderr is a terminal) shows a tqdm counter of accepted
steps and the current cost on stderr (``paper`` on a full VGA wall runs its 60 iterations
for several seconds); ``--no-progress`` turns it off. ``--overwrite`` replaces an existing
``--overlay`` or ``--mesh`` (never an input of the command). ``--refine-projector-f``
(``fast``; planes, and boxes on their floor) refines the projector's focal length too — a
laser wavelength drift since the calibration scales the pattern — and adds the refined
``projector_f`` to the JSON. A calibration of another camera (another serial than the
recording's, or intrinsics beyond ``core.trust``'s tolerance) is refused (exit 2) unless
``--force-calibration``; the JSON then has ``calibration_forced`` (why). ``--mesh`` writes
the refined primitive as a triangle mesh (as
``slcapture export --primitive-mesh`` does; a plane clipped to ``--mask`` or to the depth
near it).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from core.detect import (
    BoxRefused,
    DetectionError,
    detect_background_plane,
    detect_primitive,
)
from core.formats import FormatError
from core.overlay import BLUE, GREEN, draw_overlay
from core.primitives import PRIMITIVE_KINDS, Plane, primitive_from_json
from core.refine import METHODS, PAPER_MAX_ITERATIONS, RefineResult, prepare, refine
from core.trust import (
    calibration_problem,
    cost_reference,
    dots_refusal,
    first_refusal,
    refusal_from_detection,
    result_checks,
)
from core.uncertainty import mean_image
from drivers.storage import atomic_write_bytes, load_calibration, load_recording, read_json
from slcapture.cli import CliError
from slcapture.cli._args import finite_cost, progress_enabled
from slcapture.cli._outputs import Outputs
from slcapture.cli.cmd_detect import read_mask_png, refused
from slcapture.cli.cmd_export import add_mesh_arguments, mesh_path, write_frame_mesh

__all__ = ["read_init", "register", "run"]

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "refine", help="refine a plane, sphere or cuboid against a recorded IR frame",
        description="Refine a primitive by matching the rendered virtual IR view to the observed "
                    "IR image (Fuersattel et al. 2018).",
    )
    p.add_argument("recording", metavar="REC", help="recording directory (or its recording.json)")
    p.add_argument("--frame", type=int, required=True, metavar="N", help="frame index")
    p.add_argument("--frames", type=int, default=1, metavar="K",
                   help="refine against frames N … N+K-1 of a static scene at once (their mean "
                        "IR image; the initial estimate from frame N's depth); default 1")
    p.add_argument("--calibration", required=True, metavar="CAL.json",
                   help="calibration file (calibration.json with its pattern beside it)")
    p.add_argument("--primitive", required=True, choices=tuple(PRIMITIVE_KINDS))
    p.add_argument("--mask", metavar="MASK.png",
                   help="8-bit PNG, non-zero = the primitive's pixels (default: all valid "
                        "pixels); a cuboid's detection seeks the box top inside, the floor "
                        "outside")
    p.add_argument("--init", metavar="INIT.json",
                   help="initial primitive in DESIGN.md's JSON (default: detected from depth)")
    p.add_argument("--method", choices=METHODS, default="fast",
                   help="fast (default: Levenberg-Marquardt, coarse to fine) or paper "
                        "(gradient descent with central differences)")
    p.add_argument("--json", action="store_true", help="print one JSON object to stdout")
    p.add_argument("--overlay", metavar="OUT.png",
                   help="write the IR image with the initial (blue) and refined (green) outline")
    p.add_argument("--mesh", metavar="OUT.ply|OUT.obj",
                   help="write the refined primitive as a triangle mesh (camera frame, metres)")
    add_mesh_arguments(p)
    p.add_argument("--refine-projector-f", action="store_true",
                   help="also refine the projector focal length (a pattern scaled by a laser "
                        "wavelength drift since the calibration; --method fast, planes and "
                        "boxes on their floor)")
    p.add_argument("--force-calibration", action="store_true",
                   help="use a calibration of another camera (another serial, or intrinsics "
                        "that differ from the recording's); the result then says so")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="a counter of accepted steps and the cost on stderr (default: when "
                        "stderr is a terminal)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --overlay or --mesh file")
    p.set_defaults(handler=run)


def read_init(path: str, kind: str | None):
    """A primitive JSON file (or detect/refine ``--json`` output); ``kind`` checked if given."""
    p = Path(path)
    if not os.path.lexists(p):
        raise CliError(f"init {p}: no such file")
    try:
        data = read_json(p)
    except FormatError as exc:
        raise CliError(f"init {exc}") from None
    if isinstance(data, dict):
        # accept the --json output of `slcapture detect` and `slcapture refine` as well
        for key in ("detected", "refined"):
            if isinstance(data.get(key), dict):
                data = data[key]
                break
    try:
        return primitive_from_json(data, kind=kind)
    except ValueError as exc:
        raise CliError(f"init {p}: {exc}") from exc


def _finite_json(value):
    """Reject NaN/inf before printing: JSON has no such numbers."""
    if isinstance(value, float) and not math.isfinite(value):
        raise CliError("the refinement produced a non-finite number")
    if isinstance(value, dict):
        return {k: _finite_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_json(v) for v in value]
    return value


def _background_plane(frame, cam, cal, initial) -> Plane | None:
    """The wall behind a sphere or the floor under a box of a primitive given with ``--init``."""
    depth_m = np.where(frame.depth > 0, frame.depth * frame.depth_unit_m, np.nan)
    plane = detect_background_plane(depth_m, cam, cal, initial)
    if plane is None:
        log.info("no background plane found: refining the %s alone", initial.kind)
    return plane


def _detect_while_preparing(args, depth_m: np.ndarray, cal, mask):
    """``detect_primitive`` in a thread while this one runs ``core.refine.prepare``: what a
    first refinement builds (rays, blurred patterns, lookup tables, for planes the memory of
    a full-resolution evaluation) is then ready in the thread that refines, and a cold call
    runs about as fast as a warm one (``benchmarks/refine.py --cold``)."""
    found: dict = {}

    def detect() -> None:
        try:
            found["det"] = detect_primitive(args.primitive, depth_m, cal.camera, mask)
        except BaseException as exc:  # re-raised in the caller's thread below
            found["error"] = exc

    worker = threading.Thread(target=detect, name="detect", daemon=True)
    worker.start()
    if args.method == "fast":
        prepare(cal, args.primitive, args.primitive != "plane")
    worker.join()
    if "error" in found:
        raise found["error"]
    return found["det"]


def run(args) -> int:
    with Outputs(args.overwrite) as outputs:
        outputs.input_recording(args.recording, "REC")
        outputs.input_calibration(args.calibration, "--calibration")
        outputs.input_file(args.mask, "--mask")
        outputs.input_file(args.init, "--init")
        overlay = outputs.file(args.overlay, "--overlay") if args.overlay else None
        if args.mesh:
            mesh_path(args.mesh, "--mesh")  # the name's suffix, before any work
        mesh = outputs.file(args.mesh, "--mesh") if args.mesh else None
        code = _run(args, overlay, mesh)
        outputs.commit()
    if overlay is not None:
        log.info("overlay written to %s", args.overlay)
    if mesh is not None:
        log.info("mesh written to %s", args.mesh)
    return code


def _run(args, overlay: Path | None, mesh: Path | None) -> int:
    rec = load_recording(args.recording)
    n = len(rec)
    if not 0 <= args.frame < n:
        raise CliError(f"--frame {args.frame} is out of range: {args.recording} has {n} frames")
    frame = rec.load_frame(args.frame)
    if frame.ir is None:
        raise CliError(f"frame {args.frame} of {args.recording} has no IR image")
    if not 1 <= args.frames <= n - args.frame:
        raise CliError(f"--frames {args.frames}: frames {args.frame}…{args.frame + args.frames - 1}"
                       f" are not all in {args.recording} ({n} frames); give 1 to "
                       f"{n - args.frame}")
    irs = [frame.ir]
    for k in range(args.frame + 1, args.frame + args.frames):
        other = rec.load_frame(k).ir
        if other is None or other.shape != frame.ir.shape:
            raise CliError(f"frame {k} of {args.recording} has no IR image of frame "
                           f"{args.frame}'s size")
        irs.append(other)
    ir = mean_image(irs)  # the frames' mean: one joint refinement
    cal = load_calibration(args.calibration)
    cam = cal.camera
    if frame.ir.shape != cam.shape:
        raise CliError(
            f"frame {args.frame} is {frame.ir.shape[1]}x{frame.ir.shape[0]} but the calibration's "
            f"camera is {cam.width}x{cam.height}"
        )
    forced = calibration_problem(cal.device, cal.camera, rec.device, rec.camera)
    if forced is not None:
        if not args.force_calibration:
            raise CliError(f"--calibration {args.calibration}: {forced}; give "
                           "--force-calibration to use it anyway")
        log.warning("forced: %s", forced)
    mask = read_mask_png(args.mask, cam.shape) if args.mask else None
    if mask is not None and not mask.any():
        raise CliError(f"mask {args.mask}: no pixel is non-zero")
    det = None
    if args.init:
        initial = read_init(args.init, args.primitive)
        source = args.init
    else:
        if frame.depth is None:
            raise CliError(
                f"frame {args.frame} has no depth image to detect the {args.primitive} in: "
                "give --init"
            )
        depth_m = np.where(frame.depth > 0, frame.depth * frame.depth_unit_m, np.nan)
        try:
            det = _detect_while_preparing(args, depth_m, cal, mask)
        except BoxRefused as exc:
            raise refused(exc, args.primitive, args.frame, args.json) from None
        except DetectionError as exc:
            if args.primitive == "cuboid":  # a box is a measurement: no box, no floor
                raise refused(refusal_from_detection(exc), args.primitive, args.frame,
                              args.json) from None
            raise CliError(f"could not detect the {args.primitive} in the depth of frame "
                           f"{args.frame} ({exc}); give --init") from exc
        initial = det.primitive
        source = "depth detection"
        background = det.extra.get("background_plane", det.extra.get("floor_plane"))
    log.info("initial %s from %s: %s", args.primitive, source, json.dumps(initial.to_json()))
    if args.init and initial.kind != "plane" and frame.depth is not None:
        background = _background_plane(frame, cam, cal, initial)
    elif args.init or initial.kind == "plane":
        background = None
    if background is not None:
        log.info("background plane from depth: %s", json.dumps(background.to_json()))
    bar = tqdm(total=PAPER_MAX_ITERATIONS if args.method == "paper" else None,
               desc=f"refine ({args.method})", unit="step", file=sys.stderr,
               disable=not progress_enabled(args.progress))

    def step(_primitive, cost: float) -> None:
        bar.update(1)
        bar.set_postfix(cost=finite_cost(cost), refresh=False)

    if det is not None and initial.kind == "cuboid" and "floor_plane" in det.extra:
        dotless = dots_refusal(frame.ir, det)  # refused before a refinement that cannot succeed
        if dotless is not None:
            raise refused(dotless, args.primitive, args.frame, args.json,
                          None if forced is None else {"calibration_forced": forced})
    if args.init and args.method == "fast":
        prepare(cal, args.primitive, background is not None)
    try:
        result: RefineResult = refine(ir, cal, initial, mask=mask, method=args.method,
                                      background=background, on_iterate=step,
                                      refine_projector_f=args.refine_projector_f)
    finally:
        bar.close()
    log.info("refined in %d iterations, %.3f s (%s); cost %.5f -> %.5f", result.iterations,
             result.elapsed_s, result.stop_reason, result.cost_initial, result.cost_final)
    cost_ref = cost_reference(cal.quality)[0]
    checks = result_checks(frame.ir, det, mask, result, cost_ref)
    out = _finite_json(result.to_json() | {"checks": [c.to_json() for c in checks]}
                       | ({} if forced is None else {"calibration_forced": forced}))
    if overlay is not None:
        canvas = draw_overlay(frame.ir, cam, [(result.initial, BLUE), (result.refined, GREEN)],
                              mask)
        ok, buf = cv2.imencode(".png", canvas)
        if not ok:
            raise CliError(f"could not encode the overlay for {args.overlay}")
        atomic_write_bytes(overlay, buf.tobytes())
    refusal = first_refusal(checks)
    if refusal is not None:  # the overlay is written (to see why); the mesh and JSON are not
        raise refused(refusal, args.primitive, args.frame, args.json,
                      None if forced is None else {"calibration_forced": forced})
    if mesh is not None:
        write_frame_mesh(mesh, result.refined, frame, mask, args, camera=cam,
                         suffix=Path(args.mesh).suffix)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{result.kind} refined with {result.method} in {result.iterations} iterations "
              f"({result.elapsed_s:.3f} s, {result.stop_reason})")
        print(f"  cost     {result.cost_initial:.5f} -> {result.cost_final:.5f} "
              f"over {result.n_pixels} pixels")
        print(f"  initial  {json.dumps(out['initial'])}")
        print(f"  refined  {json.dumps(out['refined'])}")
        if "sigma" in out:
            print(f"  sigma    {json.dumps(out['sigma'])}")
        if result.projector_f is not None:
            print(f"  projector f {cal.projector.f:.3f} -> {result.projector_f:.3f} px "
                  f"({result.projector_f / cal.projector.f - 1:+.2e})")
    return 0
