"""Sensor presets (``astra``, ``kinect``) and the per-unit deviations sampled from a unit seed.

A *preset* holds what is common to every unit of a model: nominal intrinsics,
the nominal baseline and projector, the dot pattern, the radiometry and the
depth engine's settings. A *unit* is one physical device: its TRUE camera
intrinsics, projector pose and focal length, and its factory errors — where
the factory reference wall really was (distance and tilt) and how far the
nominal focal length × baseline that the depth firmware uses is off. Units
are sampled from a seed unless the scene file gives the values.

Conventions: camera frame x right, y down, z forward (metres). The projector
centre sits at ``x = -baseline`` in the camera frame; camera → projector is
``x_p = R x_c + t`` with ``t = -R c_p`` (so ``t ≈ [+0.075, 0, 0]`` as in
DESIGN.md's example). With that sign, a point nearer than the reference wall
appears at a smaller column in the live image than in the reference image:
``disparity = u_ref - u_live = f·b (1/z - 1/z0) > 0``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.camera import CameraModel, Distortion
from core.transforms import RigidTransform, rotvec_to_matrix

__all__ = ["PRESETS", "SensorPreset", "Unit", "sample_unit"]


@dataclass(frozen=True)
class SensorPreset:
    """Everything common to all units of one sensor model (nominal values, optics, depth engine)."""

    name: str
    vendor: str
    model: str
    pattern: str  # "kinect" (the real pattern) or "procedural"
    width: int = 640
    height: int = 480
    fx_nominal: float = 570.0
    cx_nominal: float = 319.5
    cy_nominal: float = 239.5
    baseline_nominal_m: float = 0.075
    projector_f_nominal: float = 532.0
    reference_distance_nominal_m: float = 1.0
    range_m: tuple[float, float] = (0.6, 8.0)
    # pattern
    pattern_tile_px: tuple[int, int] = (213, 160)  # (width, height) of one of the 3x3 tiles
    pattern_density: float = 0.111
    pattern_seed: int = 2016
    dot_sigma_px: float = 0.35  # Gaussian spot, projector pixels
    dot_brightness_spread: float = 0.2  # log-normal sigma of per-dot brightness
    dot_position_jitter_px: float = 0.25  # uniform +- sub-pixel offset of each dot
    registration_gain: float = 2.5  # brightness of the tile-centre dots relative to others
    projector_vignetting_power: float = 3.0  # cos^p of the projector ray angle
    pattern_oversample: int = 4
    # radiometry (DN = digital numbers of the 10-bit IR image)
    projector_power_dn: float = 1400.0  # white Lambertian, normal incidence, 1 m, pattern value 1
    ambient_dn: float = 10.0  # white Lambertian under ambient IR alone, emitter-on exposure
    emitter_off_gain: float = 4.0  # exposure gain of emitter-off frames (auto-exposure)
    camera_vignetting_power: float = 4.0  # cos^p of the camera ray angle
    electrons_per_dn: float = 4.0
    read_noise_dn: float = 1.5
    saturation_dn: int = 1023
    # optics
    psf_sigma_px: float = 0.6
    defocus_px_m: float = 1.2  # blur sigma grows by this × |1/z - 1/z_focus| (px · m)
    focus_distance_m: float = 1.5
    supersample: int = 2
    # depth engine
    match_window_px: int = 9
    match_sigma_px: float | None = None  # Gaussian weights inside the window (None: uniform)
    min_zncc: float = 0.6
    max_second_ratio: float = 0.9
    min_texture_dn: float = 1.5
    subpixel_steps: int = 8  # disparity steps per pixel of the 640 x 480 image
    # per-unit spreads (magnitudes; signs and axes are random)
    spread_fx_rel: float = 0.005
    spread_cxy_px: float = 3.0
    spread_baseline_m: float = 0.0005
    spread_projector_offset_m: float = 0.0003  # y and z of the projector centre
    spread_projector_rotation_deg: float = 0.1
    spread_projector_f_rel: float = 0.005
    reference_distance_error_m: tuple[float, float] = (0.004, 0.007)
    reference_tilt_deg: tuple[float, float] = (0.45, 1.1)
    fb_error_rel: tuple[float, float] = (0.001, 0.004)

    @property
    def pattern_size(self) -> tuple[int, int]:
        """``(width, height)`` of the projected pattern in projector pixels (3 × 3 tiles)."""
        return (3 * self.pattern_tile_px[0], 3 * self.pattern_tile_px[1])

    @property
    def fb_nominal(self) -> float:
        """The firmware's focal length × baseline (pixel · metre)."""
        return self.fx_nominal * self.baseline_nominal_m

    def nominal_camera(self) -> CameraModel:
        return CameraModel(self.width, self.height, self.fx_nominal, self.fx_nominal,
                           self.cx_nominal, self.cy_nominal)


PRESETS: dict[str, SensorPreset] = {
    "astra": SensorPreset(
        name="astra", vendor="Orbbec (simulated)", model="Astra", pattern="procedural",
        fx_nominal=570.0, projector_f_nominal=532.0, reference_distance_nominal_m=1.2,
        range_m=(0.6, 8.0), pattern_tile_px=(213, 160), pattern_seed=2016,
        reference_distance_error_m=(0.006, 0.010),
    ),
    "kinect": SensorPreset(
        name="kinect", vendor="Microsoft (simulated)", model="Kinect v1", pattern="kinect",
        fx_nominal=580.0, projector_f_nominal=527.0, reference_distance_nominal_m=1.0,
        range_m=(0.8, 4.0), pattern_tile_px=(211, 165), projector_power_dn=1350.0,
        # 1/8 px at the 1280 x 1024 sensor the Kinect matches on = 1/16 px at VGA: the depth
        # levels of a real Kinect (data/kinect-distReal.mat) are spaced z^2 / (16 f b)
        subpixel_steps=16,
        reference_distance_error_m=(0.0045, 0.007),
    ),
}


@dataclass(frozen=True)
class Unit:
    """One physical device: true optics and the factory errors of its depth firmware.

    - ``camera``: the TRUE IR camera intrinsics (what the recording reports, unless the
      scene has ``unit.intrinsics_error``: then ``Simulator.camera`` is reported).
    - ``projector_center_m``: the projector centre in the camera frame.
    - ``projector_rotation``: 3×3, camera axes → projector axes.
    - ``projector_f``: the TRUE projector focal length (pattern pixels).
    - ``reference_distance_m`` / ``reference_normal``: where the factory reference wall
      really was (plane ``n · x = d`` in the camera frame).
    - ``fb_firmware``: the focal length × baseline the firmware uses (nominal, slightly off).
    - ``z0_firmware_m``: the reference distance the firmware assumes (nominal).
    """

    seed: int
    camera: CameraModel
    projector_center_m: np.ndarray
    projector_rotation: np.ndarray
    projector_f: float
    reference_distance_m: float
    reference_normal: np.ndarray
    fb_firmware: float
    z0_firmware_m: float
    deviations: dict = field(default_factory=dict)

    @property
    def camera_to_projector(self) -> RigidTransform:
        r = self.projector_rotation
        return RigidTransform(r, -r @ self.projector_center_m)

    @property
    def fb_true(self) -> float:
        """True focal length × baseline along x (pixel · metre)."""
        return self.camera.fx * float(-self.projector_center_m[0])


def _signed(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.choice([-1.0, 1.0]) * rng.uniform(*lo_hi))


def sample_unit(preset: SensorPreset, seed: int, overrides: dict | None = None) -> Unit:
    """Sample a unit of ``preset`` from ``seed``; keys of ``overrides`` replace sampled values.

    Override keys (all optional): ``fx``, ``fy``, ``cx``, ``cy``, ``distortion``
    (Brown coefficients), ``baseline_m``, ``projector_offset_m`` ([y, z]),
    ``projector_rotation_deg`` (rotation vector, degrees), ``projector_f``,
    ``reference_distance_error_m``, ``reference_tilt_deg`` ([about x, about y]),
    ``fb_error`` (relative error of the firmware's f·b).
    """
    o = dict(overrides or {})
    rng = np.random.default_rng([int(seed), 0x51CA])
    fx = preset.fx_nominal * (1.0 + rng.uniform(-1, 1) * preset.spread_fx_rel)
    fy = fx * (1.0 + rng.uniform(-1, 1) * 5e-4)
    cx = preset.cx_nominal + rng.uniform(-1, 1) * preset.spread_cxy_px
    cy = preset.cy_nominal + rng.uniform(-1, 1) * preset.spread_cxy_px
    baseline = preset.baseline_nominal_m + rng.uniform(-1, 1) * preset.spread_baseline_m
    offset = rng.uniform(-1, 1, 2) * preset.spread_projector_offset_m
    axis = rng.normal(size=3)
    rot_deg = (axis / np.linalg.norm(axis) * rng.uniform(0.3, 1.0)
               * preset.spread_projector_rotation_deg)
    proj_f = preset.projector_f_nominal * (1.0 + rng.uniform(-1, 1) * preset.spread_projector_f_rel)
    dz0 = _signed(rng, preset.reference_distance_error_m)
    tilt_angle = rng.uniform(*preset.reference_tilt_deg)
    phi = rng.uniform(0, 2 * np.pi)
    tilt = [tilt_angle * np.cos(phi), tilt_angle * np.sin(phi)]
    fb_err = _signed(rng, preset.fb_error_rel)

    fx = float(o.pop("fx", fx))
    fy = float(o.pop("fy", fy))
    cx = float(o.pop("cx", cx))
    cy = float(o.pop("cy", cy))
    dist_coeffs = o.pop("distortion", None)
    baseline = float(o.pop("baseline_m", baseline))
    offset = np.asarray(o.pop("projector_offset_m", offset), dtype=np.float64).reshape(2)
    rot_deg = np.asarray(o.pop("projector_rotation_deg", rot_deg), dtype=np.float64).reshape(3)
    proj_f = float(o.pop("projector_f", proj_f))
    dz0 = float(o.pop("reference_distance_error_m", dz0))
    tilt = np.asarray(o.pop("reference_tilt_deg", tilt), dtype=np.float64).reshape(2)
    fb_err = float(o.pop("fb_error", fb_err))
    if o:
        raise ValueError(f"unknown unit fields: {', '.join(sorted(o))}")

    distortion = Distortion("brown", tuple(dist_coeffs)) if dist_coeffs else Distortion()
    camera = CameraModel(preset.width, preset.height, fx, fy, cx, cy, distortion)
    center = np.array([-baseline, offset[0], offset[1]])
    rotation = rotvec_to_matrix(np.deg2rad(rot_deg))
    # reference wall: tilt about x then y of the normal (0, 0, 1), through the point on the axis
    tx, ty = np.deg2rad(tilt)
    normal = rotvec_to_matrix(np.array([tx, ty, 0.0])) @ np.array([0.0, 0.0, 1.0])
    z0_true = preset.reference_distance_nominal_m + dz0
    ref_distance = float(normal @ np.array([0.0, 0.0, z0_true]))
    fb_true = fx * baseline
    deviations = {
        "fx": fx, "fy": fy, "cx": cx, "cy": cy, "baseline_m": baseline,
        "projector_offset_m": offset.tolist(), "projector_rotation_deg": rot_deg.tolist(),
        "projector_f": proj_f, "reference_distance_error_m": dz0,
        "reference_tilt_deg": tilt.tolist(), "fb_error": fb_err,
        "distortion": list(distortion.coeffs),
    }
    return Unit(
        seed=int(seed), camera=camera, projector_center_m=center, projector_rotation=rotation,
        projector_f=proj_f, reference_distance_m=ref_distance, reference_normal=normal,
        fb_firmware=fb_true * (1.0 + fb_err), z0_firmware_m=preset.reference_distance_nominal_m,
        deviations=deviations,
    )
