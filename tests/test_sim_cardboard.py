"""Opt-in simulator features the refiner's model does not share (issue 11): cardboard boxes
(rounded edges, bulged tops) and the ``optics`` block (PSF σ and shape, defocus, dots,
pattern family, noise, exposure). Each against an analytic truth; absent = bit-identical.

Geometry: a camera looking straight down at a floor 1.5 m away, a 30 × 20 × 10 cm box
axis-aligned below the optical axis (its top at z = 1.4 m).
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from scipy.optimize import brentq

from drivers.sim import SceneError, Simulator, parse_scene
from drivers.sim.optics import defocus, pillbox_kernel
from drivers.sim.raytrace import RoundedBlock
from tests.conftest import SCENES

FLOOR_M = 1.5
SIZE_M = [0.30, 0.20, 0.10]
TOP_M = FLOOR_M - SIZE_M[2]
# tolerances: the true depth is the harmonic mean of the 2 × 2 sub-pixel rays' z
TOL = {"flat_m": 1e-7, "bulge_m": 2e-6, "edge_m": 2e-6}


def _doc(box: dict | None = None, optics: dict | None = None) -> dict:
    doc = {"format": "slcapture.scene/1", "name": "overhead", "sensor": "astra",
           "unit": {"seed": 3},
           "objects": [
               {"name": "floor", "type": "plane", "normal": [0, 0, 1], "distance_m": FLOOR_M,
                "material": {"albedo": 0.5}},
               {"name": "box", "type": "box", "center_m": [0.0, 0.0, FLOOR_M - SIZE_M[2] / 2],
                # box axes: x, −y, −z of the camera (its third axis, the height, up: −z)
                "rotation": [[1, 0, 0], [0, -1, 0], [0, 0, -1]], "size_m": SIZE_M,
                "material": {"albedo": 0.8}, **(box or {})}]}
    if optics is not None:
        doc["optics"] = optics
    return doc


def _depth(box: dict | None = None) -> tuple[np.ndarray, Simulator]:
    sim = Simulator(parse_scene(_doc(box)))
    return sim.noise_free(None, True).depth_m, sim


def _pixel_of(sim: Simulator, point) -> tuple[int, int]:
    u, v = sim.unit.camera.project(np.asarray(point, dtype=np.float64))
    return int(np.rint(v)), int(np.rint(u))


def test_sharp_box_and_default_optics_are_bit_identical():
    doc = json.loads((SCENES / "box_on_floor.json").read_text())
    explicit = copy.deepcopy(doc)
    explicit["optics"] = {"psf_shape": "gaussian", "exposure": 1.0}
    for o in explicit["objects"]:
        if o["type"] == "box":
            o.update(edge_radius_m=0.0, top_bulge_m=0.0)
    a = Simulator(parse_scene(doc), seed=1).render_arrays(0)
    b = Simulator(parse_scene(explicit), seed=1).render_arrays(0)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_bulged_top_rises_by_the_bulge_at_its_centre_and_cosine_profile():
    b = 0.004
    flat, _ = _depth()
    bulged, sim = _depth({"top_bulge_m": b})
    r, c = _pixel_of(sim, [0.0, 0.0, TOP_M])
    assert abs(flat[r, c] - TOP_M) < TOL["flat_m"]
    # the pixel's sub-pixel rays sit within 0.7 mm of the centre: cos² ≈ 1 − 1e-5
    assert abs(bulged[r, c] - (TOP_M - b)) < TOL["bulge_m"], bulged[r, c]
    # halfway to the long side: b·cos(π/4); the ray meets the surface at x = z·u'
    x_half = SIZE_M[0] / 4
    r, c = _pixel_of(sim, [x_half, 0.0, TOP_M - b * np.cos(np.pi / 4)])
    ray = sim.unit.camera.unproject(np.array([c, r], dtype=np.float64))
    z = brentq(lambda z: z - (TOP_M - b * np.cos(np.pi * ray[0] * z / SIZE_M[0])
                              * np.cos(np.pi * ray[1] * z / SIZE_M[1])), 1.3, 1.45)
    assert abs(bulged[r, c] - z) < 5e-5, (bulged[r, c], z)  # 2×2 sub-pixels on a slope
    # the sides do not move: the floor next to the box is the floor
    r, c = _pixel_of(sim, [SIZE_M[0] / 2 + 0.02, 0.0, FLOOR_M])
    assert abs(bulged[r, c] - FLOOR_M) < TOL["flat_m"]


def _analytic_top_z(x_abs: float, radius: float) -> float:
    """Camera z of the rounded top at |x| (box frame) near the x side, y = 0."""
    inner = SIZE_M[0] / 2 - radius
    if x_abs <= inner:
        return TOP_M
    return TOP_M + radius - np.sqrt(max(radius**2 - (x_abs - inner) ** 2, 0.0))


def test_rounded_edge_follows_the_quarter_circle():
    radius = 0.01  # about 4 px at 1.4 m
    depth, sim = _depth({"edge_radius_m": radius})
    cam = sim.unit.camera
    s = sim.preset.supersample
    r0, _ = _pixel_of(sim, [0.0, 0.0, TOP_M])
    checked = 0
    for c in range(cam.width // 2, cam.width):
        # the 2 × 2 sub-pixel rays of pixel (r0, c), z = 1
        offs = (np.arange(s) + 0.5) / s - 0.5
        uv = np.array([[c + du, r0 + dv] for dv in offs for du in offs])
        rays = cam.unproject(uv)
        zs = []
        for ray in rays:
            def f(z, ray=ray):
                return z - _analytic_top_z(abs(ray[0] * z), radius)
            if f(TOP_M + radius - 1e-9) < 0:  # misses the rounded top: the side or the floor
                break
            zs.append(brentq(f, TOP_M - 1e-6, TOP_M + radius - 1e-9))
        if len(zs) < len(rays):
            break
        expected = 1.0 / np.mean(1.0 / np.array(zs))
        assert abs(depth[r0, c] - expected) < TOL["edge_m"], (c, depth[r0, c], expected)
        checked += expected > TOP_M + 1e-4  # pixels on the rounding itself
    assert checked >= 2


def test_rounded_block_sphere_traces_to_the_exact_profile():
    radius = 0.004
    shape = RoundedBlock(np.array([0.0, 0.0, 1.45]), np.diag([1.0, -1.0, -1.0]),
                         np.array([0.15, 0.1, 0.05]), radius, 0.0)
    xs = np.linspace(0.15 - radius, 0.15 - 1e-5, 9)
    for x in xs:
        t = shape.hit(np.array([x, 0.0, 0.0]), np.array([[0.0, 0.0, 1.0]]))[0]
        assert abs(t - _analytic_top_z(x, radius)) < 5e-7, x  # grazing within 10 µm
    # the bottom edge stays sharp: a horizontal ray 1 mm above the floor meets the side
    t = shape.hit(np.array([-1.0, 0.0, 1.499]), np.array([[1.0, 0.0, 0.0]]))[0]
    assert abs(t - (1.0 - 0.15)) < 1e-7


@pytest.mark.parametrize("sigma", [0.6, 1.0, 2.0])
def test_pillbox_psf_has_the_same_sigma_per_axis(sigma):
    k = pillbox_kernel(2.0 * sigma, oversample=32).astype(np.float64)
    x = np.arange(k.shape[1]) - k.shape[1] // 2
    var = float((k.sum(axis=0) * x**2).sum())
    # a disc of radius 2σ has σ² per axis; integrating it over pixels and sampling the
    # result at pixel centres adds less than 0.15 px²
    assert 0.0 < var - sigma**2 < 0.15, var
    assert k.shape[0] <= 2 * int(np.ceil(2 * sigma)) + 1  # nothing beyond the disc


def test_halo_psf_second_moment_is_the_mixture_of_its_parts():
    img = np.zeros((81, 81), dtype=np.float32)
    img[40, 40] = 1.0
    out = defocus(img, np.full(img.shape, 0.8), shape="halo", halo_fraction=0.2,
                  halo_sigma_px=4.0).astype(np.float64)
    x = np.arange(81) - 40
    var = float((out.sum(axis=0) * x**2).sum() / out.sum())
    assert abs(out.sum() - 1.0) < 1e-4
    # each Gaussian is cut at 3σ (cv2 kernel size): within 3 % of the mixture's σ²
    assert abs(var - (0.8 * 0.8**2 + 0.2 * 4.0**2)) < 0.03 * (0.8 * 0.8**2 + 0.2 * 4.0**2)


def test_exposure_scales_the_live_signal_and_not_the_reference():
    base = Simulator(parse_scene(_doc()))
    dim = Simulator(parse_scene(_doc(optics={"exposure": 0.3})))
    a = base.noise_free(None, True).signal_dn.astype(np.float64)
    b = dim.noise_free(None, True).signal_dn.astype(np.float64)
    assert np.allclose(b, 0.3 * a, rtol=1e-5, atol=1e-4)
    assert np.array_equal(base.reference_image(), dim.reference_image())


def test_optics_block_replaces_preset_fields_and_pattern_family():
    sim = Simulator(parse_scene(_doc(optics={"psf_sigma_px": 1.1, "defocus_px_m": 0.0,
                                              "dot_sigma_px": 0.6, "pattern_density": 0.06,
                                              "supersample": 3, "read_noise_dn": 3.0})))
    p = sim.preset
    assert (p.psf_sigma_px, p.defocus_px_m, p.dot_sigma_px, p.supersample,
            p.read_noise_dn) == (1.1, 0.0, 0.6, 3, 3.0)
    assert abs(float(sim.pattern.binary.mean()) - 0.06) < 0.002
    kinect = Simulator(parse_scene(_doc(optics={"pattern": "kinect"})))
    assert kinect.pattern.binary.shape == (495, 633)  # the real Kinect capture


@pytest.mark.parametrize("patch, message", [
    ({"optics": {"blur": 1}}, "optics.blur"),
    ({"optics": {"psf_shape": "square"}}, "optics.psf_shape"),
    ({"optics": {"supersample": 2.5}}, "optics.supersample"),
    ({"optics": {"halo_fraction": 0.2}}, "need psf_shape 'halo'"),
    ({"optics": []}, "optics"),
    ({"box": {"edge_radius_m": 0.06}}, "edge_radius_m"),
    ({"box": {"top_bulge_m": 0.05}}, "top_bulge_m"),
])
def test_bad_cardboard_and_optics_fields_are_refused(patch, message):
    doc = _doc(patch.get("box"))
    if "optics" in patch:
        doc["optics"] = patch["optics"]
    with pytest.raises(SceneError, match=message.replace("(", r"\(")):
        parse_scene(doc)


def test_unknown_psf_shape_in_defocus_is_refused():
    with pytest.raises(ValueError, match="unknown PSF shape"):
        defocus(np.zeros((5, 5), np.float32), np.ones((5, 5)), shape="square")
