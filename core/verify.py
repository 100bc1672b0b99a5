"""Verification of a dimensioning station against a reference box of known dimensions.

A station is verified by measuring a reference box N times and comparing each indication
with the box's known dimensions. The rule, in the style of OIML R 129 (multi-dimensional
measuring instruments; README "Verification" states what is simplified):

- an indication is the measured dimension rounded to the scale division ``d`` (the station
  shows multiples of ``d``);
- the station meets ``d`` when, for each of length, width and height, every indication of
  the N measurements lies within the maximum permissible error ``MPE = 1 d`` of the
  reference dimension, and the indications of one dimension spread over at most ``1 d``
  (max − min: the repeatability condition), and no measurement was refused;
- the result is the smallest of the candidate divisions (2, 5, 10, 20 mm) the station meets.

Pure: the measured sizes in, the figures out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["DIVISIONS_M", "MPE_DIVISIONS", "SPREAD_DIVISIONS", "Verification", "verify_reference"]

#: the candidate scale divisions, metres
DIVISIONS_M = (0.002, 0.005, 0.010, 0.020)
#: the maximum permissible error of an indication, in divisions
MPE_DIVISIONS = 1.0
#: the largest spread (max − min) of one dimension's indications, in divisions
SPREAD_DIVISIONS = 1.0


@dataclass(frozen=True)
class Verification:
    """The figures of a verification (lengths in metres, per dimension ``[l, w, h]``).

    ``sizes_m`` ``(N, 3)``: the measured sizes (``l ≥ w``); ``refused``: the number of
    measurements refused (they fail every division); ``error_m``: mean error (measured −
    reference, the bias); ``max_error_m``: the largest absolute error; ``repeatability_m``:
    the standard deviation of the N measurements (ddof 1; 0 for one); ``divisions``: per
    candidate ``{"division_m", "max_error_m" (of the indications), "spread_m", "meets"}``;
    ``division_m``: the smallest division met (None: none).
    """

    reference_m: tuple[float, float, float]
    sizes_m: tuple[tuple[float, float, float], ...]
    refused: int
    error_m: tuple[float, float, float]
    max_error_m: tuple[float, float, float]
    repeatability_m: tuple[float, float, float]
    divisions: tuple[dict, ...]
    division_m: float | None

    def to_json(self) -> dict:
        """JSON (no NaN: a figure without measurements is null)."""
        def clean(v):
            if isinstance(v, float) and not np.isfinite(v):
                return None
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, list | tuple):
                return [clean(x) for x in v]
            return v

        return clean({"reference_m": list(self.reference_m), "n": len(self.sizes_m) + self.refused,
                "measured": len(self.sizes_m), "refused": self.refused,
                "sizes_m": [list(s) for s in self.sizes_m], "error_m": list(self.error_m),
                "max_error_m": list(self.max_error_m),
                "repeatability_m": list(self.repeatability_m),
                "divisions": [dict(d) for d in self.divisions], "division_m": self.division_m,
                "rule": f"every indication (rounded to d) within ±{MPE_DIVISIONS:g} d of the "
                        f"reference and spread ≤ {SPREAD_DIVISIONS:g} d, per dimension; no "
                        "refusal"})


def _canonical(size) -> np.ndarray:
    s = np.asarray(size, dtype=np.float64).reshape(3)
    return np.array([max(s[0], s[1]), min(s[0], s[1]), s[2]])


def verify_reference(sizes_m: Sequence[Sequence[float]], reference_m: Sequence[float],
                     refused: int = 0,
                     divisions_m: Sequence[float] = DIVISIONS_M) -> Verification:
    """Verify N measured sizes ``[l, w, h]`` of a reference box of ``reference_m``
    ``[l, w, h]`` (length and width in either order; ``h`` the height) by the module's rule;
    ``refused`` measurements of the box were refused."""
    ref = _canonical(reference_m)
    if not np.all(np.isfinite(ref)) or np.any(ref <= 0):
        raise ValueError(f"reference_m must be three positive lengths, got {list(reference_m)}")
    divs = sorted(float(d) for d in divisions_m)
    if not divs or any(not np.isfinite(d) or d <= 0 for d in divs):
        raise ValueError(f"divisions must be positive lengths, got {list(divisions_m)}")
    if refused < 0:
        raise ValueError(f"refused must be >= 0, got {refused}")
    sizes = np.array([_canonical(s) for s in sizes_m]).reshape(-1, 3)
    if len(sizes) + refused == 0:
        raise ValueError("no measurement to verify")
    if not np.all(np.isfinite(sizes)):
        raise ValueError("a measured size is not finite")
    err = sizes - ref
    rows = []
    for d in divs:
        if len(sizes):
            shown = np.round(sizes / d) * d
            max_err = np.max(np.abs(shown - ref), axis=0)
            spread = np.ptp(shown, axis=0)
            # 1e-9 m: the rounding of float multiples of d is not exact
            meets = bool(refused == 0 and np.all(max_err <= MPE_DIVISIONS * d + 1e-9)
                         and np.all(spread <= SPREAD_DIVISIONS * d + 1e-9))
        else:
            max_err = spread = np.full(3, np.nan)
            meets = False
        rows.append({"division_m": d, "max_error_m": [float(x) for x in max_err],
                     "spread_m": [float(x) for x in spread], "meets": meets})
    met = [r["division_m"] for r in rows if r["meets"]]

    def triple(a) -> tuple[float, float, float]:
        return (float(a[0]), float(a[1]), float(a[2]))

    nan3 = np.full(3, np.nan)
    return Verification(
        reference_m=triple(ref),
        sizes_m=tuple(triple(s) for s in sizes),
        refused=int(refused),
        error_m=triple(err.mean(axis=0) if len(sizes) else nan3),
        max_error_m=triple(np.abs(err).max(axis=0) if len(sizes) else nan3),
        repeatability_m=triple(sizes.std(axis=0, ddof=1) if len(sizes) > 1
                               else np.zeros(3) if len(sizes) else nan3),
        divisions=tuple(rows),
        division_m=min(met) if met else None,
    )
