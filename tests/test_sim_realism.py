"""Realism of the simulated device against its own ground truth (issue 2).

Fits here are simple least squares inside the truth masks (detection is not
under test). Tolerance tables beside each case.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.optimize import least_squares

from core.primitives import Plane

WALLS = ["white_wall_0.7m", "white_wall_1.2m", "white_wall_1.7m"]
BORDER_PX = 40

# case: valid fraction, noise RMS window (mm), LSQ plane normal error (deg), distance error (mm)
WALL_TOLERANCES = {
    "valid_min": 0.95,
    "noise_rms_mm": (0.5, 5.0),
    "normal_err_deg": (0.2, 2.0),
    "distance_err_mm": (2.0, 25.0),
}


def _points(frame, mask: np.ndarray) -> np.ndarray:
    d = frame.depth_m()
    sel = mask & np.isfinite(d)
    return frame.camera.ray_image()[sel] * d[sel][:, None]


def _wall_figures(simulate, name: str) -> dict:
    frames, _, sim = simulate(name)
    frame = frames[0]
    truth = sim.truth(0)[0]["primitive"]
    inner = np.zeros(frame.camera.shape, dtype=bool)
    inner[BORDER_PX:-BORDER_PX, BORDER_PX:-BORDER_PX] = True
    valid = float(np.isfinite(frame.depth_m())[inner].mean())
    pts = _points(frame, inner)
    fit = Plane.fit(pts)
    return {
        "valid": valid,
        "rms_mm": 1000 * float(np.sqrt(np.mean(fit.signed_distance(pts) ** 2))),
        "normal_deg": float(np.degrees(np.arccos(min(1.0, abs(fit.normal @ truth.normal))))),
        "distance_mm": 1000 * abs(fit.distance_m - truth.distance_m),
    }


@pytest.mark.parametrize("name", WALLS)
def test_white_wall_depth_is_like_the_device(simulate, name):
    f = _wall_figures(simulate, name)
    t = WALL_TOLERANCES
    assert f["valid"] >= t["valid_min"], f
    assert t["noise_rms_mm"][0] <= f["rms_mm"] <= t["noise_rms_mm"][1], f
    assert t["normal_err_deg"][0] <= f["normal_deg"] <= t["normal_err_deg"][1], f
    assert t["distance_err_mm"][0] <= f["distance_mm"] <= t["distance_err_mm"][1], f


def test_wall_noise_grows_with_distance(simulate):
    rms = [_wall_figures(simulate, n)["rms_mm"] for n in WALLS]
    assert rms[0] < rms[1] < rms[2], rms


def test_close_wall_saturates_dots_far_wall_does_not(simulate):
    near = simulate("white_wall_0.7m")[0][0].ir
    far = simulate("white_wall_1.7m")[0][0].ir
    assert near.max() == 1023 and (near == 1023).mean() < 0.01, (near == 1023).mean()
    assert far.max() < 1023
    assert np.percentile(near, 99) > 2.5 * np.percentile(far, 99)  # ~ inverse square (5.9x)


def _fit_sphere(p: np.ndarray) -> tuple[np.ndarray, float]:
    a = np.c_[2 * p, np.ones(len(p))]
    x = np.linalg.lstsq(a, (p**2).sum(1), rcond=None)[0]
    c0 = x[:3]
    r0 = float(np.sqrt(x[3] + c0 @ c0))
    res = least_squares(lambda q: np.linalg.norm(p - q[:3], axis=1) - q[3], np.r_[c0, r0])
    return res.x[:3], float(res.x[3])


def test_sphere_radius_from_depth_is_off_by_about_a_millimetre(simulate):
    # tolerance: |radius error| <= 2.5 mm (paper, RANSAC on depth: 0.93 +- 0.76 mm)
    frames, _, sim = simulate("sphere_on_wall")
    mask = sim.object_mask(0, "sphere")
    # pixels whose 9x9 matching window lies on the sphere
    mask = cv2.erode(mask.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    truth = sim.truth(0)[1]["primitive"]
    centre, radius = _fit_sphere(_points(frames[0], mask))
    assert mask.sum() > 5000
    assert abs(radius - truth.radius_m) <= 0.0025, radius
    assert np.linalg.norm(centre - truth.center_m) < 0.02


def _box_dimensions(frame, sim) -> np.ndarray:
    """Length, width (top face: min-area-rectangle orientation, 0.5 %-trimmed extents of a
    uniform distribution) and height (top points above the floor plane) from depth."""
    box_mask = sim.object_mask(0, "box")
    near = cv2.dilate(box_mask.astype(np.uint8), np.ones((31, 31), np.uint8)) > 0
    floor = Plane.fit(_points(frame, sim.object_mask(0, "floor") & ~near))
    d = frame.depth_m()
    pts = frame.camera.ray_image() * d[..., None]
    ok = near & np.isfinite(d)
    height = np.where(ok, -floor.signed_distance(pts), np.nan)
    h_top = np.nanmedian(height[height > np.nanpercentile(height, 90)])
    top = ok & (np.abs(height - h_top) < 0.015)
    for _ in range(3):
        plane = Plane.fit(pts[top])
        top = ok & (np.abs(plane.signed_distance(pts)) < 0.005)
    _, lab, stats, _ = cv2.connectedComponentsWithStats(top.astype(np.uint8), connectivity=4)
    top = lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    plane = Plane.fit(pts[top])
    h = float(np.median(-floor.signed_distance(pts[top])))
    e1 = np.cross(plane.normal, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(plane.normal, e1)
    q = np.c_[pts[top] @ e1, pts[top] @ e2]
    _, _, angle = cv2.minAreaRect(q.astype(np.float32))
    th = np.deg2rad(angle)
    r = q @ np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]]).T
    trim = 0.005
    ext = (np.percentile(r, 100 * (1 - trim), axis=0) - np.percentile(r, 100 * trim, axis=0))
    ext /= 1 - 2 * trim
    return np.array([ext.max(), ext.min(), h])


def test_box_dimensions_from_depth_are_off_by_about_a_centimetre(simulate):
    # tolerance: 1 mm <= sum |dimension errors| <= 20 mm (paper, from depth: 9.4 mm)
    frames, _, sim = simulate("box_on_floor")
    truth = sim.truth(0)[1]["primitive"]
    dims = _box_dimensions(frames[0], sim)
    err = np.abs(dims - truth.size_m)
    assert 0.001 <= err.sum() <= 0.020, (dims, truth.size_m)
    assert err[2] < 0.006  # the height: two large planes


def test_projector_shadows_are_where_geometry_says(simulate):
    frames, _, sim = simulate("sphere_on_wall")
    frame = frames[0]
    ball = sim.truth(0)[1]["primitive"]
    wall = sim.truth(0)[0]["primitive"]
    c_p = sim.unit.projector_center_m
    # analytic: a wall pixel is in shadow when the segment projector -> wall point meets the ball
    rays = frame.camera.ray_image()
    pts = rays * (wall.distance_m / (rays @ wall.normal))[..., None]
    seg = pts - c_p
    s = np.clip(np.einsum("hwi,i->hw", seg, ball.center_m - c_p)
                / np.einsum("hwi,hwi->hw", seg, seg), 0, 1)
    closest = c_p + s[..., None] * seg
    miss = np.linalg.norm(closest - ball.center_m, axis=-1)
    # wall pixels inside the projected pattern (outside it there is no light either)
    uv = sim.projector.project(sim.unit.camera_to_projector.apply(pts))
    wall_lit = sim.object_mask(0, "wall") & sim.projector.in_pattern(uv, margin=2.0)
    expected = wall_lit & (miss < ball.radius_m - 0.003)  # surely in shadow
    possible = wall_lit & (miss < ball.radius_m + 0.003)  # maybe (the pixel straddles the edge)
    got = sim.shadow_mask(0) & wall_lit
    assert expected.sum() > 500
    assert (expected & got).sum() >= 0.99 * expected.sum()
    assert (got & ~possible).sum() <= 0.01 * got.sum()
    # the shadow falls on the side away from the projector (projector at x < 0: to the right)
    xs = np.nonzero(expected)[1]
    u_ball = frame.camera.project(ball.center_m)[0]
    assert np.median(xs) > u_ball
    # in the shadow: no dots (IR at ambient level) and no depth
    core_shadow = cv2.erode(expected.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    lit = sim.object_mask(0, "wall") & ~cv2.dilate(expected.astype(np.uint8),
                                                   np.ones((41, 41), np.uint8)).astype(bool)
    assert np.percentile(frame.ir[core_shadow], 99) < 0.25 * np.percentile(frame.ir[lit], 99)
    # ... the shadow is lit by ambient IR alone: ambient x albedo x camera vignetting
    cos_c = 1.0 / np.linalg.norm(rays[core_shadow], axis=-1)
    ambient = sim.ambient_dn * 0.8 * cos_c**sim.preset.camera_vignetting_power
    assert abs(frame.ir[core_shadow].mean() - ambient.mean()) < 1.0
    assert np.isnan(frame.depth_m()[core_shadow]).mean() > 0.9


def test_emitter_off_shot_shows_the_checkerboard(simulate):
    frames, _, sim = simulate("calibration_sequence", frames=2)
    off, on = frames
    assert not off.emitter and on.emitter
    assert off.extra["sim"]["shot"] == on.extra["sim"]["shot"] == 0
    # dim (ambient only) but a readable checkerboard: OpenCV finds its 8 x 6 inner corners
    assert np.percentile(off.ir, 99) < 120
    img8 = cv2.normalize(off.ir.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    found, corners = cv2.findChessboardCorners(img8, (8, 6))
    assert found
    # ... where the true board puts them (within 1 px)
    board = sim.truth(0)[1]["board"]
    rot, centre = np.array(board["rotation"]), np.array(board["center_m"])
    g = np.array([[(i - 3.5) * 0.05, (j - 2.5) * 0.05, 0.0] for j in range(6) for i in range(8)])
    uv = off.camera.project(g @ rot.T + centre)
    found_uv = corners.reshape(-1, 2)
    dist = np.linalg.norm(found_uv[:, None] - uv[None], axis=-1).min(axis=1)
    assert np.median(dist) < 1.0
    # both frames of the pair carry the same reference plane, close to the truth
    truth = sim.truth(0)[1]["primitive"]
    assert off.reference_plane is not None
    np.testing.assert_allclose(off.reference_plane.normal, on.reference_plane.normal)
    ang = np.degrees(np.arccos(min(1.0, off.reference_plane.normal @ truth.normal)))
    assert 0.0 < ang < 0.25
    assert abs(off.reference_plane.distance_m - truth.distance_m) < 0.002


def test_true_calibration_predicts_the_observed_dots(simulate):
    """An independent forward model (bilinear lookup of the exported pattern at the true
    plane, no shading) correlates with the IR; a 3 mm baseline error breaks it."""
    frames, cal, sim = simulate("white_wall_1.2m")
    ir = frames[0].ir.astype(np.float64)
    wall = sim.truth(0)[0]["primitive"]

    def virtual(t_offset_m: float) -> np.ndarray:
        rays = cal.camera.ray_image()
        pts = rays * (wall.distance_m / (rays @ wall.normal))[..., None]
        t = cal.camera_to_projector.translation_m + np.array([t_offset_m, 0, 0])
        pp = pts @ cal.camera_to_projector.rotation.T + t
        uv = cal.projector.project(pp).astype(np.float32)
        return cv2.remap(cal.pattern, uv[..., 0], uv[..., 1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.float64)

    def zncc(a, b):
        sl = np.s_[60:-60, 60:-60]
        a, b = a[sl] - a[sl].mean(), b[sl] - b[sl].mean()
        return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))

    good = zncc(ir, virtual(0.0))
    bad = zncc(ir, virtual(0.003))
    assert good > 0.5 and bad < 0.5 * good, (good, bad)


def test_kinect_preset_uses_its_range(simulate):
    frames, cal, sim = simulate("kinect_wall_1.2m")
    assert sim.preset.name == "kinect" and cal.pattern.shape == (495, 633)
    d = frames[0].depth_m()
    assert np.isfinite(d[BORDER_PX:-BORDER_PX, BORDER_PX:-BORDER_PX]).mean() > 0.95
    assert abs(np.nanmedian(d) - 1.2) < 0.03


def test_textured_board_plane_and_texture(simulate):
    # tolerance: LSQ plane on the board's depth off by 0.05-2.5 deg and 0.5-25 mm
    # (paper, six textured boards: 1.32 deg, 7.6 mm); the texture shows with the emitter off
    frames, _, sim = simulate("textured_board")
    board_mask = cv2.erode(sim.object_mask(0, "board").astype(np.uint8),
                           np.ones((9, 9), np.uint8)) > 0
    truth = sim.truth(0)[1]["primitive"]
    d = frames[0].depth_m()
    assert np.isfinite(d[board_mask]).mean() > 0.95
    fit = Plane.fit(_points(frames[0], board_mask))
    ang = np.degrees(np.arccos(min(1.0, abs(fit.normal @ truth.normal))))
    assert 0.05 <= ang <= 2.5 and 0.0005 <= abs(fit.distance_m - truth.distance_m) <= 0.025
    off = sim.render(0, emitter=False)
    assert not off.emitter
    wall_mask = sim.object_mask(0, "wall") & ~cv2.dilate(
        sim.object_mask(0, "board").astype(np.uint8), np.ones((21, 21), np.uint8)).astype(bool)
    # band-pass: texture scale, neither pixel noise nor the vignetting gradient
    ir = off.ir.astype(np.float32)
    band = cv2.GaussianBlur(ir, (0, 0), 2.0) - cv2.GaussianBlur(ir, (0, 0), 12.0)
    assert band[board_mask].std() > 3 * band[wall_mask].std()


def test_lens_distortion_is_rendered(tmp_path, fixtures_dir):
    """A unit with Brown distortion: the checkerboard corners land where the distorted camera
    model projects them (the renderer traces rays through the distorted model)."""
    import json

    from drivers.sim import Simulator, load_scene

    doc = json.loads((fixtures_dir / "scenes" / "calibration_sequence.json").read_text())
    doc["unit"] = {"seed": 5, "distortion": [-0.3, 0.1, 0.0, 0.0]}
    doc["shots"] = doc["shots"][1:2]  # 0.9 m
    path = tmp_path / "distorted.json"
    path.write_text(json.dumps(doc))
    sim = Simulator(load_scene(path))
    off = sim.render(0)
    assert not off.emitter and off.camera.distortion.model == "brown"
    img8 = cv2.normalize(off.ir.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    found, corners = cv2.findChessboardCorners(img8, (8, 6))
    assert found
    board = sim.truth(0)[1]["board"]
    rot, centre = np.array(board["rotation"]), np.array(board["center_m"])
    g = np.array([[(i - 3.5) * 0.05, (j - 2.5) * 0.05, 0.0] for j in range(6) for i in range(8)])
    pts = g @ rot.T + centre
    dist = np.linalg.norm(corners.reshape(-1, 2)[:, None] - off.camera.project(pts)[None], axis=-1)
    assert np.median(dist.min(axis=1)) < 1.0
    # ... and not where the undistorted pinhole would
    from core.camera import CameraModel

    c = off.camera
    pinhole = CameraModel(c.width, c.height, c.fx, c.fy, c.cx, c.cy)
    dist0 = np.linalg.norm(corners.reshape(-1, 2)[:, None] - pinhole.project(pts)[None], axis=-1)
    assert np.max(dist0.min(axis=1)) > 2.0


def test_kinect_depth_levels_are_spaced_like_a_real_kinect(simulate):
    """The depth values a real Kinect v1 can report (KinectSimulator's distReal, BSD-3) are its
    disparity quantisation; the simulated Kinect's levels near 1.2 m are spaced alike."""
    import scipy.io

    from drivers.sim.pattern import KINECT_PATTERN_PATH

    real = scipy.io.loadmat(str(KINECT_PATTERN_PATH.parent / "kinect-distReal.mat"))
    real_mm = np.sort(real["distReal"].ravel().astype(np.float64))
    frames, _, _ = simulate("kinect_wall_1.2m")
    levels = np.unique(frames[0].depth[frames[0].depth > 0]).astype(np.float64)
    assert len(levels) >= 5
    ours = np.median(np.diff(levels))
    near = real_mm[(real_mm > levels.min() - 50) & (real_mm < levels.max() + 50)]
    theirs = np.median(np.diff(near))
    # tolerance: within 35 % (both are rounded to whole millimetres)
    assert abs(ours - theirs) <= 0.35 * theirs, (ours, theirs)
