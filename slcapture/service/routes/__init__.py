"""The v1 routes, one module per resource; each module defines ``router``."""

from slcapture.service.routes import (
    calibrations,
    devices,
    dimensioning,
    health,
    jobs,
    keys,
    recordings,
    refinements,
    sessions,
    web,
)

#: the routes of every mode
ROUTERS = [
    health.router, devices.router, recordings.router, calibrations.router,
    sessions.router, jobs.router, refinements.router, dimensioning.router, web.router,
]

#: key management, mounted only when keys are required (never in the open loopback mode)
KEY_ROUTER = keys.router

__all__ = ["KEY_ROUTER", "ROUTERS"]
