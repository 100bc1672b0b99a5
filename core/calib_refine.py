"""Refinement of the projector and the dot pattern (paper §4.5, eq. 5–6).

The cost of one calibration shot ``j`` (a dot image ``I_j`` of a known plane
``θ_j``) is the refiner's: the mean squared difference of the locally
normalised observed and virtual images over the plane's eroded valid mask
(``core.cost``), the virtual image rendered by ``core.render``. Eq. 6 sums
it over the shots. This module alternates

1. a Levenberg–Marquardt step on the projector parameters with the pattern
   ``S`` fixed (analytic Jacobian: ``core.render.projector_jacobian``
   carried through the normalisation by
   ``core.cost.normalize_local_mean_jacobian``), and
2. the pattern update of eq. 5: ``S`` = the pixel-wise median of the
   per-shot back-projections (``core.calib_init.reconstruct_pattern``),

coarse to fine (both images and pattern blurred at the first levels), until
the projector centre and the cost stop changing.

Parameters and the gauge. The projector is ``x_p = R (x_c − c)`` with centre
``c`` (camera frame), rotation ``R`` and focal length ``f``; its principal
point stays at the pattern centre. A rotation about the centre, or a change
of ``f``, is absorbed by relabelling (resampling) the pattern, so only ``c``
is identifiable from the images — together with the pattern itself. The
default ``free=("center",)`` fixes the gauge (``R`` and ``f`` stay as the
initialisation set them: ``R = I``, the projector's axis parallel to the
camera's, and ``f`` from eq. 1); ``free=("center", "rotation", "focal")``
refines all seven as the paper does, with the pattern of the previous
iteration pinning ``R`` and ``f``. The step parameters are ``(δω, δc,
δ log f)`` with ``R' = exp([δω]×) R``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from core.calib_init import median_pattern, reconstruct_pattern
from core.camera import CameraModel
from core.cost import cost_mask, normalize_local_mean, normalize_local_mean_jacobian
from core.primitives import Plane
from core.render import camera_rays, projector_jacobian, trace_rays
from core.sensor import Calibration, Projector
from core.transforms import RigidTransform, rotvec_to_matrix

__all__ = [
    "FREE_PARAMETERS",
    "CalibrationError",
    "CalibrationShot",
    "CenterReport",
    "ProjectorState",
    "RefineReport",
    "pair_residuals",
    "projector_step_jacobian",
    "refine_center_dense",
    "refine_projector",
    "shot_cost",
    "shot_pairs",
    "shot_residuals",
    "update_pattern",
]

FREE_PARAMETERS = ("center", "rotation", "focal")


class CalibrationError(ValueError):
    """The calibration cannot run on these shots (the message says what to change)."""


_CENTRAL_DIFF = np.array([[-0.5, 0.0, 0.5]], dtype=np.float32)
_COLUMNS = {"rotation": slice(0, 3), "center": slice(3, 6), "focal": slice(6, 7)}


@dataclass(frozen=True)
class CalibrationShot:
    """One calibration image: the emitter-on IR ``image`` ``(H, W)`` of the known ``plane``.

    ``mask`` ``(H, W)`` bool marks the pixels that show the plane (None = all).
    """

    image: np.ndarray
    plane: Plane
    mask: np.ndarray | None = None
    name: str = ""

    def __post_init__(self) -> None:
        img = np.asarray(self.image)
        if img.ndim != 2:
            raise ValueError(f"calibration shot {self.name!r}: image must be 2-D, got {img.shape}")
        if self.mask is not None and np.asarray(self.mask).shape != img.shape:
            raise ValueError(
                f"calibration shot {self.name!r}: mask shape {np.asarray(self.mask).shape} "
                f"differs from the image's {img.shape}"
            )


@dataclass(frozen=True)
class ProjectorState:
    """Projector pose and pinhole: centre ``center_c`` (camera frame, m) and ``rotation`` R."""

    center_c: np.ndarray
    rotation: np.ndarray
    projector: Projector

    @property
    def camera_to_projector(self) -> RigidTransform:
        r = np.asarray(self.rotation, dtype=np.float64)
        return RigidTransform(r, -r @ np.asarray(self.center_c, dtype=np.float64))

    def calibration(self, camera: CameraModel, pattern: np.ndarray) -> Calibration:
        return Calibration(camera, self.projector, self.camera_to_projector, pattern)

    def stepped(self, delta: np.ndarray) -> ProjectorState:
        """The state moved by step parameters ``delta = (δω(3), δc(3), δ log f)``."""
        delta = np.asarray(delta, dtype=np.float64).reshape(7)
        p = self.projector
        proj = Projector(p.width, p.height, p.f * float(np.exp(delta[6])), p.cx, p.cy)
        rot = rotvec_to_matrix(delta[0:3]) @ np.asarray(self.rotation, dtype=np.float64)
        return ProjectorState(np.asarray(self.center_c) + delta[3:6], rot, proj)


def projector_step_jacobian(calibration: Calibration, trace) -> np.ndarray:
    """``dV/d(δω, δc, δ log f)`` ``(7, N)`` of a trace (``core.render.Trace``), the centre held
    fixed under ``δω`` (0 where invalid).

    From the renderer's ``dV/d(δω, T, f)`` (translation held fixed): ``T = −R c``
    gives ``dV/dc = −Rᵀ (dV/dT)`` and, rotating about the centre,
    ``dV/dδω|_c = dV/dδω|_T + [T]× (dV/dT)``; ``dV/dlog f = f dV/df``.
    """
    j = np.asarray(projector_jacobian(calibration, trace))
    rot = calibration.camera_to_projector.rotation
    t = calibration.camera_to_projector.translation_m
    skew_t = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    out = np.empty_like(j)
    out[0:3] = j[0:3] + skew_t @ j[3:6]
    out[3:6] = -rot.T @ j[3:6]
    out[6] = j[6] * calibration.projector.f
    return out


def _blur(img: np.ndarray, sigma_px: float) -> np.ndarray:
    img = np.asarray(img, dtype=np.float32)
    if sigma_px <= 0:
        return img
    return cv2.GaussianBlur(img, (0, 0), float(sigma_px))


def shot_residuals(
    calibration: Calibration,
    shot: CalibrationShot,
    pattern: np.ndarray | None = None,
    image: np.ndarray | None = None,
    window: int = 11,
    erode_px: int = 3,
    jacobian: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Residuals ``I' − V'`` ``(n,)`` over the shot's cost mask, optionally ``d/d(step)`` (n, 7).

    ``pattern`` and ``image`` override the calibration's pattern and the
    shot's image (blurred copies at coarse levels). Raises ``ValueError``
    when the mask selects no pixel (the plane is not where the shot says).
    """
    cam = calibration.camera
    img = np.asarray(shot.image if image is None else image, dtype=np.float32)
    if img.shape != cam.shape:
        raise ValueError(
            f"calibration shot {shot.name!r}: image is {img.shape[1]}x{img.shape[0]} "
            f"but the camera is {cam.width}x{cam.height}"
        )
    rays = camera_rays(cam).reshape(-1, 3)
    tr = trace_rays(calibration, shot.plane, rays, pattern)
    valid = tr.valid.reshape(cam.shape)
    m = valid if shot.mask is None else valid & np.asarray(shot.mask, bool)
    cm = cost_mask(valid, shot.mask, erode_px)
    if not cm.any():
        raise CalibrationError(
            f"calibration shot {shot.name!r}: no pixel of the plane is both seen and lit"
        )
    v = tr.value.astype(np.float32).reshape(cam.shape)
    obs = normalize_local_mean(img, window, m)
    if not jacobian:
        virt = normalize_local_mean(v, window, m)
        return (obs[cm] - virt[cm]).astype(np.float64), None
    jv = projector_step_jacobian(calibration, tr).astype(np.float32)
    jv = np.ascontiguousarray(jv).reshape(7, *cam.shape)  # (P, H, W) as core.cost wants
    virt, jn = normalize_local_mean_jacobian(v, jv, window, m)
    return (obs[cm] - virt[cm]).astype(np.float64), -jn[:, cm].T.astype(np.float64)


def shot_cost(
    calibration: Calibration, shot: CalibrationShot, window: int = 11, erode_px: int = 3
) -> float:
    """Eq. 4 for one shot: the mean squared normalised difference over its cost mask."""
    r, _ = shot_residuals(calibration, shot, window=window, erode_px=erode_px)
    return float(r @ r / len(r))


def update_pattern(
    state: ProjectorState,
    camera: CameraModel,
    shots: Sequence[CalibrationShot],
    window: int = 11,
    return_seen: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Eq. 5: the median of the shots' back-projections into the projector (float32 pattern).

    With ``return_seen``, also the bool map ``(H, W)`` of the pattern pixels
    at least one shot saw (on its mask, i.e. lit).
    """
    recs = [
        reconstruct_pattern(
            s.image, camera, s.plane, state.projector, state.camera_to_projector, s.mask, window
        )
        for s in shots
    ]
    pattern = median_pattern(recs)
    if not return_seen:
        return pattern
    seen = np.zeros(pattern.shape, bool)
    for r in recs:
        seen |= np.isfinite(r)
    return pattern, seen


@dataclass(frozen=True)
class RefineReport:
    """Outcome of ``refine_projector``: final state and pattern, per-shot costs and the history.

    ``history``: one dict per outer iteration (level blur, total cost, centre).
    """

    state: ProjectorState
    pattern: np.ndarray
    cost_per_shot: tuple[float, ...]
    history: tuple[dict, ...] = field(default_factory=tuple)
    converged: bool = False


def _total(state, camera, shots, pattern, images, window, erode_px, jacobian, free_idx):
    cal = state.calibration(camera, pattern)
    jtj = np.zeros((len(free_idx), len(free_idx)))
    jtr = np.zeros(len(free_idx))
    total = 0.0
    per = []
    for shot, img in zip(shots, images, strict=True):
        r, j = shot_residuals(cal, shot, pattern, img, window, erode_px, jacobian)
        n = len(r)
        c = float(r @ r / n)
        per.append(c)
        total += c
        if jacobian:
            jf = j[:, free_idx]
            jtj += jf.T @ jf / n
            jtr += jf.T @ r / n
    return total, per, jtj, jtr


def refine_projector(
    camera: CameraModel,
    shots: Sequence[CalibrationShot],
    initial: ProjectorState,
    free: Sequence[str] = ("center",),
    blur_levels_px: Sequence[float] = (2.0, 1.0, 0.0),
    max_outer: int = 8,
    inner_steps: int = 2,
    center_tol_m: float = 2e-5,
    cost_tol: float = 1e-4,
    window: int = 11,
    erode_px: int = 3,
    progress: Callable[[str, int, int, float], None] | None = None,
) -> RefineReport:
    """Alternate projector LM steps and eq. 5 pattern updates (eq. 6), coarse to fine.

    At each blur level (Gaussian sigma in pixels, applied to images and
    pattern alike) up to ``max_outer`` iterations run ``inner_steps`` LM steps
    with the pattern fixed, then rebuild the pattern; a level ends when the
    centre moves less than ``center_tol_m`` and the total cost changes by
    less than ``cost_tol`` (relative). ``progress(stage, i, n, cost)`` is
    called after every iteration.
    """
    free = tuple(free)
    unknown = [f for f in free if f not in FREE_PARAMETERS]
    if unknown or not free:
        raise ValueError(
            f"free parameters must be a non-empty subset of {FREE_PARAMETERS}, got {free}"
        )
    if len(shots) < 2:
        raise ValueError(f"the refinement needs at least 2 calibration shots, got {len(shots)}")
    free_idx = np.concatenate([np.arange(7)[_COLUMNS[f]] for f in free])
    state = initial
    pattern = update_pattern(state, camera, shots, window)
    history: list[dict] = []
    converged = False
    for level, sigma in enumerate(blur_levels_px):
        images = [_blur(s.image, sigma) for s in shots]
        lam = 1e-3
        prev_total = None
        for it in range(max_outer):
            pat = _blur(pattern, sigma)
            start_c = np.asarray(state.center_c, dtype=np.float64).copy()
            total, _, jtj, jtr = _total(
                state, camera, shots, pat, images, window, erode_px, True, free_idx
            )
            for _ in range(inner_steps):
                accepted = False
                for _try in range(6):
                    a = jtj + lam * np.diag(np.maximum(np.diag(jtj), 1e-12))
                    step = np.zeros(7)
                    step[free_idx] = -np.linalg.solve(a, jtr)
                    trial = state.stepped(step)
                    try:
                        t_total, _, t_jtj, t_jtr = _total(
                            trial, camera, shots, pat, images, window, erode_px, True, free_idx
                        )
                    except ValueError:
                        t_total = np.inf
                    if t_total < total:
                        state, total, jtj, jtr = trial, t_total, t_jtj, t_jtr
                        lam = max(lam / 3.0, 1e-7)
                        accepted = True
                        break
                    lam *= 4.0
                if not accepted:
                    break
            pattern = update_pattern(state, camera, shots, window)
            moved = float(np.linalg.norm(np.asarray(state.center_c) - start_c))
            history.append(
                {
                    "level": level,
                    "blur_px": float(sigma),
                    "iteration": it,
                    "cost": total,
                    "center_c": np.asarray(state.center_c).tolist(),
                    "moved_m": moved,
                }
            )
            if progress is not None:
                progress(f"refine (blur {sigma:g} px)", it + 1, max_outer, total)
            done = moved < center_tol_m and (
                prev_total is not None and abs(prev_total - total) <= cost_tol * abs(total)
            )
            prev_total = total
            if done:
                converged = level == len(blur_levels_px) - 1
                break
    cal = state.calibration(camera, pattern)
    per = tuple(shot_cost(cal, s, window, erode_px) for s in shots)
    return RefineReport(state, pattern, per, tuple(history), converged)


# -- the projector centre from the shots alone (dense §4.2) -------------------------------


def shot_pairs(distances_m: Sequence[float]) -> list[tuple[int, int]]:
    """Pairs of shot indices for the dense centre fit: far apart in distance, every shot used.

    Shots sorted by distance; each is paired with the one ``⌈M/2⌉`` and the one
    ``⌈M/4⌉`` places further on (when they exist, without repeats).
    """
    order = [int(i) for i in np.argsort(np.asarray(distances_m, dtype=np.float64))]
    m = len(order)
    pairs: list[tuple[int, int]] = []
    for step in sorted({max(1, (m + 1) // 2), max(1, (m + 3) // 4)}, reverse=True):
        for i in range(m - step):
            pair = (order[i], order[i + step])
            if pair not in pairs:
                pairs.append(pair)
    return pairs


def pair_residuals(
    camera: CameraModel,
    center_c: np.ndarray,
    points_j: np.ndarray,
    image_j: np.ndarray,
    plane_k: Plane,
    image_k: np.ndarray,
    grad_k: tuple[np.ndarray, np.ndarray],
    valid_k: np.ndarray,
    jacobian: bool = True,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Photometric residuals between two shots linked through the projector centre.

    A pixel of shot ``j`` sees the plane point ``X_j`` (``points_j`` ``(N, 3)``,
    camera frame); the projector ray from ``c`` through it meets plane ``k`` at
    ``X_k = c + s (X_j − c)``, ``s = (d_k − n_k·c) / (n_k·(X_j − c))``; the
    camera sees that point at ``w = Π_c(X_k)``. The same dot lights both, so
    ``r = I_j − I_k(w)`` (locally normalised images) vanishes at the true
    centre, whatever the pattern, the projector's rotation or focal length.

    ``image_j`` ``(N,)`` the values of shot ``j`` at those pixels; ``image_k``
    ``(H, W)`` with its gradients ``grad_k = (d/du, d/dv)`` and validity
    ``valid_k`` (float32, 1 = usable). Returns ``(r (n,), dr/dc (n, 3) or None,
    used (N,) bool)``. Jacobian: ``dX_k/dc = (1 − s)(I − D n_kᵀ / (n_k·D))``
    with ``D = X_j − c``, through the camera projection's derivative.
    """
    c = np.asarray(center_c, dtype=np.float64)
    n = plane_k.normal
    dvec = points_j - c
    nd = dvec @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (plane_k.distance_m - n @ c) / nd
    x_k = c + dvec * s[:, None]
    uv = camera.project(x_k)
    u, v = uv[:, 0], uv[:, 1]
    h, w = camera.shape
    ok = np.isfinite(u) & np.isfinite(v) & (u >= 1) & (u <= w - 2) & (v >= 1) & (v <= h - 2)
    ok &= np.isfinite(s) & (s > 0)
    # cv2.remap wants float32 maps shaped like an image, each side < 32767: rows of 1024
    n_pts = len(u)
    rows = max(1, -(-n_pts // 1024))
    mu = np.full(rows * 1024, -10, np.float32)
    mv = np.full(rows * 1024, -10, np.float32)
    mu[:n_pts] = np.where(ok, u, -10)
    mv[:n_pts] = np.where(ok, v, -10)
    mu, mv = mu.reshape(rows, 1024), mv.reshape(rows, 1024)

    def sample(img):
        out = cv2.remap(
            img, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
        return out.reshape(-1)[:n_pts].astype(np.float64)

    ok &= sample(valid_k) > 0.999
    r = np.asarray(image_j, dtype=np.float64) - sample(image_k)
    if not jacobian:
        return r[ok], None, ok
    gu, gv = sample(grad_k[0])[ok], sample(grad_k[1])[ok]
    # d(u, v)/dX of the camera projection: analytic for a pinhole, central differences
    # through a distortion model
    xk = x_k[ok]
    duv = np.zeros((len(xk), 2, 3))
    if camera.distortion.is_identity:
        iz = 1.0 / xk[:, 2]
        duv[:, 0, 0] = camera.fx * iz
        duv[:, 0, 2] = -camera.fx * xk[:, 0] * iz * iz
        duv[:, 1, 1] = camera.fy * iz
        duv[:, 1, 2] = -camera.fy * xk[:, 1] * iz * iz
    else:
        eps = 1e-6 * np.maximum(np.abs(xk[:, 2]), 1e-3)
        for a in range(3):
            dx = np.zeros(3)
            dx[a] = 1.0
            duv[:, :, a] = (
                camera.project(xk + dx * eps[:, None]) - camera.project(xk - dx * eps[:, None])
            ) / (2 * eps[:, None])
    dk = dvec[ok]
    one_s = 1.0 - s[ok]
    # dX_k/dc = (1 - s) (I - D n^T / (n.D))
    dxdc = one_s[:, None, None] * (
        np.eye(3)[None] - dk[:, :, None] * n[None, None, :] / nd[ok][:, None, None]
    )
    g = np.stack([gu, gv], axis=-1)  # (n, 2)
    jac = -np.einsum("ni,nij,njk->nk", g, duv, dxdc)
    return r[ok], jac, ok


@dataclass(frozen=True)
class CenterReport:
    """Outcome of ``refine_center_dense``: the centre, the final RMS residual, the iterations."""

    center_c: np.ndarray
    rms: float
    iterations: int
    history: tuple[dict, ...] = field(default_factory=tuple)


def refine_center_dense(
    camera: CameraModel,
    shots: Sequence[CalibrationShot],
    center_c: np.ndarray,
    blur_levels_px: Sequence[float] = (2.0, 1.0, 0.0),
    max_iterations: int = 10,
    stride_px: int = 2,
    tol_m: float = 1e-6,
    window: int = 11,
    progress: Callable[[str, int, int, float], None] | None = None,
) -> CenterReport:
    """The projector centre that makes all calibration shots agree with each other.

    Gauss–Newton (Levenberg–Marquardt damped) on ``pair_residuals`` summed
    over ``shot_pairs``, coarse to fine over Gaussian blur levels, every
    ``stride_px``-th pixel of the first shot of a pair. The pattern, the
    projector's rotation and its focal length do not enter: this is the
    dense form of the §4.2 ray intersection, and it fixes the one geometric
    quantity that the images determine.
    """
    if len(shots) < 2:
        raise ValueError(
            f"the projector centre needs at least 2 calibration shots, got {len(shots)}"
        )
    if stride_px < 1:
        raise ValueError(f"stride_px must be >= 1, got {stride_px}")
    c = np.asarray(center_c, dtype=np.float64).reshape(3).copy()
    h, w = camera.shape
    centre_px = np.array([camera.cx, camera.cy])
    rays = camera_rays(camera)
    grid = (slice(stride_px // 2, h, stride_px), slice(stride_px // 2, w, stride_px))
    sub_rays = rays[grid].reshape(-1, 3)
    points, dists, masks = [], [], []
    for sh in shots:
        t, _ = sh.plane.intersect(np.zeros(3), sub_rays)
        points.append(sub_rays * np.where(np.isfinite(t), t, np.nan)[:, None])
        tc, _ = sh.plane.intersect(np.zeros(3), camera.unproject(centre_px))
        dists.append(float(tc) if np.isfinite(tc) else np.inf)
        m = np.ones(camera.shape, bool) if sh.mask is None else np.asarray(sh.mask, bool)
        masks.append(m)
    pairs = shot_pairs(dists)
    history: list[dict] = []
    rms = np.nan
    it_total = 0
    for sigma in blur_levels_px:
        norm = []
        for sh, m in zip(shots, masks, strict=True):
            img = normalize_local_mean(_blur(sh.image, sigma), window, m)
            valid = (m & (img > 0)).astype(np.float32)
            # central differences: the derivative the bilinear lookup sees, on average
            gu = cv2.filter2D(img, cv2.CV_32F, _CENTRAL_DIFF, borderType=cv2.BORDER_REPLICATE)
            gv = cv2.filter2D(img, cv2.CV_32F, _CENTRAL_DIFF.T, borderType=cv2.BORDER_REPLICATE)
            # a gradient is only trusted where its whole 3x3 support is valid
            valid = cv2.erode(valid, np.ones((3, 3), np.uint8))
            norm.append((img, (gu, gv), valid))

        def evaluate(cc, jacobian, norm=norm):
            jtj, jtr, sse, count = np.zeros((3, 3)), np.zeros(3), 0.0, 0
            for j, k in pairs:
                img_j, _, valid_j = norm[j]
                sel = valid_j[grid].reshape(-1) > 0.999
                sel &= np.all(np.isfinite(points[j]), axis=1)
                vals = img_j[grid].reshape(-1)[sel]
                img_k, grad_k, valid_k = norm[k]
                r, jac, _ = pair_residuals(
                    camera,
                    cc,
                    points[j][sel],
                    vals,
                    shots[k].plane,
                    img_k,
                    grad_k,
                    valid_k,
                    jacobian,
                )
                if len(r) == 0:
                    continue
                sse += float(r @ r)
                count += len(r)
                if jacobian:
                    jtj += jac.T @ jac
                    jtr += jac.T @ r
            if count == 0:
                raise CalibrationError(
                    "no pixel of any calibration shot pair overlaps through the projector: "
                    "check the planes and the initial projector centre"
                )
            return sse / count, jtj / count, jtr / count

        cost, jtj, jtr = evaluate(c, True)
        rms = float(np.sqrt(cost))
        lam = 1e-4
        for it in range(max_iterations):
            it_total += 1
            step_ok = False
            for _try in range(8):
                a = jtj + lam * np.diag(np.maximum(np.diag(jtj), 1e-12))
                step = -np.linalg.solve(a, jtr)
                trial = c + step
                t_cost, t_jtj, t_jtr = evaluate(trial, True)
                if t_cost < cost:
                    c, cost, jtj, jtr = trial, t_cost, t_jtj, t_jtr
                    lam = max(lam / 3.0, 1e-8)
                    step_ok = True
                    break
                lam *= 5.0
            rms = float(np.sqrt(cost))
            history.append(
                {"blur_px": float(sigma), "iteration": it, "rms": rms, "center_c": c.tolist()}
            )
            if progress is not None:
                progress(f"projector centre (blur {sigma:g} px)", it + 1, max_iterations, rms)
            if not step_ok or float(np.linalg.norm(step)) < tol_m:
                break
    return CenterReport(c, rms, it_total, tuple(history))
