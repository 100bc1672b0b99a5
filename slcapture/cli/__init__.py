"""The ``slcapture`` command.

Each subcommand lives in its own module ``slcapture/cli/cmd_<name>.py`` that
defines ``register(subparsers)``; ``main`` loads them all. A command's
handler returns the process exit code. Errors a user can act on are raised
as ``CliError`` (or a known library error) and printed to stderr with a
non-zero exit, never as a traceback.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import io
import logging
import os
import pkgutil
import sys
import tempfile
import traceback
from pathlib import Path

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


def _one_line(text: str, limit: int = 1000) -> str:
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[: limit - 1] + "…"


def _os_error(exc: OSError) -> str:
    """``OSError`` → ``PATH: reason`` (both paths of a rename or link)."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    if exc.filename is not None and exc.filename2 is not None:
        return f"{exc.filename} -> {exc.filename2}: {reason}"
    if exc.filename is not None:
        return f"{exc.filename}: {reason}"
    return str(exc) if exc.strerror is None else reason


def _cv2_error(exc: Exception) -> str:
    err = getattr(exc, "err", None) or str(exc)
    return f"OpenCV refused the input ({_one_line(err)})"


def _quiet_stdout() -> None:
    """Point stdout at /dev/null: a reader that went away (``| head``) must not make the
    interpreter's final flush fail."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError, io.UnsupportedOperation):
        pass  # stdout is closed or no file descriptor: the final flush has nothing to fail on


def _internal_error_log(command: str) -> str | None:
    """Write the current exception's traceback to a log file; its path, or None."""
    directory = Path(os.environ.get("SLCAPTURE_LOG_DIR") or tempfile.gettempdir())
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd, path = tempfile.mkstemp(dir=directory, prefix=f"slcapture-{command}-error-",
                                    suffix=".log")
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(f"slcapture {command}: argv {sys.argv!r}\n")
            traceback.print_exc(file=fh)
        return path
    except OSError:
        return None


def _print_error(command: str, message: str) -> None:
    try:
        print(f"slcapture {command}: error: {message}", file=sys.stderr)
    except OSError:
        pass  # stderr itself is gone: the exit status still tells


def main(argv: list[str] | None = None) -> int:
    """Run one command; the CLI's only error boundary.

    Exit status: 0 a result (also when stdout was closed by its reader), 2 bad
    input (one line ``slcapture COMMAND: error: …`` on stderr naming the file or
    field), 3 reserved for a measured but refused result, 1 an internal error
    (one line naming the log file with the traceback; ``-v`` prints it) or a
    finite device that ended early, 130 interrupted. Never a traceback without ``-v``.
    """
    import cv2

    from core.formats import FormatError
    from drivers.base import CaptureError

    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    command = args.command
    try:
        code = int(args.handler(args) or 0)
        sys.stdout.flush()
        return code
    except BrokenPipeError:  # the reader of stdout went away (| head): not an error
        _quiet_stdout()
        return 0
    except CliError as exc:
        _print_error(command, _one_line(str(exc)))
        return exc.exit_code
    except (FormatError, CaptureError) as exc:
        _print_error(command, _one_line(str(exc)))
        return 2
    except RecursionError:
        _print_error(command, "the input is nested too deeply to be read")
        return 2
    except OverflowError as exc:
        _print_error(command, f"a number of the input is too large ({_one_line(str(exc))})")
        return 2
    except cv2.error as exc:
        _print_error(command, _cv2_error(exc))
        return 2
    except MemoryError:
        _print_error(command, "out of memory: the input is too large")
        return 2
    except ValueError as exc:
        _print_error(command, _one_line(str(exc)))
        return 2
    except OSError as exc:
        if exc.filename is None and exc.errno in (errno.EPIPE, errno.ENOSPC, errno.EIO,
                                                  errno.EBADF):
            _quiet_stdout()
            _print_error(command, f"cannot write the output: {exc.strerror or exc}")
        else:
            _print_error(command, _os_error(exc))
        return 2
    except KeyboardInterrupt:
        print(f"slcapture {command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        log_path = _internal_error_log(command)
        where = f"the traceback is in {log_path}" if log_path else "no log could be written"
        if args.verbose:
            traceback.print_exc(file=sys.stderr)
        _print_error(command, f"internal error ({type(exc).__name__}: {_one_line(str(exc), 200)}); "
                              f"{where}; please report it")
        return 1


if __name__ == "__main__":
    sys.exit(main())
