"""``slcapture record --device URI --out REC --frames N`` — record any device to a recording.

Options: ``--emitter on|off`` (switch the projector first), ``--timeout S``
(per frame, default 2 s), ``--overwrite`` (replace an existing recording),
``--json`` (print ``{"path", "frames", "device"}`` to stdout). A tqdm
progress bar goes to stderr when it is a terminal (``--progress`` forces it).
The recording is written beside ``REC`` and renamed into place when complete:
a failure leaves nothing (``slcapture.cli._outputs``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tqdm import tqdm

from drivers.recorder import record
from drivers.registry import open_device
from drivers.storage import load_recording
from slcapture.cli import CliError
from slcapture.cli._args import (
    add_progress_argument,
    positive_float,
    positive_int,
    progress_enabled,
)
from slcapture.cli._outputs import Outputs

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
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing recording (only one slcapture wrote)")
    p.add_argument("--json", action="store_true", help="print a JSON summary to stdout")
    add_progress_argument(p)
    p.set_defaults(handler=run)


def _device_inputs(outputs: Outputs, uri: str) -> None:
    """The files a device URI reads: a replay's recording, a simulator's scene file."""
    from urllib.parse import parse_qs, urlsplit

    parts = urlsplit(uri)
    if parts.scheme == "replay":
        outputs.input_recording(uri[len("replay://"):].split("?", 1)[0], "--device replay")
    elif parts.scheme == "sim":
        scene = parse_qs(parts.query).get("scene")
        if scene:
            outputs.input_file(scene[0], "--device scene")


def run(args: argparse.Namespace) -> int:
    emitter = None if args.emitter is None else args.emitter == "on"
    with Outputs(args.overwrite) as outputs:
        _device_inputs(outputs, args.device)
        staged = outputs.recording(args.out, "--out")  # checked before the device is opened
        camera = open_device(args.device)
        bar = tqdm(total=args.frames, unit="frame", file=sys.stderr, desc="record",
                   disable=not progress_enabled(args.progress), leave=False)
        try:
            record(camera, staged, args.frames,
                   progress=lambda done, total: bar.update(1), timeout_s=args.timeout,
                   emitter=emitter)
        finally:
            bar.close()
        n = len(load_recording(staged))
        if n == 0:  # nothing to keep: leave no empty recording behind
            raise CliError(f"{args.device} gave no frame; nothing was written", exit_code=1)
        outputs.commit()
    out = Path(args.out)
    rec = load_recording(out)
    if args.json:
        print(json.dumps({"path": str(out), "frames": n, "device": rec.device}))
    else:
        print(f"recorded {n} frames from {args.device} to {out}")
    if n < args.frames:
        raise CliError(f"the device ended after {n} of {args.frames} frames "
                       f"(the recording at {out} holds those)", exit_code=1)
    return 0
