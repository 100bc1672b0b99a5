"""The ``calibration_solve`` job's calibration: ``core.calibrate`` on a session's shots.

Each shot's emitter-on frame becomes a ``CalibrationShot`` (its IR image, its
known plane, and the pixels that show that plane well lit, from
``core.calibrate.shot_mask`` with the frame's depth). ``calibrate``'s
progress callback drives the job's progress and stage — which is also where
a cancellation takes effect.
"""

from __future__ import annotations

from core.calibrate import (
    CalibrationError,
    CalibrationOptions,
    CalibrationShot,
    calibrate,
    shot_mask,
)
from core.camera import CameraModel
from core.primitives import Plane
from core.sensor import Calibration
from drivers.base import Frame
from slcapture.service.jobs import JobContext, JobFailed

__all__ = ["OPTION_NAMES", "calibration_options", "run_calibration"]

#: the ``CalibrationOptions`` fields a solve request may set
OPTION_NAMES = ("pattern_scale", "center_iterations", "alternation_iterations", "free",
                "stride_px", "blur_levels_px")

# the share of the job each stage of core.calibrate takes (rough, for the progress bar)
_STAGES = (("coarse", 0.05, 0.15), ("dense", 0.15, 0.55), ("centre", 0.15, 0.55),
           ("pattern", 0.55, 0.95), ("alternation", 0.55, 0.95), ("eq.", 0.55, 0.95))


def calibration_options(params: dict) -> CalibrationOptions:
    """``CalibrationOptions`` from a solve request's fields (``ValueError`` naming the bad one)."""
    given = {k: params[k] for k in OPTION_NAMES if params.get(k) is not None}
    for name in ("free", "blur_levels_px"):
        if name in given:
            given[name] = tuple(given[name])
    try:
        return CalibrationOptions(**given)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"calibration options: {exc}") from None


def run_calibration(camera: CameraModel, frames: list[Frame], planes: list[Plane],
                    ctx: JobContext) -> Calibration:
    options = calibration_options(ctx.params)
    ctx.progress(0.03, "masking the shots")
    shots = []
    for i, (frame, plane) in enumerate(zip(frames, planes, strict=True)):
        depth = frame.depth_m() if frame.depth is not None else None
        mask = shot_mask(frame.ir, camera, plane, depth)
        if mask.sum() < 1000:
            raise JobFailed(f"shot {i + 1}: fewer than 1000 pixels show its plane well lit; "
                            "delete it and take it again with the board filling more of the view")
        shots.append(CalibrationShot(frame.ir, plane, mask, name=f"shot {i + 1}"))

    def progress(stage: str, i: int, n: int, cost: float) -> None:
        lo, hi = 0.1, 0.95
        for key, a, b in _STAGES:
            if key in stage.lower():
                lo, hi = a, b
                break
        frac = lo + (hi - lo) * (i / n if n else 1.0)
        ctx.progress(frac, f"{stage} {i}/{n}" + (f", cost {cost:.4g}" if cost == cost else ""))

    try:
        return calibrate(camera, shots, options, progress=progress)
    except CalibrationError as exc:
        raise JobFailed(f"the calibration failed: {exc}") from None
