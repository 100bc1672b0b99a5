"""Refinement (paper §6): convergence on self-rendered frames, accuracy on simulated frames
against the simulator's ground truth, the analytic gradient, and every input error."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

import core.refine as refine_mod
from core.camera import CameraModel
from core.cost import erode_mask
from core.detect import detect_box, detect_sphere
from core.metrics import cuboid_errors, plane_errors, sphere_errors
from core.primitives import Cuboid, Plane, Sphere
from core.refine import RefineError, RefineResult, _Level, reference_cost, refine
from core.render import render_virtual_view
from core.sensor import Calibration, Projector
from core.transforms import RigidTransform, rotvec_to_matrix

# -- self-rendered frames (our own forward model + blur + noise) ---------------------------


def _calibration(seed: int = 0, scale: float = 1.0) -> Calibration:
    rng = np.random.default_rng(seed)
    w, h, pw, ph = (round(v * scale) for v in (200, 150, 260, 200))
    cam = CameraModel(w, h, 180.0 * scale, 180.0 * scale, (w - 1) / 2, (h - 1) / 2)
    pattern = cv2.GaussianBlur((rng.random((ph, pw)) < 0.15).astype(np.float32), (0, 0),
                               0.7) + 0.02
    proj = Projector(pw, ph, 185.0 * scale, (pw - 1) / 2, (ph - 1) / 2)
    pose = RigidTransform.from_rotvec([0.003, -0.002, 0.001], [-0.075, 0.001, 0.0])
    return Calibration(cam, proj, pose, pattern)


def _observe(cal: Calibration, primitive, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img, _ = render_virtual_view(cal, primitive)
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    shading = np.linspace(0.7, 1.0, img.shape[1], dtype=np.float32)[None, :]
    return np.clip(img * shading + 0.01 * rng.standard_normal(img.shape), 0, None) * 800


def _tilted(plane: Plane, deg: float, dmm: float) -> Plane:
    axis = np.cross(plane.normal, [0.0, 1.0, 0.0])
    axis /= np.linalg.norm(axis)
    return Plane(rotvec_to_matrix(np.deg2rad(deg) * axis) @ plane.normal,
                 plane.distance_m + dmm / 1000)


@pytest.fixture(scope="module")
def synthetic_plane():
    cal = _calibration()
    truth = Plane([0.06, -0.05, 1.0], 1.0)
    return cal, truth, _observe(cal, truth)


@pytest.mark.parametrize("method, line_search", [("fast", False), ("paper", False),
                                                 ("paper", True)])
def test_plane_converges_on_self_rendered_frames(synthetic_plane, method, line_search):
    cal, truth, ir = synthetic_plane
    init = _tilted(truth, 1.0, 12.0)
    r = refine(ir, cal, init, method=method, paper_line_search=line_search)
    e0, e1 = plane_errors(init, truth), plane_errors(r.refined, truth)
    # fast: about −95 %; the paper's fixed-step gradient descent crawls along the normal
    # (about −12 % here, the distance −98 %), the Armijo search less so (about −60 %)
    bound = 0.25 if method == "fast" else 0.6 if line_search else 0.95
    assert e1.angle_deg < bound * e0.angle_deg
    assert abs(e1.distance_m) < 0.2 * abs(e0.distance_m)
    if method == "paper":
        assert r.levels[-1]["step"] == ("armijo" if line_search else "fixed")
    assert r.cost_final < r.cost_initial
    assert r.method == method and r.kind == "plane" and r.iterations >= 1
    assert r.cost_history and r.elapsed_s > 0 and r.n_pixels > 10_000
    if method == "paper":
        assert r.iterations <= 60 and r.stop_reason in ("converged", "no_decrease",
                                                        "max_iterations")


def test_background_and_silhouette_levels_on_self_rendered_frames():
    # a box before a wall, rendered by our own model: the silhouette levels must move it home
    cal = _calibration(2, scale=2.0)
    wall = Plane([0, 0, 1], 1.4)
    truth = Cuboid([0.0, 0.02, 0.95], rotvec_to_matrix([0.5, 0.6, 0.1]), [0.3, 0.25, 0.1])
    init = Cuboid([0.004, 0.017, 0.955], rotvec_to_matrix([0.51, 0.6, 0.09]),
                  [0.302, 0.247, 0.101])
    img_obj, valid_obj = render_virtual_view(cal, truth)
    img_bg, _ = render_virtual_view(cal, wall)
    ir = cv2.GaussianBlur(np.where(valid_obj, img_obj, img_bg), (0, 0), 0.6) * 800
    r = refine(ir, cal, init, background=wall)
    assert r.levels[0]["image_sigma_px"] > 0
    assert cuboid_errors(r.refined, truth).center_m < 0.5 * cuboid_errors(init, truth).center_m


def test_paper_renders_nine_views_per_iteration_for_four_parameters(synthetic_plane,
                                                                    monkeypatch):
    # the paper: two views per parameter (central differences) and one at the update; a
    # plane has three parameters here, so seven per iteration (plus the start's one, and one
    # at the result for its σ's Jacobian)
    cal, truth, ir = synthetic_plane
    renders = []
    original = _Level.render
    monkeypatch.setattr(_Level, "render",
                        lambda self, p, g: renders.append(p) or original(self, p, g))
    r = refine(ir, cal, _tilted(truth, 0.5, 4.0), method="paper", max_iterations=5)
    assert r.iterations == 5 and r.stop_reason == "max_iterations"
    assert len(renders) == 1 + 5 * 7 + 1
    assert len(r.cost_history) == 5  # every step taken, none searched


@pytest.mark.parametrize("method", ["fast", "paper"])
def test_on_iterate_sees_every_accepted_step(synthetic_plane, method):
    cal, truth, ir = synthetic_plane
    init = _tilted(truth, 0.6, 6.0)
    seen: list[tuple[Plane, float]] = []
    r = refine(ir, cal, init, method=method, on_iterate=lambda p, c: seen.append((p, c)))
    assert [c for _, c in seen] == list(r.cost_history)
    assert all(isinstance(p, Plane) for p, _ in seen)
    # the last accepted step is the result
    np.testing.assert_allclose(seen[-1][0].to_params(), r.refined.to_params())
    assert plane_errors(seen[-1][0], truth).angle_deg < plane_errors(init, truth).angle_deg


def test_projector_focal_length_refined_with_a_plane():
    # a pattern scaled since the calibration (a laser's wavelength drift): the frame is
    # rendered with the projector's f × (1 − 8e-4), refined with the calibration's f
    # (400 × 300: the scale shows in the dots' vertical motion, which grows with the field)
    cal = _calibration(scale=2.0)
    truth = Plane([0.06, -0.05, 1.0], 1.0)
    f_true = cal.projector.f * (1 - 8e-4)
    drifted = Calibration(cal.camera, Projector(cal.projector.width, cal.projector.height,
                                                f_true, cal.projector.cx, cal.projector.cy),
                          cal.camera_to_projector, cal.pattern)
    ir = _observe(drifted, truth)
    init = _tilted(truth, 0.4, 3.0)
    fixed = refine(ir, cal, init)
    free = refine(ir, cal, init, refine_projector_f=True)
    assert fixed.projector_f is None and "projector_f" not in fixed.to_json()
    assert free.projector_f == pytest.approx(f_true, rel=5e-5)  # 6 % of the drift
    assert free.to_json()["projector_f"] == free.projector_f
    e_fixed, e_free = plane_errors(fixed.refined, truth), plane_errors(free.refined, truth)
    assert e_fixed.angle_deg > 0.4  # the drift looks like a tilt of about 0.6°
    assert e_free.angle_deg < 0.1 * e_fixed.angle_deg
    assert abs(e_free.distance_m) < 3e-4


def test_projector_focal_length_only_for_planes_with_fast(synthetic_plane):
    cal, truth, ir = synthetic_plane
    with pytest.raises(RefineError, match="refine_projector_f is for planes"):
        refine(ir, cal, truth, method="paper", refine_projector_f=True)
    with pytest.raises(RefineError, match="refine_projector_f is for planes"):
        refine(ir, cal, Sphere([0, 0, 1.0], 0.1), refine_projector_f=True)
    with pytest.raises(RefineError, match="refine_projector_f is for planes"):
        refine(ir, cal, truth, background=Plane([0, 0, 1], 2.0), refine_projector_f=True)


def test_analytic_gradient_of_the_cost_matches_finite_differences(synthetic_plane):
    cal, truth, ir = synthetic_plane
    plane = _tilted(truth, 0.3, 2.0)
    region = np.ones(cal.camera.shape, bool)
    level = _Level(cal, ir.astype(np.float32), region, 1.0, 1.0, 11, 3, 100)
    ev = level.evaluate(plane, jacobian=True)
    h = 2e-5
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        plus = level.evaluate(Plane.from_params(plane.to_params() + e), jacobian=False)
        minus = level.evaluate(Plane.from_params(plane.to_params() - e), jacobian=False)
        fd = (plus.cost - minus.cost) / (2 * h)
        # cost = Σ r² / n with r = I' − V'(θ): d cost/dθ = −2 Jᵀr / n
        assert -2 * ev.gradient[k] / ev.n == pytest.approx(fd, rel=0.05, abs=1e-3)


def test_image_blurred_levels_have_no_analytic_jacobian(synthetic_plane):
    cal, truth, ir = synthetic_plane
    region = np.ones(cal.camera.shape, bool)
    level = _Level(cal, ir.astype(np.float32), region, 1.0, 1.0, 11, 3, 100, None, 1.0)
    with pytest.raises(ValueError, match="no analytic Jacobian"):
        level.evaluate(truth, jacobian=True)
    fd = level.evaluate_fd(truth, np.full(3, 1e-4))
    assert fd.normal.shape == (3, 3) and np.all(np.isfinite(fd.gradient))


def test_result_json_is_the_cli_object(synthetic_plane):
    cal, truth, ir = synthetic_plane
    r = refine(ir, cal, _tilted(truth, 0.5, 5.0))
    assert isinstance(r, RefineResult)
    out = json.loads(json.dumps(r.to_json()))
    assert set(out) >= {"primitive", "initial", "refined", "cost", "iterations", "elapsed_s",
                        "method"}
    assert out["primitive"] == "plane" and out["method"] == "fast"
    assert set(out["cost"]) == {"initial", "final"}
    assert Plane(**out["refined"]).distance_m == pytest.approx(r.refined.distance_m)
    assert reference_cost(ir, cal, r.refined) == pytest.approx(r.cost_final, rel=1e-6)


# -- simulated frames: the simulator's truth, device depth as the baseline ----------------


def _depth_m(frame) -> np.ndarray:
    return np.where(frame.depth > 0, frame.depth * frame.depth_unit_m, np.nan)


def test_wall_refinement_beats_least_squares_on_depth(simulate):
    frames, cal, _ = simulate("white_wall_1.2m")
    frame = frames[0]
    truth = frame.extra["sim_truth"][0]["primitive"]
    truth = Plane(truth["normal"], truth["distance_m"])
    depth = _depth_m(frame)
    pts = (cal.camera.ray_image() * depth[..., None])[erode_mask(np.isfinite(depth), 5)]
    init = Plane.fit(pts)
    e0 = plane_errors(init, truth)
    fast = refine(frame.ir, cal, init)
    e1 = plane_errors(fast.refined, truth)
    # benchmark: about −95 %; conservative here
    assert e1.angle_deg < 0.4 * e0.angle_deg
    assert abs(e1.distance_m) < 0.3 * abs(e0.distance_m)
    paper = refine(frame.ir, cal, init, method="paper", max_iterations=6)
    assert abs(plane_errors(paper.refined, truth).distance_m) < 0.7 * abs(e0.distance_m)


def test_sphere_refinement_on_the_simulator(simulate):
    frames, cal, sim = simulate("sphere_on_wall")
    frame = frames[0]
    truth = next(t["primitive"] for t in sim.truth(0) if t["kind"] == "sphere")
    det = detect_sphere(_depth_m(frame), cal.camera)
    r = refine(frame.ir, cal, det.primitive, background=det.extra["background_plane"])
    e0, e1 = sphere_errors(det.primitive, truth), sphere_errors(r.refined, truth)
    assert e1.center_m < 0.6 * e0.center_m
    assert abs(e1.radius_m) < max(abs(e0.radius_m), 0.0006)


def test_box_refinement_on_the_simulator(simulate):
    frames, cal, sim = simulate("box_on_floor")
    frame = frames[0]
    truth = next(t["primitive"] for t in sim.truth(0) if t["kind"] == "cuboid")
    det = detect_box(_depth_m(frame), cal.camera)
    r = refine(frame.ir, cal, det.primitive, background=det.extra["floor_plane"])
    e0, e1 = cuboid_errors(det.primitive, truth), cuboid_errors(r.refined, truth)
    # measured: dimensions 9.8 → 3.2 mm, centre 7.0 → 1.3 mm (the box stands on the refined
    # floor: its height comes from the top face against it)
    assert e1.dimension_m < 0.6 * e0.dimension_m
    assert e1.center_m < 0.4 * e0.center_m
    assert abs(e1.dims_m[2]) < 0.5 * abs(e0.dims_m[2])
    # faces first, the scene levels, the height on the faces last
    assert r.levels[0]["image_sigma_px"] == 0 and r.levels[-2]["image_sigma_px"] > 0
    assert r.levels[-1]["image_sigma_px"] == 0


# -- bad input: a clear RefineError, never a NaN ---------------------------------------------


def test_image_size_must_match_the_calibration(synthetic_plane):
    cal, truth, ir = synthetic_plane
    with pytest.raises(RefineError, match=r"IR image is 100x150 .* camera is 200x150"):
        refine(ir[:, :100], cal, truth)
    with pytest.raises(RefineError, match="2-D"):
        refine(np.stack([ir, ir]), cal, truth)
    bad = ir.copy()
    bad[0, 0] = np.nan
    with pytest.raises(RefineError, match="non-finite values"):
        refine(bad, cal, truth)


def test_empty_tiny_and_misshapen_masks(synthetic_plane):
    cal, truth, ir = synthetic_plane
    with pytest.raises(RefineError, match="mask is empty"):
        refine(ir, cal, truth, mask=np.zeros(ir.shape, bool))
    tiny = np.zeros(ir.shape, bool)
    tiny[70:78, 90:98] = True
    with pytest.raises(RefineError, match=r"only \d+ valid pixels .* at least 100"):
        refine(ir, cal, truth, mask=tiny)
    with pytest.raises(RefineError, match="the mask is 10x10"):
        refine(ir, cal, truth, mask=np.ones((10, 10), bool))
    with pytest.raises(RefineError, match="covers too few"):
        reference_cost(ir, cal, truth, mask=tiny)


def test_primitives_behind_the_camera_or_out_of_view(synthetic_plane):
    cal, _, ir = synthetic_plane
    with pytest.raises(RefineError, match="behind the camera"):
        refine(ir, cal, Sphere([0, 0, -1.0], 0.1))
    with pytest.raises(RefineError, match="behind the camera"):
        refine(ir, cal, Plane([0, 0, -1.0], 1.0))
    with pytest.raises(RefineError, match="not in view"):
        refine(ir, cal, Sphere([5.0, 0, 1.0], 0.1), mask=np.ones(ir.shape, bool))


def test_non_finite_initial_and_wrong_arguments(synthetic_plane):
    cal, truth, ir = synthetic_plane
    nan_plane = Plane([0, 0, 1], 1.0)
    object.__setattr__(nan_plane, "distance_m", float("nan"))  # bypass the constructor's check
    with pytest.raises(RefineError, match="non-finite parameters"):
        refine(ir, cal, nan_plane)
    with pytest.raises(RefineError, match="Plane, Sphere or Cuboid"):
        refine(ir, cal, {"normal": [0, 0, 1], "distance_m": 1.0})
    with pytest.raises(RefineError, match="method must be one of fast, paper"):
        refine(ir, cal, truth, method="newton")
    with pytest.raises(RefineError, match="window"):
        refine(ir, cal, truth, window=10)
    with pytest.raises(RefineError, match="erode_px"):
        refine(ir, cal, truth, erode_px=-1)
    with pytest.raises(RefineError, match="levels must be"):
        refine(ir, cal, truth, levels=((2.0, 1.0, 3),))
    with pytest.raises(RefineError, match="background must be a Plane"):
        refine(ir, cal, truth, background=Sphere([0, 0, 2], 0.1))


def test_a_diverging_refinement_is_an_error_not_a_nan(synthetic_plane, monkeypatch):
    cal, truth, ir = synthetic_plane

    def nan_normalisation(img, window=11, mask=None):
        return np.full(np.shape(img), np.nan, np.float32)

    monkeypatch.setattr(refine_mod, "normalize_local_mean", nan_normalisation)
    with pytest.raises(RefineError, match="diverged"):
        refine(ir, cal, truth, method="paper", max_iterations=1)



@pytest.mark.parametrize("seed", range(6))
def test_dilation_on_the_rectangle_equals_the_whole_image_dilation(seed):
    rng = np.random.default_rng(seed)
    h, w = 60, 80
    y0, x0 = rng.integers(0, 40), rng.integers(0, 60)
    y1, x1 = y0 + rng.integers(1, 20), x0 + rng.integers(1, 20)
    image = np.zeros((h, w), dtype=np.uint8)
    image[y0:y1, x0:x1] = rng.random((y1 - y0, x1 - x0)) < 0.2
    r = int(rng.integers(1, 12))
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    expected = cv2.dilate(image, disc) > 0
    np.testing.assert_array_equal(refine_mod._dilate_disc(image, (y0, y1, x0, x1), r), expected)
    assert not refine_mod._dilate_disc(image, (5, 5, 0, w), r).any()  # an empty rectangle


def test_a_refinement_that_cannot_lower_its_cost_returns_the_start(fixtures_dir):
    # IR of uniform noise instead of the wall's dots: the levels' steps fit the noise, which
    # the last level's own cost does not reward -> the start comes back, and it says so
    from core.detect import detect_plane
    from drivers.storage import load_calibration, load_recording

    frame = load_recording(fixtures_dir / "recordings" / "wall").load_frame(0)
    cal = load_calibration(fixtures_dir / "recordings" / "true_calibration" / "calibration.json")
    start = detect_plane(frame.depth_m(), cal.camera).primitive
    noise = np.random.default_rng(0).uniform(0, 1000, frame.ir.shape)
    r = refine(noise, cal, start)
    assert r.stop_reason == "no_improvement"
    np.testing.assert_array_equal(r.refined.to_params(), start.to_params())
    assert r.cost_final == r.cost_initial
    good = refine(frame.ir, cal, start)  # the wall's own IR: refined as usual
    assert good.stop_reason != "no_improvement"
    assert good.cost_final < good.cost_initial


def test_prepare_builds_what_a_first_refinement_builds(synthetic_plane):
    # a refinement after prepare() finds every ray bundle and blurred pattern it needs in the
    # caches (a cold call then runs as a warm one: benchmarks/refine.py --cold)
    import core.refine as R

    cal, truth, ir = synthetic_plane
    R._BUNDLES.clear()
    R._PATTERNS.clear()
    R.prepare(cal, "plane")
    bundles, patterns = set(R._BUNDLES), set(R._PATTERNS)
    assert len(bundles) == 3 and len(patterns) == 4  # three levels and the reference cost
    refine(ir, cal, _tilted(truth, 0.5, 4.0))
    assert set(R._BUNDLES) == bundles and set(R._PATTERNS) == patterns
