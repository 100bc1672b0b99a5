"""``slcapture udev-rules`` — print the udev rules that let a user open the cameras.

Install them with::

    slcapture udev-rules | sudo tee /etc/udev/rules.d/99-slcapture.rules
    sudo udevadm control --reload-rules && sudo udevadm trigger

``--output PATH`` writes the rules to a file (atomically) instead.
"""

from __future__ import annotations

import argparse
import sys
from importlib import resources

__all__ = ["RULES_NAME", "register", "rules_text"]

RULES_NAME = "99-slcapture.rules"


def rules_text() -> str:
    """The shipped rules file (``drivers/data/99-slcapture.rules``)."""
    return resources.files("drivers").joinpath("data", RULES_NAME).read_text(encoding="utf-8")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "udev-rules",
        help="print udev rules giving users access to the cameras",
        description="Print the udev rules for Orbbec, PrimeSense and Kinect v1 cameras "
        "(install: slcapture udev-rules | sudo tee /etc/udev/rules.d/99-slcapture.rules).",
    )
    p.add_argument("--output", metavar="PATH", help="write the rules to PATH instead of stdout")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    text = rules_text()
    if args.output:
        from drivers.storage import atomic_write_text

        atomic_write_text(args.output, text)
        print(f"wrote {args.output}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0
