"""What the routes do, wired from ``core`` and ``drivers``: no maths here, only orchestration.

Each function takes the ``Services`` of the running app plus validated
request values, and returns JSON-ready dicts (or raises ``ApiError``).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

from sqlalchemy import select

from core.formats import FormatError, jsonable
from drivers.storage import (
    RecordingWriter,
    load_calibration,
    load_recording,
    read_json,
    save_calibration,
)
from slcapture.service.db import (
    CalibrationRow,
    DeviceCalibrationRow,
    JobRow,
    RecordingRow,
    new_id,
    utcnow,
)
from slcapture.service.errors import ApiError
from slcapture.service.files import check_id, find_member_dir, safe_extract_zip, spool_upload
from slcapture.service.jobs import JobKind
from slcapture.service.listing import page

if TYPE_CHECKING:
    from slcapture.service.app import Services
    from slcapture.service.devices import DeviceHandle

__all__ = [
    "activate_calibration",
    "active_calibration_id",
    "calibration_info",
    "calibration_json",
    "capture_recording",
    "job_kinds",
    "list_calibrations",
    "list_jobs",
    "list_recordings",
    "recording_info",
    "recording_json",
    "store_calibration",
    "store_uploaded_calibration",
    "store_uploaded_recording",
    "strip_paths",
]


def job_kinds(services: Services) -> dict[str, JobKind]:
    """The kinds of job this service runs."""

    def solve(ctx):
        from slcapture.service import sessions

        return sessions.solve_job(services, ctx)

    def dimension(ctx):
        from slcapture.service import measure

        return measure.dimension_job(services, ctx)

    limit_s = services.settings.job_time_limit_s
    # a measurement is stored once under its key, so running it again is safe
    return {"calibration_solve": JobKind(solve, resumable=True, time_limit_s=limit_s),
            "dimension": JobKind(dimension, resumable=True,
                                 time_limit_s=min(limit_s, services.settings.job_wait_s))}


# -- uploads ------------------------------------------------------------------------------


@contextmanager
def _names_inside(root: Path):
    """``FormatError`` messages name files relative to ``root`` (the unpacked upload): the
    client learns which member is broken, never where the server keeps it."""
    try:
        yield
    except FormatError as exc:
        raise FormatError(strip_paths(str(exc), root), source=Path(exc.source).name,
                          field=exc.field) from None


def strip_paths(message: str, root: Path) -> str:
    """``message`` with the directory ``root`` (and anything inside it) named relative to it."""
    prefix = str(root)
    return message.replace(prefix + os.sep, "").replace(prefix, ".")


def _unpack_upload(services: Services, stream: BinaryIO, marker: str) -> tuple[Path, Path]:
    """Spool and unpack an uploaded zip into a fresh temporary directory; (tmp, content dir)."""
    s = services.settings
    tmp = services.data.tmpdir()
    try:
        zip_path = tmp / "upload.zip"
        spool_upload(stream, zip_path, s.max_upload_bytes)
        out = tmp / "unpacked"
        out.mkdir()
        safe_extract_zip(zip_path, out, max_uncompressed=s.max_uncompressed_bytes,
                         max_members=s.max_zip_members)
        zip_path.unlink()
        return tmp, find_member_dir(out, marker)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def store_uploaded_recording(services: Services, stream: BinaryIO) -> dict:
    """Validate an uploaded recording completely (every frame decodes) and store it."""
    tmp, content = _unpack_upload(services, stream, "recording.json")
    try:
        with _names_inside(tmp / "unpacked"):
            rec = load_recording(content)
            if len(rec) == 0:
                raise ApiError(422, "bad_upload", "the recording has no frames")
            for i in range(len(rec)):  # FormatError (→ 422) names the broken member
                rec.load_ir(i)
                rec.load_depth(i)
        rec_id = new_id("rec")
        services.data.publish("recordings", check_id(rec_id, "recording"), content)
        with services.db.session() as db:
            db.add(RecordingRow(id=rec_id, frames=len(rec), source="upload"))
        return {"id": rec_id, "frames": len(rec)}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def store_uploaded_calibration(services: Services, stream: BinaryIO) -> dict:
    """Validate an uploaded calibration (JSON and pattern load) and store it."""
    tmp, content = _unpack_upload(services, stream, "calibration.json")
    try:
        with _names_inside(tmp / "unpacked"):
            cal = load_calibration(content / "calibration.json")
        cal_id = new_id("cal")
        services.data.publish("calibrations", check_id(cal_id, "calibration"), content)
        with services.db.session() as db:
            db.add(CalibrationRow(id=cal_id, source="upload"))
        return {"id": cal_id, "quality": jsonable(cal.quality)}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def store_calibration(services: Services, cal, source: str,
                      session_id: str | None = None) -> str:
    """Write ``cal`` (a ``core.sensor.Calibration``) under a new id — into a temporary
    directory first, then renamed into place — and record it (``source``: session,
    simulator). Returns the id."""
    cal_id = new_id("cal")
    tmp = services.data.tmpdir()
    try:
        save_calibration(cal, tmp / "cal")
        services.data.publish("calibrations", check_id(cal_id, "calibration"), tmp / "cal")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    with services.db.session() as db:
        db.add(CalibrationRow(id=cal_id, source=source, session_id=session_id))
    return cal_id


# -- lookups ------------------------------------------------------------------------------


def recording_json(services: Services, rec_id: str) -> dict:
    rec = services.caches.recording(rec_id)
    row = services.db.get(RecordingRow, rec_id)
    data = read_json(rec.path / "recording.json")
    return {"id": rec_id, "frames": len(rec), "source": row.source, "device_id": row.device_id,
            "created_at": row.created_at.isoformat(), "recording": data}


def calibration_json(services: Services, cal_id: str) -> dict:
    cal = services.caches.calibration(cal_id)
    row = services.db.get(CalibrationRow, cal_id)
    data = read_json(services.data.calibration(cal_id) / "calibration.json")
    data.setdefault("quality", jsonable(cal.quality))
    # the file's JSON as it is, with the service's own fields beside it
    return {**data, "id": cal_id, "source": row.source, "session_id": row.session_id,
            "created_at": row.created_at.isoformat()}


# -- devices ------------------------------------------------------------------------------


def active_calibration_id(services: Services, device_id: str) -> str | None:
    row = services.db.get(DeviceCalibrationRow, device_id)
    return None if row is None else row.calibration_id


def activate_calibration(services: Services, device_id: str, cal_id: str) -> None:
    services.caches.calibration(cal_id)  # 404 unless it exists and loads
    with services.db.session() as db:
        row = db.get(DeviceCalibrationRow, device_id)
        if row is None:
            db.add(DeviceCalibrationRow(device_id=device_id, calibration_id=cal_id))
        else:
            row.calibration_id, row.activated_at = cal_id, utcnow()


def register_simulator_calibrations(services: Services) -> list[str]:
    """For each simulated device without an active calibration: store the simulator's true
    calibration (source ``simulator``) and activate it. Returns the device ids it served."""
    from drivers.sim.camera import SimCamera

    done = []
    for dev_id in services.devices.ids():
        handle = services.devices.get(dev_id)
        if not isinstance(handle.camera, SimCamera):
            continue
        if active_calibration_id(services, dev_id) is not None:
            continue
        cal_id = store_calibration(services, handle.camera.simulator.true_calibration(),
                                   "simulator")
        activate_calibration(services, dev_id, cal_id)
        done.append(dev_id)
    return done


def capture_recording(services: Services, handle: DeviceHandle, n_frames: int) -> dict:
    """Record ``n_frames`` frames newer than this call from the device's grabber."""
    camera, grabber = handle.require()
    rec_id = new_id("rec")
    tmp = services.data.tmpdir()
    try:
        info = camera.info
        device = {"vendor": info.vendor, "model": info.model, "serial": info.serial,
                  "uri": handle.uri}
        with RecordingWriter(tmp / "rec", device=device) as writer:
            last_ns = time.monotonic_ns()
            for _ in range(n_frames):
                frame = grabber.wait_frame(newer_than_ns=last_ns,
                                           timeout_s=services.settings.frame_timeout_s)
                writer.add(frame)
                last_ns = frame.host_monotonic_ns
        services.data.publish("recordings", check_id(rec_id, "recording"), tmp / "rec")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    with services.db.session() as db:
        db.add(RecordingRow(id=rec_id, frames=n_frames, source="capture", device_id=handle.id))
    return {"id": rec_id, "frames": n_frames}


def dumps(value) -> str:
    return json.dumps(jsonable(value), sort_keys=True)


# -- lists --------------------------------------------------------------------------------


def calibration_info(row: CalibrationRow) -> dict:
    return {"id": row.id, "source": row.source, "session_id": row.session_id,
            "created_at": row.created_at}


def recording_info(row: RecordingRow) -> dict:
    return {"id": row.id, "frames": row.frames, "source": row.source,
            "device_id": row.device_id, "created_at": row.created_at}


def list_calibrations(services: Services, source: str | None, limit: int,
                      cursor: str | None) -> dict:
    q = select(CalibrationRow)
    if source is not None:
        q = q.where(CalibrationRow.source == source)
    return page(services.db, q, CalibrationRow, limit=limit, cursor=cursor,
                to_json=calibration_info)


def list_recordings(services: Services, source: str | None, device_id: str | None,
                    limit: int, cursor: str | None) -> dict:
    q = select(RecordingRow)
    if source is not None:
        q = q.where(RecordingRow.source == source)
    if device_id is not None:
        q = q.where(RecordingRow.device_id == device_id)
    return page(services.db, q, RecordingRow, limit=limit, cursor=cursor,
                to_json=recording_info)


def list_jobs(services: Services, state: str | None, kind: str | None, limit: int,
              cursor: str | None, to_json) -> dict:
    q = select(JobRow)
    if state is not None:
        q = q.where(JobRow.state == state)
    if kind is not None:
        q = q.where(JobRow.kind == kind)
    return page(services.db, q, JobRow, limit=limit, cursor=cursor, to_json=to_json)
