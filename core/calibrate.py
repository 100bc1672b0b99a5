"""Calibration of the camera–projector pair and its unknown dot pattern (paper §4).

``calibrate(camera, shots)`` runs the whole pipeline on calibration shots
(emitter-on IR images of known planes, ``core.calib_refine.CalibrationShot``):

1. checks: at least two planes, not all coplanar (``check_planes``);
2. §4.2 coarse projector centre: block matching between shots far apart in
   distance and least-squares ray intersection (``core.calib_init``);
3. the projector centre refined densely: every pixel of every shot pair
   must see the same dot through the centre (``refine_center_dense``) — the
   pattern, ``R`` and ``f`` do not enter, so this fixes the identifiable
   part of the geometry first;
4. the projector pinhole (eq. 1; principal point at the pattern centre,
   ``R = I``: its axis parallel to the camera's, the paper's assumption) and
   the pattern of eq. 2, then the paper's alternation (eq. 5–6,
   ``refine_projector``): projector steps against the summed cost, pattern
   = pixel-wise median of the per-shot back-projections, until converged
   (off by default, see ``CalibrationOptions``); the pattern is cropped to
   the part the shots saw lit — the projector's real field of view;
5. the quality block: shots used, final cost per shot, the centre, the
   pattern coverage.

What is identifiable: a rotation of the projector about its centre, or a
change of its focal length, is absorbed by relabelling the pattern, so a
calibration is judged by its projector centre and by how well its virtual
views match the images — never by ``R`` or ``f`` alone.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from core.calib_init import (
    coarse_projector_center,
    crop_to_seen,
    plane_points,
    projector_for_coverage,
)
from core.calib_refine import (
    FREE_PARAMETERS,
    CalibrationError,
    CalibrationShot,
    ProjectorState,
    refine_center_dense,
    refine_projector,
    shot_cost,
    update_pattern,
)
from core.camera import CameraModel
from core.cost import erode_mask, normalize_local_mean
from core.metrics import flatness_deviation, plane_errors
from core.primitives import Plane
from core.refine import refine
from core.render import render_virtual_view
from core.sensor import Calibration
from core.transforms import RigidTransform

__all__ = [
    "CalibrationError",
    "CalibrationOptions",
    "CalibrationShot",
    "calibrate",
    "check_planes",
    "pattern_coverage",
    "plane_distance_at_center",
    "shot_mask",
    "wall_quality",
]

Progress = Callable[[str, int, int, float], None]


@dataclass(frozen=True)
class CalibrationOptions:
    """Settings of ``calibrate``.

    - ``pattern_scale``: pattern resolution as a multiple of the camera's
      angular resolution (``f_p = scale · fx``).
    - ``blur_levels_px``: coarse-to-fine Gaussian blur of the dense centre fit.
    - ``center_iterations``: LM iterations per level of the dense centre fit;
      ``stride_px``: its pixel subsampling.
    - ``alternation_iterations``: outer iterations of the eq. 5–6 alternation
      (0 = only build the eq. 5 pattern at the dense centre); ``free``: the
      projector parameters the alternation refines (``center``,
      ``rotation``, ``focal``).
    - ``max_baseline_m``: the farthest the projector may be from the camera
      (bounds the block-matching search); ``min_separation_m``: how far apart
      (along the camera axis) two planes must be.
    - ``window``, ``erode_px``: the cost's normalisation window and mask erosion.
    - ``crop_pattern``: crop the pattern to the part the shots saw lit
      (``crop_to_seen``): the projector's real field of view.
    """

    pattern_scale: float = 1.0
    blur_levels_px: tuple[float, ...] = (2.0, 1.0, 0.0)
    center_iterations: int = 10
    stride_px: int = 2
    alternation_iterations: int = 0
    free: tuple[str, ...] = ("center",)
    max_baseline_m: float = 0.2
    min_separation_m: float = 0.05
    window: int = 11
    erode_px: int = 3
    crop_pattern: bool = True

    def __post_init__(self) -> None:
        if not np.isfinite(self.pattern_scale) or self.pattern_scale <= 0:
            raise ValueError(f"pattern_scale must be positive, got {self.pattern_scale}")
        if self.alternation_iterations < 0 or self.center_iterations < 0:
            raise ValueError("iteration counts must be >= 0")
        bad = [f for f in self.free if f not in FREE_PARAMETERS]
        if bad or not self.free:
            raise ValueError(
                f"free must be a non-empty subset of {FREE_PARAMETERS}, got {self.free}"
            )
        if self.max_baseline_m <= 0:
            raise ValueError(f"max_baseline_m must be positive, got {self.max_baseline_m}")


def plane_distance_at_center(camera: CameraModel, plane: Plane) -> float:
    """Depth (z, metres) of ``plane`` at the camera's principal point; inf if the ray misses."""
    z = plane_points(camera, plane, np.array([camera.cx, camera.cy]))[2]
    return float(z) if np.isfinite(z) else float("inf")


def check_planes(
    camera: CameraModel, planes: Sequence[Plane], min_separation_m: float = 0.05
) -> None:
    """Raise ``CalibrationError`` unless there are >= 2 planes, two of them not coplanar.

    Two planes count as different when they are at least ``min_separation_m``
    apart somewhere in the camera's view (at its centre or its corners).
    """
    if len(planes) < 2:
        raise CalibrationError(
            f"calibration needs at least 2 shots of known planes at different distances, "
            f"got {len(planes)}"
        )
    probe = np.array(
        [
            [camera.cx, camera.cy],
            [0, 0],
            [camera.width - 1, 0],
            [0, camera.height - 1],
            [camera.width - 1, camera.height - 1],
        ],
        dtype=np.float64,
    )
    depths = np.array([plane_points(camera, p, probe)[:, 2] for p in planes])
    if not np.all(np.isfinite(depths[:, 0])):
        bad = [i for i in range(len(planes)) if not np.isfinite(depths[i, 0])]
        raise CalibrationError(f"shot(s) {bad}: the known plane is not in front of the camera")
    spread = np.nanmax(depths, axis=0) - np.nanmin(depths, axis=0)
    if not np.nanmax(spread) >= min_separation_m:
        raise CalibrationError(
            "the calibration planes are coplanar (they differ by at most "
            f"{1000 * float(np.nanmax(spread)):.1f} mm in view): take shots at different "
            f"distances, at least {1000 * min_separation_m:.0f} mm apart"
        )


def shot_mask(
    ir: np.ndarray,
    camera: CameraModel,
    plane: Plane,
    depth_m: np.ndarray | None = None,
    depth_tol_m: float = 0.03,
    depth_tol_rel: float = 0.03,
    min_light: float = 0.35,
    window: int = 15,
) -> np.ndarray:
    """The pixels of a calibration shot ``(H, W)`` that show its known plane, well lit.

    - With ``depth_m`` (metres, NaN or 0 = invalid): pixels whose depth agrees
      with the plane within ``max(depth_tol_m, depth_tol_rel · z)`` (the
      device's factory error is about a centimetre).
    - Everywhere: the local mean (``window``) of the IR image at least
      ``min_light`` × its median over the plane, which drops shadows and the
      dark squares of a checkerboard, where the dots are drowned in noise.
    Returns bool ``(H, W)``, cleaned by a morphological opening.
    """
    img = np.asarray(ir, dtype=np.float32)
    if img.shape != camera.shape:
        raise ValueError(f"IR image is {img.shape} but the camera is {camera.shape}")
    rays = camera.ray_image()
    t, _ = plane.intersect(np.zeros(3), rays)
    z_plane = np.where(np.isfinite(t), t * rays[..., 2], np.nan)
    m = np.isfinite(z_plane)
    if depth_m is not None:
        d = np.asarray(depth_m, dtype=np.float64)
        if d.shape != camera.shape:
            raise ValueError(f"depth is {d.shape} but the camera is {camera.shape}")
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(d) & (d > 0)
            m &= ok & (np.abs(d - z_plane) <= np.maximum(depth_tol_m, depth_tol_rel * z_plane))
        # block matching leaves holes between dots: close them within the plane
        m = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
        m = m.astype(bool) & np.isfinite(z_plane)
    if not m.any():
        return m
    mf = m.astype(np.float32)
    num = cv2.boxFilter(img * mf, -1, (window, window), normalize=False)
    den = cv2.boxFilter(mf, -1, (window, window), normalize=False)
    local = num / np.maximum(den, 1.0)
    ref = float(np.median(local[m]))
    m &= local >= min_light * ref
    m = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    return m.astype(bool)


def pattern_coverage(
    camera: CameraModel, shots: Sequence[CalibrationShot], calibration: Calibration
) -> float:
    """Fraction of the pattern's pixels that at least one shot saw (on its mask)."""
    proj = calibration.projector
    seen = np.zeros((proj.height, proj.width), bool)
    rays = camera.ray_image()
    for s in shots:
        t, _ = s.plane.intersect(np.zeros(3), rays)
        ok = np.isfinite(t) if s.mask is None else np.isfinite(t) & np.asarray(s.mask, bool)
        pts = rays[ok] * t[ok][:, None]
        uv = proj.project(calibration.camera_to_projector.apply(pts))
        inside = proj.in_pattern(uv)
        ij = np.round(uv[inside]).astype(int)
        seen[ij[:, 1], ij[:, 0]] = True
    return float(seen.mean())


def calibrate(
    camera: CameraModel,
    shots: Sequence[CalibrationShot],
    options: CalibrationOptions | None = None,
    progress: Progress | None = None,
    depths_m: Sequence[np.ndarray | None] | None = None,
) -> Calibration:
    """Calibrate projector pose, focal length and dot pattern from ``shots`` (paper §4).

    ``camera``: the IR camera's intrinsics (the shots' images must have its
    size); ``progress(stage, i, n, cost)`` is called per stage and iteration.
    Returns a ``Calibration`` whose ``quality`` holds: ``images_used``,
    ``cost_per_image``, ``cost_mean``, ``projector_center_m``, ``baseline_m``,
    ``pattern_coverage``, ``coarse_center_m`` and its ray count,
    ``dense_center_rms``, ``elapsed_s``, the options used and, when
    ``depths_m`` (one depth image in metres or None per shot) is given,
    ``walls``: the flatness deviation and plane errors of each calibration
    wall measured with the new calibration (``wall_quality``). Raises
    ``CalibrationError`` for too few or coplanar planes, or shots that do not
    fit together.
    """
    opts = options or CalibrationOptions()
    t0 = time.monotonic()
    shots = list(shots)
    for s in shots:
        if np.asarray(s.image).shape != camera.shape:
            raise CalibrationError(
                f"shot {s.name!r}: image is {np.asarray(s.image).shape[::-1]} (WxH) but the "
                f"camera is {camera.width}x{camera.height}"
            )
    planes = [s.plane for s in shots]
    check_planes(camera, planes, opts.min_separation_m)

    def report(stage: str, i: int, n: int, cost: float) -> None:
        if progress is not None:
            progress(stage, i, n, cost)

    images = [np.asarray(s.image, dtype=np.float32) for s in shots]
    masks = [s.mask for s in shots]
    try:
        coarse = coarse_projector_center(
            camera,
            images,
            planes,
            max_baseline_m=opts.max_baseline_m,
            grid=(32, 24),
            masks=masks,
        )
    except ValueError as exc:
        raise CalibrationError(f"coarse projector centre (§4.2): {exc}") from exc
    report("coarse centre (§4.2)", 1, 1, coarse.rms_m)
    if opts.center_iterations > 0:
        dense = refine_center_dense(
            camera,
            shots,
            coarse.center_c,
            blur_levels_px=opts.blur_levels_px,
            max_iterations=opts.center_iterations,
            stride_px=opts.stride_px,
            window=opts.window,
            progress=progress,
        )
        center, dense_rms = dense.center_c, dense.rms
    else:
        center, dense_rms = coarse.center_c, float("nan")
    c2p = RigidTransform(np.eye(3), -center)
    projector = projector_for_coverage(camera, planes, c2p, scale=opts.pattern_scale)
    state = ProjectorState(center, np.eye(3), projector)
    history: tuple[dict, ...] = ()
    if opts.alternation_iterations > 0:
        rep = refine_projector(
            camera,
            shots,
            state,
            free=opts.free,
            blur_levels_px=(0.0,),
            max_outer=opts.alternation_iterations,
            window=opts.window,
            erode_px=opts.erode_px,
            progress=progress,
        )
        state, history = rep.state, rep.history
        converged = rep.converged
    else:
        converged = True
    pattern, seen = update_pattern(state, camera, shots, opts.window, return_seen=True)
    uncropped = (state.projector.width, state.projector.height)
    if opts.crop_pattern:
        projector, pattern = crop_to_seen(state.projector, pattern, seen)
        state = ProjectorState(state.center_c, state.rotation, projector)
    report("pattern (eq. 5)", 1, 1, float("nan"))
    cal = state.calibration(camera, pattern)
    costs = [shot_cost(cal, s, opts.window, opts.erode_px) for s in shots]
    quality = {
        "method": "Fuersattel et al. 2018 §4 (dense centre, eq. 1, eq. 2, eq. 5-6)",
        "images_used": len(shots),
        "image_names": [s.name for s in shots],
        "plane_distance_m": [plane_distance_at_center(camera, p) for p in planes],
        "cost_per_image": costs,
        "cost_mean": float(np.mean(costs)),
        "projector_center_m": np.asarray(state.center_c, dtype=np.float64).tolist(),
        "baseline_m": float(np.linalg.norm(state.center_c)),
        "pattern_coverage": pattern_coverage(camera, shots, cal),
        "pattern_size_uncropped": list(uncropped),
        "coarse_center_m": np.asarray(coarse.center_c).tolist(),
        "coarse_rays": coarse.n_rays,
        "dense_center_rms": dense_rms,
        "alternation": [{"cost": h["cost"], "center_m": h["center_c"]} for h in history],
        "converged": bool(converged),
        "gauge": "R, f set at initialisation (R = I, f from eq. 1) unless refined: "
        "only the projector centre and the pattern are identifiable",
        "options": {
            "pattern_scale": opts.pattern_scale,
            "free": list(opts.free),
            "alternation_iterations": opts.alternation_iterations,
            "blur_levels_px": list(opts.blur_levels_px),
            "crop_pattern": opts.crop_pattern,
        },
    }
    if depths_m is not None:
        if len(depths_m) != len(shots):
            raise CalibrationError(f"{len(shots)} shots but {len(depths_m)} depth images")
        walls = wall_quality(cal, shots, depths_m, progress=progress)
        quality["walls"] = walls
        measured = [w for w in walls if "fd_refined" in w]
        if measured:
            for key in ("fd_least_squares", "fd_refined"):
                for f in ("fd_mm", "fd_p99_mm"):
                    quality[f"{key}_mean_{f}"] = float(np.mean([w[key][f] for w in measured]))
    psf = estimate_psf(cal, shots, opts.window, opts.erode_px)
    quality["psf_sigma_px"] = psf
    quality["elapsed_s"] = time.monotonic() - t0
    return Calibration(
        cal.camera, cal.projector, cal.camera_to_projector, cal.pattern, quality=quality,
        psf_sigma_px=psf,
    )


PSF_SIGMAS_PX = tuple(np.round(np.arange(0.0, 1.55, 0.1), 2))
"""The Gaussian blurs (camera pixels) ``estimate_psf`` tries."""
PSF_MAX_SHOTS = 6


def estimate_psf(cal: Calibration, shots: Sequence[CalibrationShot], window: int = 11,
                 erode_px: int = 3, sigmas_px: Sequence[float] = PSF_SIGMAS_PX) -> float:
    """The camera blur the calibration's pattern does not hold: the Gaussian σ (camera
    pixels) by which the planes' virtual views (``core.render.render_virtual_view`` at the
    shots' planes) must be blurred in image space to match the shots' images best (the
    summed normalised squared difference of eq. 4 over the lit masks, eroded by the blur's
    reach; the grid's minimum refined by a parabola through its neighbours).

    The pattern of eq. 5 is made from the images, so it already holds the blur the camera
    adds on a surface at the calibration distances: the σ found here is what remains (about
    0 for a pattern reconstructed from sharp shots; the PSF itself for a pattern that came
    from elsewhere, such as a simulator's true one). The refiner's scene levels blur their
    virtual views by it (``Calibration.psf_sigma_px``). Uses up to ``PSF_MAX_SHOTS`` shots,
    spread over the sequence."""
    picked = list(shots)[:: max(1, len(shots) // PSF_MAX_SHOTS)][:PSF_MAX_SHOTS]
    sigmas = np.asarray(sigmas_px, dtype=np.float64)
    costs = np.zeros(len(sigmas))
    reach = int(np.ceil(3 * sigmas.max()))
    for shot in picked:
        virtual, valid = render_virtual_view(cal, shot.plane)
        lit = valid if shot.mask is None else valid & (np.asarray(shot.mask) != 0)
        m = erode_mask(lit, erode_px + reach)
        if np.count_nonzero(m) < 1000:
            continue
        image = np.asarray(shot.image, dtype=np.float32)
        obs = normalize_local_mean(image, window, m)[m]
        v0 = np.where(valid, virtual, 0.0).astype(np.float32)
        for i, s in enumerate(sigmas):
            vb = cv2.GaussianBlur(v0, (0, 0), s) if s > 0 else v0
            r = obs - normalize_local_mean(vb, window, m)[m]
            costs[i] += float(r @ r) / len(r)
    if not np.any(costs):
        return 0.0
    k = int(np.argmin(costs))
    if 0 < k < len(sigmas) - 1:  # the parabola's vertex through the minimum and its neighbours
        c0, c1, c2 = costs[k - 1:k + 2]
        denom = c0 - 2 * c1 + c2
        if denom > 0:
            step = sigmas[k + 1] - sigmas[k]
            return float(np.clip(sigmas[k] + 0.5 * step * (c0 - c2) / denom,
                                 sigmas[k - 1], sigmas[k + 1]))
    return float(sigmas[k])


def _fd_dict(points: np.ndarray, plane: Plane) -> dict:
    """The second seed's FD (extremes) and its robust 99th-percentile variant, in millimetres."""
    fd = flatness_deviation(points, plane)
    robust = flatness_deviation(points, plane, percentile=99.0)
    return {
        "fd_mm": 1e3 * fd.fd_m,
        "e_pos_mm": 1e3 * fd.e_pos_m,
        "e_neg_mm": 1e3 * fd.e_neg_m,
        "fd_p99_mm": 1e3 * robust.fd_m,
        "rms_mm": 1e3 * fd.rms_m,
        "n_points": fd.n_points,
    }


def wall_quality(
    calibration: Calibration,
    shots: Sequence[CalibrationShot],
    depths_m: Sequence[np.ndarray | None],
    erode_px: int = 5,
    progress: Progress | None = None,
) -> list[dict]:
    """Flatness deviation and plane errors of each calibration wall, measured with ``calibration``.

    For every shot with a depth image ``(H, W)`` (metres, NaN = invalid): the
    depth points inside the shot's mask (eroded by ``erode_px``), their
    least-squares plane, and that plane refined against the IR image with the
    new calibration (``core.refine``). Reports the second seed's flatness
    deviation (``FD = |e⁺max| + |e⁻max|``, with both parts, and the robust
    99th-percentile variant — extremes are dominated by a few stray depth
    pixels) of the points against the least-squares plane and against the
    refined plane, and both
    planes' errors against the shot's known plane. Shots without depth give
    ``{"name": ..., "depth": false}``.
    """
    cam = calibration.camera
    rays = cam.ray_image()
    out: list[dict] = []
    for i, (s, depth) in enumerate(zip(shots, depths_m, strict=True)):
        if depth is None:
            out.append({"name": s.name, "depth": False})
            continue
        m = np.ones(cam.shape, bool) if s.mask is None else np.asarray(s.mask, bool)
        m = erode_mask(m, erode_px)
        d = np.asarray(depth, dtype=np.float64)
        ok = m & np.isfinite(d) & (d > 0)
        pts = (rays * np.where(ok, d, 0.0)[..., None])[ok]
        if len(pts) < 100:
            out.append({"name": s.name, "depth": True, "error": "fewer than 100 depth points"})
            continue
        ls = Plane.fit(pts)
        res = refine(s.image, calibration, ls, mask=m)
        e_ls, e_ref = plane_errors(ls, s.plane), plane_errors(res.refined, s.plane)
        out.append(
            {
                "name": s.name,
                "depth": True,
                "fd_least_squares": _fd_dict(pts, ls),
                "fd_refined": _fd_dict(pts, res.refined),
                "least_squares_error": {
                    "angle_deg": e_ls.angle_deg,
                    "distance_mm": 1e3 * e_ls.distance_m,
                },
                "refined_error": {
                    "angle_deg": e_ref.angle_deg,
                    "distance_mm": 1e3 * e_ref.distance_m,
                },
                "refined_plane": res.refined.to_json(),
                "cost_final": res.cost_final,
            }
        )
        if progress is not None:
            progress("flatness of the walls", i + 1, len(shots), res.cost_final)
    return out
