"""The scene cost of a box on its floor and of a sphere before its wall, and the camera PSF a
calibration estimates.

A dimensioning station looks down at a box on the floor. The box's length and width are
measured at its edges, so the cost must compare a fixed set of pixels (not the current
estimate's eroded silhouette, which a shrinking box leaves behind) and model both sides of
every edge. Checked on the simulator (an independent forward model): the truth stays where
it is, and a box started 10 mm short in length and width is pulled out to the truth.

A sphere's radius is measured at its limb: the view must change smoothly when the limb moves
by a fraction of a pixel (a point-sampled view is a staircase there), and the wall and the
sphere's projector shadow are rendered where the sphere does not cover; the geometry is
checked against analytic answers (the projected disc's area, the brute-force shadow test).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import core.refine as R
from core.calib_refine import CalibrationShot
from core.calibrate import estimate_psf
from core.camera import CameraModel
from core.metrics import cuboid_errors, sphere_errors
from core.primitives import Cuboid, Plane, Sphere
from core.refine import refine
from core.render import RayBundle, camera_rays, shadowed_by
from drivers.sim import Simulator, parse_scene


def _station_scene(floor_m: float = 1.5, tilt_deg: float = 5.0, yaw_deg: float = 20.0,
                   size=(0.324, 0.264, 0.1)) -> dict:
    t = np.deg2rad(tilt_deg)
    n = np.array([0.0, np.sin(t), np.cos(t)])  # the floor's normal, away from the camera
    up = -n
    e1 = np.array([1.0, 0.0, 0.0])
    e2 = np.cross(up, e1)
    a = np.deg2rad(yaw_deg)
    a1 = np.cos(a) * e1 + np.sin(a) * e2
    foot = np.array([0.0, 0.0, floor_m / n[2]]) + 0.02 * e1 - 0.03 * e2
    return {"format": "slcapture.scene/1", "name": "station", "sensor": "astra",
            "unit": {"seed": 7},
            "objects": [
                {"name": "floor", "type": "plane", "normal": n.tolist(), "distance_m": floor_m,
                 "material": {"albedo": 0.55}},
                {"name": "box", "type": "box", "center_m": (foot + up * size[2] / 2).tolist(),
                 "rotation": np.stack([a1, np.cross(up, a1), up], axis=1).tolist(),
                 "size_m": list(size), "material": {"albedo": 0.8}}]}


@pytest.fixture(scope="module")
def station():
    sim = Simulator(parse_scene(_station_scene(), "station"), seed=0)
    frame = sim.render(0)
    truth = {t["kind"]: t["primitive"] for t in sim.truth(0)}
    return sim, frame, truth["cuboid"], truth["plane"]


def _worst_dimension_mm(box: Cuboid, truth: Cuboid) -> float:
    return 1e3 * float(np.max(cuboid_errors(box, truth).dims_m))


@pytest.mark.parametrize("psf_sigma_px", [0.0, 0.6])
def test_the_true_box_is_a_fixed_point(station, psf_sigma_px):
    sim, frame, truth, floor = station
    cal = replace(sim.true_calibration(), psf_sigma_px=psf_sigma_px)
    r = refine(frame.ir, cal, truth, background=floor)
    # measured: 0.4 / 0.3 mm (the frame's noise and the models' differences)
    assert _worst_dimension_mm(r.refined, truth) < 1.0
    assert cuboid_errors(r.refined, truth).center_m < 1.0e-3


def test_a_box_started_short_is_pulled_out_to_its_edges(station):
    # the old cost (the estimate's own eroded faces) stopped such a start 6.6 and 3.0 mm
    # short, at a cost below the truth's; the scene cost sees the edges
    sim, frame, truth, floor = station
    cal = replace(sim.true_calibration(), psf_sigma_px=0.6)
    short = Cuboid(truth.center_m, truth.rotation, truth.size_m - np.array([0.010, 0.010, 0.0]))
    r = refine(frame.ir, cal, short, background=floor)
    assert _worst_dimension_mm(short, truth) == pytest.approx(10.0, abs=1e-6)
    assert _worst_dimension_mm(r.refined, truth) < 1.5  # measured 0.5 mm
    long = Cuboid(truth.center_m, truth.rotation, truth.size_m + np.array([0.008, 0.008, 0.0]))
    assert _worst_dimension_mm(refine(frame.ir, cal, long, background=floor).refined,
                               truth) < 1.5


@pytest.mark.parametrize("psf", [0.6, 0.9])
def test_the_psf_a_calibration_estimates_is_the_cameras(psf):
    # the simulator's true pattern is sharp: what its views lack is the camera's blur (its
    # Gaussian PSF, a little defocus at 1.5 m: none, the focus distance)
    doc = {"format": "slcapture.scene/1", "name": "wall", "sensor": "astra",
           "unit": {"seed": 7}, "optics": {"psf_sigma_px": psf},
           "objects": [{"name": "wall", "type": "plane", "normal": [0, 0, 1],
                        "distance_m": 1.5, "material": {"albedo": 0.8}}]}
    sim = Simulator(parse_scene(doc, "wall"), seed=0)
    cal, frame = sim.true_calibration(), sim.render(0)
    shot = CalibrationShot(frame.ir, sim.truth(0)[0]["primitive"], None, "wall")
    assert estimate_psf(cal, [shot]) == pytest.approx(psf, abs=0.1)  # measured 0.61, 0.96



@pytest.fixture(scope="module")
def scenes(fixtures_dir):
    from drivers.sim import load_scene

    out = {}
    for name in ("white_wall_1.2m", "sphere_on_wall"):
        out[name] = Simulator(load_scene(fixtures_dir / "scenes" / f"{name}.json"), seed=0)
    out["station"] = Simulator(parse_scene(_station_scene(), "station"), seed=0)
    return out


@pytest.mark.parametrize("noisy", [True, False])
@pytest.mark.parametrize("name", ["white_wall_1.2m", "sphere_on_wall", "station"])
def test_the_truth_is_a_fixed_point_of_every_primitive(scenes, name, noisy):
    # refined from the simulator's truth on its frame (noisy) and on its noise-free render
    # (clean), with the true calibration and the unit's PSF: the result stays within the
    # models' differences (measured: wall 0.025° / 0.07 mm; the sphere's start returned,
    # no_improvement; box dimensions 0.45 mm, centre 0.47 mm)
    from core.metrics import plane_errors

    sim = scenes[name]
    cal = replace(sim.true_calibration(), psf_sigma_px=0.6)
    truth = {t["kind"]: t["primitive"] for t in sim.truth(0)}
    ir = sim.render(0).ir if noisy else sim.noise_free(None, True).signal_dn
    if name.startswith("white"):
        e = plane_errors(refine(ir, cal, truth["plane"]).refined, truth["plane"])
        assert e.angle_deg < 0.05 and abs(e.distance_m) < 2e-4
    elif name == "sphere_on_wall":  # the scene levels (anti-aliased limb and shadow)
        r = refine(ir, cal, truth["sphere"], background=truth["plane"])
        assert [lv["image_sigma_px"] > 0 for lv in r.levels] == [True] * len(
            R.SPHERE_SCENE_LEVELS)
        e = sphere_errors(r.refined, truth["sphere"])
        assert abs(e.radius_m) < 3e-4 and e.center_m < 8e-4
    else:
        r = refine(ir, cal, truth["cuboid"], background=truth["plane"])
        assert _worst_dimension_mm(r.refined, truth["cuboid"]) < 1.0
        assert cuboid_errors(r.refined, truth["cuboid"]).center_m < 1e-3


CAM = CameraModel(320, 240, 300.0, 300.0, 159.5, 119.5)


def test_the_coverage_is_the_hit_test_and_integrates_to_the_discs_area():
    # a sphere on the optical axis images as a disc of radius f tan(asin(r/d))
    rays = camera_rays(CAM).reshape(-1, 3)
    bundle = RayBundle.make(rays, np.eye(3))
    c, r = np.array([0.0, 0.0, 1.0]), 0.105
    cov = R._sphere_coverage(bundle, c, r, CAM.fx)
    d = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    hit = (d @ c) ** 2 - (c @ c - r * r) > 0  # the ray meets the sphere
    assert np.array_equal(cov > 0.5, hit)
    area = np.pi * (CAM.fx * np.tan(np.arcsin(r / 1.0))) ** 2
    assert float(cov.sum()) == pytest.approx(area, rel=2e-3)  # a hard mask: ±perimeter/2
    assert 0 < np.count_nonzero((cov > 0) & (cov < 1)) < 3 * 2 * np.pi * np.sqrt(area / np.pi)


def test_the_shadow_coverage_is_the_brute_force_shadow_test():
    # points on a wall 0.45 m behind the sphere, the projector 7.5 cm to the side
    projector = np.array([0.075, 0.0, 0.0])
    c, r = np.array([0.02, -0.01, 1.0]), 0.105
    g = np.linspace(-0.3, 0.3, 241)
    pts = np.stack([*np.meshgrid(g, g), np.full((241, 241), 1.45)], axis=-1).reshape(-1, 3)
    sh = R._sphere_shadow(pts, c, r, projector, CAM.fx)
    truth = shadowed_by(Sphere(c, r), pts, projector)
    agree = (sh > 0.5) == truth
    # they may differ only within half a pixel of the shadow's edge
    assert np.all(agree | ((sh > 0.0) & (sh < 1.0)))
    assert np.count_nonzero(truth) > 1000 and np.mean(agree) > 0.995


@pytest.fixture(scope="module")
def sphere_scene(scenes):
    sim = scenes["sphere_on_wall"]
    cal = replace(sim.true_calibration(), psf_sigma_px=0.6)
    truth = {t["kind"]: t["primitive"] for t in sim.truth(0)}
    return sim, cal, truth["sphere"], truth["plane"], sim.render(0).ir


def _scene_level(sim, cal, ir, sphere: Sphere, wall: Plane) -> R._Level:
    region = R._auto_region(cal, sphere)
    return R._Level(cal, ir.astype(np.float32), region, 1.0, 0.5, 11, 3, R.MIN_PIXELS, wall,
                    0.5, scene=True, psf_sigma_px=cal.psf_sigma_px)


def test_the_scene_view_moves_smoothly_with_the_limb(sphere_scene):
    # a point-sampled view jumps by a dot's full value where a pixel centre crosses the limb;
    # the anti-aliased one changes in proportion to the move
    sim, cal, truth, wall, ir = sphere_scene
    lev = _scene_level(sim, cal, ir, truth, wall)
    px = truth.center_m[2] / cal.camera.fx  # one pixel at the sphere, metres

    def view(dx_px: float) -> np.ndarray:
        s = Sphere(truth.center_m + np.array([dx_px * px, 0.0, 0.0]), truth.radius_m)
        return lev.render(s, False)[2]

    v0 = view(0.0)
    small, large = (float(np.abs(view(e) - v0).max()) for e in (0.01, 0.2))
    assert small > 0 and small < 0.12 * large  # 0.05 if linear


def test_the_cone_parametrisation_and_its_map(sphere_scene):
    _, _, truth, _, _ = sphere_scene
    cone = R._SphereCone()
    # along the line of sight the silhouette (angular radius) is kept
    unit = truth.center_m / np.linalg.norm(truth.center_m)
    moved = cone.step(truth, np.r_[0.01 * unit, 0.0])
    assert (moved.radius_m / np.linalg.norm(moved.center_m)
            == pytest.approx(truth.radius_m / np.linalg.norm(truth.center_m), rel=1e-12))
    # free_map is d(centre, radius)/d(delta): against central differences
    h = 1e-6
    fd = np.stack([(cone.step(truth, h * e).to_params() - cone.step(truth, -h * e).to_params())
                   / (2 * h) for e in np.eye(4)], axis=1)
    assert np.allclose(cone.free_map(truth), fd, atol=1e-8)


def test_a_detector_like_start_is_pulled_to_the_truth(sphere_scene):
    # the depth's typical error: the whole sphere 5 mm too deep (its radius scaled along,
    # the silhouette unchanged) and 2 mm to the side — the valley the old levels stopped in
    _, cal, truth, wall, ir = sphere_scene
    unit = truth.center_m / np.linalg.norm(truth.center_m)
    start = R._SphereCone.step(truth, np.r_[0.005 * unit + np.array([0.002, 0.0, 0.0]), 0.0])
    r = R.refine(ir, cal, start, background=wall)
    e0, e = sphere_errors(start, truth), sphere_errors(r.refined, truth)
    assert e0.center_m > 5e-3
    assert e.center_m < 1.5e-3 and e.radius_m < 4e-4


def test_a_sphere_that_moves_farther_than_any_start_error_returns_its_start(sphere_scene,
                                                                            monkeypatch):
    # the guard against a calibration the data disagrees with (SPHERE_MAX_MOVE_M), here
    # tripped by a limit below the 5 mm the truth is away
    _, cal, truth, wall, ir = sphere_scene
    monkeypatch.setattr(R, "SPHERE_MAX_MOVE_M", 0.002)
    start = Sphere(truth.center_m + np.array([0.0, 0.0, 0.005]), truth.radius_m)
    r = R.refine(ir, cal, start, background=wall)
    assert r.stop_reason == "moved_too_far"
    assert np.array_equal(r.refined.center_m, start.center_m)
    assert r.refined.radius_m == start.radius_m
