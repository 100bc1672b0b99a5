"""The base of every request body: unknown fields and loose types are refused.

``extra="forbid"``: a misspelt field (``{"frmae": 3}``) is a 422 naming it,
not silently ignored. ``strict=True``: ``"frame": true`` is not frame 1 and
``{"on": "yes"}`` does not switch an emitter on (JSON integers still fill
float fields).
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["Roi", "StrictBody"]


class StrictBody(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


#: a pixel rectangle ``[x, y, w, h]`` of integers ≥ 0 (a list: FastAPI validates the parsed
#: JSON, where a strict tuple would refuse an array); w, h ≥ 1 and inside the image are
#: checked with the frame (``measure._roi``)
Roi = Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=4, max_length=4)]
