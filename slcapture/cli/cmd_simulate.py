"""``slcapture simulate SCENE --out REC`` — render a scene with the simulated camera.

Options: ``--frames N`` (default: the scene's frame count, two per calibration
shot), ``--seed S`` (noise seed, default 0), ``--sensor astra|kinect``
(override the scene's preset), ``--export-calibration DIR`` (write the unit's
TRUE calibration, ``calibration.json`` + ``pattern.png``), ``--overwrite``,
``--json`` (print ``{"recording", "frames", "calibration"}`` to stdout).
``SCENE`` is a scene file or a bare name of ``fixtures/scenes/``. Every frame
carries its ground truth in ``extra["sim_truth"]``. A tqdm progress bar goes
to stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from tqdm import tqdm

from drivers.sim import PRESETS, Simulator, load_scene
from drivers.sim.camera import resolve_scene
from drivers.storage import RecordingWriter, save_calibration
from slcapture.cli import CliError
from slcapture.cli._args import non_negative_int, positive_int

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
    p.add_argument("--overwrite", action="store_true", help="replace an existing recording")
    p.add_argument("--json", action="store_true", help="print a JSON summary to stdout")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if args.out is None and args.export_calibration is None:
        raise CliError("nothing to do: give --out REC and/or --export-calibration DIR")
    scene = load_scene(resolve_scene(args.scene))
    sim = Simulator(scene, seed=args.seed, preset=args.sensor)
    summary: dict = {"recording": None, "frames": 0, "calibration": None}
    if args.export_calibration is not None:
        path = save_calibration(sim.true_calibration(), args.export_calibration)
        summary["calibration"] = str(path)
        log.info("true calibration written to %s", path)
    if args.out is not None:
        n = args.frames or sim.n_frames
        p = sim.preset
        device = {"vendor": p.vendor, "model": p.model, "serial": f"SIM-{p.name.upper()}-"
                  f"{sim.unit.seed}", "backend": "sim", "uri": f"sim://{p.name}?scene={args.scene}"
                  f"&seed={args.seed}"}
        try:
            writer = RecordingWriter(args.out, device=device, camera=sim.camera, depth_unit_m=0.001,
                                     overwrite=args.overwrite,
                                     extra={"sim_scene": scene.name, "sim_preset": p.name})
        except FileExistsError as exc:
            raise CliError(str(exc)) from None
        with writer, tqdm(total=n, unit="frame", file=sys.stderr, desc="simulate",
                          disable=None, leave=False) as bar:
            for i in range(n):
                writer.add(sim.render(i))
                bar.update(1)
        summary["recording"] = str(writer.path)
        summary["frames"] = n
        log.info("%d frames of %s written to %s", n, scene.name, writer.path)
    if args.json:
        print(json.dumps(summary))
    return 0
