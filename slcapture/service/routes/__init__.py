"""The v1 routes, one module per resource; each module defines ``router``."""

from slcapture.service.routes import (
    calibrations,
    devices,
    health,
    jobs,
    keys,
    recordings,
    web,
)

ROUTERS = [
    health.router, keys.router, devices.router, recordings.router, calibrations.router,
    jobs.router, web.router,
]

__all__ = ["ROUTERS"]
