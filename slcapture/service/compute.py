"""Where the CPU-heavy maths of a measurement runs: in the request's thread or a process pool.

Threads of one process share the GIL, so the pure-Python parts of detection
and refinement serialise; with ``workers > 0`` measurements run in a pool of
processes (``spawn``: safe beside the server's threads) and use both cores.
``measure_box`` is the unit of work — plain data in, plain data out — and
keeps, per process, the loaded calibrations (the refiner caches its pattern
tables by the pattern array, so one object per calibration matters) and the
box detections of recorded frames.
"""

from __future__ import annotations

import logging
import multiprocessing
import re
import threading
from collections import OrderedDict
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import numpy as np

from core.detect import BoxRefused, DetectionError, detect_box
from core.feedback import canonical_box, floor_change
from core.overlay import BLUE, GREEN, draw_overlay, label_box
from core.primitives import Plane
from core.refine import RefineError, refine
from core.sensor import Calibration
from core.trust import (
    box_checks,
    cost_reference,
    dots_refusal,
    first_refusal,
    refusal_from_detection,
)
from core.uncertainty import match_axes, mean_image
from drivers.base import Frame
from drivers.storage import load_calibration
from slcapture.service.errors import ApiError
from slcapture.service.imaging import encode_png8

__all__ = ["Compute", "measure_box"]

log = logging.getLogger(__name__)

_CALIBRATIONS: OrderedDict = OrderedDict()
_DETECTIONS: OrderedDict = OrderedDict()
_LOCK = threading.Lock()


def _remember(cache: OrderedDict, key, value, size: int) -> None:
    with _LOCK:
        cache[key] = value
        cache.move_to_end(key)
        while len(cache) > size:
            cache.popitem(last=False)


def _recall(cache: OrderedDict, key):
    with _LOCK:
        return cache.get(key)


def _calibration(ref) -> Calibration:
    if isinstance(ref, Calibration):
        return ref
    cal_id, path = ref
    cal = _recall(_CALIBRATIONS, cal_id)
    if cal is None:
        cal = load_calibration(path)
        _remember(_CALIBRATIONS, cal_id, cal, 8)
    return cal


def _refused(refusal, **extra) -> dict:
    return {"refused": refusal.to_json(), "checks": [c.to_json() for c in refusal.checks],
            **extra}


def mean_ir(frames: list[Frame]):
    """The mean IR image of several frames of one static scene (``core.uncertainty.mean_image``:
    refining it is the joint refinement against all of them)."""
    if any(f.ir is None or f.ir.shape != frames[0].ir.shape for f in frames):
        raise ValueError("every frame of a measurement needs an IR image of one size")
    return mean_image([f.ir for f in frames])


def measure_box(frame: Frame, calibration, roi, cache_key=None,
                refine_projector_f: bool = False, size_range_m=None,
                tare_floor: dict | None = None, more: tuple[Frame, ...] = ()) -> dict:
    """The box on the floor of ``frame``: detection (cached by ``cache_key`` when given),
    refinement as a cuboid, the checks (``core.trust.box_checks``) and the overlay PNG.
    ``calibration``: a ``Calibration`` or ``(calibration id, path of its calibration.json)``;
    ``size_range_m``: the station's ``(smallest, largest)`` box dimension (None: no bound);
    ``tare_floor``: the station's tared floor (plane JSON, or None); ``more``: further
    frames of the same scene: the box is detected in ``frame``'s depth and refined against
    the mean IR of all (one joint refinement; ``sigma_m`` then is the combined σ).

    Returns plain data: ``{"initial", "refined"}`` (``Cuboid`` JSON, ``l ≥ w``),
    ``support_px``, ``rms_m``, ``floor`` (plane JSON), the refinement's ``cost_initial``,
    ``cost_final``, ``iterations``, ``stop_reason``, ``method``, ``projector_f`` (the refined
    projector focal length with ``refine_projector_f``, else None), ``sigma_m`` (the σ of
    ``[l, w, h]`` of the refined box, or None), ``checks`` (every
    verdict) and ``overlay_png`` bytes; or ``{"refused": {"code", "message"}, "checks",
    "overlay_png"}`` (the overlay only when a box was found) when the measurement is refused
    (``core.trust.REFUSAL_CODES``: no box, no floor, a box not whole in view, a check that
    failed); or ``{"error": (status, code, message)}`` when it cannot be refined. ``roi``
    marks the box: its top is sought inside, the floor everywhere.
    """
    cal = _calibration(calibration)
    roi = None if roi is None else tuple(int(v) for v in roi)
    key = None if cache_key is None else ("box", cache_key, roi)
    det = None if key is None else _recall(_DETECTIONS, key)
    if det is None:
        try:
            det = detect_box(frame.depth_m(), frame.camera, roi=roi)
        except BoxRefused as exc:  # box_touches_border, several_boxes: found, not measured
            got = exc.detection
            png = None if got is None else encode_png8(
                draw_overlay(frame.ir, frame.camera, [(got.primitive, BLUE)]))
            return _refused(exc, overlay_png=png)
        except DetectionError as exc:
            # the API takes no seed pixel (the CLI does): drop core's advice to give one
            why = re.sub(r"\s*\(give a seed pixel[^)]*\)", "", str(exc))
            refusal = refusal_from_detection(exc)
            hint = ("put one box fully in view on the floor, or give a roi around it"
                    if refusal.code == "no_box" else "the floor must be in view around the box")
            refusal.message = f"{refusal.code.replace('_', ' ')}: {why}; {hint}"
            return _refused(refusal, overlay_png=None)
        if key is not None:
            _remember(_DETECTIONS, key, det, 256)
    initial = canonical_box(det.primitive)
    ir = mean_ir([frame, *more])
    dotless = dots_refusal(ir, det)
    if dotless is not None:  # refused before a refinement that cannot succeed
        return _refused(dotless, overlay_png=encode_png8(
            draw_overlay(frame.ir, frame.camera, [(initial, BLUE)])))
    try:
        # the floor rendered behind the box, as `slcapture refine` does for a detected cuboid
        result = refine(ir, cal, initial, method="fast",
                        background=det.extra.get("floor_plane"),
                        refine_projector_f=refine_projector_f)
    except RefineError as exc:
        return {"error": (422, "refinement_failed", f"the box could not be refined: {exc}")}
    box = canonical_box(result.refined)
    sigma = result.sigma
    sigma_m = (None if sigma is None else
               [float(sigma["size_m"][j]) for j in match_axes(box, result.refined)])
    canvas = draw_overlay(frame.ir, frame.camera, [(initial, BLUE), (box, GREEN)])
    label_box(canvas, box.size_m, sigma_m)
    floor = det.extra["floor_plane"]
    moved = None
    if tare_floor is not None:
        angle, dist = floor_change(Plane(**tare_floor), floor)
        moved = (float(np.rad2deg(angle)), float(dist))
    checks = box_checks(frame.ir, det, result, cost_reference(cal.quality)[0],
                        size_range_m=size_range_m, floor_moved=moved)
    out = {
        "initial": initial.to_json(), "refined": box.to_json(), "support_px": int(det.support),
        "rms_m": float(det.rms_m), "floor": floor.to_json(),
        "cost_initial": result.cost_initial, "cost_final": result.cost_final,
        "iterations": result.iterations, "stop_reason": result.stop_reason,
        "method": result.method, "projector_f": result.projector_f, "sigma_m": sigma_m,
        "checks": [c.to_json() for c in checks],
        "overlay_png": encode_png8(canvas),
    }
    if sigma is not None:
        out["sigma"] = sigma
    if moved is not None:
        out["floor_check"] = {"angle_deg": moved[0], "distance_m": moved[1],
                              "moved": not next(c.passed for c in checks
                                                if c.code == "floor_moved_since_tare")}
    refusal = first_refusal(checks)
    if refusal is not None:
        out["refused"] = refusal.to_json()
    return out


def _warm() -> bool:
    return True


class Compute:
    """Runs ``measure_box`` here (``workers == 0``, at most ``slots`` at once) or in a pool."""

    def __init__(self, workers: int, slots: int) -> None:
        if workers < 0 or slots < 1:
            raise ValueError(f"workers must be >= 0 and slots >= 1, got {workers}, {slots}")
        self.workers = workers
        self._slots = threading.BoundedSemaphore(slots)
        self._pool: ProcessPoolExecutor | None = None
        self._pool_lock = threading.Lock()

    def _executor(self) -> ProcessPoolExecutor:
        with self._pool_lock:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    self.workers, mp_context=multiprocessing.get_context("spawn"))
            return self._pool

    def slot(self) -> threading.BoundedSemaphore:
        """A context manager bounding in-process heavy work (tare, refinements) to the slots."""
        return self._slots

    def start(self) -> None:
        """Start the worker processes now (their imports take a second or two)."""
        if self.workers:
            pool = self._executor()
            for _ in range(self.workers):
                pool.submit(_warm)

    def measure_box(self, frame: Frame, calibration: Calibration, cal_ref, roi,
                    cache_key=None, refine_projector_f: bool = False, size_range_m=None,
                    tare_floor: dict | None = None, more: tuple[Frame, ...] = ()) -> dict:
        """``measure_box`` here or in the pool; an ``error`` is raised as an ``ApiError``, a
        refusal is returned (``"refused"``) for the caller to log."""
        args = (roi, cache_key, refine_projector_f, size_range_m, tare_floor, more)
        if not self.workers:
            with self._slots:
                out = measure_box(frame, calibration, *args)
        else:
            try:
                out = self._executor().submit(measure_box, frame, cal_ref, *args).result()
            except BrokenProcessPool:
                with self._pool_lock:
                    self._pool = None  # the next request starts a new pool
                raise ApiError(503, "compute_unavailable",
                               "a measurement worker process died; try again") from None
        if "error" in out:
            raise ApiError(*out["error"])
        return out

    def close(self) -> None:
        with self._pool_lock:
            if self._pool is not None:
                self._pool.shutdown(wait=True, cancel_futures=True)
                self._pool = None
