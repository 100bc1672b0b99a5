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
from datetime import timedelta
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

from sqlalchemy import select

from core.formats import FormatError, jsonable
from core.trust import calibration_problem
from drivers.storage import (
    RecordingWriter,
    load_calibration,
    load_recording,
    read_json,
    save_calibration,
)
from slcapture.service.db import (
    CalibrationActivationRow,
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
    "activation_json",
    "active_calibration_id",
    "calibration_for_frames",
    "calibration_info",
    "calibration_json",
    "capture_recording",
    "device_identity",
    "job_kinds",
    "keep_measurement_frame",
    "list_activations",
    "list_calibrations",
    "list_jobs",
    "list_recordings",
    "prune_measurement_frames",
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

    def refine(ctx):
        from slcapture.service import measure

        return measure.refine_job(services, ctx)

    def tare(ctx):
        from slcapture.service import measure

        return measure.tare_job(services, ctx)

    def verify(ctx):
        from slcapture.service import verification

        return verification.verify_job(services, ctx)

    limit_s = services.settings.job_time_limit_s
    # a request waits for these (``measure.run_job``): not longer than its wait
    waited_s = min(limit_s, services.settings.job_wait_s)
    # each is safe to run again: a measurement is stored once under its key, a refinement
    # and a verification under an id made from their job's, a tare overwrites the same floor
    return {"calibration_solve": JobKind(solve, resumable=True, time_limit_s=limit_s),
            "dimension": JobKind(dimension, resumable=True, time_limit_s=waited_s),
            "refine": JobKind(refine, resumable=True, time_limit_s=waited_s),
            "tare": JobKind(tare, resumable=True, time_limit_s=waited_s),
            "verify": JobKind(verify, resumable=True, time_limit_s=waited_s)}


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


def device_identity(services: Services, device_id: str) -> tuple[dict, object | None]:
    """``({"vendor", "model", "serial"}, camera model)`` of a configured device (empty and None
    when it is not open)."""
    handle = services.devices.get(device_id)
    if handle.camera is None:
        return {}, None
    info = handle.camera.info
    return ({"vendor": info.vendor, "model": info.model, "serial": info.serial},
            handle.camera.camera_model)


def _activations(services: Services, device_id: str):
    """The device's activations, newest first: by its serial (any device id it had), or by
    its id when it reports no serial."""
    serial = device_identity(services, device_id)[0].get("serial", "")
    q = select(CalibrationActivationRow)
    if serial:
        q = q.where(CalibrationActivationRow.device_serial == serial)
    else:
        q = q.where(CalibrationActivationRow.device_serial == "",
                    CalibrationActivationRow.device_id == device_id)
    return q


def active_calibration_id(services: Services, device_id: str) -> str | None:
    """The newest activation of the device's serial; a database from before activations were
    keyed by serial falls back to its row keyed by the device id, unless that calibration
    belongs to another serial."""
    rows = services.db.scalars(_activations(services, device_id).order_by(
        CalibrationActivationRow.created_at.desc(), CalibrationActivationRow.id.desc()).limit(1))
    if rows:
        return rows[0].calibration_id
    row = services.db.get(DeviceCalibrationRow, device_id)
    if row is None:
        return None
    try:
        cal = services.caches.calibration(row.calibration_id)
    except ApiError:
        return None
    device = device_identity(services, device_id)[0]
    if calibration_problem(cal.device, None, device, None) is not None:
        return None  # the legacy row was keyed by position: another camera's calibration
    return row.calibration_id


def activate_calibration(services: Services, device_id: str, cal_id: str,
                         force: bool = False) -> str | None:
    """Activate a stored calibration on the device; 409 ``calibration_other_device`` when it
    belongs to another camera (``core.trust.calibration_problem``) unless ``force``. Returns
    the problem that was forced (None: none)."""
    cal = services.caches.calibration(cal_id)  # 404 unless it exists and loads
    device, camera = device_identity(services, device_id)
    if camera is not None and camera.shape != cal.camera.shape:
        raise ApiError(422, "calibration_mismatch",
                       f"the device's camera is {camera.width}x{camera.height} but the "
                       f"calibration's is {cal.camera.width}x{cal.camera.height}")
    problem = calibration_problem(cal.device, cal.camera, device, camera)
    if problem is not None and not force:
        raise ApiError(409, "calibration_other_device",
                       f"calibration {cal_id} is not device {device_id}'s: {problem}; send "
                       "\"force\": true to activate it anyway")
    with services.db.session() as db:
        db.add(CalibrationActivationRow(id=new_id("act"), device_serial=device.get("serial", ""),
                                        device_id=device_id, calibration_id=cal_id,
                                        forced=problem, created_at=utcnow()))
    return problem


def calibration_for_frames(services: Services, cal_id: str, calibration,
                           recording_id: str | None, device_id: str | None,
                           force: bool) -> str | None:
    """Whether the calibration belongs to the camera of the frames (a stored recording's
    device and camera, or the capturing device's): 409 ``calibration_other_device`` unless
    ``force``; the problem that was forced (None: none)."""
    if recording_id is not None:
        rec = services.caches.recording(recording_id)
        device, camera = rec.device, rec.camera
    elif device_id is not None:
        device, camera = device_identity(services, device_id)
    else:
        return None
    if camera is not None and camera.shape != calibration.camera.shape:
        return None  # no calibration of this camera at all: 422 calibration_mismatch later
    problem = calibration_problem(calibration.device, calibration.camera, device, camera)
    if problem is not None and not force:
        raise ApiError(409, "calibration_other_device",
                       f"calibration {cal_id} is not this camera's: {problem}; send "
                       "\"force\": true to use it anyway")
    return problem


def activation_json(row: CalibrationActivationRow) -> dict:
    return {"id": row.id, "device_id": row.device_id, "device_serial": row.device_serial,
            "calibration_id": row.calibration_id, "forced": row.forced,
            "activated_at": row.created_at}


def list_activations(services: Services, device_id: str, limit: int,
                     cursor: str | None) -> dict:
    """The device's calibration activations (its serial's), newest first."""
    return page(services.db, _activations(services, device_id), CalibrationActivationRow,
                limit=limit, cursor=cursor, to_json=activation_json)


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
        # the true calibration holds the unit's serial, which the open device reports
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


def keep_measurement_frame(services: Services, frame, device_id: str | None,
                           device: dict | None = None) -> str | None:
    """Keep a capture-now frame a measurement was made on as a recording (source
    ``measurement``; its device block the device's vendor, model and serial — ``device``, or
    looked up by ``device_id`` in this process) and prune those older than
    ``Settings.measurement_frames_days``; the recording's id (None: not kept)."""
    days = services.settings.measurement_frames_days
    if days is not None and days <= 0:
        return None
    rec_id = new_id("rec")
    if device is None:
        device = device_identity(services, device_id)[0] if device_id is not None else {}
    tmp = services.data.tmpdir()
    try:
        with RecordingWriter(tmp / "rec", device=device | {"device_id": device_id}) as writer:
            writer.add(frame)
        services.data.publish("recordings", check_id(rec_id, "recording"), tmp / "rec")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    with services.db.session() as db:
        db.add(RecordingRow(id=rec_id, frames=1, source="measurement", device_id=device_id))
    if days is not None:
        prune_measurement_frames(services, days)
    return rec_id


def prune_measurement_frames(services: Services, days: float) -> int:
    """Delete the kept measurement frames older than ``days``; how many."""
    cutoff = utcnow() - timedelta(days=days)
    old = services.db.scalars(select(RecordingRow).where(
        RecordingRow.source == "measurement", RecordingRow.created_at < cutoff))
    for row in old:
        services.data.delete("recordings", check_id(row.id, "recording"))
        with services.db.session() as db:
            gone = db.get(RecordingRow, row.id)
            if gone is not None:
                db.delete(gone)
    return len(old)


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
