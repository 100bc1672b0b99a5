"""``SimCamera``: the simulator behind the ``sim://`` device interface.

URIs: ``sim://astra?scene=PATH&seed=S&fps=F`` and ``sim://kinect?scene=PATH``.
``scene`` is a scene file, or a bare name resolved to ``fixtures/scenes/<name>.json``
of the repository; without a scene the camera looks at a white wall at 1 m.
The preset in the URI overrides the scene's ``sensor``. Frame ``i`` of the stream
is ``Simulator.render(i)`` with the camera's emitter state; device timestamps
are ``i / fps``. Frames are rendered on demand but never delivered faster than
``fps`` (frame ``i`` is due ``i / fps`` seconds after ``start()``; a read that
would have to wait longer than its time-out raises ``StreamTimeout``).
"""

from __future__ import annotations

import time
from pathlib import Path

from core.camera import CameraModel
from core.plausible import FPS, check_range
from drivers.base import (
    Backend,
    Camera,
    DeviceInfo,
    DeviceNotFound,
    Frame,
    StreamTimeout,
    parse_uri,
)
from drivers.sim.presets import PRESETS
from drivers.sim.scene import SCENE_FORMAT, Scene, load_scene, parse_scene
from drivers.sim.simulator import Simulator

__all__ = ["SCENES_DIR", "SimCamera", "backend", "default_scene", "resolve_scene"]

SCENES_DIR = Path(__file__).resolve().parents[2] / "fixtures" / "scenes"


def default_scene(sensor: str) -> Scene:
    """A white wall at 1 m, facing the camera."""
    return parse_scene({
        "format": SCENE_FORMAT, "name": "default_wall", "sensor": sensor,
        "objects": [{"name": "wall", "type": "plane", "normal": [0, 0, 1], "distance_m": 1.0,
                     "material": {"albedo": 0.9}}],
    }, "<default scene>")


def resolve_scene(spec: str) -> Path:
    """A scene path, or a bare name → ``fixtures/scenes/<name>.json``."""
    path = Path(spec)
    if path.exists() or path.suffix == ".json" or "/" in spec:
        return path
    return SCENES_DIR / f"{spec}.json"


class SimCamera(Camera):
    """A simulated Astra or Kinect v1 (see the module docstring for the URI)."""

    def __init__(self, uri: str) -> None:
        super().__init__(uri)
        scheme, rest, query = parse_uri(uri)
        if scheme != "sim":
            raise DeviceNotFound(f"{uri}: not a sim:// URI")
        preset = rest.strip("/") or "astra"
        if preset not in PRESETS:
            raise DeviceNotFound(f"{uri}: unknown simulated sensor {preset!r}; "
                                 f"expected one of {', '.join(PRESETS)}")
        unknown = set(query) - {"scene", "seed", "fps"}
        if unknown:
            raise DeviceNotFound(f"{uri}: unknown parameter(s) {', '.join(sorted(unknown))}; "
                                 "expected scene, seed, fps")
        try:
            self._seed = int(query.get("seed", "0"))
            self._fps = float(query.get("fps", "30"))
        except ValueError:
            raise DeviceNotFound(f"{uri}: seed must be an integer and fps a number") from None
        if (problem := check_range(self._fps, FPS, "frames/s")) is not None:
            raise DeviceNotFound(f"{uri}: fps: {problem}")
        self._preset = preset
        self._scene_spec = query.get("scene")
        self._sim: Simulator | None = None
        self._emitter = True
        self._index = 0
        self._t_start = 0.0

    @property
    def simulator(self) -> Simulator:
        if self._sim is None:
            raise DeviceNotFound(f"{self.uri}: not open")
        return self._sim

    @property
    def info(self) -> DeviceInfo:
        """Open, the serial names the simulated unit (``SIM-ASTRA-<unit seed>``, as ``slcapture
        simulate`` writes it and the unit's true calibration holds it: calibrations are bound
        to serials); before opening, when the scene is not read yet, the URI's seed."""
        p = PRESETS[self._preset]
        serial = (f"SIM-{self._preset.upper()}-{self._seed}" if self._sim is None
                  else self._sim.device_info()["serial"])
        return DeviceInfo(uri=self.uri, backend="sim", vendor=p.vendor, model=p.model,
                          serial=serial, note=f"scene {self._scene_spec or 'default wall'}")

    @property
    def camera_model(self) -> CameraModel:
        return self.simulator.camera

    @property
    def emitter(self) -> bool:
        return self._emitter

    def set_emitter(self, on: bool) -> None:
        # under the read lock: a frame being rendered keeps the state it started with, and
        # every frame read after this returns has the new state
        with self._lock:
            self._emitter = bool(on)

    def _open(self) -> None:
        if self._scene_spec:
            path = resolve_scene(self._scene_spec)
            if not path.exists():
                raise DeviceNotFound(f"{self.uri}: scene {self._scene_spec!r} not found ({path})")
            scene = load_scene(path)
        else:
            scene = default_scene(self._preset)
        self._sim = Simulator(scene, seed=self._seed, preset=self._preset)

    def _start(self) -> None:
        self._index = 0
        self._t_start = time.monotonic()

    def _read(self, timeout_s: float) -> Frame:
        i = self._index
        wait = self._t_start + i / self._fps - time.monotonic()
        if wait > timeout_s:
            time.sleep(max(timeout_s, 0.0))
            raise StreamTimeout(f"{self.uri}: frame {i} is due in {wait:.3f} s "
                                f"(fps {self._fps:g}), after the {timeout_s:.3f} s time-out")
        if wait > 0:
            time.sleep(wait)
        self._index += 1
        sim = self.simulator
        emitter = self._emitter  # read once: the frame's label is the state it was rendered in
        ir, depth, plane = sim.render_arrays(i, emitter=emitter)
        return self._stamp(ir=ir, depth=depth, depth_unit_m=0.001,
                           device_timestamp_s=i / self._fps, emitter=emitter,
                           camera=sim.camera, reference_plane=plane, extra=sim.frame_extra(i))

    def _stop(self) -> None:
        """Nothing runs between reads: frames are rendered on demand."""

    def _close(self) -> None:
        self._sim = None


def _list() -> list[DeviceInfo]:
    return [DeviceInfo(uri=f"sim://{name}", backend="sim", vendor=p.vendor, model=p.model,
                       serial=f"SIM-{name.upper()}", note="simulated structured-light camera")
            for name, p in PRESETS.items()]


backend = Backend(scheme="sim", opener=SimCamera, lister=_list,
                  description="simulated structured-light cameras (astra, kinect)")
