"""slcapture — the application layer: CLI, REST service, persistence and workflows."""

__version__ = "0.1.0"
