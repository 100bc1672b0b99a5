"""The slcapture REST service: ``create_app(settings)`` (FastAPI) and its ``Settings``."""

from slcapture.service.app import create_app
from slcapture.service.settings import Settings

__all__ = ["Settings", "create_app"]
