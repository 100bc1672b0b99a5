"""The forward model: scene + unit → IR and depth frames, true calibration and ground truth.

Per frame (see docs/readme/simulator.md for the model and its parameters):

1. ``supersample × supersample`` camera rays per pixel through the unit's TRUE
   intrinsics (with its distortion) → nearest hit over all objects (``raytrace``).
2. Emitter on: hit point → projector frame → pattern pixel → bilinear lookup in the
   oversampled pattern (cv2.remap); projector shadow test (segment from the
   projector centre to the point); irradiance ``P · S(u, v) · cos(incidence) / r²``.
   Always: ambient IR (``ambient_dn``; × ``emitter_off_gain`` when the emitter is off).
3. × albedo/texture (Lambertian) × camera vignetting, area-averaged to pixels.
4. Gaussian PSF + depth-dependent defocus, shot noise, read noise, 10-bit
   quantisation and saturation (``optics``).
5. Depth: block matching against the factory reference image, converted with the
   firmware's generic calibration (``depth_engine``).

Opt-in realism effects (scene ``unit.speckle``, ``unit.thermal``,
``unit.intrinsics_error``, material ``subsurface_sigma_m``; all off by default, and then
the output is bit-identical to the simulator without them): laser speckle multiplies the
projector light by ``1 − c + c·I`` (``I`` fully developed speckle of the surface point);
thermal drift renders live frames with a drifted projector pose (the factory reference
and the exported calibration keep the calibration-time pose); an intrinsics error makes
the recording and the exported calibration report perturbed intrinsics (rendering uses
the truth); subsurface scattering blurs the dots on a material by a Gaussian of
``σ_m · fx / z`` pixels inside that object's pixels; a laser wavelength drift scales the
live pattern's angles by ``1 + s`` about the projector's principal point
(:func:`pattern_scale`; the factory reference and the exported calibration keep
``s = 0``); a residual lens distortion is added to the TRUE lens the frames are rendered
with and left out of the reported camera model (:func:`residual_lens`).

Opt-in cardboard and optics (scene ``edge_radius_m`` / ``top_bulge_m`` on a box, the
``optics`` block; absent = unchanged, bit-identical): rounded edges and a bulged top are
traced exactly (:class:`RoundedBlock`); the optics block replaces preset fields (PSF σ,
defocus, supersampling, dot size, density, pattern family, noise), chooses the PSF shape
(Gaussian, pillbox, Gaussian + halo) and an ``exposure`` gain of the live frames.

Noise-free renders are cached per (shot, emitter); every frame draws its own
noise (seeded by ``seed`` and the frame index) and runs its own block matching.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace

import cv2
import numpy as np

from core.camera import CameraModel, Distortion
from core.primitives import Cuboid, Plane, Sphere
from core.sensor import Calibration, Projector
from core.transforms import RigidTransform, rotvec_to_matrix
from drivers.base import Frame
from drivers.sim.depth_engine import DepthEngine
from drivers.sim.optics import (
    albedo_at,
    blur_sigma_px,
    defocus,
    masked_blur,
    sensor_readout,
    speckle_intensity,
)
from drivers.sim.pattern import DotPattern, dot_pattern
from drivers.sim.presets import PRESETS, SensorPreset, Unit, sample_unit
from drivers.sim.raytrace import (
    Ball,
    Block,
    InfinitePlane,
    Rectangle,
    RoundedBlock,
    Shape,
    occluded,
    rows_times,
    trace,
)
from drivers.sim.scene import OPTICS_PRESET_FIELDS, Material, Scene, SceneObject

__all__ = ["Render", "Simulator", "distortion_residual_px", "pattern_scale", "perturbed_intrinsics",
           "residual_lens", "shape_of", "thermal_pose", "truth_of"]

DEPTH_UNIT_M = 0.001

# factory reference images by (preset, unit, projector power): a unit has one reference,
# whichever scene it looks at (bounded: a reference image is 1.2 MB)
_REFERENCES: dict[tuple, np.ndarray] = {}
_MAX_REFERENCES = 8
# supersampled camera rays by (camera model, supersampling): 29 MB each at VGA and 2 x 2
_RAYS: dict[tuple, np.ndarray] = {}
_MAX_RAYS = 4


def shape_of(obj: SceneObject) -> Shape:
    """The ray-tracer shape of a scene object."""
    g = obj.geometry
    if obj.type == "plane":
        return InfinitePlane(np.asarray(g["normal"]), float(g["distance_m"]))
    if obj.type == "board":
        return Rectangle(np.asarray(g["center_m"]), np.asarray(g["rotation"]),
                         np.asarray(g["size_m"]) / 2.0)
    if obj.type == "sphere":
        return Ball(np.asarray(g["center_m"]), float(g["radius_m"]))
    radius, bulge = float(g.get("edge_radius_m", 0.0)), float(g.get("top_bulge_m", 0.0))
    if radius > 0 or bulge > 0:  # cardboard (opt-in): the sharp Block otherwise
        return RoundedBlock(np.asarray(g["center_m"]), np.asarray(g["rotation"]),
                            np.asarray(g["size_m"]) / 2.0, radius, bulge)
    return Block(np.asarray(g["center_m"]), np.asarray(g["rotation"]),
                 np.asarray(g["size_m"]) / 2.0)


def truth_of(obj: SceneObject) -> dict:
    """Ground truth of one object: ``name``, ``kind``, ``type``, ``primitive`` (core), ``json``."""
    g = obj.geometry
    extra: dict = {}
    if obj.type == "plane":
        prim = Plane(g["normal"], g["distance_m"])
        kind = "plane"
    elif obj.type == "board":
        n = np.asarray(g["rotation"])[:, 2]
        prim = Plane(n, float(n @ np.asarray(g["center_m"])))
        kind = "plane"
        extra["board"] = {"center_m": np.asarray(g["center_m"]).tolist(),
                          "rotation": np.asarray(g["rotation"]).tolist(),
                          "size_m": np.asarray(g["size_m"]).tolist()}
    elif obj.type == "sphere":
        prim = Sphere(g["center_m"], g["radius_m"])
        kind = "sphere"
    else:
        prim = Cuboid(g["center_m"], g["rotation"], g["size_m"])
        kind = "cuboid"
        for key in ("edge_radius_m", "top_bulge_m"):  # cardboard: the nominal size stays
            if g.get(key, 0.0) > 0:
                extra[key] = float(g[key])
    return {"name": obj.name, "kind": kind, "type": obj.type, "primitive": prim,
            "json": prim.to_json(), **extra}


def perturbed_intrinsics(camera: CameraModel, fx_rel: float, cxy_px: float,
                         seed: int) -> CameraModel:
    """``camera`` as an imperfect intrinsics calibration reports it: ``fx`` and ``fy`` scaled by
    ``1 ± fx_rel`` (one sign: focal-length errors of a calibration are common to both axes),
    ``cx ± cxy_px`` and ``cy ± cxy_px`` (independent signs from ``seed``); distortion kept."""
    sign = np.random.default_rng([int(seed), 0x1E77]).choice([-1.0, 1.0], 3)
    scale = 1.0 + sign[0] * fx_rel
    return CameraModel(camera.width, camera.height, camera.fx * scale, camera.fy * scale,
                       camera.cx + sign[1] * cxy_px, camera.cy + sign[2] * cxy_px,
                       camera.distortion)


def thermal_pose(center_m: np.ndarray, rotation: np.ndarray, thermal: dict
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The projector pose at ``ΔT = thermal["delta_t_k"]`` from the calibration-time pose.

    ``center_m (3,)`` the projector centre in the camera frame (at ``x = -baseline``),
    ``rotation (3, 3)`` camera axes → projector axes. The baseline grows by
    ``baseline_m_per_k · ΔT`` (the centre moves to more negative x), y and z move by
    ``offset_m_per_k · ΔT``, and the projector turns by ``rotation_deg_per_k · ΔT``
    (a rotation vector in the camera frame): ``R' = R · exp(ω)``.
    Returns ``(center' (3,), R' (3, 3))``.
    """
    dt = float(thermal["delta_t_k"])
    shift = np.array([-thermal["baseline_m_per_k"], *np.asarray(thermal["offset_m_per_k"])]) * dt
    turn = rotvec_to_matrix(np.deg2rad(np.asarray(thermal["rotation_deg_per_k"]) * dt))
    return np.asarray(center_m, dtype=np.float64) + shift, np.asarray(rotation) @ turn


def pattern_scale(wavelength_drift: dict) -> float:
    """The live pattern's scale ``1 + s``, ``s = dλ/λ = nm_per_k · ΔT / wavelength_nm``.

    A diffractive optical element sends order ``(m, n)`` to the direction cosines
    ``(α, β) = (m λ / Λx, n λ / Λy)`` (the grating equation): both scale with ``λ`` — the
    pattern's angular scale, about the projector's principal point (its zero order).
    """
    dt = float(wavelength_drift["delta_t_k"])
    return 1.0 + float(wavelength_drift["nm_per_k"]) * dt / float(wavelength_drift["wavelength_nm"])


def residual_lens(camera: CameraModel, residual: dict) -> CameraModel:
    """``camera`` with the Brown coefficients ``residual`` (``k1 k2 p1 p2 k3``) added to its
    own: the true lens when the calibration's model lacks that part of the distortion."""
    if camera.distortion.model not in ("none", "brown"):
        raise ValueError(f"unit.residual_distortion needs a Brown or distortion-free camera, "
                         f"got {camera.distortion.model!r}")
    own = (*camera.distortion.coeffs, 0.0, 0.0, 0.0, 0.0, 0.0)[:5]
    add = [residual[k] for k in ("k1", "k2", "p1", "p2", "k3")]
    if not any(add):
        return camera
    return replace(camera, distortion=Distortion("brown", tuple(
        float(a + b) for a, b in zip(own, add, strict=True))))


def distortion_residual_px(true_camera: CameraModel, model: CameraModel) -> np.ndarray:
    """``(H, W, 2)`` where the true lens images the point that ``model`` puts at each pixel,
    minus that pixel: ``true.project(model.unproject(uv)) − uv`` (pixels)."""
    uv = model.pixel_grid()
    return true_camera.project(model.unproject(uv)) - uv


@dataclass(frozen=True)
class Render:
    """A noise-free render at pixel resolution.

    - ``signal_dn``: float32 ``(H, W)`` expected IR signal after blur (DN, unclipped).
    - ``labels``: int16 ``(H, W)`` index of the object covering the whole pixel, −1 for
      mixed pixels or background.
    - ``shadow``: bool ``(H, W)`` every sample of the pixel is in projector shadow
      (or outside the pattern) while lying on an object.
    - ``depth_m``: float64 ``(H, W)`` true z over the pixel (harmonic mean of its samples;
      inf where nothing is hit).
    """

    signal_dn: np.ndarray
    labels: np.ndarray
    shadow: np.ndarray
    depth_m: np.ndarray


class Simulator:
    """A simulated structured-light unit looking at a scene.

    ``seed`` seeds the per-frame noise; the unit (its true optics and factory
    errors) comes from the scene's ``unit`` block. ``preset`` overrides the
    scene's ``sensor`` (the ``sim://kinect`` URI does that).
    """

    def __init__(self, scene: Scene, seed: int = 0, preset: str | None = None) -> None:
        name = preset or scene.sensor
        if name not in PRESETS:
            raise ValueError(
                f"unknown sensor preset {name!r}; expected one of {', '.join(PRESETS)}")
        if isinstance(seed, bool) or int(seed) != seed or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        base = PRESETS[name]
        preset_optics = {k: v for k, v in scene.optics.items() if k in OPTICS_PRESET_FIELDS}
        if preset_optics:  # the scene's optics block replaces the preset's values
            base = replace(base, **preset_optics)
        # the simulator's own optics (absent: a Gaussian PSF, exposure 1)
        self.psf_shape: str = scene.optics.get("psf_shape", "gaussian")
        self.halo: tuple[float, float] = (float(scene.optics.get("halo_fraction", 0.1)),
                                          float(scene.optics.get("halo_sigma_px", 3.0)))
        self.exposure: float = float(scene.optics.get("exposure", 1.0))
        self.scene = scene
        self.seed = int(seed)
        self.preset: SensorPreset = base
        self.unit: Unit = sample_unit(base, scene.unit_seed, scene.unit_overrides)
        self.realism: dict = dict(scene.realism)
        model = self.unit.camera  # the camera model a calibration of the unit holds
        residual = self.realism.get("residual_distortion")
        if residual is not None:  # the true lens has more distortion than the model
            self.unit = replace(self.unit, camera=residual_lens(model, residual))
        err = self.realism.get("intrinsics_error")
        # the intrinsics the recording reports (rendering always uses self.unit.camera)
        self.camera = model if err is None else perturbed_intrinsics(
            model, err["fx_rel"], err["cxy_px"], err["seed"])
        drift = self.realism.get("wavelength_drift")
        # live frames' pattern scale (the factory reference is rendered at 1)
        self._live_scale = 1.0 if drift is None else pattern_scale(drift)
        thermal = self.realism.get("thermal")
        if thermal is None:
            self._live_center_m = self.unit.projector_center_m
            self._live_c2p = self.unit.camera_to_projector
        else:
            c, r = thermal_pose(self.unit.projector_center_m, self.unit.projector_rotation,
                                thermal)
            self._live_center_m = c
            self._live_c2p = RigidTransform(r, -r @ c)
        self.pattern: DotPattern = dot_pattern(base, base.projector_f_nominal)
        self.projector = Projector(self.pattern.width, self.pattern.height, self.unit.projector_f,
                                   (self.pattern.width - 1) / 2.0, (self.pattern.height - 1) / 2.0)
        light = scene.lighting
        self.projector_power_dn = float(light.get("projector_power_dn", base.projector_power_dn))
        self.ambient_dn = float(light.get("ambient_dn", base.ambient_dn))
        self.emitter_off_gain = float(light.get("emitter_off_gain", base.emitter_off_gain))
        self._rays: np.ndarray | None = None
        self._vignetting: np.ndarray | None = None
        self._cache: dict[tuple, Render] = {}
        self._engine: DepthEngine | None = None

    # -- public API ---------------------------------------------------------------------

    @property
    def n_frames(self) -> int:
        """Frames in one pass: two per shot (emitter off, on), else the scene's ``frames``."""
        return 2 * len(self.scene.shots) if self.scene.shots else self.scene.frames

    def shot_of(self, index: int) -> int | None:
        """The shot frame ``index`` shows (``None`` for a static scene)."""
        if not self.scene.shots:
            return None
        return (int(index) // 2) % len(self.scene.shots)

    def default_emitter(self, index: int) -> bool:
        """Shots alternate emitter off (even frames: checkerboard) and on; static scenes: on."""
        return bool(index % 2 == 1) if self.scene.shots else True

    def truth(self, index: int) -> list[dict]:
        """Ground truth of frame ``index``: one dict per object (see :func:`truth_of`)."""
        return [truth_of(o) for o in self.scene.objects_for_shot(self.shot_of(index))]

    def labels(self, index: int) -> np.ndarray:
        """Truth mask image of frame ``index``: int ``(H, W)``, the index (into ``truth(index)``)
        of the object that covers the whole pixel, −1 on mixed pixels and background."""
        return self.noise_free(self.shot_of(index), True).labels

    def object_mask(self, index: int, name: str) -> np.ndarray:
        """Bool ``(H, W)``: pixels of frame ``index`` entirely covered by object ``name``."""
        names = [t["name"] for t in self.truth(index)]
        if name not in names:
            raise KeyError(f"no object {name!r} in the scene (objects: {', '.join(names)})")
        return self.labels(index) == names.index(name)

    def shadow_mask(self, index: int) -> np.ndarray:
        """Bool ``(H, W)``: pixels on an object whose every sample gets no projector light
        (projector shadow, back-facing, or outside the pattern)."""
        return self.noise_free(self.shot_of(index), True).shadow

    def render(self, index: int, emitter: bool | None = None,
               device_timestamp_s: float | None = None) -> Frame:
        """Frame ``index``: IR (uint16, 10-bit), depth (uint16 mm, 0 invalid) and metadata."""
        ir, depth, plane = self.render_arrays(index, emitter)
        on = self.default_emitter(index) if emitter is None else bool(emitter)
        return Frame(
            ir=ir, depth=depth, depth_unit_m=DEPTH_UNIT_M,
            device_timestamp_s=float(index) / 30.0 if device_timestamp_s is None
            else float(device_timestamp_s),
            host_monotonic_ns=time.monotonic_ns(), sequence=int(index), emitter=on,
            camera=self.camera, reference_plane=plane, extra=self.frame_extra(index),
        )

    def frame_extra(self, index: int) -> dict:
        """Frame ``extra``: ``sim_truth`` (the truth as JSON) and ``sim`` (preset, seeds, shot)."""
        truth = [{k: v for k, v in t.items() if k != "primitive"} | {"primitive": t["json"]}
                 for t in self.truth(index)]
        for t in truth:
            t.pop("json")
        sim = {"preset": self.preset.name, "seed": self.seed, "unit_seed": self.unit.seed,
               "shot": self.shot_of(index), "scene": self.scene.name}
        if self.realism:
            sim["realism"] = self.realism_json()
        return {"sim_truth": truth, "sim": sim}

    def realism_json(self) -> dict:
        """The realism effects in force (JSON): the scene's parameters, plus the drifted
        projector pose and the true intrinsics where those effects are on."""
        out = {k: {f: (v.tolist() if isinstance(v, np.ndarray) else v) for f, v in d.items()}
               for k, d in self.realism.items()}
        if "thermal" in out:
            out["thermal"]["camera_to_projector"] = self._live_c2p.to_dict()
        if "intrinsics_error" in out:
            out["intrinsics_error"]["true_camera"] = self.unit.camera.to_dict()
        if "wavelength_drift" in out:
            out["wavelength_drift"]["scale"] = self._live_scale
        if "residual_distortion" in out:
            res = distortion_residual_px(self.unit.camera, self.camera)
            out["residual_distortion"]["true_camera"] = self.unit.camera.to_dict()
            out["residual_distortion"]["rms_px"] = float(
                np.sqrt(np.mean(np.sum(res**2, axis=-1))))
        return out

    def render_arrays(self, index: int, emitter: bool | None = None
                      ) -> tuple[np.ndarray, np.ndarray, Plane | None]:
        """``(ir uint16, depth uint16 mm, reference plane or None)`` of frame ``index``."""
        index = int(index)
        if index < 0:
            raise ValueError(f"frame index must be >= 0, got {index}")
        on = self.default_emitter(index) if emitter is None else bool(emitter)
        shot = self.shot_of(index)
        rend = self.noise_free(shot, on)
        rng = np.random.default_rng([self.seed, index, int(on)])
        p = self.preset
        ir = sensor_readout(rend.signal_dn, rng, p.electrons_per_dn, p.read_noise_dn,
                            p.saturation_dn)
        depth_m = self.depth_engine().compute(ir).depth_m
        depth = np.where(np.isfinite(depth_m), np.rint(depth_m / DEPTH_UNIT_M), 0)
        depth = np.clip(depth, 0, 65535).astype(np.uint16)
        return ir, depth, self.reference_plane(index)

    def reference_plane(self, index: int) -> Plane | None:
        """The known plane of frame ``index`` at checkerboard accuracy (≈ 0.05°, 0.5 mm) or None."""
        shot = self.shot_of(index)
        if shot is not None:
            name = self.scene.shots[shot].object
        elif self.scene.reference is not None:
            name = self.scene.reference
        else:
            return None
        obj = next(o for o in self.scene.objects_for_shot(shot) if o.name == name)
        true_plane = truth_of(obj)["primitive"]
        rng = np.random.default_rng([self.seed, 0xCB, 0 if shot is None else shot + 1])
        tilt = np.deg2rad(0.05) * rng.normal(size=3)
        n = rotvec_to_matrix(tilt) @ true_plane.normal
        return Plane(n, true_plane.distance_m + 0.0005 * rng.normal())

    def true_calibration(self) -> Calibration:
        """The unit's true calibration; the pattern is the native-resolution area average.

        The camera block is :attr:`camera` — the reported intrinsics, perturbed when the
        scene has ``unit.intrinsics_error`` — and the projector pose the calibration-time one
        (without ``unit.thermal``'s drift), as a real calibration of the unit would hold."""
        u = self.unit
        return Calibration(
            camera=self.camera, projector=self.projector,
            camera_to_projector=u.camera_to_projector,
            pattern=np.array(self.pattern.native, dtype=np.float32),
            quality={"source": "simulator ground truth"},
            extra={"sim": {"preset": self.preset.name, "unit_seed": u.seed,
                           "deviations": u.deviations}
                   | ({"realism": self.realism_json()} if self.realism else {})},
            device=self.device_info(),
        )

    def device_info(self) -> dict:
        """``{"vendor", "model", "serial"}`` of this simulated unit (the serial names the
        unit's seed, as ``slcapture simulate`` writes it into a recording)."""
        p = self.preset
        return {"vendor": p.vendor, "model": p.model,
                "serial": f"SIM-{p.name.upper()}-{self.unit.seed}"}

    # -- rendering ------------------------------------------------------------------------

    def _camera_rays(self) -> np.ndarray:
        """Rays (z = 1) through the ``s × s`` sub-pixel centres, ``(H·s·W·s, 3)``, row-major
        over the supersampled grid (shared between simulators of the same camera)."""
        if self._rays is None:
            s = self.preset.supersample
            key = (self.unit.camera, s)
            rays = _RAYS.get(key)
            if rays is None:
                h, w = self.unit.camera.height, self.unit.camera.width
                u = (np.arange(w * s) + 0.5) / s - 0.5
                v = (np.arange(h * s) + 0.5) / s - 0.5
                uu, vv = np.meshgrid(u, v)
                rays = self.unit.camera.unproject(np.stack([uu, vv], axis=-1)).reshape(-1, 3)
                rays.setflags(write=False)
                if len(_RAYS) >= _MAX_RAYS:
                    _RAYS.pop(next(iter(_RAYS)))
                _RAYS[key] = rays
            self._rays = rays
        return self._rays

    def _camera_vignetting(self) -> np.ndarray:
        """cos^p of each supersampled ray's angle to the optical axis (rays have z = 1)."""
        if self._vignetting is None:
            rays = self._camera_rays()
            cos_c = 1.0 / np.sqrt(np.einsum("ij,ij->i", rays, rays))
            self._vignetting = cos_c**self.preset.camera_vignetting_power
        return self._vignetting

    def noise_free(self, shot: int | None, emitter: bool) -> Render:
        """The cached noise-free render of a shot (``None``: the static scene)."""
        key = (shot, emitter)
        if key not in self._cache:
            objects = self.scene.objects_for_shot(shot)
            ambient = self.ambient_dn * (1.0 if emitter else self.emitter_off_gain)
            power = self.projector_power_dn
            if self.exposure != 1.0:  # live frames only: the factory reference keeps its own
                ambient, power = ambient * self.exposure, power * self.exposure
            self._cache[key] = self._render(objects, emitter, ambient, power)
        return self._cache[key]

    def _render(self, objects: tuple[SceneObject, ...], emitter: bool, ambient_dn: float,
                power_dn: float, live: bool = True) -> Render:
        """``live`` False: the calibration-time projector pose (the factory reference)."""
        p = self.preset
        s = p.supersample
        h, w = self.unit.camera.height, self.unit.camera.width
        rays = self._camera_rays()
        shapes = [shape_of(o) for o in objects]
        textured = [o.material.texture is not None for o in objects]
        hits = trace(shapes, np.zeros(3), rays, need_local=textured)
        hit = hits.index >= 0
        pts = hits.points[hit]
        nrm = hits.normals[hit]
        albedo = np.zeros(int(hit.sum()))
        idx_hit = hits.index[hit]
        local_hit = hits.local[hit] if any(textured) else None
        for k, o in enumerate(objects):
            sel = idx_hit == k
            if not np.any(sel):
                continue
            if textured[k]:
                albedo[sel] = albedo_at(o.material, local_hit[sel])
            else:
                albedo[sel] = o.material.albedo
        irradiance = np.full(len(pts), ambient_dn)
        lit = np.zeros(len(pts), dtype=bool)
        if emitter and len(pts):
            c2p = self._live_c2p if live else self.unit.camera_to_projector
            c_p = self._live_center_m if live else self.unit.projector_center_m
            pattern_value, inside = self._pattern_at(pts, c2p,
                                                     self._live_scale if live else 1.0)
            to_proj = c_p - pts
            r2 = np.einsum("ij,ij->i", to_proj, to_proj)
            cos_i = np.maximum(np.einsum("ij,ij->i", nrm, to_proj) / np.sqrt(r2), 0.0)
            shadow = occluded(shapes, c_p, pts)
            lit = inside & ~shadow & (cos_i > 0)
            light = power_dn * pattern_value * cos_i / r2
            speckle = self.realism.get("speckle")
            if speckle is not None and speckle["contrast"] > 0:
                c = speckle["contrast"]
                light *= (1.0 - c) + c * speckle_intensity(pts, speckle["grain_m"],
                                                           speckle["seed"])
            irradiance += np.where(lit, light, 0.0)
        signal_ss = np.zeros(len(rays), dtype=np.float32)
        signal_ss[hit] = albedo * irradiance * self._camera_vignetting()[hit]
        signal = cv2.resize(signal_ss.reshape(h * s, w * s), (w, h), interpolation=cv2.INTER_AREA)
        inv_z_ss = np.zeros(len(rays), dtype=np.float32)
        inv_z_ss[hit] = 1.0 / hits.t[hit]
        inv_z = cv2.resize(inv_z_ss.reshape(h * s, w * s), (w, h), interpolation=cv2.INTER_AREA)
        with np.errstate(divide="ignore"):
            depth_px = np.where(inv_z > 0, 1.0 / inv_z.astype(np.float64), np.inf)
        # labels: the object covering all samples of a pixel
        lab = hits.index.reshape(h, s, w, s)
        first = lab[:, 0, :, 0]
        same = np.all(lab == first[:, None, :, None], axis=(1, 3))
        labels = np.where(same, first, -1).astype(np.int16)
        for k, o in enumerate(objects):  # subsurface scattering: σ on the surface → pixels
            sigma_m = o.material.subsurface_sigma_m
            inside_k = labels == k
            if sigma_m > 0 and np.any(inside_k):
                sigma_k = sigma_m * self.unit.camera.fx / np.where(inside_k, depth_px, 1.0)
                signal = masked_blur(signal, inside_k, sigma_k)
        sigma = blur_sigma_px(depth_px, p.psf_sigma_px, p.defocus_px_m, p.focus_distance_m)
        if self.psf_shape == "gaussian":
            signal = defocus(signal, sigma)
        else:
            signal = defocus(signal, sigma, shape=self.psf_shape, halo_fraction=self.halo[0],
                             halo_sigma_px=self.halo[1])
        unlit = np.ones(len(rays), dtype=bool)
        if emitter:
            unlit[np.flatnonzero(hit)[lit]] = False
            unlit[~hit] = False
            shadow_px = np.all(unlit.reshape(h, s, w, s), axis=(1, 3))
        else:
            shadow_px = np.zeros((h, w), dtype=bool)
        return Render(signal_dn=signal.astype(np.float32), labels=labels, shadow=shadow_px,
                      depth_m=depth_px)

    def _pattern_at(self, points_c: np.ndarray, c2p: RigidTransform, scale: float = 1.0
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Pattern value (oversampled image, bilinear) at camera-frame points ``(N, 3)``
        for the projector pose ``c2p`` (camera → projector). ``scale`` ≠ 1: the pattern's
        direction cosines (to the projector's x and y axes) are ``scale`` × those of the
        pinhole projector at calibration time (:func:`pattern_scale`)."""
        pts_p = rows_times(points_c, c2p.rotation.T) + c2p.translation_m
        pr = self.projector
        if scale != 1.0:  # the direction the pattern pixel had at calibration time
            cosines = pts_p[:, :2] / (np.sqrt(np.einsum("ij,ij->i", pts_p, pts_p))[:, None]
                                      * scale)
            gamma = np.sqrt(np.maximum(1.0 - np.einsum("ij,ij->i", cosines, cosines), 0.0))
            pts_p = np.column_stack([cosines, np.where(pts_p[:, 2] > 0, gamma, pts_p[:, 2])])
        z = pts_p[:, 2]
        front = z > 1e-6
        inv_z = np.where(front, 1.0 / np.where(front, z, 1.0), np.nan)
        u = pr.f * pts_p[:, 0] * inv_z + pr.cx
        v = pr.f * pts_p[:, 1] * inv_z + pr.cy
        inside = front & (u >= -0.5) & (u <= pr.width - 0.5) & (v >= -0.5) & (v <= pr.height - 0.5)
        s = self.pattern.oversample
        n = len(u)
        cols = 4096
        rows = -(-n // cols)
        mapx = np.full(rows * cols, -10.0, dtype=np.float32)
        mapy = np.full(rows * cols, -10.0, dtype=np.float32)
        mapx[:n] = np.where(front, (u + 0.5) * s - 0.5, -10.0)
        mapy[:n] = np.where(front, (v + 0.5) * s - 0.5, -10.0)
        # cv2.remap wants float32 maps of at most SHRT_MAX columns: lay the points out in rows
        value = cv2.remap(self.pattern.fine, mapx.reshape(rows, cols), mapy.reshape(rows, cols),
                          interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0.0).reshape(-1)[:n]
        return value.astype(np.float64), inside

    # -- the device's depth pipeline -------------------------------------------------------

    def reference_image(self) -> np.ndarray:
        """The factory reference IR image (float32): a white wall at the unit's TRUE reference pose,
        dark room, averaged exposures (a quarter of the frame noise)."""
        speckle = self.realism.get("speckle")
        key = (self.preset, self.unit.seed, json.dumps(self.unit.deviations, sort_keys=True),
               self.projector_power_dn, json.dumps(speckle, sort_keys=True),
               self.unit.camera.distortion)  # the true lens (with a residual distortion)
        cached = _REFERENCES.get(key)
        if cached is not None:
            return cached
        wall = SceneObject("factory_wall", "plane",
                           {"normal": self.unit.reference_normal,
                            "distance_m": self.unit.reference_distance_m}, Material(albedo=1.0))
        rend = self._render((wall,), True, 0.0, self.projector_power_dn, live=False)
        rng = np.random.default_rng([self.unit.seed, 0xFAC7])
        p = self.preset
        ref = sensor_readout(rend.signal_dn, rng, p.electrons_per_dn, p.read_noise_dn,
                             p.saturation_dn, noise_scale=0.25).astype(np.float32)
        ref.setflags(write=False)
        if len(_REFERENCES) >= _MAX_REFERENCES:
            _REFERENCES.pop(next(iter(_REFERENCES)))
        _REFERENCES[key] = ref
        return ref

    def depth_engine(self) -> DepthEngine:
        if self._engine is None:
            p = self.preset
            self._engine = DepthEngine(
                self.reference_image(), fb_px_m=self.unit.fb_firmware,
                z0_m=self.unit.z0_firmware_m, range_m=p.range_m, window_px=p.match_window_px,
                min_zncc=p.min_zncc, max_second_ratio=p.max_second_ratio,
                min_texture_dn=p.min_texture_dn, subpixel_steps=p.subpixel_steps,
                window_sigma_px=p.match_sigma_px)
        return self._engine
