"""The service's files: where things live in the data directory, and safe upload unpacking.

No path is ever taken from a request: files are named by ids the server made
(checked against ``ID_RE`` before use). Uploaded zips are unpacked only after
every member passed the checks: no absolute names, no ``..``, no symlinks or
special files, a bounded member count and total uncompressed size.
"""

from __future__ import annotations

import abc
import re
import shutil
import stat
import tempfile
import zipfile
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from slcapture.service.errors import ApiError

__all__ = [
    "ID_PREFIXES",
    "ID_RE",
    "DataDir",
    "DataStore",
    "check_id",
    "find_member_dir",
    "megabytes",
    "safe_extract_zip",
    "spool_upload",
]

ID_RE = re.compile(r"^[a-z]{2,8}_[0-9a-f]{16}$")


#: what each kind of id starts with (for the 404 of a malformed one)
ID_PREFIXES = {"recording": "rec", "calibration": "cal", "calibration session": "ses",
               "shot": "shot", "job": "job", "refinement": "ref", "measurement": "meas",
               "overlay": "meas", "mesh": "ref", "frame": "frm"}


def check_id(value: str, what: str) -> str:
    """``value`` if it is a server-made id; else a 404 naming ``what`` and its id's form."""
    if not ID_RE.match(value):
        example = f"{ID_PREFIXES.get(what, 'rec')}_0123456789abcdef"
        also = " or 'ref_…'" if what == "overlay" else ""
        raise ApiError(404, "not_found",
                       f"no {what} {value!r} ({what} ids look like '{example}'{also})")
    return value


def megabytes(n_bytes: int) -> str:
    """A byte count as people read it: ``200 MB`` (MiB, as the README's limits), exact when
    whole, else with one decimal."""
    mb = n_bytes / (1024 * 1024)
    return f"{mb:.0f} MB" if mb == int(mb) else f"{mb:.1f} MB"


class DataStore(abc.ABC):
    """Where the service keeps its files beside the database, shared by every replica and
    worker: items of a ``kind`` (``KINDS``) named by server-made ids — a directory
    (recordings, calibrations, calibration sessions, staged frames) or one file (overlays
    ``<id>.png``, meshes ``<id>.ply``).

    The interface is what the service needs and no more, so that an object store can stand
    behind it later (``local`` would then download into a cache, ``publish`` and
    ``put_bytes`` upload): items are written once, completely, in ``scratch()`` and then
    ``publish``-ed (or ``put_bytes``-ed) whole; readers ask for a ``local`` path. The one
    exception is a calibration session's directory, to which shots are added one by one
    (``DataDir`` only)."""

    KINDS = ("recordings", "calibrations", "sessions", "overlays", "meshes", "frames")

    @abc.abstractmethod
    def local(self, kind: str, name: str) -> Path:
        """A local path to read item ``name`` of ``kind`` (it may not exist)."""

    @abc.abstractmethod
    def publish(self, kind: str, name: str, src: Path) -> None:
        """Make the finished directory or file ``src`` (made in ``scratch()``) the item
        ``name``, all at once (replacing an older one)."""

    @abc.abstractmethod
    def put_bytes(self, kind: str, name: str, data: bytes) -> None:
        """Store a one-file item, all at once."""

    @abc.abstractmethod
    def delete(self, kind: str, name: str) -> None:
        """Remove an item (nothing when there is none)."""

    @abc.abstractmethod
    def scratch(self) -> Path:
        """A new empty local directory to write items in before they are published."""

    @abc.abstractmethod
    def ping(self) -> None:
        """Raise ``OSError`` when the store cannot be written (``/readyz``)."""

    # -- named accessors (ids checked) ------------------------------------------------
    def recording(self, rec_id: str) -> Path:
        return self.local("recordings", check_id(rec_id, "recording"))

    def calibration(self, cal_id: str) -> Path:
        return self.local("calibrations", check_id(cal_id, "calibration"))

    def session(self, sid: str) -> Path:
        return self.local("sessions", check_id(sid, "calibration session"))

    def overlay(self, overlay_id: str) -> Path:
        return self.local("overlays", f"{check_id(overlay_id, 'overlay')}.png")

    def mesh(self, mesh_id: str) -> Path:
        return self.local("meshes", f"{check_id(mesh_id, 'mesh')}.ply")

    def put_overlay(self, overlay_id: str, png: bytes) -> None:
        self.put_bytes("overlays", f"{check_id(overlay_id, 'overlay')}.png", png)

    def delete_overlay(self, overlay_id: str) -> None:
        self.delete("overlays", f"{check_id(overlay_id, 'overlay')}.png")

    def tmpdir(self) -> Path:
        return self.scratch()

    def stage_frame(self, frame) -> str:
        """Store ``frame`` (a captured one) as a one-frame recording for a worker on another
        machine; its id (``frm_…``)."""
        from drivers.storage import RecordingWriter
        from slcapture.service.db import new_id

        frame_id = new_id("frm")
        tmp = self.scratch()
        try:
            with RecordingWriter(tmp / "frame") as writer:
                writer.add(frame)
            self.publish("frames", frame_id, tmp / "frame")
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return frame_id

    def load_staged(self, frame_id: str):
        """The frame ``stage_frame`` stored (404 ``not_found`` when it is gone)."""
        from drivers.storage import load_recording

        path = self.local("frames", check_id(frame_id, "frame"))
        if not path.is_dir():
            raise ApiError(404, "not_found", f"no staged frame {frame_id!r}")
        return load_recording(path).load_frame(0)

    def drop_staged(self, frame_id: str) -> None:
        self.delete("frames", check_id(frame_id, "frame"))


class DataDir(DataStore):
    """The data store as a directory (local, or shared storage mounted on every machine):
    ``root/{recordings,calibrations,sessions,overlays,meshes,frames,tmp}``, created on
    first use; ``frames/`` holds the frames an API replica staged for a worker's job.
    Publishing is a rename inside one file system (atomic)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root).resolve()
        for sub in (*self.KINDS, "tmp"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)

    def _item(self, kind: str, name: str) -> Path:
        if kind not in self.KINDS:
            raise ValueError(f"unknown kind {kind!r}; known: {', '.join(self.KINDS)}")
        if "/" in name or name in ("", ".", ".."):
            raise ValueError(f"item name {name!r} is not a plain name")
        return self.root / kind / name

    def local(self, kind: str, name: str) -> Path:
        return self._item(kind, name)

    def publish(self, kind: str, name: str, src: Path) -> None:
        move_into_place(Path(src), self._item(kind, name))

    def put_bytes(self, kind: str, name: str, data: bytes) -> None:
        from drivers.storage import atomic_write_bytes

        atomic_write_bytes(self._item(kind, name), data)

    def delete(self, kind: str, name: str) -> None:
        path = self._item(kind, name)
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)

    def scratch(self) -> Path:
        return Path(tempfile.mkdtemp(dir=self.root / "tmp"))

    def ping(self) -> None:
        probe = self.scratch()
        try:
            (probe / "ping").write_bytes(b"ok")
        finally:
            shutil.rmtree(probe, ignore_errors=True)


def spool_upload(src: BinaryIO, dest: Path, max_bytes: int, chunk: int = 1 << 20) -> int:
    """Copy an upload stream to ``dest``, refusing (413) more than ``max_bytes``; bytes copied."""
    total = 0
    with open(dest, "wb") as out:
        while True:
            block = src.read(chunk)
            if not block:
                break
            total += len(block)
            if total > max_bytes:
                raise ApiError(413, "too_large",
                               f"the upload exceeds the limit of {megabytes(max_bytes)}")
            out.write(block)
    return total


def safe_extract_zip(zip_path: Path, dest: Path, *, max_uncompressed: int,
                     max_members: int) -> None:
    """Unpack ``zip_path`` into the empty directory ``dest`` after checking every member (422)."""
    try:
        zf = zipfile.ZipFile(zip_path)
    except zipfile.BadZipFile as exc:
        raise ApiError(422, "bad_upload",
                       f"the field 'file' is not a zip archive ({exc})") from None
    with zf:
        members = zf.infolist()
        if len(members) > max_members:
            raise ApiError(422, "bad_upload",
                           f"the zip has {len(members)} members; at most {max_members} are allowed")
        total = 0
        for m in members:
            name = m.filename
            parts = PurePosixPath(name.replace("\\", "/")).parts
            if (name.startswith(("/", "\\")) or ".." in parts or (parts and ":" in parts[0])
                    or not parts):
                raise ApiError(422, "bad_upload",
                               f"zip member {name!r} has an absolute or parent-relative path")
            kind = stat.S_IFMT(m.external_attr >> 16)  # 0: no Unix mode recorded
            if kind not in (0, stat.S_IFREG, stat.S_IFDIR):
                raise ApiError(422, "bad_upload",
                               f"zip member {name!r} is a symlink or special file; only files "
                               "and directories are allowed")
            total += m.file_size
            if total > max_uncompressed:
                raise ApiError(422, "bad_upload",
                               f"the zip unpacks to more than {megabytes(max_uncompressed)}")
        try:
            for m in members:
                target = dest.joinpath(*PurePosixPath(m.filename.replace("\\", "/")).parts)
                if m.is_dir():
                    target.mkdir(parents=True, exist_ok=True)
                    continue
                target.parent.mkdir(parents=True, exist_ok=True)
                with zf.open(m) as src, open(target, "wb") as out:
                    # the header's size was checked; count again while copying in case it lied
                    written = 0
                    while block := src.read(1 << 20):
                        written += len(block)
                        if written > m.file_size:
                            raise ApiError(
                                422, "bad_upload",
                                f"zip member {m.filename!r} is larger than its header says")
                        out.write(block)
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            why = str(exc).replace(str(dest) + "/", "").replace(str(dest), ".")  # no server path
            raise ApiError(422, "bad_upload", f"the zip is corrupt ({why})") from None


def find_member_dir(root: Path, marker: str) -> Path:
    """The directory of an unpacked upload holding ``marker`` (at the top or one level down)."""
    if (root / marker).is_file():
        return root
    subdirs = [p for p in root.iterdir() if p.is_dir() and not p.name.startswith("__MACOSX")]
    if len(subdirs) == 1 and (subdirs[0] / marker).is_file():
        return subdirs[0]
    raise ApiError(422, "bad_upload",
                   f"the zip holds no {marker} at its top level (or inside a single folder)")


def move_into_place(src: Path, dest: Path) -> None:
    """Rename an unpacked directory (or a file) to its final place (same file system:
    atomic; a file replaces an older one atomically, a directory after removing it)."""
    if dest.is_dir() and not dest.is_symlink():
        shutil.rmtree(dest)
    src.replace(dest)
