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
from core.feedback import plane_figures
from core.formats import jsonable
from core.mesh import frame_primitive_mesh
from core.overlay import BLUE, GREEN, draw_overlay
from core.primitives import primitive_from_json
from core.refine import RefineError, refine
from core.trust import (
    FLOOR_MOVED_DEG,
    FLOOR_MOVED_M,
    cost_reference,
    first_refusal,
    refusal_from_detection,
    result_checks,
)
from drivers.base import Frame
from drivers.export import write_mesh
from drivers.storage import png_size
from slcapture import __version__
from slcapture.service import workflows
from slcapture.service.db import (
    AttemptRow,
    MeasurementRow,
    RefinementRow,
    StationRow,
    new_id,
    utcnow,
)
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
    "SIGMA_SHARE",
    "decode_mask",
    "dimension",
    "dimension_job",
    "fingerprint",
    "get_measurement",
    "list_attempts",
    "list_measurements",
    "measure_and_store",
    "refine_job",
    "refinement",
    "run_job",
    "station_key",
    "tare",
    "tare_job",
]


#: a station refuses a box whose σ of a dimension exceeds this share of its division
#: (``StationRow.sigma_share`` replaces it), the division 5 mm when the station sets none
SIGMA_SHARE = 0.5
DEFAULT_DIVISION_M = 0.005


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


def sigma_limit_m(station: StationRow | None) -> float | None:
    """The largest σ of a dimension a station accepts: its ``sigma_share`` (default
    ``SIGMA_SHARE``) of its division (default ``DEFAULT_DIVISION_M``); None without a
    station."""
    if station is None:
        return None
    share = SIGMA_SHARE if station.sigma_share is None else station.sigma_share
    division = DEFAULT_DIVISION_M if station.division_m is None else station.division_m
    return share * division


def _check_sigma(station: StationRow | None, sigma_m) -> str | None:
    """Why the box is refused ``uncertainty_too_high`` (a dimension's σ above the station's
    limit, or unknown at a station), or None."""
    limit = sigma_limit_m(station)
    if limit is None:
        return None
    if sigma_m is None:
        return "its uncertainty could not be evaluated"
    worst = max(sigma_m)
    if not worst <= limit:
        names = ("length", "width", "height")
        k = int(np.argmax(sigma_m))
        return (f"the σ of its {names[k]} is {1000 * worst:.2f} mm, above the station's limit "
                f"of {1000 * limit:.2f} mm (sigma_share × division_m); measure with more "
                "frames (\"frames\": N), nearer, or raise the station's sigma_share")
    return None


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


def _log_attempt(services: Services, station_id, got: dict, provenance: dict) -> str:
    """Store a refused attempt (never a measurement) and its overlay; its id."""
    a_id = new_id("att")
    refused = got["refused"]
    details = {"checks": got.get("checks", []), **provenance}
    for key in ("initial", "refined", "floor", "cost_initial", "cost_final", "stop_reason"):
        if key in got:
            details[key] = got[key]
    if got.get("overlay_png") is not None:
        services.data.put_overlay(a_id, got["overlay_png"])
        details["overlay_url"] = f"/v1/overlays/{a_id}.png"
    with services.db.session() as s:
        s.add(AttemptRow(id=a_id, station_id=station_id, code=refused["code"],
                         message=refused["message"], details=_finite(jsonable(details)),
                         created_at=utcnow()))
    return a_id


def _provenance(services: Services, frame: Frame, body: dict, station_id, device_id,
                calibration_id: str, calibration_forced, key_id, got: dict,
                device: dict | None = None) -> dict:
    """Where a measurement (or refused attempt) comes from: the camera (id, vendor, model,
    serial), the calibration, the recording and frame(s) (a capture-now frame is kept as a
    recording), the key that asked, the software version, σ (when the refinement gives one)
    and the checks' verdicts."""
    recording_id, frames = body.get("recording_id"), [int(body.get("frame") or 0)]
    if recording_id is not None:
        device = dict(services.caches.recording(recording_id).device)
    elif device_id is not None:
        # a worker has no devices: the capturing process sent the device's identity along
        if device is None:
            device = workflows.device_identity(services, device_id)[0]
        recording_id = workflows.keep_measurement_frame(services, frame, device_id, device)
        frames = [0]
        if recording_id is None:
            frames = []
    else:
        device = {}
    out = {"device": {"id": device_id, **{k: str(device.get(k, "")) for k in
                                          ("vendor", "model", "serial")}},
           "calibration_id": calibration_id, "calibration_forced": calibration_forced,
           "recording_id": recording_id, "frames": frames, "station_id": station_id,
           "key_id": key_id, "software_version": __version__,
           "roi": body.get("roi"), "checks": got.get("checks", [])}
    if got.get("sigma") is not None:
        out["sigma"] = got["sigma"]
    return out


def dimension(services: Services, *, frame_source, calibration: Calibration,
              calibration_id: str, station_id, roi, idempotency_key: str | None, body: dict,
              cache_key=None, device_id: str | None = None, key_id: str | None = None,
              calibration_forced: str | None = None, frame_ref: dict | None = None) -> dict:
    """Measure the box on the floor in a frame; ``frame_source()`` gives the frame, or a list
    of frames of one scene (lazily, so that a retried request with a known Idempotency-Key
    captures nothing): the box is detected in the first and refined against all.

    ``cache_key`` (hashable) names an immutable frame (a recorded one): its box
    detection is then cached, and only the refinement runs per request. A measurement
    that fails a check (``core.trust``) is refused: 422 with the check's code, the attempt
    logged (``GET /v1/attempts``), nothing stored as a measurement.

    On a broker queue (``services.jobs.remote``) the measurement is a ``dimension`` job run
    by a worker (which stores it); this request waits for it. ``frame_ref``
    (``{"recording_id", "frame"}``: the first of the frames) lets the worker load recorded
    frames itself; any other frames are staged in the data store for it."""
    fp = fingerprint(body)
    if idempotency_key is not None:
        idempotency_key = station_key(station_id, idempotency_key)
        previous = _stored(services, idempotency_key, fp)
        if previous is not None:
            return previous
    started = time.perf_counter()
    frames = frame_source()
    frames = list(frames) if isinstance(frames, list | tuple) else [frames]
    frame = frames[0]
    for f in frames:
        _check_camera(f, calibration)
        if f.ir is None:
            raise ApiError(422, "no_ir",
                           "the frame has no IR image; refinement needs IR (emitter on)")
    _depth_m(frame)  # 422 without depth
    params = {"calibration_id": calibration_id, "station_id": station_id,
              "roi": None if roi is None else list(_roi(roi, frame)),
              "idempotency_key": idempotency_key, "fingerprint": fp, "device_id": device_id,
              "refine_projector_f": bool(body.get("refine_projector_f")),
              "key_id": key_id, "calibration_forced": calibration_forced,
              # the capturing device's vendor, model and serial (a worker has no devices)
              "device": (None if device_id is None
                         else workflows.device_identity(services, device_id)[0]),
              "source": {"recording_id": body.get("recording_id"), "frame": body.get("frame"),
                         "roi": body.get("roi")}}
    if not services.jobs.remote:
        return measure_and_store(services, frames, calibration, params, cache_key, started)
    staged = []
    if frame_ref is None:
        staged = [services.data.stage_frame(f) for f in frames]
        frame_ref = {"staged": staged}
    else:
        frame_ref = {**frame_ref, "n": len(frames)}
    try:
        return run_job(services, "dimension", {**params, "frame": frame_ref})
    finally:
        for name in staged:
            services.data.drop_staged(name)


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
    frames, cache_key = _job_frames(services, p["frame"])
    ctx.progress(0.1, "measuring")
    calibration = services.caches.calibration(p["calibration_id"])
    return measure_and_store(services, frames, calibration, {**p, "idempotency_key": key},
                             cache_key, time.perf_counter())


def measure_and_store(services: Services, frames: list[Frame], calibration: Calibration,
                      params: dict, cache_key, started: float) -> dict:
    """Detect, refine, check and store one measurement of ``frames`` (one scene: detected in
    the first, refined against all; ``params`` as ``dimension`` makes them). A refused one
    is logged as an attempt and raised (422); a measurement whose key is stored already (a
    racing retry) answers with the stored one."""
    calibration_id, station_id = params["calibration_id"], params["station_id"]
    idempotency_key, fp = params["idempotency_key"], params["fingerprint"]
    device_id, key_id = params["device_id"], params.get("key_id")
    calibration_forced = params.get("calibration_forced")
    frame = frames[0]
    station = _station(services, station_id)
    size_range = None
    if station is not None and (station.min_size_m is not None
                                or station.max_size_m is not None):
        size_range = (station.min_size_m, station.max_size_m)
    tare_floor = None if station is None else station.floor
    cal_ref = (calibration_id, str(services.data.calibration(calibration_id) / "calibration.json"))
    got = services.compute.measure_box(frame, calibration, cal_ref, params["roi"], cache_key,
                                       refine_projector_f=params["refine_projector_f"],
                                       size_range_m=size_range, tare_floor=tare_floor,
                                       more=tuple(frames[1:]))
    if "refused" not in got and "refined" in got:
        too_uncertain = _check_sigma(station, got.get("sigma_m"))
        if too_uncertain is not None:
            got["refused"] = {"code": "uncertainty_too_high", "message": too_uncertain}
    provenance = _provenance(services, frame, params.get("source") or {}, station_id,
                             device_id, calibration_id, calibration_forced, key_id, got,
                             params.get("device"))
    if "refused" in got:
        a_id = _log_attempt(services, station_id, got, provenance)
        r = got["refused"]
        raise ApiError(422, r["code"], f"the box is not measured: {r['message']}",
                       {"attempt_id": a_id, "checks": got.get("checks", [])})
    box = primitive_from_json(got["refined"], "cuboid")
    elapsed = time.perf_counter() - started
    m_id = new_id("meas")
    out = {
        "id": m_id,
        "station_id": station_id,
        "size_m": box.size_m.tolist(),
        "sigma_m": got.get("sigma_m"),
        "frames": len(frames),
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
        "checks": got["checks"],
        "provenance": provenance,
    }
    if got.get("sigma") is not None:
        out["sigma"] = got["sigma"]
    out["calibration_id"] = calibration_id
    if calibration_forced is not None:
        out["calibration_forced"] = calibration_forced
    if device_id is not None:
        out["device_id"] = device_id
    if station is not None and station.division_m is not None:
        out["division_m"] = station.division_m
    if "floor_check" in got:
        out["floor_check"] = got["floor_check"]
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


def list_attempts(services: Services, station_id: str | None, limit: int,
                  cursor: str | None = None) -> dict:
    """A page of refused attempts, newest first (``{"items", "next_cursor"}``)."""
    q = select(AttemptRow)
    if station_id is not None:
        q = q.where(AttemptRow.station_id == station_id)
    return page(services.db, q, AttemptRow, limit=limit, cursor=cursor,
                to_json=lambda r: {"id": r.id, "station_id": r.station_id, "code": r.code,
                                   "message": r.message, **r.details,
                                   "created_at": r.created_at})


def tare(services: Services, station_id: str, frame: Frame, roi,
         frame_ref: dict | None = None) -> dict:
    """Store the plane of the empty floor in ``frame`` for ``station_id``. On a broker queue a
    ``tare`` job on a worker does it (``frame_ref`` ``{"recording_id", "frame"}`` names a
    recorded frame; otherwise the frame is staged in the data store for the worker)."""
    _depth_m(frame)  # 422 no_depth here, before anything is queued
    roi = None if roi is None else list(_roi(roi, frame))
    if not services.jobs.remote:
        with services.compute.slot():
            return _tare(services, station_id, frame, roi)
    staged = None
    if frame_ref is None:
        staged = services.data.stage_frame(frame)
        frame_ref = {"staged": [staged]}
    try:
        return run_job(services, "tare", {"station_id": station_id, "roi": roi,
                                          "frame": frame_ref})
    finally:
        if staged is not None:
            services.data.drop_staged(staged)


def _job_frames(services: Services, ref: dict) -> tuple[list[Frame], tuple | None]:
    """The frames a job's ``frame`` parameter names: staged ones (``{"staged": [ids]}``) or
    a recording's ``n`` frames from ``frame`` on; and the detection cache key (recorded
    frames only)."""
    if "staged" in ref:
        staged = ref["staged"] if isinstance(ref["staged"], list) else [ref["staged"]]
        return [services.data.load_staged(name) for name in staged], None
    frames = [services.caches.frame(ref["recording_id"], int(ref.get("frame") or 0) + k)
              for k in range(int(ref.get("n", 1)))]
    return frames, (ref["recording_id"], int(ref.get("frame") or 0))


def tare_job(services: Services, ctx) -> dict:
    """The ``tare`` job (a broker worker): detect the floor and store it for the station. Run
    twice (a message delivered again) it stores the same floor again: idempotent."""
    p = ctx.params
    frames, _ = _job_frames(services, p["frame"])
    ctx.progress(0.2, "detecting the floor")
    return _tare(services, p["station_id"], frames[0], p["roi"])


def _tare(services: Services, station_id: str, frame: Frame, roi) -> dict:
    try:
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
               refine_projector_f: bool = False, mesh: bool = False,
               job_params: dict | None = None) -> dict:
    """Refine one primitive in a frame; the ``slcapture refine --json`` object plus ids
    (and with ``mesh`` the URL of the refined primitive's PLY mesh). On a broker queue a
    ``refine`` job on a worker does it from ``job_params`` (``recording_id``, ``frame``,
    ``calibration_id``, ``kind``, ``init``, ``mask_png_base64``, ``roi``, ``method``,
    ``refine_projector_f``, ``mesh``: the request, checked here first)."""
    _check_camera(frame, calibration)
    if services.jobs.remote:
        if job_params is None:
            raise ValueError("a refinement on a broker queue needs its job_params")
        return run_job(services, "refine", job_params)
    with services.compute.slot():
        return _refinement(services, frame, calibration, kind, init, mask, roi, method,
                           refine_projector_f, mesh)


def refine_job(services: Services, ctx) -> dict:
    """The ``refine`` job (a broker worker). Its refinement's id comes from the job's, so a
    job delivered again after it stored its refinement answers with the stored one."""
    p = ctx.params
    r_id = "ref_" + ctx.job_id.split("_", 1)[1]

    def make() -> dict:
        frame = services.caches.frame(p["recording_id"], int(p["frame"]))
        calibration = services.caches.calibration(p["calibration_id"])
        mask = (None if p.get("mask_png_base64") is None
                else decode_mask(p["mask_png_base64"], frame.camera.shape))
        ctx.progress(0.1, "refining")
        return _refinement(services, frame, calibration, p["kind"], p.get("init"), mask,
                           p.get("roi"), p["method"], bool(p.get("refine_projector_f")),
                           bool(p.get("mesh")), r_id=r_id)

    return services.db.stored_once(RefinementRow, r_id, make)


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
                refine_projector_f=False, mesh=False, r_id: str | None = None) -> dict:
    if frame.ir is None:
        raise ApiError(422, "no_ir", "the frame has no IR image; refinement needs IR")
    background = None
    det = None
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
            if kind == "cuboid":  # as `slcapture refine`: no box (or floor) is a refusal
                r = refusal_from_detection(exc)
                raise ApiError(422, r.code, f"the box is not measured: {r.message}") from None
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
    # the checks of `slcapture refine` (core.trust): a refused refinement is a 422
    cost_ref = cost_reference(calibration.quality)[0]
    checks = result_checks(frame.ir, det, mask, result, cost_ref)
    refusal = first_refusal(checks)
    if refusal is not None:
        raise ApiError(422, refusal.code, f"the {kind} is not refined: {refusal.message}",
                       {"checks": [c.to_json() for c in checks]})
    r_id = r_id or new_id("ref")
    urls = {"overlay_url": f"/v1/overlays/{r_id}.png", "checks": [c.to_json() for c in checks]}
    if mesh:
        urls["mesh_url"] = _write_mesh(services, r_id, frame, calibration, result.refined, mask)
    out = _finite(jsonable({**result.to_json(), "id": r_id, **urls}))
    _write_overlay(services, r_id, frame, result.initial, result.refined, mask)
    with services.db.session() as s:
        s.add(RefinementRow(id=r_id, result=out))
    return out
