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
import shutil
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
from core.mesh import frame_primitive_mesh
from core.overlay import BLUE, GREEN, draw_overlay
from core.primitives import Plane, primitive_from_json
from core.refine import RefineError, refine
from drivers.base import Frame
from drivers.export import write_mesh
from drivers.storage import png_size
from slcapture.service.db import MeasurementRow, RefinementRow, StationRow, new_id, utcnow
from slcapture.service.errors import ApiError
from slcapture.service.files import check_id
from slcapture.service.imaging import encode_png8
from slcapture.service.listing import page

if TYPE_CHECKING:
    from core.sensor import Calibration
    from slcapture.service.app import Services

__all__ = [
    "FLOOR_MOVED_DEG",
    "FLOOR_MOVED_M",
    "decode_mask",
    "dimension",
    "dimension_job",
    "fingerprint",
    "get_measurement",
    "list_measurements",
    "measure_and_store",
    "refinement",
    "run_job",
    "station_key",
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


def _roi(roi, frame: Frame):
    """``roi`` ``(x, y, w, h)`` as ints, or None; 422 ``invalid_request`` unless it lies
    inside the frame (the request model already holds x, y ≥ 0 and w, h ≥ 1)."""
    if roi is None:
        return None
    x, y, w, h = (int(v) for v in roi)
    height, width = frame.camera.shape
    if w < 1 or h < 1 or x < 0 or y < 0 or x + w > width or y + h > height:
        raise ApiError(422, "invalid_request",
                       f"roi [{x}, {y}, {w}, {h}] is not inside the {width}x{height} image: "
                       "give [x, y, w, h] with x + w ≤ width and y + h ≤ height",
                       [{"field": "roi", "problem": "not inside the image"}])
    return x, y, w, h


def _write_overlay(services: Services, overlay_id: str, frame: Frame, initial, refined,
                   mask=None) -> str:
    """The IR image with the initial (blue) and refined (green) outlines, as the CLI draws it."""
    canvas = draw_overlay(frame.ir, frame.camera, [(initial, BLUE), (refined, GREEN)], mask)
    services.data.put_overlay(overlay_id, encode_png8(canvas))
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


def station_key(station_id: str | None, idempotency_key: str) -> str:
    """The stored form of an ``Idempotency-Key``: scoped to its station (two stations may use
    the same key), hashed so that any station id and key fit the column."""
    return hashlib.sha256(f"{station_id or ''}\0{idempotency_key}".encode()).hexdigest()


def dimension(services: Services, *, frame_source, calibration: Calibration,
              calibration_id: str, station_id, roi, idempotency_key: str | None, body: dict,
              cache_key=None, device_id: str | None = None, frame_ref: dict | None = None
              ) -> dict:
    """Measure the box on the floor in a frame; ``frame_source()`` gives the frame (lazily,
    so that a retried request with a known Idempotency-Key captures nothing).

    ``cache_key`` (hashable) names an immutable frame (a recorded one): its box
    detection is then cached, and only the refinement runs per request.

    On a broker queue (``services.jobs.remote``) the measurement is a ``dimension`` job run
    by a worker (which stores it); this request waits for it. ``frame_ref``
    (``{"recording_id", "frame"}``) lets the worker load a recorded frame itself; any other
    frame is staged in the data store for it."""
    fp = fingerprint(body)
    if idempotency_key is not None:
        idempotency_key = station_key(station_id, idempotency_key)
        previous = _stored(services, idempotency_key, fp)
        if previous is not None:
            return previous
    started = time.perf_counter()
    frame = frame_source()
    _check_camera(frame, calibration)
    if frame.ir is None:
        raise ApiError(422, "no_ir", "the frame has no IR image; refinement needs IR (emitter on)")
    _depth_m(frame)  # 422 without depth
    params = {"calibration_id": calibration_id, "station_id": station_id,
              "roi": None if roi is None else list(_roi(roi, frame)),
              "idempotency_key": idempotency_key, "fingerprint": fp, "device_id": device_id,
              "refine_projector_f": bool(body.get("refine_projector_f"))}
    if not services.jobs.remote:
        return measure_and_store(services, frame, calibration, params, cache_key, started)
    staged = None
    if frame_ref is None:
        staged = services.data.stage_frame(frame)
        frame_ref = {"staged": staged}
    try:
        return run_job(services, "dimension", {**params, "frame": frame_ref})
    finally:
        if staged is not None:
            services.data.drop_staged(staged)


def run_job(services: Services, kind: str, params: dict) -> dict:
    """Submit a job and wait for it (the request of a broker-queue API replica): its result,
    or the ``ApiError`` it was refused with; 503 ``compute_unavailable`` when it failed
    otherwise, 504 ``job_timeout`` when it did not end within ``job_wait_s``."""
    job = services.jobs.submit(kind, params)
    timeout_s = services.settings.job_wait_s
    try:
        row = services.jobs.wait(job.id, timeout_s)
    except TimeoutError:
        services.jobs.cancel(job.id)
        raise ApiError(504, "job_timeout",
                       f"the {kind} job {job.id} did not finish within {timeout_s:g} s (are "
                       "workers running? see GET /readyz); it was cancelled") from None
    if row.state == "done":
        return row.result
    if row.result and "api_error" in row.result:
        raise ApiError(*row.result["api_error"])
    raise ApiError(503, "compute_unavailable",
                   f"the {kind} job {job.id} {row.state}: {row.error}; try again")


def dimension_job(services: Services, ctx) -> dict:
    """The ``dimension`` job (a broker worker): measure and store once. The measurement is
    keyed by the request's Idempotency-Key or else by the job, so a job delivered again after
    it stored its measurement answers with the stored one and measures nothing."""
    p = ctx.params
    key = p["idempotency_key"] or f"job:{ctx.job_id}"
    previous = _stored(services, key, p["fingerprint"])
    if previous is not None:
        return previous
    ref = p["frame"]
    if "staged" in ref:
        frame, cache_key = services.data.load_staged(ref["staged"]), None
    else:
        frame = services.caches.frame(ref["recording_id"], ref["frame"])
        cache_key = (ref["recording_id"], ref["frame"])
    ctx.progress(0.1, "measuring")
    calibration = services.caches.calibration(p["calibration_id"])
    return measure_and_store(services, frame, calibration, {**p, "idempotency_key": key},
                             cache_key, time.perf_counter())


def measure_and_store(services: Services, frame: Frame, calibration: Calibration, params: dict,
                      cache_key, started: float) -> dict:
    """Detect, refine and store one measurement (``params`` as ``dimension`` makes them);
    a measurement whose key is stored already (a racing retry) answers with the stored one."""
    calibration_id, station_id = params["calibration_id"], params["station_id"]
    idempotency_key, fp = params["idempotency_key"], params["fingerprint"]
    device_id = params["device_id"]
    cal_ref = (calibration_id, str(services.data.calibration(calibration_id) / "calibration.json"))
    got = services.compute.measure_box(frame, calibration, cal_ref, params["roi"], cache_key,
                                       refine_projector_f=params["refine_projector_f"])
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
    out["calibration_id"] = calibration_id
    if device_id is not None:
        out["device_id"] = device_id
    if station is not None and station.division_m is not None:
        out["division_m"] = station.division_m
    if station is not None and station.floor is not None:
        angle, dist = floor_change(Plane(**station.floor), floor_plane)
        out["floor_check"] = {"angle_deg": float(np.rad2deg(angle)), "distance_m": dist,
                              "moved": bool(np.rad2deg(angle) > FLOOR_MOVED_DEG
                                            or abs(dist) > FLOOR_MOVED_M)}
    out = _finite(jsonable(out))
    services.data.put_overlay(m_id, got["overlay_png"])
    row = MeasurementRow(id=m_id, station_id=station_id, idempotency_key=idempotency_key,
                         fingerprint=fp, result=out, created_at=utcnow())
    try:
        with services.db.session() as s:
            s.add(row)
    except IntegrityError:  # a concurrent retry with the same key stored first: answer with it
        services.data.delete_overlay(m_id)
        previous = _stored(services, idempotency_key, fp) if idempotency_key else None
        if previous is None:
            raise
        return previous
    return out


def tare(services: Services, station_id: str, frame: Frame, roi) -> dict:
    """Store the plane of the empty floor in ``frame`` for ``station_id``."""
    try:
        with services.compute.slot():
            det = detect_plane(_depth_m(frame), frame.camera, roi=_roi(roi, frame))
    except DetectionError as exc:
        raise ApiError(422, "no_floor_found", f"no floor plane found: {exc}") from None
    floor = det.primitive
    now = utcnow()
    with services.db.session() as s:
        row = s.get(StationRow, station_id)
        if row is None:
            s.add(StationRow(id=station_id, floor=floor.to_json(), tared_at=now, created_at=now,
                             updated_at=now))
        else:
            row.floor, row.tared_at, row.updated_at = floor.to_json(), now, now
    distance_m, tilt_rad = plane_figures(floor)
    return _finite(jsonable({"station_id": station_id, "floor": floor.to_json(),
                     "support_px": det.support,
                     "rms_m": det.rms_m, "distance_m": distance_m,
                     "tilt_deg": float(np.rad2deg(tilt_rad)), "tared_at": now.isoformat()}))


def _measurement_json(row: MeasurementRow) -> dict:
    return {**row.result, "created_at": row.created_at}


def list_measurements(services: Services, station_id: str | None, since: datetime | None,
                      limit: int, cursor: str | None = None) -> dict:
    """A page of measurements, newest first (``{"items", "next_cursor"}``)."""
    q = select(MeasurementRow)
    if station_id is not None:
        q = q.where(MeasurementRow.station_id == station_id)
    if since is not None:
        q = q.where(MeasurementRow.created_at >= since)
    return page(services.db, q, MeasurementRow, limit=limit, cursor=cursor,
                to_json=_measurement_json)


def get_measurement(services: Services, measurement_id: str,
                    station_id: str | None = None) -> dict:
    """One stored measurement; with ``station_id`` (a key bound to it) only that station's."""
    row = services.db.get(MeasurementRow, check_id(measurement_id, "measurement"))
    if row is None or (station_id is not None and row.station_id != station_id):
        raise ApiError(404, "not_found", f"no measurement {measurement_id!r}")
    return _measurement_json(row)


def decode_mask(b64: str, shape: tuple[int, int]) -> np.ndarray:
    """A base64 PNG (8- or 16-bit, non-zero = inside) → ``(H, W)`` bool; 422 when unusable."""
    try:
        raw = base64.b64decode(b64, validate=True)
    except ValueError:
        raise ApiError(422, "invalid_request", "mask_png_base64 is not valid base64") from None
    size = png_size(raw)
    if size is None:
        raise ApiError(422, "invalid_request", "mask_png_base64 is not a PNG image")
    if size != (shape[1], shape[0]):  # from the header: a decompression bomb is not inflated
        raise ApiError(422, "invalid_request",
                       f"mask_png_base64 is {size[0]}x{size[1]} but the frame is "
                       f"{shape[1]}x{shape[0]}")
    img = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ApiError(422, "invalid_request", "mask_png_base64 is not a PNG image")
    if img.ndim == 3:
        img = img.max(axis=2)
    return img > 0


def refinement(services: Services, *, frame: Frame, calibration: Calibration, kind: str,
               init: dict | None, mask: np.ndarray | None, roi, method: str,
               refine_projector_f: bool = False, mesh: bool = False) -> dict:
    """Refine one primitive in a frame; the ``slcapture refine --json`` object plus ids
    (and with ``mesh`` the URL of the refined primitive's PLY mesh)."""
    _check_camera(frame, calibration)
    with services.compute.slot():
        return _refinement(services, frame, calibration, kind, init, mask, roi, method,
                           refine_projector_f, mesh)


def _write_mesh(services: Services, mesh_id: str, frame: Frame, calibration: Calibration,
                primitive, mask) -> str:
    """The refined primitive as a PLY mesh, as ``slcapture refine --mesh`` writes it."""
    depth_m = None if frame.depth is None else frame.depth_m()
    try:
        mesh = frame_primitive_mesh(primitive, calibration.camera, depth_m=depth_m, mask=mask)
    except ValueError as exc:
        raise ApiError(422, "mesh_failed", f"the refined {primitive.kind} cannot be meshed: "
                                           f"{exc}") from None
    tmp = services.data.scratch()
    try:
        write_mesh(tmp / "mesh.ply", mesh)
        services.data.publish("meshes", services.data.mesh(mesh_id).name, tmp / "mesh.ply")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return f"/v1/meshes/{mesh_id}.ply"


def _refinement(services, frame, calibration, kind, init, mask, roi, method,
                refine_projector_f=False, mesh=False) -> dict:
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
            det = detect_primitive(kind, _depth_m(frame), frame.camera, mask,
                                   roi=_roi(roi, frame))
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
    urls = {"overlay_url": f"/v1/overlays/{r_id}.png"}
    if mesh:
        urls["mesh_url"] = _write_mesh(services, r_id, frame, calibration, result.refined, mask)
    out = _finite(jsonable({**result.to_json(), "id": r_id, **urls}))
    _write_overlay(services, r_id, frame, result.initial, result.refined, mask)
    with services.db.session() as s:
        s.add(RefinementRow(id=r_id, result=out))
    return out
