"""Calibration quality: sensitivity of the calibration to pixel noise in its inputs (second seed).

The second seed perturbs the image points of its calibration with Gaussian
pixel noise (σ = 0.05 … 1 px), re-calibrates, and reports the spread of
each calibration parameter (its Table 2) and the flatness deviation of
planes measured with the perturbed calibrations (its Figure 5). Here the
inputs are the known planes of the calibration shots, which come from
checkerboard corners: each trial adds noise to the corners (the detected
ones, or — for shots whose plane was typed in — those of a virtual board of
the same size lying on the plane), recovers the planes by ``solvePnP``,
re-calibrates (warm-started: the dense projector centre from the given
calibration, then the eq. 5 pattern), and measures

- the projector centre (the identifiable parameter; ``R`` and ``f`` are a
  gauge, see ``core.calib_refine``), and
- on evaluation shots: the planes refined with the perturbed calibration
  from the least-squares plane of the depth, their errors against the
  unperturbed known planes, and the flatness deviation of the depth points
  against the refined plane (``core.metrics.flatness_deviation``).

Flatness deviation itself is ``core.metrics.flatness_deviation`` (the
detection engineer's), not duplicated here.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from core.calib_refine import CalibrationShot, ProjectorState, refine_center_dense, update_pattern
from core.camera import CameraModel
from core.cost import erode_mask
from core.intrinsics import Checkerboard, board_plane, board_pose
from core.metrics import flatness_deviation, plane_errors
from core.primitives import Plane
from core.refine import refine
from core.sensor import Calibration
from core.transforms import RigidTransform

__all__ = [
    "SensitivityTrial",
    "perturbed_plane",
    "sensitivity_analysis",
    "summarize_sensitivity",
    "virtual_board",
]


def virtual_board(
    camera: CameraModel, plane: Plane, board: Checkerboard
) -> tuple[RigidTransform, np.ndarray]:
    """A board lying on ``plane``, centred where the camera's optical axis meets it.

    Its x axis is the camera's x projected onto the plane. Returns the
    board→camera pose and the corners ``(N, 2)`` in pixels (ideal projection).
    """
    n = plane.normal
    hit = plane.intersect(np.zeros(3), np.array([0.0, 0.0, 1.0]))[0]
    if not np.isfinite(hit):
        raise ValueError("the plane does not cross the camera's optical axis")
    centre = np.array([0.0, 0.0, float(hit)])
    x = np.array([1.0, 0.0, 0.0]) - n[0] * n
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    rot = np.stack([x, y, n], axis=1)
    half = np.array(
        [(board.cols - 1) * board.square_m / 2, (board.rows - 1) * board.square_m / 2, 0.0]
    )
    pose = RigidTransform(rot, centre - rot @ half)
    corners = camera.project(pose.apply(board.object_points()))
    return pose, corners


def perturbed_plane(
    camera: CameraModel,
    plane: Plane,
    board: Checkerboard,
    noise_px: float,
    rng: np.random.Generator,
    corners: np.ndarray | None = None,
) -> Plane:
    """The plane recovered from board corners with Gaussian pixel noise of σ = ``noise_px``.

    ``corners`` ``(N, 2)``: the detected corners of the shot; None = the
    corners of a ``virtual_board`` on ``plane``.
    """
    if noise_px < 0 or not np.isfinite(noise_px):
        raise ValueError(f"noise must be a finite number of pixels >= 0, got {noise_px}")
    if corners is None:
        _, corners = virtual_board(camera, plane, board)
    noisy = np.asarray(corners, dtype=np.float64) + rng.normal(0.0, noise_px, np.shape(corners))
    return board_plane(board_pose(noisy, board, camera))


@dataclass(frozen=True)
class SensitivityTrial:
    """One re-calibration with perturbed inputs.

    ``center_m``: the projector centre found; ``input_angle_deg`` /
    ``input_distance_mm``: mean error of the perturbed planes against the
    unperturbed ones; ``eval_angle_deg`` / ``eval_distance_mm``: mean error of
    the evaluation planes refined with this calibration; ``fd_mm`` /
    ``fd_p99_mm``: mean flatness deviation of their depth points against the
    refined planes (extremes, and 99th percentile).
    """

    noise_px: float
    trial: int
    center_m: tuple[float, float, float]
    input_angle_deg: float
    input_distance_mm: float
    eval_angle_deg: float
    eval_distance_mm: float
    fd_mm: float
    fd_p99_mm: float


def _evaluate(cal: Calibration, shots, depths, eval_idx, erode_px=5):
    rays = cal.camera.ray_image()
    angles, dists, fds, fd99 = [], [], [], []
    for i in eval_idx:
        s, depth = shots[i], depths[i]
        m = erode_mask(np.ones(cal.camera.shape, bool) if s.mask is None else s.mask, erode_px)
        d = np.asarray(depth, dtype=np.float64)
        ok = m & np.isfinite(d) & (d > 0)
        pts = (rays * np.where(ok, d, 0.0)[..., None])[ok]
        if len(pts) < 100:
            continue
        res = refine(s.image, cal, Plane.fit(pts), mask=m)
        e = plane_errors(res.refined, s.plane)
        angles.append(e.angle_deg)
        dists.append(1e3 * e.distance_m)
        fds.append(1e3 * flatness_deviation(pts, res.refined).fd_m)
        fd99.append(1e3 * flatness_deviation(pts, res.refined, percentile=99.0).fd_m)
    if not angles:
        raise ValueError("no evaluation shot has depth: the sensitivity needs depth frames")
    return float(np.mean(angles)), float(np.mean(dists)), float(np.mean(fds)), float(np.mean(fd99))


def sensitivity_analysis(
    calibration: Calibration,
    shots: Sequence[CalibrationShot],
    depths_m: Sequence[np.ndarray | None],
    board: Checkerboard,
    noise_levels_px: Sequence[float] = (0.05, 0.1, 0.5, 1.0),
    trials: int = 3,
    corners: Sequence[np.ndarray | None] | None = None,
    n_eval: int = 4,
    seed: int = 0,
    progress: Callable[[str, int, int, float], None] | None = None,
) -> list[SensitivityTrial]:
    """Re-calibrate ``trials`` times per noise level with perturbed plane inputs.

    ``calibration``: the calibration to perturb (its camera, projector pinhole
    and centre are the warm start); ``shots`` / ``depths_m``: the calibration
    shots and their depth images (metres, NaN invalid); ``corners``: detected
    board corners per shot (None: a virtual board on the shot's plane);
    ``n_eval``: shots (spread over the distances) used to evaluate each
    perturbed calibration. The first row (noise 0, trial 0) is the same
    re-calibration without noise, the reference of the shifts.
    """
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    if len(shots) < 2:
        raise ValueError(f"the sensitivity needs at least 2 calibration shots, got {len(shots)}")
    if len(depths_m) != len(shots):
        raise ValueError(f"{len(shots)} shots but {len(depths_m)} depth images")
    levels = [float(x) for x in noise_levels_px]
    if any(not np.isfinite(x) or x < 0 for x in levels) or not levels:
        raise ValueError(f"noise levels must be finite pixels >= 0, got {noise_levels_px}")
    corners = [None] * len(shots) if corners is None else list(corners)
    have_depth = [i for i, d in enumerate(depths_m) if d is not None]
    if not have_depth:
        raise ValueError("no calibration shot has depth: the sensitivity needs depth frames")
    pick = np.unique(np.round(np.linspace(0, len(have_depth) - 1, min(n_eval, len(have_depth)))))
    eval_idx = [have_depth[int(i)] for i in pick]
    cam = calibration.camera
    base = ProjectorState(
        calibration.projector_center_c,
        calibration.camera_to_projector.rotation,
        calibration.projector,
    )
    rng = np.random.default_rng(seed)
    c0 = calibration.projector_center_c

    def recalibrate(planes: list[Plane]) -> tuple[np.ndarray, tuple]:
        pert = [
            CalibrationShot(s.image, p, s.mask, s.name) for s, p in zip(shots, planes, strict=True)
        ]
        dense = refine_center_dense(
            cam, pert, c0, blur_levels_px=(1.0, 0.0), max_iterations=6, stride_px=3
        )
        state = ProjectorState(dense.center_c, base.rotation, base.projector)
        cal = state.calibration(cam, update_pattern(state, cam, pert))
        # evaluated against the unperturbed planes: the shots as given
        return dense.center_c, _evaluate(cal, shots, depths_m, eval_idx)

    total = len(levels) * trials + 1
    # the reference row: the same re-calibration without noise
    c, ev = recalibrate([s.plane for s in shots])
    rows = [SensitivityTrial(0.0, 0, (float(c[0]), float(c[1]), float(c[2])), 0.0, 0.0, *ev)]
    done = 1
    if progress is not None:
        progress("sensitivity", done, total, ev[0])
    for level in levels:
        for t in range(trials):
            planes = [
                perturbed_plane(cam, s.plane, board, level, rng, cs)
                for s, cs in zip(shots, corners, strict=True)
            ]
            errs = [plane_errors(p, s.plane) for p, s in zip(planes, shots, strict=True)]
            c, ev = recalibrate(planes)
            rows.append(
                SensitivityTrial(
                    level,
                    t,
                    (float(c[0]), float(c[1]), float(c[2])),
                    float(np.mean([e.angle_deg for e in errs])),
                    float(np.mean([1e3 * e.distance_m for e in errs])),
                    *ev,
                )
            )
            done += 1
            if progress is not None:
                progress("sensitivity", done, total, ev[0])
    return rows


def summarize_sensitivity(rows: Sequence[SensitivityTrial]) -> list[dict]:
    """Per noise level: the spread of the projector centre's x, y, z across trials (standard
    deviation, mm), its RMS shift from the lowest level's centre (the unperturbed
    calibration: noise and the bias noise causes), and the means of the other
    columns of ``SensitivityTrial``."""
    out = []
    ref = min(rows, key=lambda r: r.noise_px)
    ref_c = np.array(ref.center_m) * 1e3
    for level in sorted({r.noise_px for r in rows}):
        rs = [r for r in rows if r.noise_px == level]
        c = np.array([r.center_m for r in rs]) * 1e3
        out.append(
            {
                "noise_px": level,
                "trials": len(rs),
                "center_std_mm": c.std(axis=0).tolist() if len(rs) > 1 else [0.0, 0.0, 0.0],
                "center_mean_mm": c.mean(axis=0).tolist(),
                "center_rms_shift_mm": np.sqrt(np.mean((c - ref_c) ** 2, axis=0)).tolist(),
                "input_angle_deg": float(np.mean([r.input_angle_deg for r in rs])),
                "input_distance_mm": float(np.mean([r.input_distance_mm for r in rs])),
                "eval_angle_deg": float(np.mean([r.eval_angle_deg for r in rs])),
                "eval_distance_mm": float(np.mean([r.eval_distance_mm for r in rs])),
                "fd_mm": float(np.mean([r.fd_mm for r in rs])),
                "fd_p99_mm": float(np.mean([r.fd_p99_mm for r in rs])),
            }
        )
    return out
