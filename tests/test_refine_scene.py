"""The scene cost of a box on its floor, and the camera PSF a calibration estimates.

A dimensioning station looks down at a box on the floor. The box's length and width are
measured at its edges, so the cost must compare a fixed set of pixels (not the current
estimate's eroded silhouette, which a shrinking box leaves behind) and model both sides of
every edge. Checked on the simulator (an independent forward model): the truth stays where
it is, and a box started 10 mm short in length and width is pulled out to the truth.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core.calib_refine import CalibrationShot
from core.calibrate import estimate_psf
from core.metrics import cuboid_errors
from core.primitives import Cuboid
from core.refine import refine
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
    from core.metrics import plane_errors, sphere_errors

    sim = scenes[name]
    cal = replace(sim.true_calibration(), psf_sigma_px=0.6)
    truth = {t["kind"]: t["primitive"] for t in sim.truth(0)}
    ir = sim.render(0).ir if noisy else sim.noise_free(None, True).signal_dn
    if name.startswith("white"):
        e = plane_errors(refine(ir, cal, truth["plane"]).refined, truth["plane"])
        assert e.angle_deg < 0.05 and abs(e.distance_m) < 2e-4
    elif name == "sphere_on_wall":
        r = refine(ir, cal, truth["sphere"], background=truth["plane"])
        e = sphere_errors(r.refined, truth["sphere"])
        assert abs(e.radius_m) < 5e-4 and e.center_m < 1e-3
    else:
        r = refine(ir, cal, truth["cuboid"], background=truth["plane"])
        assert _worst_dimension_mm(r.refined, truth["cuboid"]) < 1.0
        assert cuboid_errors(r.refined, truth["cuboid"]).center_m < 1e-3


def test_spheres_on_the_scene_cost_keep_the_truth_and_improve_a_detection(scenes, monkeypatch):
    # the opt-in scene levels for spheres (core.refine.SPHERE_SCENE, not yet the default:
    # README, the refiner's known gaps): the truth stays, a start 3 mm small is pulled out
    import core.refine as R
    from core.metrics import sphere_errors
    from core.primitives import Sphere

    monkeypatch.setattr(R, "SPHERE_SCENE", True)
    sim = scenes["sphere_on_wall"]
    cal = replace(sim.true_calibration(), psf_sigma_px=0.6)
    truth = {t["kind"]: t["primitive"] for t in sim.truth(0)}
    ir = sim.render(0).ir
    r = refine(ir, cal, truth["sphere"], background=truth["plane"])
    assert [lv["image_sigma_px"] > 0 for lv in r.levels] == [True, True] or (
        r.stop_reason == "no_improvement")
    assert abs(sphere_errors(r.refined, truth["sphere"]).radius_m) < 5e-4
    small = Sphere(truth["sphere"].center_m, truth["sphere"].radius_m - 0.003)
    e = sphere_errors(refine(ir, cal, small, background=truth["plane"]).refined,
                      truth["sphere"])
    assert abs(e.radius_m) < 1e-3 and e.center_m < 2e-3
