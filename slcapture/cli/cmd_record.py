"""``slcapture record --device URI --out REC --frames N`` — record any device to a recording.

Options: ``--emitter on|off`` (switch the projector first), ``--timeout S``
(per frame, default 2 s), ``--overwrite`` (replace an existing recording),
``--json`` (print ``{"path", "frames", "device"}`` to stdout). A tqdm
progress bar goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import sys

from tqdm import tqdm

from drivers.recorder import record
from drivers.registry import open_device
from drivers.storage import load_recording
from slcapture.cli import CliError
from slcapture.cli._args import positive_float, positive_int

__all__ = ["register"]






def register(subparsers) -> None:
    p = subparsers.add_parser(
        "record", help="record frames from a device",
        description="Record IR and depth frames from a device URI into a recording directory.",
    )
    p.add_argument("--device", required=True, metavar="URI",
                   help="device URI, e.g. sim://astra?scene=fixtures/scenes/wall.json, "
                        "replay://REC, openni2://")
    p.add_argument("--out", required=True, metavar="REC", help="recording directory to write")
    p.add_argument("--frames", required=True, type=positive_int, metavar="N",
                   help="number of frames")
    p.add_argument("--emitter", choices=("on", "off"), help="switch the projector first")
    p.add_argument("--timeout", type=positive_float, default=2.0, metavar="S",
                   help="seconds to wait for each frame (default 2)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing recording")
    p.add_argument("--json", action="store_true", help="print a JSON summary to stdout")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    camera = open_device(args.device)
    emitter = None if args.emitter is None else args.emitter == "on"
    bar = tqdm(total=args.frames, unit="frame", file=sys.stderr, desc="record",
               disable=None, leave=False)
    try:
        out = record(camera, args.out, args.frames,
                     progress=lambda done, total: bar.update(1), timeout_s=args.timeout,
                     emitter=emitter, overwrite=args.overwrite)
    except FileExistsError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:  # the disk, not the device: devices raise CaptureError
        raise CliError(f"cannot write the recording {args.out}: {exc}") from None
    finally:
        bar.close()
    rec = load_recording(out)
    if args.json:
        print(json.dumps({"path": str(out), "frames": len(rec), "device": rec.device}))
    else:
        print(f"recorded {len(rec)} frames from {args.device} to {out}")
    if len(rec) < args.frames:
        raise CliError(f"the device ended after {len(rec)} of {args.frames} frames "
                       f"(the recording at {out} holds those)", exit_code=1)
    return 0
