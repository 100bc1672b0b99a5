"""Cuboids standing on a floor: the on-floor parametrisation, the hidden faces' moves, the
floor ring, the shadow prefilter and cropped traces (against brute force), and the whole
refinement on self-rendered and simulated frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import core.refine as R
from core.camera import CameraModel
from core.cost import erode_mask
from core.detect import detect_box
from core.metrics import cuboid_errors, plane_errors
from core.primitives import Cuboid, Plane
from core.refine import RefineError, refine
from core.render import camera_rays, primitive_step, shadowed_by, trace_rays
from core.sensor import Calibration, Projector
from core.transforms import RigidTransform, rotvec_to_matrix


def _calibration() -> Calibration:
    rng = np.random.default_rng(3)
    cam = CameraModel(400, 300, 360.0, 360.0, 199.5, 149.5)
    pattern = cv2.GaussianBlur((rng.random((400, 520)) < 0.15).astype(np.float32), (0, 0),
                               0.7) + 0.02
    proj = Projector(520, 400, 370.0, 259.5, 199.5)
    pose = RigidTransform.from_rotvec([0.003, -0.002, 0.001], [-0.075, 0.001, 0.0])
    return Calibration(cam, proj, pose, pattern)


def _floor_and_box(yaw_deg: float = 25.0, pitch_deg: float = 45.0, d: float = 0.8):
    pitch = np.deg2rad(pitch_deg)
    n = np.array([0.0, np.sin(pitch), np.cos(pitch)])
    up = -n
    e1 = np.array([1.0, 0.0, 0.0])
    e2 = np.cross(up, e1)
    a = np.deg2rad(yaw_deg)
    a1 = np.cos(a) * e1 + np.sin(a) * e2
    size = np.array([0.3, 0.24, 0.1])
    center = np.array([0.0, 0.0, d / n[2]]) + up * size[2] / 2
    return Plane(n, d), Cuboid(center, np.stack([a1, np.cross(up, a1), up], axis=1), size)


def _observe(cal: Calibration, floor: Plane, box: Cuboid) -> np.ndarray:
    """Our own forward model: the box over the floor, its projector shadow dark, the box
    brighter than the floor, blurred and noisy."""
    rays = camera_rays(cal.camera).reshape(-1, 3)
    b = trace_rays(cal, box, rays, gradient=False)
    f = trace_rays(cal, floor, rays, gradient=False)
    lit = f.valid & ~b.hit & ~shadowed_by(box, f.points_c, cal.projector_center_c)
    img = np.where(b.valid, 1.4 * b.value, np.where(lit, f.value, 0.0)).reshape(cal.camera.shape)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.6) + 0.01
    rng = np.random.default_rng(5)
    return np.clip(img + 0.01 * rng.standard_normal(img.shape), 0, None) * 800


def test_on_floor_parametrisation_keeps_the_box_on_the_floor():
    floor, box = _floor_and_box()
    tilted = Cuboid(box.center_m + 0.004 * floor.normal, rotvec_to_matrix([0.02, 0.0, 0.01])
                    @ box.rotation, box.size_m + np.array([0.002, -0.001, 0.003]))
    param = R._OnFloor(floor)
    c = param.canonical(tilted)
    up = -floor.normal
    np.testing.assert_allclose(c.rotation[:, 2], up, atol=1e-12)
    bottom = up @ c.center_m - c.size_m[2] / 2
    assert bottom == pytest.approx(-floor.distance_m, abs=1e-12)  # on the floor
    # the top stays where it was (its centre's height along up)
    top = up @ tilted.center_m + 0.5 * tilted.size_m[2] * abs(up @ tilted.rotation[:, 2])
    assert up @ c.center_m + c.size_m[2] / 2 == pytest.approx(top, abs=1e-4)
    # a step keeps the bottom on the floor; the prior is δ/σ; free_map is the first-order map
    delta = np.array([0.003, -0.002, 0.004, 0.01, 0.005, -0.003])
    moved = param.step(c, delta)
    assert up @ moved.center_m - moved.size_m[2] / 2 == pytest.approx(-floor.distance_m,
                                                                       abs=1e-12)
    np.testing.assert_allclose(param.prior_residual(moved, c), delta / param.sigma, rtol=1e-6)
    np.testing.assert_allclose(param.prior_residual(c, c), 0.0, atol=1e-12)
    small = 1e-6 * delta / np.abs(delta).max()
    a = param.step(c, small)
    b = primitive_step(c, param.free_map(c) @ small)
    np.testing.assert_allclose(a.center_m, b.center_m, atol=1e-14)
    np.testing.assert_allclose(a.rotation, b.rotation, atol=1e-13)
    np.testing.assert_allclose(a.size_m, b.size_m, atol=1e-14)


def test_on_floor_needs_the_top_above_the_floor():
    floor, box = _floor_and_box()
    sunk = Cuboid(box.center_m + 0.2 * floor.normal, box.rotation, box.size_m)
    with pytest.raises(RefineError, match="not above the floor"):
        R._OnFloor(floor).canonical(sunk)


def test_which_boxes_stand_on_their_background():
    floor, box = _floor_and_box()
    assert R._stands_on(box, floor)
    assert not R._stands_on(Cuboid(box.center_m - 0.1 * floor.normal, box.rotation,
                                   box.size_m), floor)  # 10 cm above it
    tilted = Cuboid(box.center_m, rotvec_to_matrix([0.3, 0, 0]) @ box.rotation, box.size_m)
    assert not R._stands_on(tilted, floor)


def test_shadow_prefilter_and_cropped_traces_equal_brute_force():
    cal = _calibration()
    floor, box = _floor_and_box(yaw_deg=-30)
    rays = camera_rays(cal.camera).reshape(-1, 3)
    region = np.ones(cal.camera.shape, dtype=bool)
    lev = R._Level(cal, np.ones(cal.camera.shape, np.float32), region, 1.0, 0.0, 11, 3, 100,
                   floor)
    _, valid, _ = lev.render(box, False)
    b = trace_rays(cal, box, rays, gradient=False)
    f = trace_rays(cal, floor, rays, gradient=False)
    shadow = f.valid & ~b.hit & shadowed_by(box, f.points_c, cal.projector_center_c)
    assert shadow.sum() > 100  # the case has a shadow
    np.testing.assert_array_equal(valid.reshape(-1), b.valid | (f.valid & ~b.hit & ~shadow))
    # the automatic region: the silhouette grown by 16 px, traced in a crop only
    k = 2 * R._SIZE_AUTO_MARGIN_PX + 1
    full = cv2.dilate(b.valid.reshape(cal.camera.shape).astype(np.uint8),
                      cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0
    np.testing.assert_array_equal(R._auto_region(cal, box), full)


def test_floor_ring_avoids_the_box_and_its_shadow():
    cal = _calibration()
    floor, box = _floor_and_box(yaw_deg=-30)
    ring = R._floor_ring(cal, box, floor)
    rays = camera_rays(cal.camera).reshape(-1, 3)
    b = trace_rays(cal, box, rays, gradient=False).hit
    f = trace_rays(cal, floor, rays, gradient=False)
    shadow = shadowed_by(box, f.points_c, cal.projector_center_c) & f.valid
    covered = (b | shadow).reshape(cal.camera.shape)
    assert ring.sum() > 5000
    assert not (ring & covered).any()
    assert not (ring & ~f.valid.reshape(cal.camera.shape)).any()
    # nothing to refine the floor on: a box reaching behind the camera
    behind = Cuboid([0.0, 0.0, 0.05], box.rotation, box.size_m)
    assert not R._floor_ring(cal, behind, floor).any()
    assert R._refine_floor(np.ones(cal.camera.shape), cal, behind, floor, 11, 3) is floor


def test_a_floor_that_cannot_be_refined_is_kept(monkeypatch):
    cal = _calibration()
    floor, box = _floor_and_box()

    def failing(*args, **kwargs):
        raise RefineError("diverged")

    monkeypatch.setattr(R, "_plane_levels", failing)
    assert R._refine_floor(np.ones(cal.camera.shape), cal, box, floor, 11, 3) is floor


def test_the_floor_levels_give_the_plane_refine_gives():
    # the floor skips refine()'s reference costs: its plane must be refine()'s to the bit
    cal = _calibration()
    floor, box = _floor_and_box()
    ir = _observe(cal, floor, box).astype(np.float32)
    start = Plane(floor.normal, floor.distance_m + 0.004)
    ring = R._floor_ring(cal, box, start)
    assert ring.sum() > 2000
    fast = R._plane_levels(ir, cal, start, ring, R.FLOOR_LEVELS, 11, 3)
    full = refine(ir, cal, start, ring, "fast", levels=R.FLOOR_LEVELS).refined
    np.testing.assert_array_equal(fast.to_params(), full.to_params())
    assert abs(plane_errors(fast, floor).distance_m) < 0.2 * 0.004


def test_products_without_blas_equal_matmul():
    rng = np.random.default_rng(0)
    j = rng.standard_normal((5, 1000)).astype(np.float32)
    r = rng.standard_normal(1000).astype(np.float32)
    np.testing.assert_allclose(R._gram(j), j.astype(np.float64) @ j.T.astype(np.float64),
                               rtol=1e-4)
    np.testing.assert_allclose(R._matvec(j, r), j.astype(np.float64) @ r, rtol=1e-4,
                               atol=1e-3)
    assert R._dot(r, r) == pytest.approx(float(r.astype(np.float64) @ r), rel=1e-5)


def test_box_on_floor_converges_on_self_rendered_frames():
    cal = _calibration()
    floor, truth = _floor_and_box(yaw_deg=25)
    ir = _observe(cal, floor, truth)
    init = Cuboid(truth.center_m + np.array([0.004, -0.003, 0.003]),
                  rotvec_to_matrix(-0.02 * floor.normal) @ truth.rotation,
                  truth.size_m + np.array([0.006, -0.005, 0.003]))
    wrong_floor = Plane(rotvec_to_matrix([0.003, 0.0, 0.0]) @ floor.normal,
                        floor.distance_m + 0.004)
    # the frame is blurred by 0.6 px: the calibration knows its camera (calibrate's PSF);
    # without it the scene level's sharp basin stops 7 mm long (measured)
    from dataclasses import replace

    r = refine(ir, replace(cal, psf_sigma_px=0.6), init, background=wrong_floor)
    e0, e1 = cuboid_errors(init, truth), cuboid_errors(r.refined, truth)
    # measured: dimensions 14.0 → 4.5 mm, centre 5.8 → 1.4 mm (errors of 2 px at this size)
    assert e1.dimension_m < 0.5 * e0.dimension_m
    assert e1.center_m < 0.35 * e0.center_m
    assert abs(e1.dims_m[2]) < 0.001  # the height: the top against the refined floor
    # faces, four scene levels, the height on the faces again
    assert [lv["image_sigma_px"] > 0 for lv in r.levels] == [False] + [True] * 3 + [False]
    # the floor under it, refined on the ring
    f = R._refine_floor(ir.astype(np.float32), cal, init, wrong_floor, 11, 3)
    assert abs(plane_errors(f, floor).distance_m) < 0.2 * 0.004


def test_floor_refinement_on_the_simulator(simulate):
    frames, cal, sim = simulate("box_on_floor")
    frame = frames[0]
    floor = next(t["primitive"] for t in sim.truth(0) if t["kind"] == "plane")
    depth = np.where(frame.depth > 0, frame.depth * frame.depth_unit_m, np.nan)
    det = detect_box(depth, cal.camera)
    start = det.extra["floor_plane"]
    refined = R._refine_floor(frame.ir.astype(np.float32), cal, det.primitive, start, 11, 3)
    # the detector's floor is about 1 cm off (the factory depth calibration); measured 0.1 mm
    assert abs(plane_errors(refined, floor).distance_m) < 0.2 * abs(
        plane_errors(start, floor).distance_m)
    assert erode_mask(R._floor_ring(cal, det.primitive, start), 0).sum() > R._FLOOR_MIN_PIXELS


def test_a_kept_candidate_render_gives_the_same_jacobian_as_a_fresh_one():
    # LM candidates are rendered once with the pattern gradient and kept: the Jacobian asked
    # for next at the same box must equal one from a fresh render, per face (labels)
    from core.refine import _Level, _OnFloor

    cal = _calibration()
    floor, box = _floor_and_box()
    ir = _observe(cal, floor, box)
    shift = np.array([0.004, -0.003, 0.002])
    moved = Cuboid(box.center_m + shift, box.rotation, box.size_m + 0.003)
    region = np.ones(cal.camera.shape, bool)
    param = _OnFloor(floor)
    kept = _Level(cal, ir, region, 1.0, 1.0, 11, 3, 100, per_face=True)
    fresh = _Level(cal, ir, region, 1.0, 1.0, 11, 3, 100, per_face=True)
    a = kept.evaluate(moved, jacobian=False, keep=True)
    b = kept.evaluate(moved, jacobian=True, param=param)
    c = fresh.evaluate(moved, jacobian=True, param=param)
    assert b.cost == c.cost and a.cost == pytest.approx(b.cost, rel=1e-5)
    np.testing.assert_array_equal(b.normal, c.normal)
    np.testing.assert_array_equal(b.gradient, c.gradient)
    other = kept.evaluate(box, jacobian=True, param=param)  # not the kept box: rendered anew
    np.testing.assert_array_equal(other.gradient,
                                  fresh.evaluate(box, jacobian=True, param=param).gradient)


def test_projector_focal_length_from_the_floor_under_a_box():
    # the fixture box with the laser's wavelength drifted 2 K since the calibration (the
    # pattern 6.0e-4 wider in direction cosines): the floor's ring sees the scale, the box
    # is then refined with it
    import json
    from pathlib import Path

    from drivers.sim import Simulator, parse_scene

    doc = json.loads((Path(__file__).parent.parent / "fixtures" / "scenes"
                      / "box_on_floor.json").read_text())
    doc["unit"]["wavelength_drift"] = {"delta_t_k": 2.0}
    sim = Simulator(parse_scene(doc, "drifted box"), seed=0)
    cal, frame = sim.true_calibration(), sim.render(0)
    truth = next(t for t in sim.truth(0) if t["kind"] == "cuboid")["primitive"]
    depth = np.where(frame.depth > 0, frame.depth * frame.depth_unit_m, np.nan)
    det = detect_box(depth, cal.camera)
    floor = det.extra["floor_plane"]
    fixed = refine(frame.ir, cal, det.primitive, background=floor)
    free = refine(frame.ir, cal, det.primitive, background=floor, refine_projector_f=True)
    # the walls of benchmarks/realism.py give −7.55e-4 for this drift (pinhole f vs grating)
    assert -9e-4 < free.projector_f / cal.projector.f - 1 < -4.5e-4
    e_fixed, e_free = cuboid_errors(fixed.refined, truth), cuboid_errors(free.refined, truth)
    # the centre gains (2.3 → 1.8 mm when measured); the dimensions, which the scene cost
    # measures at the edges (not from the scaled dots), do not (3.1 vs 3.6 mm)
    assert e_free.center_m < e_fixed.center_m
    assert e_free.dimension_m < 0.005 and e_fixed.dimension_m < 0.005
    with pytest.raises(RefineError, match="cuboids standing on their background"):
        refine(frame.ir, cal, det.primitive, refine_projector_f=True)  # no floor given
