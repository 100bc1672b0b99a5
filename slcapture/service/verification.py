"""Verification of a station against a reference box (``core.verify``): N measurements of a
box of known dimensions, stored per station.

``POST /v1/stations/{id}/verify`` measures the reference box in the frames of a stored
recording, or in ``count`` frames captured now from the station's device (kept as a
recording, source ``capture``), each as ``POST /v1/dimensioning`` measures a box (the
station's tare checked, refusals counted), and stores the figures; ``GET
/v1/stations/{id}/verifications`` lists them, newest first.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from sqlalchemy import select

from core.formats import jsonable
from core.verify import verify_reference
from slcapture import __version__
from slcapture.service import workflows
from slcapture.service.db import StationRow, VerificationRow, new_id, utcnow
from slcapture.service.errors import ApiError
from slcapture.service.listing import page

if TYPE_CHECKING:
    from slcapture.service.app import Services

__all__ = ["list_verifications", "verify_job", "verify_station"]


def verify_station(services: Services, station_id: str, *, reference_m, recording_id,
                   frames: list[int] | None, count: int, calibration_id: str | None,
                   force: bool, key_id: str | None) -> dict:
    """Measure the reference box and store the verification (see the module docstring)."""
    station = services.db.get(StationRow, station_id)
    if station is None:
        raise ApiError(404, "not_found",
                       f"no station {station_id!r} (create it with PUT /v1/stations/{{id}})")
    device_id = None
    if recording_id is None:
        if station.device_id is None:
            raise ApiError(422, "invalid_request",
                           "give recording_id, or bind the station to a device with PUT "
                           "/v1/stations/{id} {\"device_id\": …}",
                           [{"field": "recording_id", "problem": "no frame source"}])
        device_id = station.device_id
        handle = services.devices.get(device_id)
        recording_id = workflows.capture_recording(services, handle, count)["id"]
        frames = list(range(count))
    rec = services.caches.recording(recording_id)
    if frames is None:
        frames = list(range(len(rec)))
    bad = [i for i in frames if not 0 <= i < len(rec)]
    if bad:
        raise ApiError(422, "invalid_request",
                       f"frames {bad} are not in the recording's 0-{len(rec) - 1}",
                       [{"field": "frames", "problem": "outside the recording"}])
    if calibration_id is None and device_id is not None:
        calibration_id = workflows.active_calibration_id(services, device_id)
    if calibration_id is None:
        raise ApiError(422, "no_calibration",
                       "no calibration: give calibration_id, or activate one for the "
                       "station's device")
    calibration = services.caches.calibration(calibration_id)
    forced = workflows.calibration_for_frames(services, calibration_id, calibration,
                                              recording_id, None, force)
    params = {"station_id": station_id, "reference_m": list(reference_m),
              "recording_id": recording_id, "frames": frames, "device_id": device_id,
              "calibration_id": calibration_id, "calibration_forced": forced,
              "key_id": key_id}
    if services.jobs.remote:
        from slcapture.service.measure import run_job

        return run_job(services, "verify", params)
    return _verify(services, params)


def verify_job(services: Services, ctx) -> dict:
    """The ``verify`` job (a broker worker), progress frame by frame. Its verification's id
    comes from the job's, so a job delivered again after it stored the verification answers
    with the stored one."""
    v_id = "ver_" + ctx.job_id.split("_", 1)[1]
    return services.db.stored_once(VerificationRow, v_id,
                                   lambda: _verify(services, ctx.params, v_id, ctx.progress))


def _verify(services: Services, p: dict, v_id: str | None = None, progress=None) -> dict:
    """Measure the reference box in each frame and store the verification (``p`` as
    ``verify_station`` makes it)."""
    station = services.db.get(StationRow, p["station_id"])
    if station is None:  # deleted meanwhile
        raise ApiError(404, "not_found", f"no station {p['station_id']!r}")
    recording_id, frames, calibration_id = p["recording_id"], p["frames"], p["calibration_id"]
    calibration = services.caches.calibration(calibration_id)
    cal_ref = (calibration_id,
               str(services.data.calibration(calibration_id) / "calibration.json"))
    sizes, refusals = [], []
    for n, i in enumerate(frames):
        if progress is not None:
            progress(n / len(frames), f"measuring frame {n + 1} of {len(frames)}")
        frame = services.caches.frame(recording_id, i)
        if frame.camera.shape != calibration.camera.shape:
            raise ApiError(422, "calibration_mismatch",
                           "the frames' camera is not the calibration's (image size)")
        got = services.compute.measure_box(frame, calibration, cal_ref, station.roi,
                                           (recording_id, i), tare_floor=station.floor)
        if "refused" in got:
            refusals.append({"frame": i, **got["refused"]})
        else:
            sizes.append(got["refined"]["size_m"])
    try:
        figures = verify_reference(sizes, p["reference_m"], refused=len(refusals))
    except ValueError as exc:
        raise ApiError(422, "invalid_request", str(exc)) from None
    v_id = v_id or new_id("ver")
    now = utcnow()
    out = jsonable(figures.to_json() | {
        "id": v_id, "station_id": station.id, "refusals": refusals,
        "provenance": {"recording_id": recording_id, "frames": frames,
                       "device_id": p["device_id"], "calibration_id": calibration_id,
                       "calibration_forced": p["calibration_forced"], "key_id": p["key_id"],
                       "software_version": __version__},
        "created_at": now.isoformat()})
    with services.db.session() as s:
        s.add(VerificationRow(id=v_id, station_id=station.id, division_m=figures.division_m,
                              result=out, created_at=now))
    return out


def list_verifications(services: Services, station_id: str, limit: int,
                       cursor: str | None) -> dict:
    q = select(VerificationRow).where(VerificationRow.station_id == station_id)
    return page(services.db, q, VerificationRow, limit=limit, cursor=cursor,
                to_json=lambda r: r.result)
