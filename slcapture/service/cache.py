"""Small thread-safe LRU caches of what requests load again and again.

Calibrations (JSON + pattern), recordings' metadata and decoded frames are
immutable once stored (their ids are never reused), so caching them by id is
safe; dimensioning on recorded frames then costs only the maths.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from core.sensor import Calibration
from drivers.base import Frame
from drivers.storage import Recording, load_calibration, load_recording
from slcapture.service.db import CalibrationRow, RecordingRow
from slcapture.service.errors import ApiError

if TYPE_CHECKING:
    from slcapture.service.app import Services

__all__ = ["LRU", "Caches"]


class LRU:
    """A bounded mapping; ``get(key, make)`` returns the cached value or stores ``make()``."""

    def __init__(self, size: int) -> None:
        self._size = size
        self._data: OrderedDict[Any, Any] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key, make: Callable[[], Any]):
        with self._lock:
            if key in self._data:
                self._data.move_to_end(key)
                return self._data[key]
        value = make()  # outside the lock: loading may be slow; a race only loads twice
        with self._lock:
            self._data[key] = value
            self._data.move_to_end(key)
            while len(self._data) > self._size:
                self._data.popitem(last=False)
        return value


class Caches:
    """Loaded calibrations, recordings and frames by id."""

    def __init__(self, services: Services) -> None:
        self._services = services
        self._calibrations = LRU(16)
        self._recordings = LRU(64)
        self._frames = LRU(64)

    def calibration(self, cal_id: str) -> Calibration:
        path = self._services.data.calibration(cal_id)
        if self._services.db.get(CalibrationRow, cal_id) is None:
            raise ApiError(404, "not_found", f"no calibration {cal_id!r}")
        return self._calibrations.get(cal_id, lambda: load_calibration(path))

    def recording(self, rec_id: str) -> Recording:
        path = self._services.data.recording(rec_id)
        if self._services.db.get(RecordingRow, rec_id) is None:
            raise ApiError(404, "not_found", f"no recording {rec_id!r}")
        return self._recordings.get(rec_id, lambda: load_recording(path))

    def frame(self, rec_id: str, index: int) -> Frame:
        rec = self.recording(rec_id)
        if not 0 <= index < len(rec):
            raise ApiError(422, "invalid_request",
                           f"frame {index} is out of range: recording {rec_id} has {len(rec)} "
                           "frame(s), numbered from 0")
        return self._frames.get((rec_id, index), lambda: rec.load_frame(index))
