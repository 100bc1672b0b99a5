"""``slcapture verify`` — verify a station against a reference box of known dimensions.

::

    slcapture verify REC --calibration CAL.json --reference L,W,H [--frames SPEC]
                     [--roi X,Y,W,H] [--force-calibration] [--json]

Each frame of ``REC`` (or those of ``--frames``) shows the reference box on the station's
floor; each is measured as ``slcapture refine --primitive cuboid`` measures a box
(``core.detect.detect_box``, ``core.refine`` on the floor, ``core.trust``'s checks) and the
N sizes are compared with ``--reference`` (metres, ``l,w,h``) by ``core.verify``: the error
and repeatability per dimension and the smallest division (2, 5, 10, 20 mm) the station
meets (README "Verification": the rule and what it simplifies). A refused measurement is
counted (it fails every division) with its reason. Exit 0 with the result (``division_m``
null when no division is met), 2 for bad input.
"""

from __future__ import annotations

import json
import logging

import numpy as np

from core.detect import DetectionError, detect_box
from core.feedback import canonical_box
from core.refine import RefineError, refine
from core.trust import (
    box_checks,
    calibration_problem,
    cost_reference,
    dots_refusal,
    first_refusal,
    refusal_from_detection,
)
from core.verify import verify_reference
from drivers.storage import load_calibration, load_recording
from slcapture.cli import CliError
from slcapture.cli._outputs import Outputs
from slcapture.cli.cmd_calibrate import parse_frame_spec
from slcapture.cli.cmd_detect import parse_int_list

__all__ = ["measure_reference", "register", "run"]

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "verify", help="verify a station against a reference box of known dimensions",
        description="Measure a reference box in every frame of a recording and report the "
                    "error, the repeatability and the smallest scale division met.")
    p.add_argument("recording", metavar="REC", help="recording of the reference box")
    p.add_argument("--calibration", required=True, metavar="CAL.json")
    p.add_argument("--reference", required=True, metavar="L,W,H",
                   help="the reference box's length, width and height, metres")
    p.add_argument("--frames", metavar="SPEC", help="recording positions (e.g. 0-7; default "
                                                    "all)")
    p.add_argument("--roi", metavar="X,Y,W,H", help="where the box stands (its top is sought "
                                                    "inside, the floor everywhere)")
    p.add_argument("--force-calibration", action="store_true",
                   help="use a calibration of another camera (see slcapture refine)")
    p.add_argument("--json", action="store_true", help="print one JSON object to stdout")
    p.set_defaults(handler=run)


def _reference(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(np.isfinite(v) and 0 < v <= 10 for v in values):
        raise CliError(f"--reference expects three lengths in metres (0-10 m) like "
                       f"0.324,0.264,0.1, got {text!r}")
    return values  # type: ignore[return-value]


def measure_reference(frame, calibration, roi=None) -> tuple[list[float] | None, str | None]:
    """``(size_m, None)`` of the box in ``frame``, or ``(None, "code: message")`` when the
    measurement is refused."""
    try:
        det = detect_box(frame.depth_m(), frame.camera, roi=roi)
    except DetectionError as exc:
        r = refusal_from_detection(exc)
        return None, f"{r.code}: {r.message}"
    dotless = dots_refusal(frame.ir, det)
    if dotless is not None:
        return None, f"{dotless.code}: {dotless.message}"
    try:
        res = refine(frame.ir, calibration, canonical_box(det.primitive),
                     background=det.extra["floor_plane"])
    except RefineError as exc:
        return None, f"refinement_failed: {exc}"
    refusal = first_refusal(box_checks(frame.ir, det, res,
                                       cost_reference(calibration.quality)[0]))
    if refusal is not None:
        return None, f"{refusal.code}: {refusal.message}"
    return [float(v) for v in canonical_box(res.refined).size_m], None


def run(args) -> int:
    with Outputs(False) as outputs:
        outputs.input_recording(args.recording, "REC")
        outputs.input_calibration(args.calibration, "--calibration")
        code = _run(args)
        outputs.commit()
    return code


def _run(args) -> int:
    reference = _reference(args.reference)
    roi = parse_int_list(args.roi, 4, "--roi")
    rec = load_recording(args.recording)
    cal = load_calibration(args.calibration)
    if rec.camera.shape != cal.camera.shape:
        raise CliError(f"the recording is {rec.camera.width}x{rec.camera.height} but the "
                       f"calibration's camera is {cal.camera.width}x{cal.camera.height}")
    forced = calibration_problem(cal.device, cal.camera, rec.device, rec.camera)
    if forced is not None and not args.force_calibration:
        raise CliError(f"--calibration {args.calibration}: {forced}; give "
                       "--force-calibration to use it anyway")
    positions = parse_frame_spec(args.frames, len(rec))
    sizes, refusals = [], []
    for pos in positions:
        frame = rec.load_frame(pos)
        if frame.ir is None or frame.depth is None:
            raise CliError(f"frame {pos} of {args.recording} needs IR and depth")
        size, why = measure_reference(frame, cal, roi)
        if size is None:
            log.warning("frame %d refused: %s", pos, why)
            refusals.append({"frame": pos, "reason": why})
        else:
            sizes.append(size)
    result = verify_reference(sizes, reference, refused=len(refusals)).to_json()
    result |= {"frames": positions, "refusals": refusals}
    if forced is not None:
        result["calibration_forced"] = forced
    if args.json:
        print(json.dumps(result))
        return 0
    mm = [f"{1e3 * v:.1f}" for v in result["reference_m"]]
    print(f"reference {' x '.join(mm)} mm, {result['measured']} of {result['n']} measured")
    for name, i in (("length", 0), ("width", 1), ("height", 2)):
        e, m, r = result["error_m"][i], result["max_error_m"][i], result["repeatability_m"][i]
        if e is None:
            continue
        print(f"  {name:6s} error {1e3 * e:+.2f} mm, max {1e3 * m:.2f} mm, "
              f"repeatability (σ) {1e3 * r:.2f} mm")
    d = result["division_m"]
    print(f"division met: {'none' if d is None else f'{1e3 * d:g} mm'} ({result['rule']})")
    return 0
