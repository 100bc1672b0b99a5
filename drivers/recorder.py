"""Record any camera's frames as a recording directory (``drivers.storage`` format)."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from pathlib import Path

from drivers.base import Camera, EndOfStream
from drivers.storage import RecordingWriter

__all__ = ["record"]

log = logging.getLogger(__name__)


def record(camera: Camera, out_path: str | os.PathLike, frames: int,
           progress: Callable[[int, int], None] | None = None, *, timeout_s: float = 2.0,
           emitter: bool | None = None, overwrite: bool = False) -> Path:
    """Read ``frames`` frames from ``camera`` and write them to ``out_path``; returns the path.

    - The camera is left as it was found: a closed one is opened, started and
      closed again, an open one started and stopped, a streaming one used as it is.
    - ``emitter``: switch the projector first (``CaptureError`` where the
      device cannot).
    - ``progress(done, total)`` is called after every frame.
    - Each read waits up to ``timeout_s``; a ``StreamTimeout`` (or any other
      error) propagates, and the frames written until then stay a readable
      recording. A finite source that ends early (``EndOfStream``, e.g. a
      replay) ends the recording with the frames it had, with a warning.
    """
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ValueError(f"frames must be a positive integer, got {frames!r}")
    if not timeout_s > 0:
        raise ValueError(f"timeout_s must be positive, got {timeout_s}")
    out_path = Path(out_path)
    opened = not camera.is_open
    started = not camera.is_streaming
    try:
        camera.open()
        if emitter is not None:
            camera.set_emitter(emitter)
        if started:
            camera.start()
        info = camera.info
        device = {"vendor": info.vendor, "model": info.model, "serial": info.serial,
                  "backend": info.backend, "uri": camera.uri}
        with RecordingWriter(out_path, device=device, camera=camera.camera_model,
                             overwrite=overwrite) as writer:
            for done in range(1, frames + 1):
                try:
                    frame = camera.read(timeout_s)
                except EndOfStream:
                    log.warning("%s ended after %d of %d frames", camera.uri, done - 1, frames)
                    break
                writer.add(frame)
                if progress is not None:
                    progress(done, frames)
    finally:
        if opened:
            camera.close()
        elif started:
            camera.stop()
    return out_path
