"""``slcapture calibration export CAL.json --format opencv|ros OUT`` — a calibration for OpenCV
and ROS.

``opencv``: one ``cv2.FileStorage`` YAML with the camera, the projector as a
second camera and the pose ``x_p = R x_c + T``. ``ros``: the camera's
``camera_info`` YAML at ``OUT`` and the projector's at ``<stem>_projector.yaml``
beside it (``drivers.camera_files`` documents both). The dot pattern has no
place in either: it stays in the slcapture calibration. Every ``--camera``
option reads the camera of these files back.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from drivers.camera_files import write_opencv, write_ros
from drivers.storage import load_calibration
from slcapture.cli import CliError

__all__ = ["register"]

log = logging.getLogger(__name__)

FORMATS = ("opencv", "ros")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibration", help="calibration files for other tools (OpenCV, ROS)",
        description="Move calibrations between slcapture, OpenCV and ROS.",
    )
    sub = p.add_subparsers(dest="action", metavar="ACTION")
    sub.required = True
    e = sub.add_parser(
        "export", help="write a calibration as OpenCV FileStorage or ROS camera_info YAML",
        description="Write the camera and the projector (a second camera with its pose, "
                    "x_p = R x_c + t) of a calibration as OpenCV FileStorage YAML or as ROS "
                    "camera_info YAML.",
    )
    e.add_argument("calibration", metavar="CAL.json",
                   help="calibration.json (or the directory holding it)")
    e.add_argument("--format", required=True, choices=FORMATS, help="the file format")
    e.add_argument("out", metavar="OUT",
                   help="file to write (ros: the camera's; the projector's goes beside it as "
                        "<stem>_projector.yaml)")
    e.add_argument("--camera-name", default="ir", metavar="NAME",
                   help="ROS camera_name of the IR camera (default ir)")
    e.add_argument("--projector-name", default="projector", metavar="NAME",
                   help="ROS camera_name of the projector (default projector)")
    e.add_argument("--json", action="store_true", help="print the files written as JSON")
    e.set_defaults(handler=run_export)


def run_export(args) -> int:
    out = Path(args.out)
    if out.suffix.lower() not in (".yaml", ".yml"):
        raise CliError(f"{out}: expected a file name ending in .yaml or .yml")
    if out.is_dir():
        raise CliError(f"{out}: is a directory; give a file name")
    cal = load_calibration(args.calibration)
    if args.format == "opencv":
        written = [write_opencv(out, cal)]
    else:
        written = write_ros(out, cal, camera_name=args.camera_name,
                            projector_name=args.projector_name)
    for path in written:
        log.info("wrote %s", path)
    if args.json:
        print(json.dumps({"format": args.format, "files": [str(p) for p in written]}))
    else:
        print("\n".join(str(p) for p in written))
    return 0
