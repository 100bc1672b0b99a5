"""``slcapture calibrate-camera REC --checkerboard COLSxROWS --square-m S --out CAMERA.json``.

Camera intrinsics from the emitter-off checkerboard frames of a recording
(``cv2.calibrateCamera``; ``cv2.fisheye.calibrate`` for ``--model
kannala_brandt``). Options: ``--model pinhole|brown|kannala_brandt``
(default brown), ``--frames SPEC``, ``--json``. Writes ``CAMERA.json``
atomically::

    {"format": "slcapture.camera/1", "camera": {... as in a recording ...},
     "model": "brown", "rms_px": 0.12, "per_image_rms_px": [...],
     "frames": [0, 2, ...], "checkerboard": {"cols": 8, "rows": 6, "square_m": 0.05},
     "recording": "REC"}

``--format opencv`` writes an OpenCV FileStorage YAML instead, ``--format ros``
a ROS camera_info YAML (``drivers.camera_files``; the calibration's figures are then
only printed). ``slcapture calibrate --camera`` takes any of the three instead of the
recording's intrinsics. An existing ``--out`` needs ``--overwrite``; an input is never
overwritten.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from core.intrinsics import INTRINSICS_MODELS, calibrate_intrinsics, find_checkerboard
from drivers.camera_files import write_opencv, write_ros
from drivers.storage import atomic_write_text, load_recording
from slcapture.cli import CliError
from slcapture.cli._outputs import Outputs
from slcapture.cli.cmd_calibrate import (
    CAMERA_FORMAT,
    add_board_arguments,
    board_from_args,
    parse_frame_spec,
)

__all__ = ["register"]

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate-camera",
        help="camera intrinsics from checkerboard frames",
        description="Calibrate the IR camera's intrinsics from the emitter-off checkerboard "
        "frames of a recording; writes CAMERA.json for slcapture calibrate --camera.",
    )
    p.add_argument("recording", metavar="REC", help="recording with checkerboard frames")
    add_board_arguments(p, required=True)
    p.add_argument(
        "--model", choices=INTRINSICS_MODELS, default="brown", help="lens model (default brown)"
    )
    p.add_argument("--out", required=True, metavar="CAMERA.json|yaml", help="file to write")
    p.add_argument("--format", choices=("slcapture", "opencv", "ros"), default="slcapture",
                   help="slcapture.camera/1 JSON (default), OpenCV FileStorage YAML or ROS "
                        "camera_info YAML")
    p.add_argument("--camera-name", default="ir", metavar="NAME",
                   help="ROS camera_name (--format ros; default ir)")
    p.add_argument("--frames", metavar="SPEC", help="recording positions to use, e.g. 0,2,4-20")
    p.add_argument("--json", action="store_true", help="print the result to stdout")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if args.format != "slcapture" and Path(args.out).suffix.lower() not in (".yaml", ".yml"):
        raise CliError(f"--out {args.out}: --format {args.format} writes YAML; expected a file "
                       "name ending in .yaml or .yml")
    with Outputs(args.overwrite) as outputs:
        outputs.input_recording(args.recording, "REC")
        staged = outputs.file(args.out, "--out")
        code = _run(args, staged)
        outputs.commit()
    return code


def _run(args: argparse.Namespace, staged: Path) -> int:
    board = board_from_args(args)
    rec = load_recording(args.recording)
    positions = parse_frame_spec(args.frames, len(rec))
    corners, used = [], []
    for pos in positions:
        entry = rec.frames[pos]
        if entry.emitter or entry.ir is None:
            continue
        c = find_checkerboard(rec.load_ir(pos), board)
        if c is None:
            log.info("frame %d: no %dx%d checkerboard found", pos, board.cols, board.rows)
            continue
        corners.append(c)
        used.append(pos)
    if len(corners) < 3:
        raise CliError(
            f"{args.recording}: the {board.cols}x{board.rows} checkerboard was found in "
            f"{len(corners)} emitter-off frame(s); at least 3 views are needed"
        )
    cam = rec.camera
    result = calibrate_intrinsics(corners, board, (cam.width, cam.height), model=args.model)
    if result.rms_px > 1.0:
        log.warning(
            "reprojection RMS %.2f px is large: is the checkerboard really %dx%d inner corners?",
            result.rms_px,
            board.cols,
            board.rows,
        )
    doc = {
        "format": CAMERA_FORMAT,
        "camera": result.camera.to_dict(),
        "model": args.model,
        "rms_px": result.rms_px,
        "per_image_rms_px": list(result.per_image_rms_px),
        "frames": used,
        "checkerboard": {"cols": board.cols, "rows": board.rows, "square_m": board.square_m},
        "recording": str(Path(args.recording)),
    }
    if args.format == "opencv":
        write_opencv(staged, result.camera)
    elif args.format == "ros":
        write_ros(staged, result.camera, camera_name=args.camera_name)
    else:
        atomic_write_text(staged, json.dumps(doc, indent=2) + "\n")
    if args.json:
        print(json.dumps(doc))
    else:
        c = result.camera
        worst = max(range(len(used)), key=lambda i: result.per_image_rms_px[i])
        print(
            f"camera: {args.out}\n"
            f"  {len(used)} views, model {args.model}\n"
            f"  fx {c.fx:.2f}  fy {c.fy:.2f}  cx {c.cx:.2f}  cy {c.cy:.2f} px\n"
            f"  distortion {list(c.distortion.coeffs)}\n"
            f"  reprojection RMS {result.rms_px:.3f} px (worst frame {used[worst]}: "
            f"{result.per_image_rms_px[worst]:.3f} px)"
        )
    return 0
