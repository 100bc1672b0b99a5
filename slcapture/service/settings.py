"""Service settings: command-line flags or ``SLCAPTURE_*`` environment variables.

``Settings()`` reads the environment (``SLCAPTURE_HOST``, ``SLCAPTURE_PORT``,
``SLCAPTURE_DATA_DIR``, ``SLCAPTURE_DATABASE``, ``SLCAPTURE_DEVICES`` as a JSON
list, ``SLCAPTURE_REQUIRE_KEYS`` …); ``slcapture serve`` passes its flags as
keyword arguments, which win over the environment.

Embedded defaults work on a fresh machine with no camera: SQLite and files in
the data directory, one simulated Astra looking at a box on a floor.
"""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["DEFAULT_DEVICE", "Settings", "is_loopback"]

#: the camera the service opens when none is configured
DEFAULT_DEVICE = "sim://astra?scene=box_on_floor"


def is_loopback(host: str) -> bool:
    """Whether ``host`` names only this machine (127.0.0.0/8, ::1 or ``localhost``)."""
    h = host.strip().strip("[]").lower()
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """Everything the service needs to start; see the module docstring for the sources."""

    model_config = SettingsConfigDict(env_prefix="SLCAPTURE_", extra="forbid")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    data_dir: Path = Path("slcapture-data")
    database: str | None = Field(
        None, description="SQLAlchemy URL; default: SQLite file slcapture.db in data_dir"
    )
    devices: list[str] = Field(default_factory=lambda: [DEFAULT_DEVICE])
    require_keys: bool = False
    allowed_hosts: list[str] = Field(
        default_factory=list,
        description="Host header names answered besides the loopback names and the listen "
                    "address: exact names, '*.example.org', or '*' for any")
    max_upload_bytes: int = Field(200 * 1024 * 1024, gt=0)
    max_uncompressed_bytes: int = Field(1024 * 1024 * 1024, gt=0)
    max_zip_members: int = Field(20000, gt=0)
    max_capture_frames: int = Field(100, gt=0)
    grab_rate_hz: float = Field(5.0, gt=0, description="upper bound of the grabber's frame rate")
    grab_idle_s: float | None = Field(
        10.0, gt=0, description="pause a grabber after this long without readers (None: never)")
    frame_timeout_s: float = Field(15.0, gt=0, description="longest wait for a new frame")
    sim_calibration: bool = Field(
        True, description="register a simulated device's true calibration and activate it "
                          "when the device has none (the demo works out of the box)")
    compute_workers: int = Field(
        0, ge=0, le=64, description="processes measuring boxes (0: in the request's thread; "
                                    "'slcapture serve' defaults to the CPU count)")
    compute_slots: int = Field(
        default_factory=lambda: os.cpu_count() or 1, gt=0,
        description="heavy computations at once in the server process; more wait their turn")
    measurement_frames_days: float | None = Field(
        30.0, ge=0, description="keep the frame a capture-now measurement (or refused attempt) "
                                "was measured on as a recording (source 'measurement') this "
                                "many days (None: for ever, 0: not at all)")
    open_devices: bool = Field(True, description="open the configured devices at start-up")
    start_jobs: bool = Field(True, description="run the job worker thread")
    broker: str | None = Field(
        None, description="Dramatiq broker URL (redis://host:6379/0): jobs and measurements "
                          "run on 'slcapture worker' processes; default: in this process")
    job_wait_s: float = Field(
        120.0, gt=0, description="longest wait of a request for its job on a broker queue")
    job_time_limit_s: float = Field(
        600.0, gt=0, description="a broker worker stops a job that runs longer")
    job_max_attempts: int = Field(
        3, ge=1, le=20, description="runs of a job at most (retries of transient failures, "
                                    "resumes after a restart)")
    lease_ttl_s: float = Field(
        15.0, gt=0, description="the recovery lease of API replicas on a broker: another "
                                "replica takes over this long after its holder stopped")
    broker_heartbeat_s: float = Field(
        15.0, gt=0, description="a worker silent this long is dead: its jobs go to another")
    edge: bool = Field(
        False, description="an edge node: the server on the machine the cameras are plugged "
                           "into; it captures, stages the frames in the shared data store and "
                           "queues the work for 'slcapture worker' processes elsewhere; "
                           "needs broker and a shared database; takes no part in the "
                           "replicas' job recovery")

    @model_validator(mode="after")
    def _edge_shares_the_database(self):
        # the broker is checked where it is known (``Services``: a URL here, or a broker
        # object handed to ``create_app``)
        if self.edge and self.database is None:
            raise ValueError("an edge node needs database: its results go to the database "
                             "the workers and replicas share (give --database "
                             "postgresql+psycopg://…)")
        return self

    @field_validator("broker")
    @classmethod
    def _broker_is_redis(cls, value: str | None) -> str | None:
        if value is not None and not value.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError(f"broker URL {value!r} is not a Redis URL; expected e.g. "
                             "redis://127.0.0.1:6379/0")
        return value

    @field_validator("devices")
    @classmethod
    def _devices_have_schemes(cls, value: list[str]) -> list[str]:
        for uri in value:
            if "://" not in uri:
                raise ValueError(
                    f"device URI {uri!r} has no scheme; expected e.g. {DEFAULT_DEVICE}")
        return value

    @property
    def database_url(self) -> str:
        if self.database:
            return self.database
        return f"sqlite:///{(self.data_dir / 'slcapture.db').resolve()}"

    @property
    def keys_required(self) -> bool:
        """Keys are needed when asked for or whenever the server listens beyond loopback."""
        return self.require_keys or not is_loopback(self.host)
