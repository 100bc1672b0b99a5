"""§4.5: Jacobians against finite differences, the dense centre fit and the eq. 5–6 alternation."""

from __future__ import annotations

import numpy as np
import pytest
from test_calib_synth import shot, true_calibration, walls

from core.calib_init import projector_for_coverage
from core.calib_refine import (
    CalibrationError,
    CalibrationShot,
    ProjectorState,
    pair_residuals,
    projector_step_jacobian,
    refine_center_dense,
    refine_projector,
    shot_cost,
    shot_pairs,
    shot_residuals,
    update_pattern,
)
from core.camera import CameraModel, Distortion
from core.render import camera_rays, trace_rays
from core.transforms import RigidTransform


@pytest.fixture(scope="module")
def scene():
    cal = true_calibration(seed=0, scale=0.5)
    rng = np.random.default_rng(2)
    planes = walls(6, 0.7, 1.7)
    shots = [CalibrationShot(shot(cal, p, rng), p, name=f"w{i}") for i, p in enumerate(planes)]
    return cal, shots


def _state_of(cal):
    return ProjectorState(cal.projector_center_c, cal.camera_to_projector.rotation, cal.projector)


def test_projector_step_jacobian_matches_finite_differences(scene):
    cal, shots = scene
    state = _state_of(cal)
    rays = camera_rays(cal.camera).reshape(-1, 3)[::7]
    plane = shots[2].plane
    tr = trace_rays(cal, plane, rays)
    jac = projector_step_jacobian(cal, tr)
    assert jac.shape == (7, len(rays))
    steps = [1e-5] * 3 + [1e-6] * 3 + [1e-6]
    for k in range(7):
        d = np.zeros(7)
        d[k] = steps[k]
        vp = trace_rays(state.stepped(d).calibration(cal.camera, cal.pattern), plane, rays)
        vm = trace_rays(state.stepped(-d).calibration(cal.camera, cal.pattern), plane, rays)
        ok = tr.valid & vp.valid & vm.valid
        fd = (vp.value - vm.value)[ok] / (2 * steps[k])
        an = jac[k][ok]
        # bilinear kinks make single pixels differ; the bulk must agree closely
        rel = np.linalg.norm(fd - an) / np.linalg.norm(an)
        assert rel < 0.05, (k, rel)


def test_shot_residual_jacobian_through_normalisation(scene):
    cal, shots = scene
    state = _state_of(cal)
    s = shots[1]
    r0, j = shot_residuals(cal, s, jacobian=True)
    assert j.shape == (len(r0), 7)
    d = np.zeros(7)
    d[3] = 2e-6  # the centre's x: the baseline direction
    rp, _ = shot_residuals(state.stepped(d).calibration(cal.camera, cal.pattern), s)
    rm, _ = shot_residuals(state.stepped(-d).calibration(cal.camera, cal.pattern), s)
    if len(rp) == len(rm) == len(r0):
        fd = (rp - rm) / 4e-6
        assert np.linalg.norm(fd - j[:, 3]) / np.linalg.norm(j[:, 3]) < 0.1


@pytest.mark.parametrize("distorted", [False, True])
def test_pair_residual_jacobian_matches_finite_differences(scene, distorted):
    """On a smooth image with exact gradients, the analytic dr/dc equals central differences."""
    cal, shots = scene
    cam = cal.camera
    if distorted:
        cam = CameraModel(
            cam.width,
            cam.height,
            cam.fx,
            cam.fy,
            cam.cx,
            cam.cy,
            Distortion("brown", (-0.1, 0.03, 0.001, 0.0)),
        )
    vv, uu = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
    img_k = (2.0 + np.sin(uu / 25.0) * np.cos(vv / 30.0)).astype(np.float32)
    gk = (
        (np.cos(uu / 25.0) * np.cos(vv / 30.0) / 25.0).astype(np.float32),
        (-np.sin(uu / 25.0) * np.sin(vv / 30.0) / 30.0).astype(np.float32),
    )
    valid = np.ones(cam.shape, np.float32)
    rays = cam.ray_image().reshape(-1, 3)[::5]
    t, _ = shots[0].plane.intersect(np.zeros(3), rays)
    pts = rays * t[:, None]
    vals = np.ones(len(pts))
    c0 = cal.projector_center_c + np.array([3e-4, -2e-4, 4e-4])
    r, jac, used = pair_residuals(cam, c0, pts, vals, shots[4].plane, img_k, gk, valid)
    assert jac.shape == (len(r), 3) and len(r) > 1000
    for a in range(3):
        e = np.zeros(3)
        e[a] = 1e-5
        args = (pts[used], vals[used], shots[4].plane, img_k, gk, valid)
        rp, _, okp = pair_residuals(cam, c0 + e, *args, jacobian=False)
        rm, _, okm = pair_residuals(cam, c0 - e, *args, jacobian=False)
        assert okp.all() and okm.all()
        fd = (rp - rm) / 2e-5
        rel = np.linalg.norm(fd - jac[:, a]) / np.linalg.norm(jac[:, a])
        assert rel < 0.03, (a, rel)


def test_dense_centre_recovers_truth_from_5mm_off(scene):
    cal, shots = scene
    start = cal.projector_center_c + np.array([0.004, -0.002, 0.003])
    rep = refine_center_dense(cal.camera, shots, start)
    err = np.linalg.norm(rep.center_c - cal.projector_center_c)
    assert err < 1e-3, (rep.center_c, cal.projector_center_c)
    assert rep.iterations >= 2 and rep.history


def test_shot_pairs_use_every_shot():
    pairs = shot_pairs([1.0, 0.7, 1.7, 1.2, 0.9])
    used = {i for p in pairs for i in p}
    assert used == set(range(5))
    assert all(a != b for a, b in pairs)
    assert shot_pairs([0.7, 1.0]) == [(0, 1)]


def test_alternation_keeps_centre_and_lowers_cost(scene):
    cal, shots = scene
    centre = cal.projector_center_c + np.array([0.0003, 0.0, 0.0])
    c2p = RigidTransform(np.eye(3), -centre)
    proj = projector_for_coverage(cal.camera, [s.plane for s in shots], c2p)
    state = ProjectorState(centre, np.eye(3), proj)
    pattern0 = update_pattern(state, cal.camera, shots)
    cost0 = np.mean([shot_cost(state.calibration(cal.camera, pattern0), s) for s in shots])
    calls = []
    rep = refine_projector(
        cal.camera,
        shots,
        state,
        blur_levels_px=(0.0,),
        max_outer=2,
        progress=lambda *a: calls.append(a),
    )
    assert len(calls) == len(rep.history) >= 1
    assert np.mean(rep.cost_per_shot) <= cost0 * 1.001
    assert np.linalg.norm(rep.state.center_c - cal.projector_center_c) < 1.5e-3


def test_errors(scene):
    cal, shots = scene
    state = _state_of(cal)
    with pytest.raises(ValueError, match="subset"):
        refine_projector(cal.camera, shots, state, free=("pose",))
    with pytest.raises(ValueError, match="at least 2"):
        refine_projector(cal.camera, shots[:1], state)
    with pytest.raises(ValueError, match="at least 2"):
        refine_center_dense(cal.camera, shots[:1], state.center_c)
    with pytest.raises(ValueError, match="stride"):
        refine_center_dense(cal.camera, shots, state.center_c, stride_px=0)
    with pytest.raises(ValueError, match="2-D"):
        CalibrationShot(np.zeros(4), shots[0].plane)
    with pytest.raises(ValueError, match="mask shape"):
        CalibrationShot(np.zeros((4, 4)), shots[0].plane, mask=np.ones((3, 3), bool))
    small = CalibrationShot(np.zeros((4, 4)), shots[0].plane, name="tiny")
    with pytest.raises(ValueError, match="camera is"):
        shot_residuals(cal, small)
    dark = CalibrationShot(shots[0].image, shots[0].plane, np.zeros(cal.camera.shape, bool), "d")
    with pytest.raises(CalibrationError, match="no pixel"):
        shot_residuals(cal, dark)
    far = [CalibrationShot(s.image, s.plane, np.zeros(cal.camera.shape, bool)) for s in shots[:2]]
    with pytest.raises(CalibrationError, match="no pixel of any"):
        refine_center_dense(cal.camera, far, state.center_c)
