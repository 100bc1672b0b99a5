"""Calibration capture sessions (the workbench flow): shots with feedback, then a solve job.

A session belongs to one device and optionally names a checkerboard. Each
shot captures one pose of a plane:

- with a checkerboard: a frame with the emitter *off* (the board is found
  with ``core.intrinsics.find_checkerboard`` and its plane from
  ``board_pose``/``board_plane``), then a frame with the emitter *on* (the
  dots) that carries that plane as its ``reference_plane``;
- or a typed-in ``reference_plane`` and one emitter-on frame.

The shot's frames are stored as a small recording in
``sessions/<sid>/<shot id>/``; the answer comes at once with feedback from
``core.feedback`` (board found, distance, tilt, coverage of the range, what
to do next). ``solve`` queues a ``calibration_solve`` job over the shots.
"""

from __future__ import annotations

import math
import shutil
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
from sqlalchemy import func, select

from core.feedback import plane_depth_disagreement, plane_figures, shot_coverage
from core.formats import jsonable
from core.intrinsics import Checkerboard, board_plane, board_pose, find_checkerboard
from core.primitives import Plane, primitive_from_json
from drivers.base import Frame, StreamTimeout
from drivers.storage import RecordingWriter, load_recording
from slcapture.service.db import SessionRow, ShotRow, new_id
from slcapture.service.errors import ApiError
from slcapture.service.files import check_id
from slcapture.service.jobs import JobContext, JobFailed
from slcapture.service.listing import page
from slcapture.service.workflows import store_calibration

if TYPE_CHECKING:
    from slcapture.service.app import Services
    from slcapture.service.devices import DeviceHandle

__all__ = [
    "DEPTH_CHECK_M",
    "DEPTH_CHECK_REL",
    "create_session",
    "delete_shot",
    "get_shot",
    "list_sessions",
    "list_shots",
    "session_json",
    "solve_job",
    "submit_solve",
    "take_shot",
]


#: a board pose whose plane lies farther than max(DEPTH_CHECK_M, DEPTH_CHECK_REL × distance)
#: from the measured depth at its corners (median) is refused: the planar pose ambiguity of a
#: far or oblique board, or a board that moved (the factory depth error is about 1 cm)
DEPTH_CHECK_M = 0.015
DEPTH_CHECK_REL = 0.008


def _session(services: Services, sid: str) -> SessionRow:
    row = services.db.get(SessionRow, check_id(sid, "calibration session"))
    if row is None:
        raise ApiError(404, "not_found", f"no calibration session {sid!r}")
    return row


def _shots(services: Services, sid: str) -> list[ShotRow]:
    return services.db.scalars(
        select(ShotRow).where(ShotRow.session_id == sid).order_by(ShotRow.created_at))


def _coverage(shots: list[ShotRow]) -> dict:
    d = [s.feedback["distance_m"] for s in shots]
    t = [np.deg2rad(s.feedback["tilt_deg"]) for s in shots]
    return shot_coverage(d, t).to_json()


def shot_json(row: ShotRow) -> dict:
    return {"id": row.id, "session_id": row.session_id, "emitter": row.emitter,
            "reference_plane": row.reference_plane, "feedback": row.feedback,
            "created_at": row.created_at.isoformat()}


def create_session(services: Services, device_id: str, checkerboard: dict | None) -> dict:
    if checkerboard is not None:
        try:
            Checkerboard(checkerboard["cols"], checkerboard["rows"], checkerboard["square_m"])
        except ValueError as exc:
            raise ApiError(422, "invalid_request", f"checkerboard: {exc}") from None
    row = SessionRow(id=new_id("ses"), device_id=device_id, checkerboard=checkerboard)
    with services.db.session() as s:
        s.add(row)
    services.data.session(row.id).mkdir(parents=True, exist_ok=True)
    return session_json(services, row.id)


def session_json(services: Services, sid: str) -> dict:
    row = _session(services, sid)
    shots = _shots(services, sid)
    return {"id": row.id, "device_id": row.device_id, "checkerboard": row.checkerboard,
            "created_at": row.created_at.isoformat(), "shots": [shot_json(s) for s in shots],
            "coverage": _coverage(shots)}


def list_sessions(services: Services, device_id: str | None, limit: int,
                  cursor: str | None) -> dict:
    """A page of sessions, newest first, each with its number of shots."""
    q = select(SessionRow)
    if device_id is not None:
        q = q.where(SessionRow.device_id == device_id)

    def info(row: SessionRow) -> dict:
        with services.db.session() as s:
            n = s.scalar(select(func.count()).select_from(ShotRow)
                         .where(ShotRow.session_id == row.id))
        return {"id": row.id, "device_id": row.device_id, "checkerboard": row.checkerboard,
                "shots": n, "created_at": row.created_at}

    return page(services.db, q, SessionRow, limit=limit, cursor=cursor, to_json=info)


def take_shot(services: Services, handle: DeviceHandle, sid: str,
              reference_plane: dict | None) -> tuple[bool, dict]:
    """Capture one pose; ``(accepted, answer)``. A shot whose board is not found is not kept."""
    row = _session(services, sid)
    timeout = services.settings.frame_timeout_s
    frames = []
    board_found = None
    disagreement = None
    if reference_plane is not None:
        try:
            plane = primitive_from_json(reference_plane, "plane")
        except ValueError as exc:
            raise ApiError(422, "invalid_request", f"reference_plane: {exc}") from None
    elif row.checkerboard is not None:
        cb = row.checkerboard
        board = Checkerboard(cb["cols"], cb["rows"], cb["square_m"])
        board_frame, dots = _board_and_dots(handle, timeout)
        corners = find_checkerboard(board_frame.ir, board)
        board_found = corners is not None
        if corners is None:
            shots = _shots(services, sid)
            return False, {"accepted": False, "shot": None, "feedback": {
                "board_found": False,
                "next": (f"the {board.cols}x{board.rows} board (inner corners) was not found: "
                         "show the whole board to the camera, evenly lit, not steeper than "
                         "about 45°, and try again"),
                "coverage": _coverage(shots)}}
        plane = board_plane(board_pose(corners, board, board_frame.camera))
        frames.append(board_frame)
        if dots.depth is not None:
            disagreement = plane_depth_disagreement(plane, dots.depth_m(), dots.camera, corners,
                                                    0.5)
            if not math.isfinite(disagreement):  # no valid depth at the corners: no check
                disagreement = None
            limit = max(DEPTH_CHECK_M, DEPTH_CHECK_REL * plane_figures(plane)[0])
            if disagreement is not None and disagreement > limit:
                shots = _shots(services, sid)
                return False, {"accepted": False, "shot": None, "feedback": {
                    "board_found": True, "depth_disagreement_m": disagreement,
                    "next": (f"the board's pose from its corners disagrees with the depth by "
                             f"{disagreement * 100:.1f} cm (more than {limit * 100:.1f} cm): "
                             "take the shot again, closer or less oblique, the board still"),
                    "coverage": _coverage(shots)}}
    else:
        raise ApiError(422, "invalid_request",
                       "this session has no checkerboard: send {\"reference_plane\": {\"normal\": "
                       "[..], \"distance_m\": d}} with the shot")
    if reference_plane is not None or row.checkerboard is None:
        dots = handle.capture(emitter=True, timeout_s=timeout)
        if dots.ir is None:
            raise ApiError(409, "no_stream", f"device {handle.id} gives no IR image")
    frames.append(replace(dots, reference_plane=plane))
    shot_id = new_id("shot")
    info = handle.require()[0].info  # the calibration solved from the shots is this camera's
    device = {"vendor": info.vendor, "model": info.model, "serial": info.serial,
              "uri": handle.uri, "session": sid}
    with RecordingWriter(services.data.session(sid) / shot_id, device=device) as writer:
        for f in frames:
            writer.add(f)
    distance_m, tilt_rad = plane_figures(plane)
    feedback = {"board_found": board_found, "distance_m": distance_m,
                "depth_disagreement_m": disagreement,
                "tilt_deg": float(np.rad2deg(tilt_rad)), "reference_plane": plane.to_json()}
    shot = ShotRow(id=shot_id, session_id=sid, emitter=True, reference_plane=plane.to_json(),
                   feedback=feedback)
    with services.db.session() as s:
        s.add(shot)
    shots = _shots(services, sid)
    coverage = _coverage(shots)
    warnings = []
    lo, hi = coverage["bins"][0]["from_m"], coverage["bins"][-1]["to_m"]
    if not lo <= distance_m <= hi:
        warnings.append(f"the plane is at {distance_m:.2f} m, outside the working range "
                        f"{lo:.2f}–{hi:.2f} m")
    feedback = {**feedback, "warnings": warnings, "coverage": coverage, "next": coverage["advice"]}
    return True, {"accepted": True, "shot": shot_json(shot), "feedback": feedback}


def _same_pose(a: Frame, b: Frame) -> bool:
    """False only when both frames carry device-given planes that differ (the pose changed)."""
    pa, pb = a.reference_plane, b.reference_plane
    if pa is None or pb is None:
        return True
    return bool(pa.normal @ pb.normal > np.cos(1e-3) and abs(pa.distance_m - pb.distance_m) < 1e-3)


def _board_and_dots(handle: DeviceHandle, timeout_s: float) -> tuple[Frame, Frame]:
    """An emitter-off frame and then an emitter-on frame of one pose (the emitter is left on).

    A device that reports each frame's plane (the simulator steps through its
    poses) is waited on until an emitter-on frame shows the board frame's pose.
    """
    board = handle.capture(emitter=False, timeout_s=timeout_s)
    if board.ir is None:
        raise ApiError(409, "no_stream", f"device {handle.id} gives no IR image")
    try:
        dots = handle.capture(emitter=True, accept=lambda f: _same_pose(board, f),
                              timeout_s=3 * timeout_s)
    except StreamTimeout:
        raise ApiError(409, "pose_changed",
                       "the pose changed between the emitter-off and emitter-on frames: hold "
                       "the board still during a shot") from None
    if dots.ir is None:
        raise ApiError(409, "no_stream", f"device {handle.id} gives no IR image")
    return board, dots


def list_shots(services: Services, sid: str) -> list[dict]:
    _session(services, sid)
    return [shot_json(s) for s in _shots(services, sid)]


def _shot(services: Services, sid: str, shot_id: str) -> ShotRow:
    _session(services, sid)
    row = services.db.get(ShotRow, check_id(shot_id, "shot"))
    if row is None or row.session_id != sid:
        raise ApiError(404, "not_found", f"no shot {shot_id!r} in session {sid}")
    return row


def get_shot(services: Services, sid: str, shot_id: str) -> dict:
    return shot_json(_shot(services, sid, shot_id))


def delete_shot(services: Services, sid: str, shot_id: str) -> dict:
    row = _shot(services, sid, shot_id)
    with services.db.session() as s:
        s.delete(s.get(ShotRow, row.id))
    shutil.rmtree(services.data.session(sid) / row.id, ignore_errors=True)
    return session_json(services, sid)


def submit_solve(services: Services, sid: str, options: dict) -> dict:
    _session(services, sid)
    from slcapture.service.calibration import calibration_options

    try:
        calibration_options(options)
    except ValueError as exc:
        raise ApiError(422, "invalid_request", str(exc)) from None
    n = len(_shots(services, sid))
    if n < 2:
        raise ApiError(422, "too_few_shots",
                       f"the session has {n} shot(s); a calibration needs at least 2 planes "
                       "(5 or more spread over the range are better)")
    return services.jobs.submit("calibration_solve", {"session_id": sid, **options})


def _load_shots(services: Services, sid: str):
    """``(camera, [dots Frame], [Plane], device)`` of a session's shots (``device``: the
    ``{"vendor", "model", "serial"}`` of the camera that took them)."""
    frames, planes = [], []
    device: dict = {}
    for row in _shots(services, sid):
        rec = load_recording(services.data.session(sid) / row.id)
        device = device or {k: str(rec.device.get(k, "")) for k in ("vendor", "model", "serial")
                            if rec.device.get(k)}
        i = len(rec) - 1  # the dots frame is the last one
        frame = rec.load_frame(i)
        frames.append(frame)
        planes.append(frame.reference_plane or Plane(**row.reference_plane))
    if not frames:
        raise JobFailed(f"session {sid} has no shots left")
    return frames[0].camera, frames, planes, device


def solve_job(services: Services, ctx: JobContext) -> dict:
    """The ``calibration_solve`` job: calibrate from the session's shots, store the result."""
    sid = ctx.params["session_id"]
    ctx.progress(0.02, "loading shots")
    camera, frames, planes, device = _load_shots(services, sid)
    if len(frames) < 2:
        raise JobFailed(f"session {sid} has {len(frames)} shot(s); at least 2 are needed")
    from slcapture.service.calibration import run_calibration

    cal = replace(run_calibration(camera, frames, planes, ctx), device=device)
    ctx.progress(0.97, "saving the calibration")
    cal_id = store_calibration(services, cal, "session", session_id=sid)
    return {"calibration_id": cal_id, "session_id": sid, "shots": len(frames),
            "quality": jsonable(cal.quality)}
