"""The inputs and outputs of one command: outputs never clobber inputs, and appear only on success.

A command declares its inputs (files, and recording directories as whole
trees) and then its outputs, before it does any work. Each output is checked
at once (paths resolved through symlinks):

- it may not be, or lie inside, an input (nor hold one, for a recording
  directory that ``--overwrite`` would replace), nor another output;
- an existing output is refused unless ``--overwrite``, and ``--overwrite``
  only replaces what slcapture wrote: a recording directory is replaced only
  when it holds a ``recording.json`` and frame images and nothing else, a
  calibration only when its ``calibration.json`` is one;
- it is staged beside its target (a hidden temporary file or directory in
  the target's directory, which proves the directory writable before the
  work starts).

The command writes into the staged paths; ``commit()`` renames them into
place after it succeeded. A failure (any exception out of the ``with``
block) removes the staged files and the directories created for them, so it
leaves nothing and changes nothing.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from core.formats import CALIBRATION_FORMAT, FormatError, calibration_pattern_name
from drivers.storage import (
    CALIBRATION_JSON,
    PATTERN_PNG,
    RECORDING_JSON,
    is_recording_dir,
    read_json,
)
from slcapture.cli import CliError

__all__ = ["Outputs"]

_FRAME_FILE = re.compile(r"^\d+_(ir|depth)\.png$")
_STAGE_PREFIX = ".slcapture-staged-"


def _real(path: str | os.PathLike) -> Path:
    try:
        return Path(os.path.realpath(os.fspath(path)))
    except ValueError as exc:  # an embedded NUL byte
        raise CliError(f"{os.fspath(path)!r}: not a usable path ({exc})") from None


def _inside(a: Path, b: Path) -> bool:
    """``a`` is ``b`` or lies inside it."""
    return a == b or b in a.parents


@dataclass
class _Claim:
    real: Path
    label: str
    tree: bool  # a directory with everything inside it


@dataclass
class _Staged:
    kind: str  # "file", "recording", "calibration"
    final: Path
    staged: Path
    replace_existing: bool = False
    files: tuple[str, ...] = ()
    created_dirs: list[Path] = field(default_factory=list)


class Outputs:
    """Inputs and staged outputs of one command (module docstring). Use as a context manager
    around the work; call ``commit()`` at its end."""

    def __init__(self, overwrite: bool = False) -> None:
        self.overwrite = overwrite
        self._inputs: list[_Claim] = []
        self._outputs: list[_Claim] = []
        self._staged: list[_Staged] = []
        self._done = False

    # -- inputs ---------------------------------------------------------------------------

    def input_file(self, path: str | os.PathLike | None, label: str) -> None:
        if path is not None:
            self._inputs.append(_Claim(_real(path), f"{label} {path}", tree=False))

    def input_tree(self, path: str | os.PathLike | None, label: str) -> None:
        """A directory read as a whole (a recording): nothing may be written inside it."""
        if path is not None:
            self._inputs.append(_Claim(_real(path), f"{label} {path}", tree=True))

    def input_recording(self, path: str | os.PathLike | None, label: str) -> None:
        """A recording given as its directory or its ``recording.json``."""
        if path is None:
            return
        p = Path(path)
        self.input_tree(p.parent if p.name == RECORDING_JSON and not p.is_dir() else p, label)

    def input_calibration(self, path: str | os.PathLike | None, label: str) -> None:
        """``calibration.json`` (or its directory) and the pattern image it names."""
        if path is None:
            return
        p = Path(path)
        json_path = p / CALIBRATION_JSON if p.is_dir() else p
        self.input_file(json_path, label)
        try:
            name = calibration_pattern_name(read_json(json_path), str(json_path))
        except FormatError:
            return  # reading it will fail with the message naming the file
        self.input_file(json_path.parent / name, f"{label}'s pattern")

    # -- outputs --------------------------------------------------------------------------

    def _check_conflicts(self, real: Path, label: str, tree: bool) -> None:
        for claim in self._inputs + self._outputs:
            clash = (_inside(real, claim.real) if claim.tree else real == claim.real)
            if tree and not clash:
                clash = _inside(claim.real, real)
            if clash:
                kind = "input" if claim in self._inputs else "output"
                resolved = "" if claim.label.endswith(str(claim.real)) else (
                    f" (resolved to {claim.real})")
                raise CliError(
                    f"{label}: refused, it would overwrite the {kind} {claim.label}{resolved}; "
                    "expected an output path apart from the inputs"
                )

    def _stage_parent(self, final: Path, label: str) -> tuple[Path, list[Path]]:
        parent = final.parent
        created: list[Path] = []
        probe = parent
        while not os.path.lexists(probe) and probe != probe.parent:
            created.append(probe)
            probe = probe.parent
        if not probe.is_dir():
            raise CliError(f"{label}: cannot be written ({probe} is not a directory)")
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise self._fail_staging(created, label, exc) from None
        return parent, created

    def _fail_staging(self, created: list[Path], label: str, exc: OSError) -> CliError:
        for d in created:
            with contextlib.suppress(OSError):
                d.rmdir()
        return CliError(f"{label}: cannot be written ({exc.strerror or exc})")

    def file(self, path: str | os.PathLike, label: str) -> Path:
        """A file output; returns the staged path to write it to."""
        final = Path(path)
        label = f"{label} {path}"
        real = _real(final)
        self._check_conflicts(real, label, tree=False)
        if os.path.lexists(final):
            if final.is_dir():
                raise CliError(f"{label}: is a directory; expected a file path")
            if os.path.exists(final) and not final.is_file():
                raise CliError(f"{label}: exists and is not a regular file")
            if not self.overwrite:
                raise CliError(f"{label}: exists (pass --overwrite to replace it)")
        parent, created = self._stage_parent(final, label)
        try:
            fd, staged = tempfile.mkstemp(dir=parent, prefix=f"{_STAGE_PREFIX}{final.name}.",
                                          suffix=".tmp")
            os.close(fd)
        except OSError as exc:
            raise self._fail_staging(created, label, exc) from None
        self._outputs.append(_Claim(real, label, tree=False))
        self._staged.append(_Staged("file", final, Path(staged), created_dirs=created))
        return Path(staged)

    def recording(self, path: str | os.PathLike, label: str) -> Path:
        """A recording directory output; returns the (empty) staged directory to write into."""
        final = Path(path)
        label = f"{label} {path}"
        real = _real(final)
        self._check_conflicts(real, label, tree=True)
        replace_existing = False
        if os.path.lexists(final):
            if not final.is_dir():
                raise CliError(f"{label}: exists and is not a directory")
            try:
                entries = list(final.iterdir())
            except OSError as exc:
                raise CliError(f"{label}: cannot be read ({exc.strerror or exc})") from None
            if entries:
                if not self.overwrite:
                    raise CliError(f"{label}: directory exists and is not empty (pass "
                                   "--overwrite to replace the recording)")
                self._check_only_a_recording(final, label)
                replace_existing = True
        parent, created = self._stage_parent(final, label)
        try:
            staged = tempfile.mkdtemp(dir=parent, prefix=f"{_STAGE_PREFIX}{final.name}.")
        except OSError as exc:
            raise self._fail_staging(created, label, exc) from None
        self._outputs.append(_Claim(real, label, tree=True))
        self._staged.append(_Staged("recording", final, Path(staged), replace_existing,
                                    created_dirs=created))
        return Path(staged)

    def _check_only_a_recording(self, directory: Path, label: str) -> None:
        if not is_recording_dir(directory):
            raise CliError(f"{label}: is not a recording (no valid {RECORDING_JSON}); "
                           "--overwrite only replaces recordings slcapture wrote")
        foreign = []
        for entry in sorted(directory.iterdir()):
            if entry.name == RECORDING_JSON and entry.is_file():
                continue
            if entry.name == "frames" and entry.is_dir() and not entry.is_symlink():
                foreign += [f"frames/{f.name}" for f in sorted(entry.iterdir())
                            if not (f.is_file() and _FRAME_FILE.match(f.name))]
                continue
            foreign.append(entry.name)
        if foreign:
            shown = ", ".join(foreign[:3]) + (", …" if len(foreign) > 3 else "")
            raise CliError(f"{label}: holds files slcapture did not write ({shown}); "
                           "--overwrite only replaces a recording's own files: move them away")

    def calibration(self, path: str | os.PathLike, label: str) -> Path:
        """A calibration directory output (``calibration.json`` + ``pattern.png``); returns the
        staged directory to write both into."""
        final = Path(path)
        label = f"{label} {path}"
        real = _real(final)
        files = (CALIBRATION_JSON, PATTERN_PNG)
        for name in files:
            self._check_conflicts(real / name, f"{label} ({name})", tree=False)
        if os.path.lexists(final) and not final.is_dir():
            raise CliError(f"{label}: exists and is not a directory")
        existing = [n for n in files if os.path.lexists(final / n)]
        if existing:
            if not self.overwrite:
                raise CliError(f"{label}: already holds {' and '.join(existing)} (pass "
                               "--overwrite to replace the calibration)")
            try:
                doc = read_json(final / CALIBRATION_JSON)
            except FormatError:
                doc = None
            if not isinstance(doc, dict) or doc.get("format") != CALIBRATION_FORMAT:
                raise CliError(f"{label}: {' and '.join(existing)} were not written by slcapture "
                               f"(no {CALIBRATION_JSON} of {CALIBRATION_FORMAT!r}); --overwrite "
                               "only replaces calibrations")
            for name in files:
                if os.path.lexists(final / name) and not (final / name).is_file():
                    raise CliError(f"{label}: {name} is not a regular file")
        if final.is_dir():
            parent, created = final, []
        else:
            parent, created = self._stage_parent(final, label)
        try:
            staged = tempfile.mkdtemp(dir=parent, prefix=f"{_STAGE_PREFIX}{final.name}.")
        except OSError as exc:
            raise self._fail_staging(created, label, exc) from None
        for name in files:
            self._outputs.append(_Claim(real / name, f"{label} ({name})", tree=False))
        self._staged.append(_Staged("calibration", final, Path(staged), files=files,
                                    created_dirs=created))
        return Path(staged)

    # -- commit / abort -------------------------------------------------------------------

    def commit(self) -> None:
        """Rename every staged output into place (files, then directories)."""
        for s in list(self._staged):
            try:
                self._commit_one(s)
            except OSError as exc:
                self._staged.remove(s)  # kept: the work is done, only the rename failed
                raise CliError(f"{s.final}: cannot be put in place ({exc.strerror or exc}); "
                               f"the finished output is kept at {s.staged}") from None
            self._staged.remove(s)
        self._done = True

    def _commit_one(self, s: _Staged) -> None:
        if s.kind == "file":
            os.replace(s.staged, s.final)
        elif s.kind == "recording":
            if s.replace_existing:
                old = Path(tempfile.mkdtemp(dir=s.final.parent,
                                            prefix=f"{_STAGE_PREFIX}{s.final.name}.old."))
                os.rename(s.final, old / "rec")
                os.rename(s.staged, s.final)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.rename(s.staged, s.final)  # over an empty directory, or none
        else:
            if s.staged.parent == s.final:  # into an existing directory: file by file
                for name in s.files:
                    if (s.staged / name).exists():
                        os.replace(s.staged / name, s.final / name)
                shutil.rmtree(s.staged, ignore_errors=True)
            else:
                os.rename(s.staged, s.final)

    def abort(self) -> None:
        """Remove every staged output and the directories created for them."""
        for s in reversed(self._staged):
            with contextlib.suppress(OSError):
                if s.staged.is_dir():
                    shutil.rmtree(s.staged, ignore_errors=True)
                elif os.path.lexists(s.staged):
                    s.staged.unlink()
            for d in s.created_dirs:  # innermost first
                with contextlib.suppress(OSError):
                    d.rmdir()
        self._staged.clear()

    def __enter__(self) -> Outputs:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None or not self._done:
            self.abort()
