"""core.uncertainty: the sandwich against exact linear-Gaussian covariances, the named σ,
combining estimates; and the refiner's σ against the simulator's truth (a few draws)."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.primitives import Cuboid, Plane, Sphere
from core.transforms import rotvec_to_matrix
from core.uncertainty import (
    combine,
    gauss_newton_covariance,
    match_axes,
    named_sigma,
    plane_tilt_axes,
    residual_autocovariance,
    sandwich_covariance,
)

SHAPE = (120, 140)


def _linear_problem(blur_px: float, seed: int = 0):
    """A linear model ``y = J θ + ε`` over an image: three smooth-ish Jacobian images, noise
    ``ε = K w`` (white ``w`` of σ 1 blurred by a Gaussian ``K`` of ``blur_px``) inside a mask;
    returns ``(J (3, N), mask, exact covariance of the least-squares θ̂, noise draw fn)``."""
    rng = np.random.default_rng(seed)
    h, w = SHAPE
    yy, xx = np.mgrid[0:h, 0:w]
    mask = ((yy - h / 2) ** 2 / (0.45 * h) ** 2 + (xx - w / 2) ** 2 / (0.45 * w) ** 2) < 1
    jac = np.stack([np.sin(xx / 3.0) * np.cos(yy / 5.0), np.cos(xx / 7.0 + yy / 4.0),
                    (xx - w / 2) / w * np.sin(yy / 2.5)]).astype(np.float32)
    jac *= mask
    jf = jac.reshape(3, -1).astype(np.float64)

    def blur(img):
        if blur_px == 0:
            return img
        return cv2.GaussianBlur(img, (0, 0), blur_px, borderType=cv2.BORDER_CONSTANT)

    # exact: Cov θ̂ = A⁻¹ Jᵀ K Kᵀ J A⁻¹ (K symmetric: Kᵀ J is J blurred; white w of σ 1)
    kj = np.stack([blur(jac[k].astype(np.float64)) for k in range(3)]).reshape(3, -1)
    a_inv = np.linalg.inv(jf @ jf.T)
    exact = a_inv @ (kj @ kj.T) @ a_inv

    def draw():
        noise = blur(rng.normal(size=SHAPE)) * mask
        return noise.reshape(-1)

    return jf, mask, exact, draw


def _fit(jf, y):
    theta = np.linalg.solve(jf @ jf.T, jf @ y)
    return theta, y - jf.T @ theta


@pytest.mark.parametrize("blur_px", [0.0, 1.5])
def test_sandwich_matches_the_exact_linear_gaussian_covariance(blur_px):
    """White noise: the sandwich and s² (JᵀJ)⁻¹ both match the exact covariance; blurred
    (correlated) noise: the sandwich does, the independent-pixel formula underestimates."""
    jf, mask, exact, draw = _linear_problem(blur_px)
    ratios, plain_ratios, ppis = [], [], []
    for _ in range(8):
        _, res = _fit(jf, draw())
        res = np.where(mask.reshape(-1), res + 1e-12, 0.0)  # the mask told by r ≠ 0
        cov, ppi = sandwich_covariance(jf, res, SHAPE)
        ppis.append(ppi)
        ratios.append(np.diag(cov) / np.diag(exact))
        plain_ratios.append(np.diag(gauss_newton_covariance(jf, res)) / np.diag(exact))
    r, rp = np.mean(ratios, axis=0), np.mean(plain_ratios, axis=0)
    np.testing.assert_allclose(r, 1.0, atol=0.2)
    if blur_px == 0:
        np.testing.assert_allclose(rp, 1.0, atol=0.1)
        assert abs(np.mean(ppis) - 1.0) < 0.2
    else:
        assert np.all(rp < 0.6), rp  # correlated pixels: the textbook σ is far too small
        assert np.mean(ppis) > 1.6  # …by this many pixels per independent one


def test_sandwich_covers_monte_carlo_estimates():
    """Over draws of correlated noise, the least-squares estimates fall within ±2σ of the
    truth about 95 % of the time with the sandwich's σ."""
    jf, mask, _, draw = _linear_problem(1.5, seed=3)
    inside, n = 0, 0
    for _ in range(40):
        theta, res = _fit(jf, draw())
        res = np.where(mask.reshape(-1), res + 1e-12, 0.0)
        cov, _ = sandwich_covariance(jf, res, SHAPE)
        inside += int(np.sum(np.abs(theta) <= 2 * np.sqrt(np.diag(cov))))
        n += 3
    assert 0.85 <= inside / n <= 1.0


def test_residual_autocovariance_of_white_noise():
    rng = np.random.default_rng(1)
    r = rng.normal(0, 2.0, SHAPE)
    mask = np.ones(SHAPE, dtype=bool)
    c = residual_autocovariance(r, mask, 3)
    assert c.shape == (7, 7)
    assert abs(c[3, 3] - 4.0) < 0.3
    off = c.copy()
    off[3, 3] = 0
    assert np.max(np.abs(off)) < 0.25
    np.testing.assert_allclose(c, c[::-1, ::-1], atol=1e-9)  # C(δ) = C(−δ)


def test_sandwich_refuses_too_few_pixels():
    with pytest.raises(ValueError, match="pixels"):
        sandwich_covariance(np.ones((3, 4)), np.array([1.0, 0, 0, 2.0]), (2, 2))


def test_named_sigma_of_each_kind():
    plane = Plane([0, 0, 1], 1.0)
    cov = np.diag([1e-6, 4e-6, 9e-8])  # p = n d: tangent x, y; along n
    sig = named_sigma(plane, cov)
    assert sig["distance_m"] == pytest.approx(3e-4)
    assert sig["normal_deg"] == pytest.approx(np.rad2deg(2e-3))  # the worse tilt (y)
    s, axes = plane_tilt_axes(plane, cov)
    np.testing.assert_allclose(s, [2e-3, 1e-3])
    assert abs(axes[0] @ [0, 1, 0]) == pytest.approx(1.0)
    sphere = Sphere([0, 0, 1], 0.1)
    sig = named_sigma(sphere, np.diag([1e-6, 4e-6, 9e-6, 1.6e-5]))
    assert sig["center_m"] == pytest.approx([1e-3, 2e-3, 3e-3])
    assert sig["radius_m"] == pytest.approx(4e-3)
    box = Cuboid([0, 0, 1], np.eye(3), [0.3, 0.2, 0.1])
    cov9 = np.diag([1, 4, 9, 0, 0, 0, 16, 25, 36]) * 1e-6
    sig = named_sigma(box, cov9)
    assert sig["size_m"] == pytest.approx([1e-3, 2e-3, 3e-3])
    assert sig["center_m"] == pytest.approx([4e-3, 5e-3, 6e-3])
    # the same box with its first two axes swapped: the sizes' σ follow
    swapped = Cuboid([0, 0, 1], np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]]),
                     [0.2, 0.3, 0.1])
    np.testing.assert_array_equal(match_axes(swapped, box), [1, 0, 2])
    assert named_sigma(swapped, cov9, reference=box)["size_m"] == pytest.approx(
        [2e-3, 1e-3, 3e-3])


def test_combine_weights_by_the_inverse_covariances():
    a, b = Sphere([0, 0, 1.0], 0.1), Sphere([0, 0, 1.003], 0.102)
    ca, cb = np.diag([1, 1, 1, 1.0]) * 1e-6, np.diag([1, 1, 3, 1.0]) * 1e-6
    merged, cov = combine([a, b], [ca, cb])
    assert merged.center_m[2] == pytest.approx(1.0 + 0.003 * (1 / 3) / (1 + 1 / 3))
    assert merged.radius_m == pytest.approx(0.101)
    assert cov[3, 3] == pytest.approx(0.5e-6)
    box = Cuboid([0, 0, 1], rotvec_to_matrix([0, 0, 0.01]), [0.3, 0.2, 0.1])
    box2 = Cuboid([0, 0.002, 1], rotvec_to_matrix([0, 0, 0.03]), [0.302, 0.2, 0.1])
    merged, _ = combine([box, box2], [np.eye(9) * 1e-6] * 2)
    np.testing.assert_allclose(merged.size_m, [0.301, 0.2, 0.1])
    np.testing.assert_allclose(merged.center_m, [0, 0.001, 1], atol=1e-12)
    # a box on its floor: a rank-6 covariance in the 9 step parameters (the tilts held)
    m = np.zeros((9, 6))
    m[0:3, 0:3] = np.eye(3)
    m[5, 3] = 1.0
    m[6, 4] = m[7, 5] = 1.0
    m[8, 2] = 0.5
    low = m @ (np.eye(6) * 1e-6) @ m.T
    merged, cov = combine([box, box2], [low, low])
    np.testing.assert_allclose(merged.size_m, [0.301, 0.2, 0.1])
    assert np.all(np.isfinite(cov)) and cov[0, 0] == pytest.approx(0.5e-6)
    with pytest.raises(ValueError, match="one kind"):
        combine([a, box], [ca, np.eye(9)])
    with pytest.raises(ValueError, match="one covariance per estimate"):
        combine([a], [])


def test_refined_sigma_covers_the_truth_on_simulated_draws():
    """The refiner's σ on a few noise draws of the ideal simulator (benchmarks/uncertainty.py
    in small): most errors lie within ±2σ and not all within ±0.3σ (σ neither far too small
    nor far too large)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from benchmarks.uncertainty import coverage_rows

    for kind in ("plane", "sphere", "box"):
        table = coverage_rows(kind, poses=2, draws=2, seed=5, log=lambda m: None)
        z = np.concatenate([(e / s).ravel() for e, s, _, _ in table.values()])
        z = z[np.isfinite(z)]
        assert z.size >= 6, kind
        assert np.mean(np.abs(z) <= 2) >= 0.7, (kind, np.round(z, 2))
        assert np.mean(np.abs(z) <= 0.3) < 0.9, (kind, np.round(z, 2))
