"""``slcapture detect REC --frame N --primitive plane|sphere|cuboid`` — estimates from depth.

Loads one frame of a recording, detects the primitive in its depth image
(``core.detect``) and prints it in DESIGN.md's primitive JSON with its
support (the number of depth pixels that carry it). ``--json`` prints one
object ``{"primitive": kind, "detected": {...}, "support": n, "rms_m": r,
"elapsed_s": t, "frame": N, "extra": {...}}`` to stdout. ``--mask-out``
writes the supporting pixels as an 8-bit PNG (255 = supporting), usable as
``slcapture refine --mask``; an existing one needs ``--overwrite``, and an input is never
overwritten. For a cuboid ``--mask``/``--roi`` mark the box: its top is sought there, the
floor outside. A box found but refused (``core.detect.BoxRefused``: touching the image
border, several boxes) exits 3 with the reason on stderr (and, with ``--json``,
``{"primitive", "frame", "refused": {"code", "message"}}`` on stdout).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

import cv2
import numpy as np

from core.detect import BoxRefused, Detection, DetectionError, detect_primitive
from core.formats import FormatError
from core.primitives import Plane
from core.trust import Refused, refusal_from_detection
from drivers.storage import atomic_write_bytes, load_recording, read_png_file_header
from slcapture.cli import CliError
from slcapture.cli._outputs import Outputs

__all__ = ["parse_int_list", "read_mask_png", "refused", "register", "write_mask_png"]

#: exit status of a box found but refused (DESIGN.md: "measured but refused")
EXIT_REFUSED = 3

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "detect", help="detect a plane, sphere or box in a recorded depth frame",
        description="Initial estimate of a primitive from the depth image of one recorded frame "
                    "(plane segmentation, sphere RANSAC, box on a floor).",
    )
    p.add_argument("recording", metavar="REC", help="recording directory (or its recording.json)")
    p.add_argument("--frame", type=int, default=0, metavar="N", help="frame index (default 0)")
    p.add_argument("--primitive", required=True, choices=("plane", "sphere", "cuboid"))
    p.add_argument("--seed-pixel", metavar="U,V",
                   help="a pixel on the plane (plane) or on the box top (cuboid)")
    p.add_argument("--roi", metavar="X,Y,W,H",
                   help="only consider this pixel rectangle (cuboid: the box is in it, the "
                        "floor is sought everywhere)")
    p.add_argument("--mask", metavar="MASK.png",
                   help="only consider pixels where this 8-bit PNG is non-zero (cuboid: the "
                        "box's pixels; the floor is sought outside them)")
    p.add_argument("--method", choices=("segment", "ransac"), default="segment",
                   help="plane detector (default: segment)")
    p.add_argument("--mask-out", metavar="MASK.png",
                   help="write the supporting pixels as an 8-bit PNG (255 = supporting)")
    p.add_argument("--json", action="store_true", help="print one JSON object to stdout")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --mask-out file")
    p.set_defaults(handler=run)


def parse_int_list(text: str | None, n: int, option: str) -> tuple[int, ...] | None:
    """``"1,2"`` → ``(1, 2)``; a ``CliError`` naming ``option`` unless it is ``n`` integers."""
    if text is None:
        return None
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(int(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != n or len(parts) != n:
        raise CliError(f"{option} expects {n} comma-separated integers, got {text!r}")
    return values


def read_mask_png(path: str | Path, shape: tuple[int, int]) -> np.ndarray:
    """An 8-bit (or 16-bit) PNG mask → ``(H, W)`` bool (non-zero = True); checks its size."""
    path = Path(path)
    if not os.path.lexists(path):
        raise CliError(f"mask {path}: no such file")
    try:  # a regular file whose PNG header has the camera's size, before it is decoded
        width, height, _, _ = read_png_file_header(path)
    except FormatError as exc:
        reason = str(exc).removeprefix(f"{path}: ")
        raise CliError(f"mask {path}: not a readable image ({reason})") from None
    if (height, width) != tuple(shape):
        raise CliError(
            f"mask {path}: is {width}x{height} but the recording's camera is "
            f"{shape[1]}x{shape[0]}"
        )
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CliError(f"mask {path}: not a readable image")
    if img.ndim == 3:
        img = img.max(axis=2)
    if img.shape != tuple(shape):
        raise CliError(
            f"mask {path}: is {img.shape[1]}x{img.shape[0]} but the recording's camera is "
            f"{shape[1]}x{shape[0]}"
        )
    return img > 0


def write_mask_png(path: str | Path, mask: np.ndarray) -> Path:
    """Write ``mask`` ``(H, W)`` bool as an 8-bit PNG (255 / 0), atomically."""
    ok, buf = cv2.imencode(".png", np.where(mask, 255, 0).astype(np.uint8))
    if not ok:
        raise CliError(f"could not encode the mask for {path}")
    return atomic_write_bytes(path, buf.tobytes())


def refused(exc: Refused, primitive: str, frame: int, as_json: bool,
            extra: dict | None = None) -> CliError:
    """The exit-3 error for a refused measurement (``core.trust.Refused``, e.g. a box the
    detector refuses); with ``as_json`` the refusal (and the checks' verdicts, when they ran)
    is printed on stdout, with ``extra`` keys."""
    if as_json:
        out = {"primitive": primitive, "frame": frame,
               "refused": {"code": exc.code, "message": exc.message}}
        if exc.checks:
            out["checks"] = [c.to_json() for c in exc.checks]
        print(json.dumps(out | (extra or {})))
    what = "box" if primitive == "cuboid" else primitive
    return CliError(f"{what} refused ({exc.code}): {exc.message}", exit_code=EXIT_REFUSED)


def _extra_json(det: Detection) -> dict:
    out = {}
    for key, value in det.extra.items():
        if isinstance(value, Plane):
            out[key] = value.to_json()
        elif isinstance(value, int | float | str | bool):
            out[key] = value
    return out


def run(args: argparse.Namespace) -> int:
    with Outputs(args.overwrite) as outputs:
        outputs.input_recording(args.recording, "REC")
        outputs.input_file(args.mask, "--mask")
        mask_out = outputs.file(args.mask_out, "--mask-out") if args.mask_out else None
        code = _run(args, mask_out)
        outputs.commit()
    return code


def _run(args: argparse.Namespace, mask_out: Path | None) -> int:
    rec = load_recording(args.recording)
    n = len(rec)
    if not 0 <= args.frame < n:
        raise CliError(f"--frame {args.frame} is out of range: {args.recording} has {n} frames")
    entry = rec.frames[args.frame]
    if entry.depth is None:
        raise CliError(f"frame {args.frame} of {args.recording} has no depth image")
    frame = rec.load_frame(args.frame)
    camera = frame.camera
    seed = parse_int_list(args.seed_pixel, 2, "--seed-pixel")
    roi = parse_int_list(args.roi, 4, "--roi")
    mask = read_mask_png(args.mask, camera.shape) if args.mask else None
    if seed is not None and args.primitive == "sphere":
        raise CliError("--seed-pixel is used for planes and cuboids, not spheres (use --roi)")
    if args.method != "segment" and args.primitive != "plane":
        raise CliError("--method only applies to --primitive plane")

    t0 = time.perf_counter()
    try:
        det = detect_primitive(args.primitive, frame.depth_m(), camera, mask,
                               seed_pixel=seed, roi=roi, method=args.method)
    except BoxRefused as exc:
        raise refused(exc, args.primitive, args.frame, args.json) from None
    except DetectionError as exc:
        if args.primitive != "cuboid":
            raise
        # a box is a measurement: no box (or no floor) in view is a refusal, as in the API
        raise refused(refusal_from_detection(exc), args.primitive, args.frame,
                      args.json) from None
    elapsed = time.perf_counter() - t0
    log.debug("detected %s with support %d in %.3f s", args.primitive, det.support, elapsed)
    if mask_out is not None:
        write_mask_png(mask_out, det.mask)

    result = {
        "primitive": det.kind,
        "detected": det.primitive.to_json(),
        "support": det.support,
        "rms_m": det.rms_m,
        "elapsed_s": elapsed,
        "frame": args.frame,
        "extra": _extra_json(det),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{det.kind}: {json.dumps(result['detected'])}")
        print(f"support: {det.support} px, rms {det.rms_m * 1000:.2f} mm, "
              f"{elapsed * 1000:.0f} ms")
        if args.mask_out:
            print(f"mask written to {args.mask_out}")
    return 0
