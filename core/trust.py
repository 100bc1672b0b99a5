"""Refuse rather than guess: the checks a measurement passes before it is given.

A dimensioning result charges money, so a number is given only when every check
passes; otherwise the measurement is *refused* with a reason code a station can
act on (DESIGN.md, "Measurements people can trust"). One mechanism for the CLI
and the service: ``Refused`` (a code, a message for a person and, when there is
one, the box as it would have been measured — for an overlay, never to report).

``measurement_checks`` runs the checks on plain values and returns a verdict per
check (``Check``); ``first_refusal`` turns the first failed one into a
``Refused``. The thresholds are constants below, each with the measurements it
was decided from (``benchmarks/trust.py`` prints them again).

Pure: arrays and numbers in, verdicts out.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "COST_FACTOR",
    "DEFAULT_COST_REFERENCE",
    "FLOOR_MOVED_DEG",
    "FLOOR_MOVED_M",
    "FOCAL_TOLERANCE_REL",
    "HEIGHT_CHANGE_M",
    "HEIGHT_CHANGE_SHARE",
    "MIN_DOT_DENSITY",
    "MIN_TOP_CLEARANCE_M",
    "PRINCIPAL_TOLERANCE_PX",
    "REFUSAL_CODES",
    "Check",
    "Refused",
    "box_checks",
    "calibration_problem",
    "cost_reference",
    "dot_density",
    "dots_refusal",
    "first_refusal",
    "measurement_checks",
    "refinement_checks",
    "refusal_from_detection",
    "result_checks",
]

#: every refusal code with what it means (README's table of codes and the service's
#: ``ERROR_CODES`` list the same)
REFUSAL_CODES: dict[str, str] = {
    "no_floor": "no floor plane under the box in the depth image",
    "no_box": "no box on the floor in the depth image (or its roi)",
    "box_touches_border": "the box top reaches the edge of the image's depth: part of it may "
                          "be out of view",
    "several_boxes": "boxes touch each other, or the top is not one rectangle",
    "box_too_small": "a dimension is below the station's smallest box",
    "box_too_large": "a dimension is above the station's largest box",
    "not_converged": "the refinement stopped at its iteration limit",
    "cost_too_high": "the refined box's cost is far above what the calibration's planes reach",
    "refinement_worse_than_start": "the refinement could not improve on its start (or ended "
                                   "above it): the IR does not support the result",
    "floor_moved_since_tare": "the floor is not where the station's tare put it",
    "implausible_height": "the height contradicts the depth (the refinement moved it far from "
                          "the top-to-floor distance, or the top would be at the camera)",
    "too_few_dots": "too few projector dots in the box's faces (a dark or reflective surface, "
                    "the emitter off, a covered projector)",
    "uncertainty_too_high": "σ of a dimension is above the station's allowed share of its "
                            "division",
}

# ``box_too_small`` / ``box_too_large`` are the issue's ``too_small`` / ``too_large``: the
# service's ``too_large`` already means an upload above its size limit (413).

# -- thresholds (decided on simulated Astra frames; README "Refusals" has the table) ----------

#: a refined cost above COST_FACTOR × the calibration's reference cost is refused. Measured
#: (true calibrations, the 15 single boxes of benchmarks/detect.py's STATION_BOXES): good
#: boxes 0.28–0.57; checkerboards before a wall taken for boxes 0.84–1.01; dotless IR (zeros,
#: saturated, noise, another frame's IR) 1.4–2.9. The calibrations ``slcapture calibrate``
#: made of four units have plane costs (quality.cost_mean) of 0.09–0.16.
COST_FACTOR = 5.0
#: the reference of a calibration that holds none (quality.cost_mean): the median
#: ``cost_mean`` of those calibrations, so the default limit is 0.75
DEFAULT_COST_REFERENCE = 0.15
#: the dots per pixel of the box's faces (local maxima 30 % above their 11 × 11 mean):
#: good boxes 0.056–0.070 per pixel, zeros and saturated IR 0, Gaussian noise ≤ 0.004; a
#: 40 × darker IR (albedo 0.02) 0.015–0.06
MIN_DOT_DENSITY = 0.02
#: the refined height may differ from the depth's top-to-floor distance by at most
#: max(HEIGHT_CHANGE_M, HEIGHT_CHANGE_SHARE × height): good boxes moved ≤ 2.2 cm (a 5 cm box
#: at 2.2 m), a board 78 cm before its wall 12.9 cm, another frame's IR 4.6–20 cm
HEIGHT_CHANGE_M = 0.03
HEIGHT_CHANGE_SHARE = 0.15
#: a box top nearer than this to the camera (along the floor's normal) is implausible: the
#: Astra's depth starts at 0.6 m
MIN_TOP_CLEARANCE_M = 0.3
#: a floor that moved more than this since the tare is refused
FLOOR_MOVED_DEG = 1.0
FLOOR_MOVED_M = 0.01


class Refused(Exception):
    """A measurement not given: ``code`` (one of ``REFUSAL_CODES``), ``message`` for a
    person, ``detection`` (the box as it would have been measured, or None) and ``checks``
    (the verdicts, when the checks ran)."""

    def __init__(self, code: str, message: str, detection=None,
                 checks: Sequence[Check] = ()) -> None:
        if code not in REFUSAL_CODES:
            raise ValueError(f"code must be one of {', '.join(REFUSAL_CODES)}, got {code!r}")
        super().__init__(message)
        self.code = code
        self.message = message
        self.detection = detection
        self.checks = tuple(checks)

    def to_json(self) -> dict:
        return {"code": self.code, "message": self.message}


@dataclass(frozen=True)
class Check:
    """One check's verdict: ``code`` (the refusal it guards against), ``passed``, the
    ``value`` measured and the ``limit`` it was held to (None where not numeric)."""

    code: str
    passed: bool
    value: float | str | None
    limit: float | str | None
    message: str

    def to_json(self) -> dict:
        return {"code": self.code, "passed": self.passed, "value": self.value,
                "limit": self.limit, "message": self.message}


def refusal_from_detection(exc: Exception, detection=None) -> Refused:
    """The refusal of a box detection that failed (``core.detect.DetectionError``): a
    ``BoxRefused`` keeps its code; a message about the floor is ``no_floor``, anything
    else ``no_box``."""
    if isinstance(exc, Refused):
        return exc
    text = str(exc)
    code = "no_floor" if "no floor" in text or "find the floor" in text else "no_box"
    return Refused(code, text, detection)


def cost_reference(quality: Mapping | None) -> tuple[float, str]:
    """``(reference cost, where it came from)`` of a calibration's ``quality`` block: the
    mean cost of its planes at their known poses (``cost_mean``, what ``slcapture calibrate``
    stores), else ``DEFAULT_COST_REFERENCE``."""
    value = None if quality is None else quality.get("cost_mean")
    if isinstance(value, int | float) and not isinstance(value, bool) and np.isfinite(value) \
            and value > 0:
        return float(value), "calibration quality.cost_mean"
    return DEFAULT_COST_REFERENCE, "default (the calibration has no quality.cost_mean)"


def dot_density(ir: np.ndarray, mask: np.ndarray) -> tuple[int, float]:
    """``(dots, dots per pixel)`` inside ``mask`` ``(H, W)`` bool of the IR image ``ir``
    ``(H, W)``: pixels that are the maximum of their 3 × 3 neighbourhood and 30 % (plus 2
    counts) above their 11 × 11 mean. A projector dot is a few pixels wide, so a textured
    surface under the dots has about one per 15 pixels; flat, black or saturated IR none."""
    im = np.asarray(ir, dtype=np.float32)
    m = np.asarray(mask, dtype=bool)
    if im.shape != m.shape:
        raise ValueError(f"mask has shape {m.shape}, expected the IR's {im.shape}")
    mean = cv2.blur(im, (11, 11))
    peak = (im >= cv2.dilate(im, np.ones((3, 3), np.uint8))) & (im > 1.3 * mean + 2.0)
    n = int(np.count_nonzero(peak & m))
    return n, n / max(int(np.count_nonzero(m)), 1)


def _check(code: str, passed: bool, value, limit, message: str) -> Check:
    def num(x):
        return float(x) if isinstance(x, int | float | np.floating | np.integer) else x

    return Check(code, bool(passed), num(value), num(limit), message)


def measurement_checks(
    *,
    stop_reason: str,
    cost_initial: float,
    cost_final: float,
    cost_ref: float,
    dots_per_px: float | None = None,
    height_m: float | None = None,
    depth_height_m: float | None = None,
    floor_distance_m: float | None = None,
    size_m: Sequence[float] | None = None,
    size_range_m: tuple[float | None, float | None] | None = None,
    floor_moved: tuple[float, float] | None = None,
    method: str = "fast",
) -> list[Check]:
    """The verdicts of a refined measurement, in the order they are reported.

    ``stop_reason``, ``cost_initial``, ``cost_final``, ``method``: the refinement's;
    ``cost_ref``: the calibration's reference cost (``cost_reference``); ``dots_per_px``:
    ``dot_density`` of the primitive's pixels; for a box on a floor ``height_m`` (refined),
    ``depth_height_m``
    (the detection's top-to-floor distance) and ``floor_distance_m`` (the camera's distance
    to the floor); ``size_m`` and the station's ``size_range_m`` ``(smallest, largest)``
    (either None: no bound); ``floor_moved`` ``(angle_deg, distance_m)`` since the tare.
    A check whose inputs are None is left out.
    """
    out: list[Check] = []
    if dots_per_px is not None:
        out.append(_dots_check(dots_per_px))
    worse = stop_reason in ("no_improvement", "moved_too_far") or cost_final > cost_initial
    out.append(_check("refinement_worse_than_start", not worse, cost_final, cost_initial,
                      f"the refinement stopped with {stop_reason!r}, cost {cost_initial:.3f} → "
                      f"{cost_final:.3f}: the IR does not support a better result"))
    # the paper's gradient descent runs "up to 60 iterations" by its protocol: its limit is
    # its stop, not a failure (``method="paper"``); ``fast``'s limits are a safety cap. A
    # result that matches the IR as well as the calibration's own planes (cost ≤ the
    # reference: a rendered, noise-free image keeps decreasing by large relative steps near
    # zero) is not a guess even at the cap.
    capped = stop_reason == "max_iterations" and method != "paper" and cost_final > cost_ref
    out.append(_check("not_converged", not capped, stop_reason, "converged, no_decrease",
                      f"the refinement stopped with {stop_reason!r} (refused: at its iteration "
                      "limit with a cost above the calibration's reference)"))
    limit = COST_FACTOR * cost_ref
    out.append(_check("cost_too_high", cost_final <= limit, cost_final, limit,
                      f"the final cost {cost_final:.3f} is above {limit:.3f} ({COST_FACTOR:g} × "
                      f"the calibration's reference {cost_ref:.3f}) refuses it: the IR does not "
                      "match the result (no dots, another scene, a wrong calibration)"))
    if height_m is not None and depth_height_m is not None:
        allowed = max(HEIGHT_CHANGE_M, HEIGHT_CHANGE_SHARE * depth_height_m)
        change = abs(height_m - depth_height_m)
        ok = height_m > 0 and change <= allowed
        why = (f"the refined height {height_m * 100:.1f} cm differs from the depth's "
               f"{depth_height_m * 100:.1f} cm by {change * 100:.1f} cm (at most "
               f"{allowed * 100:.1f} cm)")
        if ok and floor_distance_m is not None:
            clearance = floor_distance_m - height_m
            if clearance < MIN_TOP_CLEARANCE_M:
                ok = False
                why = (f"the box top would be {clearance * 100:.0f} cm from the camera (a "
                       f"height of {height_m * 100:.1f} cm under a camera "
                       f"{floor_distance_m:.2f} m above the floor)")
        out.append(_check("implausible_height", ok, change, allowed, why))
    if size_m is not None and size_range_m is not None:
        lo, hi = size_range_m
        if lo is not None:
            small = float(min(size_m))
            out.append(_check("box_too_small", small >= lo, small, lo,
                              f"the smallest dimension {small * 1000:.0f} mm is below the "
                              f"station's {lo * 1000:.0f} mm"))
        if hi is not None:
            large = float(max(size_m))
            out.append(_check("box_too_large", large <= hi, large, hi,
                              f"the largest dimension {large * 1000:.0f} mm is above the "
                              f"station's {hi * 1000:.0f} mm"))
    if floor_moved is not None:
        angle_deg, dist = floor_moved
        ok = angle_deg <= FLOOR_MOVED_DEG and abs(dist) <= FLOOR_MOVED_M
        out.append(_check("floor_moved_since_tare", ok, max(angle_deg / FLOOR_MOVED_DEG,
                                                            abs(dist) / FLOOR_MOVED_M), 1.0,
                          f"the floor moved {angle_deg:.2f}° and {dist * 100:+.1f} cm since "
                          f"the tare (at most {FLOOR_MOVED_DEG:g}° and "
                          f"{FLOOR_MOVED_M * 100:g} cm): tare the station again"))
    return out


def _dots_check(dots_per_px: float) -> Check:
    return _check("too_few_dots", dots_per_px >= MIN_DOT_DENSITY, dots_per_px, MIN_DOT_DENSITY,
                  f"{dots_per_px:.4f} dots per pixel of the faces (at least "
                  f"{MIN_DOT_DENSITY:g}): a dark or reflective surface, or no pattern")


def dots_refusal(ir: np.ndarray, detection) -> Refused | None:
    """``too_few_dots`` of a detected primitive (``detection.mask`` its pixels) before it is
    refined: the first of ``measurement_checks`` needs only the IR, so a frame without dots
    is refused at once instead of after a refinement that cannot succeed (a second or more
    of a station's CPU on a dotless frame). None when the dots are there."""
    check = _dots_check(dot_density(ir, detection.mask)[1])
    return None if check.passed else Refused(check.code, check.message, detection, [check])


def first_refusal(checks: Sequence[Check], detection=None) -> Refused | None:
    """The ``Refused`` of the first failed check (None when all passed)."""
    for c in checks:
        if not c.passed:
            return Refused(c.code, c.message, detection, checks)
    return None


def refinement_checks(ir: np.ndarray, mask: np.ndarray | None, result,
                      cost_ref: float) -> list[Check]:
    """The checks of any refinement (``core.refine.RefineResult``) of a primitive whose
    pixels are ``mask`` (None: the whole image): dots, start, convergence, cost."""
    m = np.ones(np.shape(ir), dtype=bool) if mask is None else mask
    return measurement_checks(stop_reason=result.stop_reason, cost_initial=result.cost_initial,
                              cost_final=result.cost_final, cost_ref=cost_ref,
                              dots_per_px=dot_density(ir, m)[1], method=result.method)


def box_checks(ir: np.ndarray, detection, result, cost_ref: float,
               size_range_m: tuple[float | None, float | None] | None = None,
               floor_moved: tuple[float, float] | None = None) -> list[Check]:
    """The checks of a box on a floor: ``detection`` (``core.detect.detect_box``'s, its
    ``mask`` the box's pixels and ``extra["floor_plane"]``) refined into ``result``
    (``RefineResult`` of a ``Cuboid``, ``size_m[2]`` the height); the station's range and the
    floor's move since the tare as in ``measurement_checks``."""
    box = result.refined
    floor = detection.extra.get("floor_plane")
    return measurement_checks(
        stop_reason=result.stop_reason, cost_initial=result.cost_initial,
        cost_final=result.cost_final, cost_ref=cost_ref,
        dots_per_px=dot_density(ir, detection.mask)[1],
        height_m=float(box.size_m[2]), depth_height_m=float(detection.primitive.size_m[2]),
        floor_distance_m=None if floor is None else float(floor.distance_m),
        size_m=[float(x) for x in box.size_m], size_range_m=size_range_m,
        floor_moved=floor_moved, method=result.method)


def result_checks(ir: np.ndarray, detection, mask: np.ndarray | None, result,
                  cost_ref: float) -> list[Check]:
    """The checks of a refinement as ``slcapture refine`` and ``POST /v1/refinements`` run
    them: ``box_checks`` for a cuboid detected on its floor (``detection`` with a
    ``floor_plane``), else ``refinement_checks`` on ``mask``, or the detection's pixels
    when there is no mask (``detection`` None: an initial estimate was given)."""
    if detection is not None and result.kind == "cuboid" and "floor_plane" in detection.extra:
        return box_checks(ir, detection, result, cost_ref)
    pixels = mask if mask is not None else None if detection is None else detection.mask
    return refinement_checks(ir, pixels, result, cost_ref)


# -- a calibration belongs to a camera ---------------------------------------------------------

#: a recording's focal lengths may differ from its calibration's by at most this share, and
#: its principal point by at most PRINCIPAL_TOLERANCE_PX: a calibration solved from the
#: device's own recording holds its intrinsics exactly, while two simulated units differ by up
#: to 1 % in focal length and 6 px in principal point (``drivers.sim.presets``: ±0.5 %, ±3 px)
FOCAL_TOLERANCE_REL = 0.003
PRINCIPAL_TOLERANCE_PX = 1.5


def calibration_problem(cal_device: Mapping | None, cal_camera, device: Mapping | None,
                        camera) -> str | None:
    """Why a calibration (its ``device`` ``{"vendor", "model", "serial"}`` and camera model)
    does not belong to the camera that took a frame (its device and camera model), or None.

    Another serial (both known) is a problem; so are focal lengths differing by more than
    ``FOCAL_TOLERANCE_REL`` or a principal point by more than ``PRINCIPAL_TOLERANCE_PX``. A
    calibration or a device without a serial (files from before calibrations recorded one)
    is compared by its intrinsics alone. Different image sizes are not compared here (that is
    no calibration of this camera at all, whatever is forced)."""
    theirs = str((cal_device or {}).get("serial") or "")
    ours = str((device or {}).get("serial") or "")
    if theirs and ours and theirs != ours:
        return (f"the calibration belongs to the camera with serial {theirs!r}, the frame comes "
                f"from serial {ours!r}")
    if cal_camera is None or camera is None:
        return None
    for name in ("fx", "fy"):
        a, b = float(getattr(cal_camera, name)), float(getattr(camera, name))
        if abs(a - b) > FOCAL_TOLERANCE_REL * abs(b):
            return (f"the calibration's {name} {a:.2f} px differs from the frame camera's "
                    f"{b:.2f} px by more than {FOCAL_TOLERANCE_REL:.1%}: a calibration of "
                    "another camera (or of other intrinsics)")
    for name in ("cx", "cy"):
        a, b = float(getattr(cal_camera, name)), float(getattr(camera, name))
        if abs(a - b) > PRINCIPAL_TOLERANCE_PX:
            return (f"the calibration's {name} {a:.2f} px differs from the frame camera's "
                    f"{b:.2f} px by more than {PRINCIPAL_TOLERANCE_PX:g} px: a calibration of "
                    "another camera (or of other intrinsics)")
    return None
