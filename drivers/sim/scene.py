"""The scene file (``slcapture.scene/1``): sensor preset, unit, lighting, objects and shots.

```json
{"format": "slcapture.scene/1",
 "name": "box_on_floor",
 "sensor": "astra",                      // or "kinect"
 "unit": {"seed": 3, "fb_error": 0.002},  // seed + optional explicit deviations (presets.py)
 "lighting": {"ambient_dn": 10, "emitter_off_gain": 4},
 "frames": 1,                              // static scenes: frames per recording
 "reference": "wall",                      // optional: frames carry this plane (perturbed)
 "objects": [
   {"name": "wall", "type": "plane", "normal": [0, 0, 1], "distance_m": 1.2,
    "material": {"albedo": 0.9}},
   {"name": "board", "type": "board", "center_m": [0, 0, 1], "rotvec_deg": [0, 10, 0],
    "size_m": [0.4, 0.3], "material": {"albedo": 0.9, "texture":
      {"type": "checker", "square_m": 0.03, "squares": [9, 7], "dark_albedo": 0.05}}},
   {"name": "ball", "type": "sphere", "center_m": [0, 0, 1], "radius_m": 0.105},
   {"name": "box", "type": "box", "center_m": [0, 0, 1], "rotation": [[1,0,0],[0,1,0],[0,0,1]],
    "size_m": [0.324, 0.264, 0.1]}],
 "shots": [{"object": "board", "center_m": [0, 0, 0.8], "rotvec_deg": [5, 0, 0]}]}
```

Geometry follows DESIGN.md (camera frame, metres): planes ``n · x = d``
(``d > 0``), boards and boxes by centre and rotation (columns = the object's
axes; a board's normal is its third column), spheres by centre and radius.
A rotation may be given as ``rotation`` (3×3) or ``rotvec_deg`` (axis × angle).
Materials: ``albedo`` in [0, 1] and an optional ``texture``: ``checker``
(``square_m``, ``squares`` [columns, rows] or unbounded if absent, ``dark_albedo``,
``offset_m`` [x, y]) or ``noise`` (``scale_m``, ``contrast`` in [0, 1], ``seed``).
Textures are solid, in object coordinates (a board's x, y; a plane's in-plane axes).
A material may scatter light under its surface: ``subsurface_sigma_m`` (metres on the
surface, default 0) blurs the dots on it (wood, foam, cardboard).

Opt-in realism effects of the unit (absent = off, the output is unchanged):
``unit.speckle`` = ``{contrast (0..1, required), grain_m (1e-3), seed (0)}``;
``unit.thermal`` = ``{delta_t_k (required), baseline_m_per_k (1.7e-6), offset_m_per_k
([y, z], [0, 0]), rotation_deg_per_k ([0, 5e-4, 0])}`` — the projector pose the frames
are rendered with, relative to the calibration-time pose; ``unit.intrinsics_error`` =
``{fx_rel (0.003), cxy_px (1.0), seed (0)}`` — the error of the intrinsics the recording
and the exported calibration report (rendering uses the truth);
``unit.wavelength_drift`` = ``{delta_t_k (required), nm_per_k (0.25), wavelength_nm (830)}``
— live frames project the pattern with its angular scale × ``1 + nm_per_k · ΔT /
wavelength_nm`` (a DOE's diffraction angles scale with the wavelength; the factory
reference and the exported calibration keep the calibration-time scale);
``unit.residual_distortion`` = ``{k1, k2, p1, p2, k3}`` (Brown, each 0 by default) — added to
the TRUE lens the frames are rendered with, absent from the camera model the recording and
the exported calibration carry. See
docs/readme/simulator.md, "Realism effects (opt-in)".

Cardboard (opt-in, absent = a sharp box): a ``box`` may have ``edge_radius_m`` (0–0.02 m,
its four vertical and four top edges rounded to that radius; the bottom edges stay sharp,
the box stands on them) and ``top_bulge_m`` (0–0.02 m, the top face raised by
``b · cos(π x / l) · cos(π y / w)`` in box coordinates: ``b`` at its centre, 0 at its
edges). The ground truth stays the nominal ``size_m``.

Opt-in optics of the unit (a top-level ``optics`` block; absent = the preset's, output
unchanged): ``psf_sigma_px``, ``defocus_px_m``, ``focus_distance_m``, ``supersample``,
``dot_sigma_px``, ``pattern_density`` (procedural patterns), ``pattern`` (``procedural``
or ``kinect``: the real Kinect capture), ``read_noise_dn``, ``electrons_per_dn`` replace
the preset's values; ``psf_shape`` (``gaussian``, ``pillbox`` — a uniform disc of radius
2σ, the same σ per axis — or ``halo``: ``(1 − halo_fraction)`` of the Gaussian plus
``halo_fraction`` (0.1) of a wide Gaussian of ``halo_sigma_px`` (3 px)); ``exposure``
(gain of the live frames' signal, ambient and projector alike; the factory reference
keeps its exposure).

A scene with ``shots`` is a calibration sequence: shot ``k`` moves the named
object to the pose given (``normal``/``distance_m`` for a plane, ``center_m``
and a rotation for a board) and becomes frames ``2k`` (emitter off) and
``2k + 1`` (emitter on).

Errors raise :class:`SceneError` naming the file and the field.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from core import plausible
from core.formats import FormatError
from core.transforms import is_rotation, rotvec_to_matrix

__all__ = ["OPTICS_PRESET_FIELDS", "SCENE_FORMAT", "Material", "Scene", "SceneError",
           "SceneObject", "Shot", "Texture", "load_scene", "parse_scene"]

SCENE_FORMAT = "slcapture.scene/1"
OBJECT_TYPES = ("plane", "board", "sphere", "box")
_TOP_KEYS = ("format", "name", "description", "sensor", "unit", "lighting", "optics", "frames",
             "reference", "objects", "shots")
_LIGHTING_KEYS = ("ambient_dn", "emitter_off_gain", "projector_power_dn")


class SceneError(ValueError):
    """A scene file is malformed; the message names the file and the field."""


@dataclass(frozen=True)
class Texture:
    """``kind``: ``checker`` or ``noise``; ``params`` as in the module docstring."""

    kind: str
    params: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Material:
    """``subsurface_sigma_m``: standard deviation (metres, on the surface) of the extra blur
    of projected dots by light scattered inside the material (0: an opaque surface)."""

    albedo: float = 0.9
    texture: Texture | None = None
    subsurface_sigma_m: float = 0.0


@dataclass(frozen=True)
class SceneObject:
    """One object; ``geometry`` holds float64 arrays for the fields of its type."""

    name: str
    type: str
    geometry: dict
    material: Material


@dataclass(frozen=True)
class Shot:
    name: str
    object: str
    pose: dict


@dataclass(frozen=True)
class Scene:
    source: str
    name: str
    sensor: str
    unit_seed: int
    unit_overrides: dict
    lighting: dict
    objects: tuple[SceneObject, ...]
    shots: tuple[Shot, ...] = ()
    frames: int = 1
    reference: str | None = None
    realism: dict = field(default_factory=dict)  # unit.speckle / thermal / ... (_REALISM_KEYS)
    optics: dict = field(default_factory=dict)  # the scene's "optics" block (_OPTICS_KEYS)

    def object(self, name: str) -> SceneObject:
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise KeyError(name)

    def objects_for_shot(self, shot: int | None) -> tuple[SceneObject, ...]:
        """The objects with shot ``shot``'s pose applied (``None``: the static scene)."""
        if shot is None or not self.shots:
            return self.objects
        s = self.shots[shot % len(self.shots)]
        return tuple(
            replace(o, geometry={**o.geometry, **s.pose}) if o.name == s.object else o
            for o in self.objects
        )


# -- parsing ------------------------------------------------------------------------------


def _shown(v) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


class _Ctx:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, where: str, msg: str) -> SceneError:
        return SceneError(f"{self.source}: {where}: {msg}")

    def number(self, d: dict, key: str, where: str, *, lo: float | None = None,
               hi: float | None = None, positive: bool = False, default=None) -> float:
        if key not in d:
            if default is not None:
                return float(default)
            raise self.fail(f"{where}.{key}", "missing (expected a number)")
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.fail(f"{where}.{key}", f"expected a finite number, got {_shown(v)}")
        try:
            v = float(v)
        except OverflowError:
            raise self.fail(f"{where}.{key}", f"expected a finite number, got a "
                                              f"{len(str(abs(d[key])))}-digit integer") from None
        if not np.isfinite(v):
            raise self.fail(f"{where}.{key}", f"expected a finite number, got {v!r}")
        if positive and v <= 0:
            raise self.fail(f"{where}.{key}", f"expected a positive number, got {v}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise self.fail(f"{where}.{key}", f"expected a number in [{lo}, {hi}], got {v}")
        return v

    def vector(self, d: dict, key: str, where: str, n: int) -> np.ndarray:
        if key not in d:
            raise self.fail(f"{where}.{key}", f"missing (expected {n} numbers)")
        v = d[key]
        ok = isinstance(v, list) and len(v) == n and all(map(plausible.is_finite_number, v))
        if not ok:
            raise self.fail(f"{where}.{key}",
                            f"expected a list of {n} finite numbers, got {_shown(v)}")
        return np.array(v, dtype=np.float64)

    def rotation(self, d: dict, where: str) -> np.ndarray:
        if "rotation" in d and "rotvec_deg" in d:
            raise self.fail(where, "give either 'rotation' or 'rotvec_deg', not both")
        if "rotation" in d:
            try:
                r = np.array(d["rotation"], dtype=np.float64)
            except (TypeError, ValueError):
                raise self.fail(f"{where}.rotation", "expected a 3x3 list of numbers") from None
            if r.shape != (3, 3) or not is_rotation(r, tol=1e-5):
                raise self.fail(f"{where}.rotation",
                                "expected a 3x3 rotation matrix (orthonormal, det +1)")
            u, _, vt = np.linalg.svd(r)
            return u @ vt
        if "rotvec_deg" in d:
            return rotvec_to_matrix(np.deg2rad(self.vector(d, "rotvec_deg", where, 3)))
        return np.eye(3)


def _parse_texture(ctx: _Ctx, t, where: str) -> Texture | None:
    if t is None:
        return None
    if not isinstance(t, dict):
        raise ctx.fail(where, f"expected an object, got {type(t).__name__}")
    kind = t.get("type")
    if kind == "checker":
        params = {
            "square_m": ctx.number(t, "square_m", where, positive=True),
            "dark_albedo": ctx.number(t, "dark_albedo", where, lo=0.0, hi=1.0, default=0.05),
            "offset_m": (ctx.vector(t, "offset_m", where, 2) if "offset_m" in t
                         else np.zeros(2)),
        }
        if "squares" in t:
            sq = t["squares"]
            if not (isinstance(sq, list) and len(sq) == 2
                    and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in sq)):
                raise ctx.fail(f"{where}.squares", f"expected [columns, rows] positive integers, "
                                                   f"got {sq!r}")
            params["squares"] = (int(sq[0]), int(sq[1]))
        return Texture("checker", params)
    if kind == "noise":
        seed = t.get("seed", 0)
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise ctx.fail(f"{where}.seed", f"expected a non-negative integer, got {seed!r}")
        return Texture("noise", {
            "scale_m": ctx.number(t, "scale_m", where, positive=True),
            "contrast": ctx.number(t, "contrast", where, lo=0.0, hi=1.0, default=0.5),
            "seed": seed,
        })
    raise ctx.fail(f"{where}.type", f"expected 'checker' or 'noise', got {kind!r}")


def _parse_geometry(ctx: _Ctx, typ: str, o: dict, where: str) -> dict:
    if typ == "plane":
        n = ctx.vector(o, "normal", where, 3)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            raise ctx.fail(f"{where}.normal", "must not be zero")
        d = ctx.number(o, "distance_m", where, positive=True)
        return {"normal": n / norm, "distance_m": d}
    if typ == "board":
        size = ctx.vector(o, "size_m", where, 2)
        if np.any(size <= 0):
            raise ctx.fail(f"{where}.size_m", f"expected positive sizes, got {size.tolist()}")
        return {"center_m": ctx.vector(o, "center_m", where, 3),
                "rotation": ctx.rotation(o, where), "size_m": size}
    if typ == "sphere":
        return {"center_m": ctx.vector(o, "center_m", where, 3),
                "radius_m": ctx.number(o, "radius_m", where, positive=True)}
    size = ctx.vector(o, "size_m", where, 3)
    if np.any(size <= 0):
        raise ctx.fail(f"{where}.size_m", f"expected positive sizes, got {size.tolist()}")
    geometry = {"center_m": ctx.vector(o, "center_m", where, 3),
                "rotation": ctx.rotation(o, where), "size_m": size}
    # cardboard: rounded vertical and top edges, a top bulged up at its centre (opt-in)
    if "edge_radius_m" in o:
        r = ctx.number(o, "edge_radius_m", where, lo=0.0, hi=0.02)
        if r >= 0.5 * float(np.min(size)):
            raise ctx.fail(f"{where}.edge_radius_m",
                           f"expected less than half the smallest size ({np.min(size) / 2}), "
                           f"got {r}")
        geometry["edge_radius_m"] = r
    if "top_bulge_m" in o:
        geometry["top_bulge_m"] = ctx.number(o, "top_bulge_m", where, lo=0.0, hi=0.02)
    return geometry


def _parse_object(ctx: _Ctx, o, i: int) -> SceneObject:
    where = f"objects[{i}]"
    if not isinstance(o, dict):
        raise ctx.fail(where, f"expected an object, got {type(o).__name__}")
    typ = o.get("type")
    if typ not in OBJECT_TYPES:
        raise ctx.fail(f"{where}.type", f"expected one of {', '.join(OBJECT_TYPES)}, got {typ!r}")
    name = o.get("name", f"{typ}{i}")
    if not isinstance(name, str) or not name:
        raise ctx.fail(f"{where}.name", f"expected a non-empty string, got {name!r}")
    m = o.get("material", {})
    if not isinstance(m, dict):
        raise ctx.fail(f"{where}.material", f"expected an object, got {type(m).__name__}")
    material = Material(
        albedo=ctx.number(m, "albedo", f"{where}.material", lo=0.0, hi=1.0, default=0.9),
        texture=_parse_texture(ctx, m.get("texture"), f"{where}.material.texture"),
        subsurface_sigma_m=ctx.number(m, "subsurface_sigma_m", f"{where}.material", lo=0.0,
                                      hi=0.05, default=0.0),
    )
    return SceneObject(name=name, type=typ, geometry=_parse_geometry(ctx, typ, o, where),
                       material=material)


def _parse_shot(ctx: _Ctx, s, i: int, objects: dict[str, SceneObject]) -> Shot:
    where = f"shots[{i}]"
    if not isinstance(s, dict):
        raise ctx.fail(where, f"expected an object, got {type(s).__name__}")
    name = s.get("object")
    if name not in objects:
        raise ctx.fail(f"{where}.object",
                       f"expected the name of an object ({', '.join(objects)}), got {name!r}")
    obj = objects[name]
    if obj.type == "plane":
        pose = _parse_geometry(ctx, "plane", s, where)
    elif obj.type == "board":
        pose = {"center_m": ctx.vector(s, "center_m", where, 3), "rotation": ctx.rotation(s, where)}
    else:
        raise ctx.fail(f"{where}.object",
                       f"shots move a plane or a board, {name!r} is a {obj.type}")
    return Shot(name=str(s.get("name", f"shot{i}")), object=name, pose=pose)


def parse_scene(data, source: str = "<scene>") -> Scene:
    """Validate a scene document (already JSON-decoded) and build a :class:`Scene`."""
    from drivers.sim.presets import PRESETS

    ctx = _Ctx(source)
    if not isinstance(data, dict):
        raise ctx.fail("top level", f"expected a JSON object, got {type(data).__name__}")
    if data.get("format") != SCENE_FORMAT:
        raise ctx.fail("format", f"expected {SCENE_FORMAT!r}, got {data.get('format')!r}")
    for key in data:
        if key not in _TOP_KEYS:
            raise ctx.fail(key, f"unknown field; expected {', '.join(_TOP_KEYS)}")
    sensor = data.get("sensor", "astra")
    if sensor not in PRESETS:
        raise ctx.fail("sensor", f"expected one of {', '.join(PRESETS)}, got {sensor!r}")
    unit = data.get("unit", {})
    if not isinstance(unit, dict):
        raise ctx.fail("unit", f"expected an object, got {type(unit).__name__}")
    unit = dict(unit)
    seed = unit.pop("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ctx.fail("unit.seed", f"expected a non-negative integer, got {seed!r}")
    realism = {key: _parse_realism(ctx, key, unit.pop(key)) for key in _REALISM_KEYS
               if key in unit}
    _check_unit(ctx, unit, PRESETS[sensor].width, PRESETS[sensor].height)
    lighting = data.get("lighting", {})
    if not isinstance(lighting, dict):
        raise ctx.fail("lighting", f"expected an object, got {type(lighting).__name__}")
    for key in lighting:
        if key not in _LIGHTING_KEYS:
            raise ctx.fail(f"lighting.{key}",
                           f"unknown field; expected {', '.join(_LIGHTING_KEYS)}")
        ctx.number(lighting, key, "lighting", lo=0.0)
    lighting = {k: float(v) for k, v in lighting.items()}
    optics = _parse_optics(ctx, data.get("optics", {}))
    objs = data.get("objects")
    if not isinstance(objs, list) or not objs:
        raise ctx.fail("objects", "expected a non-empty list of objects")
    objects = [_parse_object(ctx, o, i) for i, o in enumerate(objs)]
    by_name: dict[str, SceneObject] = {}
    for i, o in enumerate(objects):
        if o.name in by_name:
            raise ctx.fail(f"objects[{i}].name", f"duplicate name {o.name!r}")
        by_name[o.name] = o
    shots_raw = data.get("shots", [])
    if not isinstance(shots_raw, list):
        raise ctx.fail("shots", "expected a list of shots")
    shots = tuple(_parse_shot(ctx, s, i, by_name) for i, s in enumerate(shots_raw))
    frames = data.get("frames", 1)
    if not isinstance(frames, int) or isinstance(frames, bool) or frames < 1:
        raise ctx.fail("frames", f"expected a positive integer, got {frames!r}")
    reference = data.get("reference")
    if reference is not None and (reference not in by_name
                                  or by_name[reference].type not in ("plane", "board")):
        raise ctx.fail("reference", f"expected the name of a plane or board, got {reference!r}")
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise ctx.fail("name", f"expected a string, got {name!r}")
    return Scene(source=source, name=name, sensor=sensor, unit_seed=seed, unit_overrides=unit,
                 lighting=lighting, objects=tuple(objects), shots=shots, frames=frames,
                 reference=reference, realism=realism, optics=optics)


_UNIT_SHAPES = {"fx": 0, "fy": 0, "cx": 0, "cy": 0, "baseline_m": 0, "projector_f": 0,
                "reference_distance_error_m": 0, "fb_error": 0, "projector_offset_m": 2,
                "projector_rotation_deg": 3, "reference_tilt_deg": 2, "distortion": -1}


# opt-in realism effects of the unit (all off unless given): field → (default, lo, hi, size)
# size 0 = a number, n > 0 = a list of n numbers, -1 = a non-negative integer
_REALISM_KEYS: dict[str, dict[str, tuple]] = {
    "speckle": {"contrast": (None, 0.0, 1.0, 0), "grain_m": (0.001, 1e-5, 0.1, 0),
                "seed": (0, 0, None, -1)},
    "thermal": {"delta_t_k": (None, -100.0, 100.0, 0),
                "baseline_m_per_k": (1.7e-6, -1e-4, 1e-4, 0),
                "offset_m_per_k": ([0.0, 0.0], -1e-4, 1e-4, 2),
                "rotation_deg_per_k": ([0.0, 5e-4, 0.0], -0.01, 0.01, 3)},
    "intrinsics_error": {"fx_rel": (0.003, 0.0, 0.05, 0), "cxy_px": (1.0, 0.0, 20.0, 0),
                         "seed": (0, 0, None, -1)},
    "wavelength_drift": {"delta_t_k": (None, -100.0, 100.0, 0),
                         "nm_per_k": (0.25, -2.0, 2.0, 0),
                         "wavelength_nm": (830.0, 300.0, 2000.0, 0)},
    "residual_distortion": {"k1": (0.0, -0.5, 0.5, 0), "k2": (0.0, -0.5, 0.5, 0),
                            "p1": (0.0, -0.05, 0.05, 0), "p2": (0.0, -0.05, 0.05, 0),
                            "k3": (0.0, -0.5, 0.5, 0)},
}


def _parse_realism(ctx: _Ctx, key: str, value) -> dict:
    """``unit.speckle`` / ``thermal`` / ``intrinsics_error`` / ``wavelength_drift`` /
    ``residual_distortion`` → validated floats."""
    where = f"unit.{key}"
    if not isinstance(value, dict):
        raise ctx.fail(where, f"expected an object, got {type(value).__name__}")
    spec = _REALISM_KEYS[key]
    for k in value:
        if k not in spec:
            raise ctx.fail(f"{where}.{k}", f"unknown field; expected {', '.join(spec)}")
    out: dict = {}
    for k, (default, lo, hi, size) in spec.items():
        if k not in value and default is None:
            raise ctx.fail(f"{where}.{k}", "missing (expected a number)")
        if size == -1:
            v = value.get(k, default)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ctx.fail(f"{where}.{k}", f"expected a non-negative integer, got {v!r}")
            out[k] = int(v)
        elif size == 0:
            out[k] = ctx.number(value, k, where, lo=lo, hi=hi, default=default)
        else:
            v = ctx.vector(value, k, where, size) if k in value else np.array(default, float)
            if np.any(v < lo) or np.any(v > hi):
                raise ctx.fail(f"{where}.{k}", f"expected numbers in [{lo}, {hi}], "
                                               f"got {v.tolist()}")
            out[k] = v
    return out


#: plausible ranges of the unit's explicit deviations (``core.plausible`` for the camera-wide
#: ones): a finite but absurd value (``fx: 1e-6``) would hang the defocus blur or measure nothing
_UNIT_RANGES = {"baseline_m": (*plausible.BASELINE_M, "m"),
                "reference_distance_error_m": (-0.5, 0.5, "m"), "fb_error": (-0.5, 0.5, ""),
                "projector_offset_m": (-0.1, 0.1, "m"), "projector_rotation_deg": (-30, 30, "deg"),
                "reference_tilt_deg": (-30, 30, "deg"), "distortion": (-10.0, 10.0, "")}


# the scene's "optics" block: field → (lo, hi) for numbers, a tuple of choices for strings,
# (lo, hi, int) for integers. Preset fields replace the preset's; the others are the
# simulator's own (psf_shape, halo_*, exposure).
_OPTICS_KEYS: dict[str, tuple] = {
    "psf_sigma_px": (0.05, 5.0), "defocus_px_m": (0.0, 20.0), "focus_distance_m": (0.2, 20.0),
    "psf_shape": ("gaussian", "pillbox", "halo"), "halo_fraction": (0.0, 0.5),
    "halo_sigma_px": (0.5, 20.0), "supersample": (1, 6, int), "dot_sigma_px": (0.05, 3.0),
    "pattern_density": (0.02, 0.3), "pattern": ("procedural", "kinect"),
    "exposure": (0.01, 4.0), "read_noise_dn": (0.0, 20.0), "electrons_per_dn": (0.1, 100.0),
}
OPTICS_PRESET_FIELDS = ("psf_sigma_px", "defocus_px_m", "focus_distance_m", "supersample",
                        "dot_sigma_px", "pattern_density", "pattern", "read_noise_dn",
                        "electrons_per_dn")


def _parse_optics(ctx: _Ctx, optics) -> dict:
    """The ``optics`` block → validated values (absent: ``{}``, the preset's optics)."""
    if not isinstance(optics, dict):
        raise ctx.fail("optics", f"expected an object, got {type(optics).__name__}")
    out: dict = {}
    for key, value in optics.items():
        spec = _OPTICS_KEYS.get(key)
        if spec is None:
            raise ctx.fail(f"optics.{key}", f"unknown field; expected {', '.join(_OPTICS_KEYS)}")
        if isinstance(spec[0], str):
            if value not in spec:
                raise ctx.fail(f"optics.{key}", f"expected one of {', '.join(spec)}, got {value!r}")
            out[key] = value
        elif len(spec) == 3:
            if not isinstance(value, int) or isinstance(value, bool) or not (
                    spec[0] <= value <= spec[1]):
                raise ctx.fail(f"optics.{key}", f"expected an integer in [{spec[0]}, {spec[1]}], "
                                                f"got {value!r}")
            out[key] = int(value)
        else:
            out[key] = ctx.number(optics, key, "optics", lo=spec[0], hi=spec[1])
    if ("halo_fraction" in out or "halo_sigma_px" in out) and out.get("psf_shape") != "halo":
        raise ctx.fail("optics.psf_shape", "halo_fraction and halo_sigma_px need psf_shape 'halo'")
    return out


def _check_unit(ctx: _Ctx, unit: dict, width: int, height: int) -> None:
    for key, value in unit.items():
        if key not in _UNIT_SHAPES:
            raise ctx.fail(f"unit.{key}",
                           f"unknown field; expected seed, {', '.join(_REALISM_KEYS)} or "
                           f"{', '.join(_UNIT_SHAPES)}")
        n = _UNIT_SHAPES[key]
        if n == 0:
            v = ctx.number(unit, key, "unit")
            values = [v]
        elif n > 0:
            values = ctx.vector(unit, key, "unit", n).tolist()
        else:
            ok = isinstance(value, list) and len(value) in (4, 5) and all(
                map(plausible.is_finite_number, value))
            if not ok:
                raise ctx.fail(f"unit.{key}",
                               "expected 4 or 5 finite Brown coefficients (k1 k2 p1 p2 [k3]), "
                               f"got {_shown(value)}")
            values = [float(x) for x in value]
        if key in ("fx", "fy", "projector_f"):
            problem = plausible.check_focal(values[0], width, height)
        elif key in ("cx", "cy"):
            problem = plausible.check_principal_point(values[0], width if key == "cx" else height)
        else:
            lo, hi, u = _UNIT_RANGES[key]
            bad = [x for x in values if not lo <= x <= hi]
            problem = None if not bad else (
                f"expected {'numbers' if len(values) > 1 else 'a value'} "
                f"{plausible.describe_range(lo, hi, u)}, got {_shown(value)}")
        if problem is not None:
            raise ctx.fail(f"unit.{key}", problem)


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file; :class:`SceneError` names the file and the field."""
    from drivers.storage import read_json  # regular files only, bounded depth and digits

    path = Path(path)
    if not os.path.lexists(path):
        raise SceneError(f"{path}: scene file not found")
    try:
        data = read_json(path)
    except FormatError as exc:
        raise SceneError(str(exc)) from None
    return parse_scene(data, str(path))
