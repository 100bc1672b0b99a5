"""``slcapture import DIR --out REC --camera CAMERA.yaml|json`` — an image sequence as a recording.

Reads a folder of 16-bit IR and depth PNGs in the TUM RGB-D layout
(``depth/<timestamp>.png``, ``depth.txt``, optionally ``ir/``) or named
``ir_<key>.png`` / ``depth_<key>.png`` (frame numbers or timestamps), pairs
them and writes the recording atomically (``drivers.sequence``). The camera
model comes from ``--camera`` (slcapture JSON, OpenCV or ROS, told by the
content). Options: ``--depth-unit-m`` (default 1/5000 m for TUM, 0.001 m
otherwise), ``--fps`` (timestamps of numbered frames, default 30),
``--max-dt-s`` (the largest IR–depth timestamp difference of a pair, default
0.02), ``--emitter on|off``, ``--serial``, ``--overwrite``, ``--json``.
"""

from __future__ import annotations

import argparse
import json
import sys

from tqdm import tqdm

from drivers.camera_files import load_camera_file
from drivers.sequence import import_sequence
from drivers.storage import load_recording
from slcapture.cli import CliError
from slcapture.cli._args import positive_float

__all__ = ["register"]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "import", help="a folder of 16-bit IR / depth PNG sequences as a recording",
        description="Import a TUM RGB-D style (depth/<timestamp>.png, depth.txt, ir/) or "
                    "ir_*.png / depth_*.png image sequence into the recording format.",
    )
    p.add_argument("directory", metavar="DIR", help="folder holding the sequence")
    p.add_argument("--out", required=True, metavar="REC", help="recording directory to write")
    p.add_argument("--camera", required=True, metavar="CAMERA.yaml|json",
                   help="the camera model: slcapture calibrate-camera JSON or calibration "
                        "JSON, OpenCV FileStorage or ROS camera_info YAML")
    p.add_argument("--depth-unit-m", type=positive_float, metavar="U",
                   help="metres per depth count (default: 0.0002 for TUM, 0.001 otherwise)")
    p.add_argument("--fps", type=positive_float, default=30.0,
                   help="frame rate for numbered names: timestamp = number / fps (default 30)")
    p.add_argument("--max-dt-s", type=positive_float, default=0.02, metavar="S",
                   help="largest IR-depth timestamp difference of a pair (default 0.02)")
    p.add_argument("--emitter", choices=("on", "off"), default="on",
                   help="the projector state of the IR images (default on)")
    p.add_argument("--serial", default="", help="the device serial to record (default none)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing recording")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                   help="a progress bar on stderr (default on)")
    p.set_defaults(handler=run)


def run(args) -> int:
    camera = load_camera_file(args.camera)
    bar = tqdm(desc="import", unit="frame", file=sys.stderr, disable=not args.progress)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    try:
        out = import_sequence(args.directory, args.out, camera, depth_unit_m=args.depth_unit_m,
                              fps=args.fps, max_dt_s=args.max_dt_s,
                              emitter=args.emitter == "on", overwrite=args.overwrite,
                              device={"serial": args.serial}, progress=progress)
    except FileExistsError as exc:
        raise CliError(str(exc)) from exc
    finally:
        bar.close()
    rec = load_recording(out)
    n_ir = sum(f.ir is not None for f in rec.frames)
    n_depth = sum(f.depth is not None for f in rec.frames)
    doc = {"path": str(out), "frames": len(rec), "ir": n_ir, "depth": n_depth,
           "layout": rec.meta.extra.get("import_layout"), "depth_unit_m": rec.depth_unit_m,
           "duration_s": rec.duration_s}
    if args.json:
        print(json.dumps(doc))
    else:
        print(f"imported {doc['frames']} frames (IR {n_ir}, depth {n_depth}, "
              f"{doc['layout']} layout) over {doc['duration_s']:.3f} s into {out}; depth unit "
              f"{doc['depth_unit_m']:g} m")
    return 0
