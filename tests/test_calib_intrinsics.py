"""Camera intrinsics and board poses against synthetic checkerboard renders with known truth."""

from __future__ import annotations

import numpy as np
import pytest

from core.camera import CameraModel, Distortion
from core.intrinsics import (
    Checkerboard,
    board_plane,
    board_pose,
    calibrate_intrinsics,
    find_checkerboard,
    parse_checkerboard,
    to_uint8,
)
from core.transforms import RigidTransform, rotvec_to_matrix

BOARD = Checkerboard(8, 6, 0.04)


def render_board(
    camera: CameraModel, pose: RigidTransform, board: Checkerboard, rng, ss: int = 3
) -> np.ndarray:
    """A supersampled IR render (uint16) of ``board`` at ``pose`` (board→camera), with noise."""
    h, w = camera.shape
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    acc = np.zeros((h, w))
    n = pose.rotation[:, 2]
    d = float(n @ pose.translation_m)
    grid = camera.pixel_grid()
    for du in offs:
        for dv in offs:
            rays = camera.unproject(grid + np.array([du, dv]))
            t = d / (rays @ n)
            pts_b = pose.inverse().apply(rays * t[..., None])
            ij = np.floor(pts_b[..., :2] / board.square_m).astype(int) + 1
            inside = (
                (ij[..., 0] >= 0)
                & (ij[..., 0] <= board.cols)
                & (ij[..., 1] >= 0)
                & (ij[..., 1] <= board.rows)
            )
            black = ((ij[..., 0] + ij[..., 1]) % 2 == 0) & inside
            acc += np.where(black, 60.0, 700.0)
    img = acc / ss**2 + rng.normal(0, 4.0, acc.shape)
    return np.clip(img, 0, 1023).astype(np.uint16)


def random_poses(rng, n: int) -> list[RigidTransform]:
    poses = []
    cx_b = (BOARD.cols - 1) * BOARD.square_m / 2
    cy_b = (BOARD.rows - 1) * BOARD.square_m / 2
    for _ in range(n):
        rot = rotvec_to_matrix(rng.uniform(-0.45, 0.45, 3) * np.array([1, 1, 0.3]))
        dist = rng.uniform(0.55, 0.9)
        centre = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.06, 0.06), dist])
        poses.append(RigidTransform(rot, centre - rot @ np.array([cx_b, cy_b, 0.0])))
    return poses


@pytest.fixture(scope="module")
def board_views():
    rng = np.random.default_rng(3)
    truth = CameraModel(
        320, 240, 290.0, 291.5, 161.3, 118.2, Distortion("brown", (-0.12, 0.05, 0.0, 0.0))
    )
    poses = random_poses(rng, 14)
    views = [render_board(truth, p, BOARD, rng) for p in poses]
    corners = [find_checkerboard(v, BOARD) for v in views]
    return truth, poses, views, corners


def test_corners_found_and_accurate(board_views):
    truth, poses, _, corners = board_views
    found = [c for c in corners if c is not None]
    assert len(found) >= 12
    for c, pose in zip(corners, poses, strict=True):
        if c is None:
            continue
        expected = truth.project(pose.apply(BOARD.object_points()))
        # OpenCV may start the corner order at either end of a symmetric board
        err = min(
            np.sqrt(np.mean((c - expected) ** 2)), np.sqrt(np.mean((c[::-1] - expected) ** 2))
        )
        assert err < 0.15


def test_calibrate_brown_recovers_truth(board_views):
    truth, _, _, corners = board_views
    found = [c for c in corners if c is not None]
    result = calibrate_intrinsics(found, BOARD, (truth.width, truth.height), model="brown")
    cam = result.camera
    assert abs(cam.fx / truth.fx - 1) < 0.005
    assert abs(cam.fy / truth.fy - 1) < 0.005
    assert abs(cam.cx - truth.cx) < 1.0 and abs(cam.cy - truth.cy) < 1.0
    assert result.rms_px < 0.3
    assert len(result.per_image_rms_px) == len(found)
    assert result.to_dict()["n_images"] == len(found)
    # a pinhole cannot fit the distorted lens: it shows in the RMS
    pinhole = calibrate_intrinsics(found, BOARD, (truth.width, truth.height), model="pinhole")
    assert pinhole.camera.distortion.model == "none"
    assert pinhole.rms_px > 1.5 * result.rms_px


def test_calibrate_pinhole_recovers_undistorted_camera():
    rng = np.random.default_rng(11)
    truth = CameraModel(320, 240, 285.0, 285.0, 157.9, 121.6)
    poses = random_poses(rng, 8)
    corners = [find_checkerboard(render_board(truth, p, BOARD, rng), BOARD) for p in poses]
    found = [c for c in corners if c is not None]
    result = calibrate_intrinsics(found, BOARD, (320, 240), model="pinhole")
    assert abs(result.camera.fx / truth.fx - 1) < 0.005
    assert abs(result.camera.cx - truth.cx) < 1.0 and abs(result.camera.cy - truth.cy) < 1.0
    assert result.rms_px < 0.3


def test_fisheye_recovers_kannala_brandt_camera():
    rng = np.random.default_rng(5)
    truth = CameraModel(
        320, 240, 250.0, 250.0, 158.7, 121.4, Distortion("kannala_brandt", (0.05, -0.02, 0.0, 0.0))
    )
    poses = random_poses(rng, 12)
    corners = [find_checkerboard(render_board(truth, p, BOARD, rng), BOARD) for p in poses]
    found = [c for c in corners if c is not None]
    assert len(found) >= 10
    result = calibrate_intrinsics(found, BOARD, (320, 240), model="kannala_brandt")
    assert result.camera.distortion.model == "kannala_brandt"
    assert abs(result.camera.fx / truth.fx - 1) < 0.005
    assert abs(result.camera.cx - truth.cx) < 1.0 and abs(result.camera.cy - truth.cy) < 1.0
    assert result.rms_px < 0.3


def test_board_plane_from_pose(board_views):
    truth, poses, _, corners = board_views
    for c, pose in zip(corners, poses, strict=True):
        if c is None:
            continue
        expected = board_plane(pose)
        est = board_plane(board_pose(c, BOARD, truth))
        angle = np.degrees(np.arccos(np.clip(est.normal @ expected.normal, -1, 1)))
        assert angle < 0.6
        assert abs(est.distance_m - expected.distance_m) < 1.5e-3


def test_board_not_found_in_blank_image():
    assert find_checkerboard(np.full((120, 160), 300, np.uint16), BOARD) is None


def test_errors():
    with pytest.raises(ValueError, match="COLSxROWS"):
        parse_checkerboard("9by6", 0.03)
    with pytest.raises(ValueError, match="at least 2x2"):
        Checkerboard(1, 5, 0.03)
    with pytest.raises(ValueError, match="square size"):
        Checkerboard(5, 4, 0.0)
    assert parse_checkerboard("9x6", 0.025) == Checkerboard(9, 6, 0.025)
    with pytest.raises(ValueError, match="not one of"):
        calibrate_intrinsics([], BOARD, (10, 10), model="poly")
    with pytest.raises(ValueError, match="at least 3"):
        calibrate_intrinsics([np.zeros((48, 2))], BOARD, (10, 10))
    with pytest.raises(ValueError, match="expected"):
        calibrate_intrinsics([np.zeros((4, 2))] * 3, BOARD, (10, 10))
    cam = CameraModel(64, 48, 50, 50, 32, 24)
    with pytest.raises(ValueError, match="expected"):
        board_pose(np.zeros((3, 2)), BOARD, cam)
    with pytest.raises(ValueError, match="finite"):
        board_pose(np.full((48, 2), np.nan), BOARD, cam)
    with pytest.raises(ValueError, match="in front of the camera"):
        board_pose(np.zeros((48, 2)), BOARD, cam)
    with pytest.raises(ValueError, match="2-D"):
        to_uint8(np.zeros((2, 2, 2)))
