"""Uncertainty of a refinement: the parameters' covariance and σ of named quantities.

A refinement minimises ``Σ r²`` with ``r = I' − V'(θ)`` over the cost's pixels. Near its
minimum ``θ̂ − θ ≈ (JᵀJ)⁻¹ Jᵀ ε`` (Gauss–Newton, ``J = ∂V'/∂θ``, ``ε`` the residual's
noise), so

    Cov(θ̂) = (JᵀJ)⁻¹ (Jᵀ Σ J) (JᵀJ)⁻¹,      Σ = Cov(ε) over the pixels.

With independent pixels ``Σ = s² 1`` and this is the textbook ``s² (JᵀJ)⁻¹``. Ours are not
independent: the levels blur both images (the coarse levels resample them too), a scene
level blurs its view by the camera's PSF, and the 11 × 11 local-mean normalisation mixes
every pixel with its window. Here ``Σ`` is taken as stationary over the cost mask and its
autocovariance ``C(δ)`` is measured on the residual image itself, up to a lag of
``LAG_PX`` level pixels each way (a heteroscedasticity-and-autocorrelation-consistent
estimate, as Newey and West, Econometrica 55 (1987) 703, in two dimensions)::

    Jᵀ Σ J ≈ Σ_δ k(δ) C(δ) Σ_x J(x) J(x + δ)ᵀ

with a flat-top lag window ``k`` (1 up to ``L/2``, then linear to 0 at ``L + 1``, per axis;
the sum's negative eigenvalues clipped): Bartlett's triangle, which keeps the sum positive
by itself, weighs the lags where the correlation is — 1–3 px — by 0.6–0.8 and was 35 % low
on blurred white noise (``tests/test_uncertainty.py``).

(``sandwich_covariance``). The ratio of its variances to the independent-pixel ones is the
number of pixels per independent pixel the correlations amount to
(``Uncertainty.pixels_per_independent``; 1 for white residuals, ≈ 4πσ² for white noise
blurred by a Gaussian of σ px when the Jacobian is smooth on that scale) — measured per
refinement, not a constant. What the residual cannot show is a *bias* of the model (a
calibration's error moves the minimum the same way in every frame): ``benchmarks/
uncertainty.py`` reports coverage about the truth and about the mean of many draws apart.

Named quantities (``named_sigma``), from the covariance in the step parameters of
``core.render.primitive_step`` (plane ``p = n d``; sphere ``(c, r)``; cuboid ``(size,
rotation vector on the left, centre)``):

- plane ``{"normal_deg", "distance_m"}``: ``normal_deg`` the σ of the normal's tilt along
  its worst direction (the larger principal σ of the normal's two tangent components);
- sphere ``{"center_m": [3], "radius_m"}``;
- cuboid ``{"size_m": [l, w, h], "center_m": [3]}``.

``combine`` merges independent estimates of one primitive by their covariances (several
frames of one box).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from core.primitives import Cuboid, Plane, Sphere
from core.transforms import matrix_to_rotvec, rotvec_to_matrix

__all__ = [
    "LAG_PX",
    "MODEL_FLOOR",
    "NOISE_FACTOR",
    "Uncertainty",
    "combine",
    "gauss_newton_covariance",
    "match_axes",
    "mean_image",
    "model_floor",
    "named_sigma",
    "plane_tilt_axes",
    "residual_autocovariance",
    "sandwich_covariance",
    "total_sigma",
]

LAG_PX = 8
"""The largest lag (level pixels, each axis) of the residual's autocovariance that the
sandwich sums: the 11 × 11 normalisation reaches 5 px, the blurs 1–3 px more."""

NOISE_FACTOR = {"plane": 0.42, "sphere": 0.40, "faces": 0.35, "scene": 1.21, "cuboid": 1.21}
"""Per kind of level the covariance came from (``plane``: a plane's levels; ``sphere``: a
sphere's; ``faces``: a standing box's face level, which gives its height; ``scene``: a
standing box's scene level, which gives its footprint; ``cuboid``: a free cuboid's last
level), the factor on the sandwich's σ that makes it the spread of the estimates over
noise draws: measured by ``benchmarks/uncertainty.py --calibrate`` as the RMS of
(estimate − mean of the draws) / σ over the calibration set (another seed than the
validation set the default run prints; seed 1, 25 poses × 8 draws per primitive). A
factor above 1 is what the sandwich misses — the linearisation at silhouettes and edges
(spheres, a box's footprint on its scene level) and a stopping rule that ends a level
before its minimum; below 1, that the residual it measured is partly the model's misfit,
which does not vary from draw to draw (white walls; a box's faces). A free cuboid (no floor)
was not measured: it takes the scene level's factor. Spheres, faces and scene re-measured
on 22 Dec after the anti-aliased scene levels (were 2.06, 0.60, 5.22: the staircase cost
had inflated the spread of a box's footprint and a sphere's centre over noise draws)."""

MODEL_FLOOR = {"plane": {"normal_deg": 0.0186, "distance_m": 6.7e-5},
               "sphere": {"center_m": 1.75e-4, "radius_m": 1.15e-4},
               "cuboid": {"size_lw_m": 5.0e-4, "size_h_m": 4.2e-4, "center_m": 2.5e-4}}
"""The model's floor, per metre of the primitive's distance from the camera (``normal_deg``
in degrees, not scaled): the σ of the errors no number of frames averages away — the
refiner's bias against the simulator's independent forward model (optics, supersampling,
the pattern's rendering) with the unit's true calibration. Measured by ``benchmarks/
uncertainty.py --calibrate`` as the value that brings the shares of the calibration set's
errors about the truth within ±1σ and ±2σ nearest 68 % and 95 % (with ``NOISE_FACTOR``
applied; the errors have heavier tails than a Gaussian, so both cannot hold at once). A
self-made calibration adds its own error on top (``benchmarks/uncertainty.py --frames``
shows how much)."""


COMBINE_RCOND = 1e-4
"""``combine`` leaves out the directions whose summed information is below this share of the
largest (what no estimate determines)."""


@dataclass(frozen=True)
class Uncertainty:
    """A refinement's uncertainty.

    ``covariance`` ``(P, P)``: the noise's, in the step parameters of
    ``core.render.primitive_step`` of the result's kind (P = 3, 4, 9; ``NOISE_FACTOR``
    applied) — what averaging frames reduces; ``noise`` its named σ (``named_sigma``);
    ``model`` the named floor (``model_floor``), which frames do not reduce; ``sigma`` the
    total ``√(noise² + model²)`` per quantity; ``pixels_per_independent`` the
    correlations' factor on the variances (median over the parameters of the sandwich's
    variance over the independent-pixel one); ``n_pixels`` the cost's pixels."""

    covariance: np.ndarray
    noise: dict
    model: dict
    pixels_per_independent: float
    n_pixels: int

    @property
    def sigma(self) -> dict:
        return total_sigma(self.noise, self.model)


def model_floor(primitive) -> dict:
    """The named ``MODEL_FLOOR`` of ``primitive`` (scaled by its distance from the camera)."""
    if isinstance(primitive, Plane):
        f = MODEL_FLOOR["plane"]
        return {"normal_deg": f["normal_deg"], "distance_m": f["distance_m"] * primitive.distance_m}
    z = float(np.linalg.norm(primitive.center_m))
    if isinstance(primitive, Sphere):
        f = MODEL_FLOOR["sphere"]
        return {"center_m": [f["center_m"] * z] * 3, "radius_m": f["radius_m"] * z}
    f = MODEL_FLOOR["cuboid"]
    return {"size_m": [f["size_lw_m"] * z] * 2 + [f["size_h_m"] * z],
            "center_m": [f["center_m"] * z] * 3}


def total_sigma(noise: dict, model: dict) -> dict:
    """``√(noise² + model²)`` per named quantity (lists element-wise)."""
    out = {}
    for key, v in noise.items():
        m = model.get(key, 0.0)
        out[key] = (np.hypot(np.asarray(v, dtype=np.float64), m).tolist() if isinstance(v, list)
                    else float(np.hypot(v, m)))
    return out


def residual_autocovariance(residual: np.ndarray, mask: np.ndarray, lag_px: int = LAG_PX
                            ) -> np.ndarray:
    """``(2L+1, 2L+1)`` float64: ``C(δ) = Σ_x r(x) r(x+δ) / #pairs`` over the pixels of
    ``mask`` (bool ``(h, w)``; ``residual`` ``(h, w)`` is read there only), ``δ`` from
    ``−L`` to ``L`` per axis (the centre is ``C(0)``, the residual's variance)."""
    r = np.where(mask, residual, 0.0).astype(np.float64)
    m = mask.astype(np.float64)
    h, w = r.shape
    L = int(lag_px)
    shape = (cv2.getOptimalDFTSize(h + L), cv2.getOptimalDFTSize(w + L))

    def auto(a: np.ndarray) -> np.ndarray:
        f = np.fft.rfft2(a, shape)
        ac = np.fft.irfft2(f * np.conj(f), shape)
        # lags −L … L on both axes (circular: the padding keeps them exact)
        idx_y = np.arange(-L, L + 1) % shape[0]
        idx_x = np.arange(-L, L + 1) % shape[1]
        return ac[np.ix_(idx_y, idx_x)]

    pairs = np.rint(auto(m))
    return np.where(pairs > 0.5, auto(r) / np.maximum(pairs, 1.0), 0.0)


def _flat_top(lag_px: int) -> np.ndarray:
    """The lag window: 1 up to half of ``lag_px``, then falling linearly to 0 past it."""
    a = np.abs(np.arange(-lag_px, lag_px + 1))
    half = lag_px / 2.0
    t = np.clip((lag_px + 1.0 - a) / (lag_px + 1.0 - half), 0.0, 1.0)
    return np.outer(t, t)


def _inverse(a: np.ndarray, rcond: float = 1e-10) -> np.ndarray:
    """The (pseudo-)inverse of a symmetric positive semi-definite matrix: directions whose
    eigenvalue is below ``rcond`` of the largest are left out (a box on its floor has a
    rank-6 covariance in its 9 step parameters)."""
    vals, vecs = np.linalg.eigh(0.5 * (a + a.T))
    top = float(np.max(vals)) if vals.size else 0.0
    keep = vals > max(top, 0.0) * rcond
    inv = (vecs[:, keep] / vals[keep]) @ vecs[:, keep].T
    return 0.5 * (inv + inv.T)


def gauss_newton_covariance(jac: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """``s² (JᵀJ)⁻¹`` with ``s² = Σ r² / (n − P)`` (independent pixels): ``jac`` ``(P, N)``,
    ``residual`` ``(N,)``, both over the ``n`` pixels of the cost (zero elsewhere)."""
    jac = np.asarray(jac, dtype=np.float64)
    r = np.asarray(residual, dtype=np.float64).reshape(-1)
    n = int(np.count_nonzero(r))
    p = len(jac)
    s2 = float(r @ r) / max(n - p, 1)
    return s2 * _inverse(jac @ jac.T)


def sandwich_covariance(jac: np.ndarray, residual: np.ndarray, shape: tuple[int, int],
                        lag_px: int = LAG_PX) -> tuple[np.ndarray, float]:
    """``(Cov(θ̂) (P, P), pixels per independent pixel)``: the module's sandwich.

    ``jac`` ``(P, h·w)`` the Jacobian of the normalised virtual view in the parameters and
    ``residual`` ``(h·w,)`` the residual, both over a crop image of ``shape`` ``(h, w)``
    and zero outside the cost's pixels (which are told by a non-zero residual). The
    sandwich carries the small-sample factor ``n / (n − P)``."""
    h, w = shape
    jac = np.asarray(jac, dtype=np.float32).reshape(-1, h, w)
    r = np.asarray(residual, dtype=np.float32).reshape(h, w)
    mask = r != 0
    n = int(np.count_nonzero(mask))
    p = len(jac)
    if n <= p:
        raise ValueError(f"{n} pixels cannot give the covariance of {p} parameters")
    kernel = (_flat_top(lag_px) * residual_autocovariance(r, mask, lag_px)).astype(np.float32)
    filtered = np.stack([cv2.filter2D(jac[k], -1, kernel, borderType=cv2.BORDER_CONSTANT)
                         for k in range(p)])
    jf = jac.reshape(p, -1)
    meat = np.einsum("ij,kj->ik", jf, filtered.reshape(p, -1)).astype(np.float64)
    # a flat-top window does not guarantee a positive semi-definite sum: clip at 0
    vals, vecs = np.linalg.eigh(0.5 * (meat + meat.T))
    meat = (vecs * np.maximum(vals, 0.0)) @ vecs.T
    bread = _inverse(np.einsum("ij,kj->ik", jf, jf).astype(np.float64))
    cov = bread @ meat @ bread * (n / (n - p))
    cov = 0.5 * (cov + cov.T)
    plain = gauss_newton_covariance(jf, r.reshape(-1))
    ratio = np.diag(cov) / np.maximum(np.diag(plain), 1e-300)
    return cov, float(np.median(ratio))


# -- named quantities --------------------------------------------------------------------


def plane_tilt_axes(plane: Plane, covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(σ (2,) radians, axes (2, 3))``: the principal σ of the normal's tilt (largest
    first) and the unit tangent directions they are along (a normal ``n`` tilted by ``t``
    along axis ``a`` is ``n + t a``), from the covariance ``(3, 3)`` of ``p = n d``."""
    n, d = plane.normal, plane.distance_m
    jn = (np.eye(3) - np.outer(n, n)) / d
    cn = jn @ covariance[:3, :3] @ jn.T
    vals, vecs = np.linalg.eigh(0.5 * (cn + cn.T))
    order = np.argsort(vals)[::-1][:2]  # the third is along n (zero)
    return np.sqrt(np.maximum(vals[order], 0.0)), vecs[:, order].T


def match_axes(box: Cuboid, reference: Cuboid) -> np.ndarray:
    """``(3,)`` int: for each axis of ``box`` the axis of ``reference`` along it (the same
    box with its axes relabelled, e.g. by ``core.feedback.canonical_box``)."""
    cos = np.abs(box.rotation.T @ reference.rotation)  # [i, j]: box axis i · reference j
    out = np.full(3, -1)
    for _ in range(3):
        i, j = np.unravel_index(np.argmax(cos), cos.shape)
        out[i] = j
        cos[i, :] = -1.0
        cos[:, j] = -1.0
    return out


def named_sigma(primitive, covariance: np.ndarray, reference: Cuboid | None = None) -> dict:
    """The named σ of ``primitive`` from the covariance of its step parameters (module
    docstring). For a cuboid whose covariance was taken at ``reference`` (the same box with
    other axis labels), the sizes' σ follow ``primitive``'s axes."""
    cov = np.asarray(covariance, dtype=np.float64)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    if isinstance(primitive, Plane):
        sig, _ = plane_tilt_axes(primitive, cov)
        return {"normal_deg": float(np.rad2deg(sig[0])),
                "distance_m": float(np.sqrt(max(primitive.normal @ cov[:3, :3]
                                                @ primitive.normal, 0.0)))}
    if isinstance(primitive, Sphere):
        return {"center_m": sd[:3].tolist(), "radius_m": float(sd[3])}
    if isinstance(primitive, Cuboid):
        size = sd[0:3]
        if reference is not None:
            size = size[match_axes(primitive, reference)]
        return {"size_m": size.tolist(), "center_m": sd[6:9].tolist()}
    raise TypeError(f"no σ for a {type(primitive).__name__}")


# -- several estimates of one primitive ---------------------------------------------------


def _offset(primitive, reference):
    """The step-parameter vector from ``reference`` to ``primitive`` (cuboids: the same axis
    labels assumed)."""
    if isinstance(primitive, Cuboid):
        rot = matrix_to_rotvec(primitive.rotation @ reference.rotation.T)
        return np.concatenate([primitive.size_m - reference.size_m, rot,
                               primitive.center_m - reference.center_m])
    return primitive.to_params() - reference.to_params()


def _moved(reference, delta: np.ndarray):
    if isinstance(reference, Cuboid):
        return Cuboid(reference.center_m + delta[6:9],
                      rotvec_to_matrix(delta[3:6]) @ reference.rotation,
                      reference.size_m + delta[0:3])
    return type(reference).from_params(reference.to_params() + delta)


def mean_image(images) -> np.ndarray:
    """The mean (float32) of several IR images of one static scene, accumulated in float64:
    refining it is the joint refinement against all of them (the least-squares cost over N
    frames is N times that of their mean, to the normalisation's first order). One image is
    returned as it is. Raises ``ValueError`` when the images differ in shape."""
    images = list(images)
    if len(images) == 1:
        return images[0]
    acc = np.zeros(np.shape(images[0]), dtype=np.float64)
    for k, img in enumerate(images):
        if np.shape(img) != acc.shape:
            raise ValueError(f"image {k} is {np.shape(img)}, the first {acc.shape}")
        acc += img
    return (acc / len(images)).astype(np.float32)


def combine(primitives: list, covariances: list[np.ndarray]) -> tuple[object, np.ndarray]:
    """``(primitive, covariance)``: independent estimates of one primitive merged by their
    covariances (``Σ = (Σ Σ_k⁻¹)⁻¹``, ``θ = Σ Σ_k⁻¹ θ_k`` in the step parameters about the
    first). Cuboids must carry the same axis labels (``match_axes`` tells them); their sizes
    and centre are merged and the rotation is the first's (a box on its floor has no
    rotation but its yaw, and each frame's floor tilts its null space a little differently:
    merged in 9 parameters those slivers amplified the differences into nonsense)."""
    if not primitives or len(primitives) != len(covariances):
        raise ValueError("combine needs one covariance per estimate, and at least one")
    ref = primitives[0]
    p = len(np.asarray(covariances[0]))
    sel = np.r_[0:3, 6:9] if isinstance(ref, Cuboid) else np.arange(p)
    info = np.zeros((len(sel), len(sel)))
    vec = np.zeros(len(sel))
    for prim, cov in zip(primitives, covariances, strict=True):
        if type(prim) is not type(ref):
            raise ValueError("combine takes estimates of one kind of primitive")
        w = _inverse(np.asarray(cov, dtype=np.float64)[np.ix_(sel, sel)], COMBINE_RCOND)
        info += w
        vec += w @ _offset(prim, ref)[sel]
    # directions no estimate determines (a standing box's height against its centre's
    # height) are left where the first estimate has them
    merged = _inverse(info, COMBINE_RCOND)
    delta = np.zeros(p)
    delta[sel] = merged @ vec
    cov = np.zeros((p, p))
    cov[np.ix_(sel, sel)] = merged
    return _moved(ref, delta), cov
