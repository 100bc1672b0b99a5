"""One server per data directory: an exclusive ``flock`` on ``<data dir>/slcapture.lock``.

The lock file holds the pid of the process that has it. A second server on the
same data directory would resume the first one's running jobs and open its
cameras, so ``slcapture serve`` takes the lock before anything else and exits
2 naming the holder's pid when it cannot. The kernel drops the lock when the
holder dies, so a crash leaves no stale lock (the file itself stays).

Within one process the lock is re-entrant (``slcapture serve`` takes it, then
the app's lifespan takes it again): the holders are counted per path.
"""

from __future__ import annotations

import fcntl
import os
import threading
from pathlib import Path

__all__ = ["LOCK_NAME", "DataDirLocked", "acquire", "holder_pid"]

LOCK_NAME = "slcapture.lock"

_held: dict[Path, list] = {}  # resolved lock path -> [open file, holder count]
_mutex = threading.Lock()


class DataDirLocked(RuntimeError):
    """Another process holds the data directory's lock."""

    def __init__(self, data_dir: Path, pid: int | None) -> None:
        who = f"process {pid}" if pid is not None else "another process"
        super().__init__(
            f"the data directory {data_dir} is in use by {who} (another slcapture serve?); "
            "stop it first, or give this server its own --data-dir")
        self.pid = pid


def holder_pid(data_dir: Path) -> int | None:
    """The pid written in the lock file (the last holder's; ``None`` when there is none)."""
    try:
        text = (Path(data_dir) / LOCK_NAME).read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


class _Held:
    """A taken lock; ``release()`` (or the context manager's exit) gives it back once."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._released = False

    def release(self) -> None:
        if self._released:
            return
        self._released = True
        with _mutex:
            entry = _held[self.path]
            entry[1] -= 1
            if entry[1] == 0:
                del _held[self.path]
                fcntl.flock(entry[0].fileno(), fcntl.LOCK_UN)
                entry[0].close()

    def __enter__(self) -> _Held:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def acquire(data_dir: Path) -> _Held:
    """Take the data directory's exclusive lock (creating the directory); ``DataDirLocked``
    when another process holds it."""
    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    path = (data_dir / LOCK_NAME).resolve()
    with _mutex:
        if path in _held:
            _held[path][1] += 1
            return _Held(path)
        f = open(path, "a+")  # kept open while the lock is held
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            raise DataDirLocked(data_dir, holder_pid(data_dir)) from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        _held[path] = [f, 1]
        return _Held(path)
