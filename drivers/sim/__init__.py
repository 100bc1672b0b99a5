"""The simulated structured-light camera (``sim://astra``, ``sim://kinect``).

An independent, supersampled ray-traced forward model of a PrimeSense-family
device: dot pattern projection with shadows and Lambertian shading, optics
and sensor noise, and a depth stream made by block matching against a
factory reference image with a slightly wrong generic calibration. See
docs/readme/simulator.md.

The Kinect v1 dot pattern in ``data/`` is from KinectSimulator by M. Landau
(BSD-3-Clause, ``data/KinectSimulator-LICENSE.txt``).
"""

from drivers.base import register_backend
from drivers.sim.camera import SimCamera, backend
from drivers.sim.presets import PRESETS, SensorPreset, Unit, sample_unit
from drivers.sim.scene import Scene, SceneError, load_scene, parse_scene
from drivers.sim.simulator import Simulator

__all__ = [
    "PRESETS",
    "Scene",
    "SceneError",
    "SensorPreset",
    "SimCamera",
    "Simulator",
    "Unit",
    "load_scene",
    "parse_scene",
    "sample_unit",
]

register_backend(backend)
