"""Plausible ranges of the numbers a structured-light camera can have.

A number can be finite and still absurd: a focal length of 1e-6 px, a
pattern scale of 1e300, a projector 0 m from the camera, a plane 1e300 m
away. Each passes ``math.isfinite`` and then hangs a blur, overflows an
image or measures nothing. The readers of the file formats (``core.formats``,
the simulator's scenes), the CLI and the refiner refuse values outside these
ranges with a message naming the field and the range; README lists them.

Pure: numbers in, a message (or None) out.
"""

from __future__ import annotations

import math

__all__ = [
    "BASELINE_M",
    "DEPTH_UNIT_M",
    "DISTANCE_M",
    "FOCAL_PER_SIDE",
    "FPS",
    "IMAGE_SIDE_PX",
    "JSON_MAX_DEPTH",
    "JSON_MAX_DIGITS",
    "PATTERN_SCALE",
    "PRINCIPAL_POINT_PER_SIDE",
    "check_focal",
    "check_principal_point",
    "check_range",
    "describe_range",
    "is_finite_number",
]

#: an image side (camera or projector), pixels
IMAGE_SIDE_PX = (1, 16384)
#: a focal length in pixels relative to the longer image side: from a 174° fisheye
#: (0.05) to a 0.6° telephoto (100)
FOCAL_PER_SIDE = (0.05, 100.0)
#: the principal point, relative to its image side (at most a whole image outside it)
PRINCIPAL_POINT_PER_SIDE = (-1.0, 2.0)
#: the depth unit of a recording, metres per count
DEPTH_UNIT_M = (1e-6, 1.0)
#: the camera–projector distance, metres (structured-light cameras: 2.5-7.5 cm)
BASELINE_M = (1e-3, 1.0)
#: ``pattern_scale`` of a calibration: pattern value per PNG count
PATTERN_SCALE = (1e-12, 1e6)
#: a (simulated) device's frame rate, frames per second
FPS = (0.01, 1000.0)
#: how far a primitive (a plane's distance, a sphere's or box's centre, a size) can be, metres
DISTANCE_M = (1e-4, 100.0)
#: JSON nesting deeper than this is refused (the formats nest 4 levels)
JSON_MAX_DEPTH = 64
#: JSON numbers with more digits than this are refused (float64 has 17)
JSON_MAX_DIGITS = 40


def is_finite_number(x) -> bool:
    """``x`` is a JSON number (an ``int`` or ``float``, not a ``bool``) with a finite value
    (an integer too large for a float is not)."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return False
    try:
        return math.isfinite(float(x))
    except OverflowError:
        return False


def describe_range(lo: float, hi: float, unit: str = "") -> str:
    u = f" {unit}" if unit else ""
    return f"between {lo:g} and {hi:g}{u}"


def check_range(value: float, bounds: tuple[float, float], unit: str = "") -> str | None:
    """None when ``lo <= value <= hi`` (and finite), else what was expected and what was got."""
    lo, hi = bounds
    if not (math.isfinite(value) and lo <= value <= hi):
        return f"expected a value {describe_range(lo, hi, unit)}, got {value:g}"
    return None


def check_focal(f: float, width: int, height: int) -> str | None:
    """A focal length ``f`` (px) for an image of ``width × height``."""
    side = max(int(width), int(height))
    lo, hi = FOCAL_PER_SIDE[0] * side, FOCAL_PER_SIDE[1] * side
    if not (math.isfinite(f) and lo <= f <= hi):
        return (f"expected a focal length {describe_range(lo, hi, 'px')} "
                f"({FOCAL_PER_SIDE[0]:g}-{FOCAL_PER_SIDE[1]:g} times the image's longer side "
                f"{side} px), got {f:g}")
    return None


def check_principal_point(c: float, side: int) -> str | None:
    """A principal point coordinate ``c`` (px) along an image side of ``side`` pixels."""
    lo, hi = PRINCIPAL_POINT_PER_SIDE[0] * side, PRINCIPAL_POINT_PER_SIDE[1] * side
    if not (math.isfinite(c) and lo <= c <= hi):
        return f"expected a principal point {describe_range(lo, hi, 'px')}, got {c:g}"
    return None
