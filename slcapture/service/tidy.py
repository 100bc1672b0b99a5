"""JSON answers with floats as people read them: 12 significant digits.

Sums like ``0.6 + 0.3 * 2`` come out as ``1.2000000000000002``; no figure the
service reports means anything beyond its 12th digit (σ are millimetres on
metres), so answers round floats to 12 significant digits: ``1.2``,
``0.31``. Stored results keep every bit; only the rendering rounds.
"""

from __future__ import annotations

import json
import math

from fastapi.responses import JSONResponse

__all__ = ["SIGNIFICANT_DIGITS", "TidyJSONResponse", "tidy"]

SIGNIFICANT_DIGITS = 12


def tidy(value):
    """``value`` with every finite float rounded to ``SIGNIFICANT_DIGITS`` significant
    digits (dicts, lists and tuples walked; everything else as it is)."""
    if isinstance(value, float):
        return float(f"{value:.{SIGNIFICANT_DIGITS}g}") if math.isfinite(value) else value
    if isinstance(value, dict):
        return {k: tidy(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [tidy(v) for v in value]
    return value


class TidyJSONResponse(JSONResponse):
    """The service's JSON response: Starlette's, with ``tidy`` floats."""

    def render(self, content) -> bytes:
        return json.dumps(tidy(content), ensure_ascii=False, allow_nan=False, indent=None,
                          separators=(",", ":")).encode("utf-8")
