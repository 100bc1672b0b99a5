"""``slcapture simulate SCENE --out REC`` — render a scene with the simulated camera.

Options: ``--frames N`` (default: the scene's frame count, two per calibration
shot), ``--seed S`` (noise seed, default 0), ``--sensor astra|kinect``
(override the scene's preset), ``--export-calibration DIR`` (write the unit's
TRUE calibration, ``calibration.json`` + ``pattern.png``), ``--overwrite``,
``--json`` (print ``{"recording", "frames", "calibration"}`` to stdout).
``SCENE`` is a scene file or a bare name of ``fixtures/scenes/``. Every frame
carries its ground truth in ``extra["sim_truth"]``. A tqdm progress bar goes
to stderr when it is a terminal (``--progress`` forces it). Both outputs are
checked before anything is rendered and renamed into place only when all is
written: a failure leaves neither.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from tqdm import tqdm

from drivers.sim import PRESETS, Simulator, load_scene
from drivers.sim.camera import resolve_scene
from drivers.storage import CALIBRATION_JSON, RecordingWriter, save_calibration
from slcapture.cli import CliError
from slcapture.cli._args import (
    add_progress_argument,
    non_negative_int,
    positive_int,
    progress_enabled,
)
from slcapture.cli._outputs import Outputs

__all__ = ["register"]

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="render a scene with the simulated structured-light camera",
        description="Render IR and depth frames of a scene file (slcapture.scene/1) into a "
                    "recording, with ground truth in every frame; optionally export the "
                    "simulated unit's true calibration.",
    )
    p.add_argument("scene", metavar="SCENE",
                   help="scene file, or a name in fixtures/scenes/ (e.g. box_on_floor)")
    p.add_argument("--out", metavar="REC", help="recording directory to write")
    p.add_argument("--frames", type=positive_int, metavar="N",
                   help="number of frames (default: the scene's; two per calibration shot)")
    p.add_argument("--seed", type=non_negative_int, default=0, metavar="S",
                   help="noise seed (default 0)")
    p.add_argument("--sensor", choices=sorted(PRESETS), help="override the scene's sensor preset")
    p.add_argument("--export-calibration", metavar="DIR",
                   help="write the true calibration (calibration.json + pattern.png) into DIR")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing recording or calibration (only ones slcapture "
                        "wrote)")
    p.add_argument("--json", action="store_true", help="print a JSON summary to stdout")
    add_progress_argument(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if args.out is None and args.export_calibration is None:
        raise CliError("nothing to do: give --out REC and/or --export-calibration DIR")
    scene_path = resolve_scene(args.scene)
    with Outputs(args.overwrite) as outputs:
        outputs.input_file(scene_path, "SCENE")
        # both outputs are checked (and staged) before anything is rendered or written
        rec_dir = outputs.recording(args.out, "--out") if args.out is not None else None
        cal_dir = (outputs.calibration(args.export_calibration, "--export-calibration")
                   if args.export_calibration is not None else None)
        scene = load_scene(scene_path)
        sim = Simulator(scene, seed=args.seed, preset=args.sensor)
        summary: dict = {"recording": None, "frames": 0, "calibration": None}
        if cal_dir is not None:
            save_calibration(sim.true_calibration(), cal_dir)
            summary["calibration"] = str(Path(args.export_calibration) / CALIBRATION_JSON)
        if rec_dir is not None:
            n = args.frames or sim.n_frames
            p = sim.preset
            device = sim.device_info() | {"backend": "sim", "uri": f"sim://{p.name}?scene="
                                                     f"{args.scene}&seed={args.seed}"}
            writer = RecordingWriter(rec_dir, device=device, camera=sim.camera,
                                     depth_unit_m=0.001,
                                     extra={"sim_scene": scene.name, "sim_preset": p.name})
            with writer, tqdm(total=n, unit="frame", file=sys.stderr, desc="simulate",
                              disable=not progress_enabled(args.progress), leave=False) as bar:
                for i in range(n):
                    writer.add(sim.render(i))
                    bar.update(1)
            summary["recording"] = str(Path(args.out))
            summary["frames"] = n
        outputs.commit()
    if summary["calibration"] is not None:
        log.info("true calibration written to %s", summary["calibration"])
    if summary["recording"] is not None:
        log.info("%d frames of %s written to %s", summary["frames"], scene.name, args.out)
    if args.json:
        print(json.dumps(summary))
    return 0
