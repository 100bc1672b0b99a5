"""Dependencies of the routes, as ``Annotated`` aliases (override them in tests)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from slcapture.service.app import Services
from slcapture.service.devices import DeviceManager
from slcapture.service.security import Principal, require_scope

__all__ = [
    "AdminKey",
    "DevicesDep",
    "OperatorKey",
    "ServicesDep",
    "StationKey",
    "get_devices",
    "get_services",
]


def get_services(request: Request) -> Services:
    return request.app.state.services


def get_devices(request: Request) -> DeviceManager:
    return request.app.state.services.devices


ServicesDep = Annotated[Services, Depends(get_services)]
DevicesDep = Annotated[DeviceManager, Depends(get_devices)]
StationKey = Annotated[Principal, Depends(require_scope("station"))]
OperatorKey = Annotated[Principal, Depends(require_scope("operator"))]
AdminKey = Annotated[Principal, Depends(require_scope("admin"))]
