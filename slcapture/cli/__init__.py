"""The ``slcapture`` command.

Each subcommand lives in its own module ``slcapture/cli/cmd_<name>.py`` that
defines ``register(subparsers)``; ``main`` loads them all. A command's
handler returns the process exit code. Errors a user can act on are raised
as ``CliError`` (or a known library error) and printed to stderr with a
non-zero exit, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys

__all__ = ["CliError", "main"]


class CliError(Exception):
    """An error the user can act on; ``exit_code`` is the process exit status."""

    def __init__(self, message: str, exit_code: int = 2) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def build_parser() -> argparse.ArgumentParser:
    from slcapture import __version__

    parser = argparse.ArgumentParser(
        prog="slcapture",
        description="Capture, calibrate and refine geometric primitives with structured-light "
                    "cameras.",
    )
    parser.add_argument("--version", action="version", version=f"slcapture {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages to stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    package = importlib.import_module(__name__)
    for mod in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        if mod.name.startswith("cmd_"):
            importlib.import_module(f"{__name__}.{mod.name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from core.formats import FormatError
    from drivers.base import CaptureError

    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return int(args.handler(args) or 0)
    except CliError as exc:
        print(f"slcapture {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except (FormatError, CaptureError, ValueError, FileNotFoundError) as exc:
        print(f"slcapture {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"slcapture {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
