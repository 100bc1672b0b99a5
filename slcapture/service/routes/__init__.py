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

ROUTERS = [
    health.router, keys.router, devices.router, recordings.router, calibrations.router,
    sessions.router, jobs.router, refinements.router, dimensioning.router, web.router,
]

__all__ = ["ROUTERS"]
