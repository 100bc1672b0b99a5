"""Dimensioning stations and refinements: detection (``core.detect``) then refinement
(``core.refine``), results stored once, overlays written beside them.

- ``dimension``: the box on the floor by ``detect_box``, refined as a cuboid,
  reported as ``size_m = (l, w, h)`` with ``l ≥ w`` (``core.feedback.canonical_box``).
  With an ``Idempotency-Key`` a retried request returns the first result and
  stores nothing twice (a unique column: two racing requests store one row).
- ``tare``: the empty floor's plane (``detect_plane``) stored for a station;
  later measurements at that station report how far the floor moved.
- ``refinement``: any primitive, as ``slcapture refine --json`` prints it.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import time
from datetime import datetime
from typing import TYPE_CHECKING

import cv2
import numpy as np
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from core.detect import (
    BoxRefused,
    DetectionError,
    detect_background_plane,
    detect_plane,
    detect_primitive,
)
from core.feedback import floor_change, plane_figures
from core.formats import jsonable
from core.overlay import BLUE, GREEN, draw_overlay
from core.primitives import Plane, primitive_from_json
from core.refine import RefineError, refine
from drivers.base import Frame
from drivers.storage import atomic_write_bytes
from slcapture.service.db import MeasurementRow, RefinementRow, StationRow, new_id, utcnow
from slcapture.service.errors import ApiError
from slcapture.service.imaging import encode_png8

if TYPE_CHECKING:
    from core.sensor import Calibration
    from slcapture.service.app import Services

__all__ = [
    "FLOOR_MOVED_DEG",
    "FLOOR_MOVED_M",
    "decode_mask",
    "dimension",
    "fingerprint",
    "list_measurements",
    "refinement",
    "tare",
]

#: a floor that moved more than this since the tare is reported as moved
FLOOR_MOVED_DEG = 1.0
FLOOR_MOVED_M = 0.01


def fingerprint(body: dict) -> str:
    """sha256 of the request body's canonical JSON (to tell a retry from a different request)."""
    return hashlib.sha256(json.dumps(body, sort_keys=True, default=str).encode()).hexdigest()


def _depth_m(frame: Frame) -> np.ndarray:
    if frame.depth is None:
        raise ApiError(422, "no_depth", "the frame has no depth image; dimensioning needs depth")
    return frame.depth_m()


def _check_camera(frame: Frame, calibration: Calibration) -> None:
    if frame.camera.shape != calibration.camera.shape:
        h, w = frame.camera.shape
        ch, cw = calibration.camera.shape
        raise ApiError(422, "calibration_mismatch",
                       f"the frame is {w}x{h} but the calibration's camera is {cw}x{ch}: "
                       "use a calibration of this device")


def _roi(roi):
    return None if roi is None else tuple(int(v) for v in roi)


def _write_overlay(services: Services, overlay_id: str, frame: Frame, initial, refined,
                   mask=None) -> str:
    """The IR image with the initial (blue) and refined (green) outlines, as the CLI draws it."""
    canvas = draw_overlay(frame.ir, frame.camera, [(initial, BLUE), (refined, GREEN)], mask)
    atomic_write_bytes(services.data.overlay(overlay_id), encode_png8(canvas))
    return f"/v1/overlays/{overlay_id}.png"


def _finite(value):
    """JSON has no NaN or infinity: refuse a result that holds one (422, not a broken 500)."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ApiError(422, "non_finite_result",
                       "the computation produced a non-finite number; check the inputs")
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def _station(services: Services, station_id: str | None) -> StationRow | None:
    if station_id is None:
        return None
    return services.db.get(StationRow, station_id)


def _stored(services: Services, key: str, fp: str) -> dict | None:
    with services.db.session() as s:
        row = s.scalars(select(MeasurementRow).where(MeasurementRow.idempotency_key == key)).first()
    if row is None:
        return None
    if row.fingerprint != fp:
        raise ApiError(409, "idempotency_conflict",
                       "this Idempotency-Key was used for a different request; use a new key "
                       "for a new measurement")
    return row.result


def dimension(services: Services, *, frame_source, calibration: Calibration,
              calibration_id: str, station_id, roi, idempotency_key: str | None, body: dict,
              cache_key=None) -> dict:
    """Measure the box on the floor in a frame; ``frame_source()`` gives the frame (lazily,
    so that a retried request with a known Idempotency-Key captures nothing).

    ``cache_key`` (hashable) names an immutable frame (a recorded one): its box
    detection is then cached, and only the refinement runs per request."""
    fp = fingerprint(body)
    if idempotency_key is not None:
        previous = _stored(services, idempotency_key, fp)
        if previous is not None:
            return previous
    started = time.perf_counter()
    frame = frame_source()
    _check_camera(frame, calibration)
    if frame.ir is None:
        raise ApiError(422, "no_ir", "the frame has no IR image; refinement needs IR (emitter on)")
    _depth_m(frame)  # 422 without depth
    cal_ref = (calibration_id, str(services.data.calibration(calibration_id) / "calibration.json"))
    got = services.compute.measure_box(frame, calibration, cal_ref, _roi(roi), cache_key,
                                       refine_projector_f=bool(body.get("refine_projector_f")))
    box = primitive_from_json(got["refined"], "cuboid")
    floor_plane = Plane(**got["floor"])
    elapsed = time.perf_counter() - started
    m_id = new_id("meas")
    out = {
        "id": m_id,
        "station_id": station_id,
        "size_m": box.size_m.tolist(),
        "center_m": box.center_m.tolist(),
        "rotation": box.rotation.tolist(),
        "initial": {**got["initial"], "support_px": got["support_px"], "rms_m": got["rms_m"]},
        "refined": {**got["refined"], "cost": {"initial": got["cost_initial"],
                                               "final": got["cost_final"]},
                    "iterations": got["iterations"], "stop_reason": got["stop_reason"],
                    "method": got["method"]}
        | ({} if got.get("projector_f") is None else {"projector_f": got["projector_f"]}),
        "elapsed_s": elapsed,
        "overlay_url": f"/v1/overlays/{m_id}.png",
        "floor": got["floor"],
    }
    station = _station(services, station_id)
    if station is not None and station.floor is not None:
        angle, dist = floor_change(Plane(**station.floor), floor_plane)
        out["floor_check"] = {"angle_deg": float(np.rad2deg(angle)), "distance_m": dist,
                              "moved": bool(np.rad2deg(angle) > FLOOR_MOVED_DEG
                                            or abs(dist) > FLOOR_MOVED_M)}
    out = _finite(jsonable(out))
    atomic_write_bytes(services.data.overlay(m_id), got["overlay_png"])
    row = MeasurementRow(id=m_id, station_id=station_id, idempotency_key=idempotency_key,
                         fingerprint=fp, result=out, created_at=utcnow())
    try:
        with services.db.session() as s:
            s.add(row)
    except IntegrityError:  # a concurrent retry with the same key stored first: answer with it
        services.data.overlay(m_id).unlink(missing_ok=True)
        previous = _stored(services, idempotency_key, fp) if idempotency_key else None
        if previous is None:
            raise
        return previous
    return out


def tare(services: Services, station_id: str, frame: Frame, roi) -> dict:
    """Store the plane of the empty floor in ``frame`` for ``station_id``."""
    try:
        with services.compute.slot():
            det = detect_plane(_depth_m(frame), frame.camera, roi=_roi(roi))
    except DetectionError as exc:
        raise ApiError(422, "no_floor_found", f"no floor plane found: {exc}") from None
    floor = det.primitive
    now = utcnow()
    with services.db.session() as s:
        row = s.get(StationRow, station_id)
        if row is None:
            s.add(StationRow(id=station_id, floor=floor.to_json(), tared_at=now))
        else:
            row.floor, row.tared_at = floor.to_json(), now
    distance_m, tilt_rad = plane_figures(floor)
    return _finite(jsonable({"station_id": station_id, "floor": floor.to_json(),
                     "support_px": det.support,
                     "rms_m": det.rms_m, "distance_m": distance_m,
                     "tilt_deg": float(np.rad2deg(tilt_rad)), "tared_at": now.isoformat()}))


def list_measurements(services: Services, station_id: str | None, since: datetime | None,
                      limit: int) -> list[dict]:
    q = select(MeasurementRow)
    if station_id is not None:
        q = q.where(MeasurementRow.station_id == station_id)
    if since is not None:
        q = q.where(MeasurementRow.created_at >= since)
    rows = services.db.scalars(q.order_by(MeasurementRow.created_at.desc()).limit(limit))
    return [{**r.result, "created_at": r.created_at.isoformat()} for r in rows]


def decode_mask(b64: str, shape: tuple[int, int]) -> np.ndarray:
    """A base64 PNG (8- or 16-bit, non-zero = inside) → ``(H, W)`` bool; 422 when unusable."""
    try:
        raw = base64.b64decode(b64, validate=True)
    except ValueError:
        raise ApiError(422, "invalid_request", "mask_png_base64 is not valid base64") from None
    img = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED) if raw else None
    if img is None:
        raise ApiError(422, "invalid_request", "mask_png_base64 is not a PNG image")
    if img.ndim == 3:
        img = img.max(axis=2)
    if img.shape != tuple(shape):
        raise ApiError(422, "invalid_request",
                       f"mask_png_base64 is {img.shape[1]}x{img.shape[0]} but the frame is "
                       f"{shape[1]}x{shape[0]}")
    return img > 0


def refinement(services: Services, *, frame: Frame, calibration: Calibration, kind: str,
               init: dict | None, mask: np.ndarray | None, roi, method: str,
               refine_projector_f: bool = False) -> dict:
    """Refine one primitive in a frame; the ``slcapture refine --json`` object plus ids."""
    _check_camera(frame, calibration)
    with services.compute.slot():
        return _refinement(services, frame, calibration, kind, init, mask, roi, method,
                           refine_projector_f)


def _refinement(services, frame, calibration, kind, init, mask, roi, method,
                refine_projector_f=False) -> dict:
    if frame.ir is None:
        raise ApiError(422, "no_ir", "the frame has no IR image; refinement needs IR")
    background = None
    if init is not None:
        try:
            initial = primitive_from_json(init, kind)
        except ValueError as exc:
            raise ApiError(422, "invalid_request", f"init: {exc}") from None
        if initial.kind != "plane" and frame.depth is not None:
            # the CLI's rule (slcapture refine), so that both give the same result
            background = detect_background_plane(_depth_m(frame), frame.camera, calibration,
                                                 initial)
    else:
        try:
            det = detect_primitive(kind, _depth_m(frame), frame.camera, mask, roi=_roi(roi))
        except BoxRefused as exc:
            raise ApiError(422, exc.reason, f"the box is not measured: {exc}") from None
        except DetectionError as exc:
            raise ApiError(422, "nothing_detected",
                           f"no {kind} found in the depth image: {exc}; give 'init' or a "
                           "'roi'") from None
        initial = det.primitive
        if initial.kind != "plane":
            background = det.extra.get("background_plane", det.extra.get("floor_plane"))
    try:
        result = refine(frame.ir, calibration, initial, mask=mask, method=method,
                        background=background, refine_projector_f=refine_projector_f)
    except RefineError as exc:
        raise ApiError(422, "refinement_failed", str(exc)) from None
    r_id = new_id("ref")
    out = _finite(jsonable({**result.to_json(), "id": r_id,
                            "overlay_url": f"/v1/overlays/{r_id}.png"}))
    _write_overlay(services, r_id, frame, result.initial, result.refined, mask)
    with services.db.session() as s:
        s.add(RefinementRow(id=r_id, result=out))
    return out
