"""Local-mean normalisation (eq. 4), its Jacobian, erosion and the masked cost (eq. 9)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from core.cost import (
    cost_mask,
    erode_mask,
    masked_cost,
    normalize_local_mean,
    normalize_local_mean_jacobian,
    normalize_local_mean_labels,
    normalize_local_mean_labels_jacobian,
)


def _brute_force(img: np.ndarray, mask: np.ndarray, window: int) -> np.ndarray:
    h, w = img.shape
    r = window // 2
    out = np.zeros((h, w))
    for y in range(h):
        for x in range(w):
            if not mask[y, x]:
                continue
            ys, xs = slice(max(0, y - r), y + r + 1), slice(max(0, x - r), x + r + 1)
            m = mask[ys, xs]
            out[y, x] = img[y, x] / img[ys, xs][m].mean()
    return out


@settings(max_examples=30, deadline=None)
@given(
    arrays(np.float32, (9, 13), elements=st.floats(0.125, 10.0, width=32)),
    arrays(np.bool_, (9, 13)),
    st.sampled_from([1, 3, 5, 11]),
)
def test_masked_local_mean_equals_brute_force(img, mask, window):
    got = normalize_local_mean(img, window, mask)
    np.testing.assert_allclose(got, _brute_force(img, mask, window), rtol=2e-5, atol=1e-6)


def test_normalisation_removes_scale_and_constant_images_become_one():
    rng = np.random.default_rng(0)
    img = rng.random((40, 50)).astype(np.float32) + 0.1
    np.testing.assert_allclose(normalize_local_mean(3.5 * img), normalize_local_mean(img),
                               rtol=1e-5)
    np.testing.assert_allclose(normalize_local_mean(np.full((20, 30), 7.0)), 1.0, rtol=1e-6)
    assert normalize_local_mean(img).dtype == np.float32


def test_masked_out_and_dark_pixels_are_zero():
    img = np.ones((20, 20), np.float32)
    img[:, :10] = 0.0
    mask = np.ones((20, 20), bool)
    mask[0, 15] = False
    out = normalize_local_mean(img, 5, mask)
    assert out[0, 15] == 0
    assert np.all(out[:, :8] == 0)  # whole neighbourhood dark
    assert out[10, 15] == pytest.approx(1.0)


def test_jacobian_of_the_normalisation_matches_finite_differences():
    rng = np.random.default_rng(1)
    base = rng.random((30, 40)) + 0.2
    dirs = rng.standard_normal((2, 30, 40))
    mask = rng.random((30, 40)) > 0.2

    def img(theta):
        return (base + theta[0] * dirs[0] + theta[1] * dirs[1]).astype(np.float32)

    theta = np.array([0.01, -0.02])
    out, jac = normalize_local_mean_jacobian(img(theta), dirs, 11, mask)
    np.testing.assert_allclose(out, normalize_local_mean(img(theta), 11, mask), rtol=1e-6)
    h = 1e-3
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        fd = (normalize_local_mean(img(theta + e), 11, mask).astype(np.float64)
              - normalize_local_mean(img(theta - e), 11, mask)) / (2 * h)
        np.testing.assert_allclose(jac[k], fd, atol=2e-3 * np.abs(fd).max())


def test_erosion_by_a_disc_and_at_the_image_border():
    m = np.zeros((21, 21), bool)
    m[5:16, 5:16] = True
    np.testing.assert_array_equal(erode_mask(m, 0), m)
    e = erode_mask(m, 2)
    assert e.sum() == 7 * 7 and e[7:14, 7:14].all()
    full = np.ones((10, 10), bool)
    e = erode_mask(full, 1)
    assert not e[0].any() and not e[:, -1].any() and e[1:-1, 1:-1].all()
    with pytest.raises(ValueError, match="erosion radius"):
        erode_mask(m, -1)


def test_cost_mask_combines_mask_valid_and_erosion():
    valid = np.ones((12, 12), bool)
    mask = np.zeros((12, 12), np.uint8)
    mask[2:10, 2:10] = 255
    got = cost_mask(valid, mask, erode_px=1)
    assert got.sum() == 6 * 6
    assert cost_mask(valid, None, erode_px=0).all()
    with pytest.raises(ValueError, match="mask shape"):
        cost_mask(valid, np.ones((3, 3)), 1)


def test_masked_cost_is_the_mean_squared_difference_over_the_mask():
    a = np.array([[1.0, 2.0], [3.0, 4.0]], np.float32)
    b = np.array([[1.0, 0.0], [0.0, 0.0]], np.float32)
    mask = np.array([[1, 1], [0, 0]])
    assert masked_cost(a, b, mask) == pytest.approx((0 + 4) / 2)
    with pytest.raises(ValueError, match="selects no pixel"):
        masked_cost(a, b, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="shapes differ"):
        masked_cost(a, b[:1], mask)


def test_bad_arguments_name_the_problem():
    img = np.ones((5, 5), np.float32)
    with pytest.raises(ValueError, match="odd"):
        normalize_local_mean(img, 4)
    with pytest.raises(ValueError, match="2-D"):
        normalize_local_mean(np.ones((2, 2, 2)))
    with pytest.raises(ValueError, match="mask shape"):
        normalize_local_mean(img, 3, np.ones((4, 4)))
    with pytest.raises(ValueError, match=r"\(P, H, W\)"):
        normalize_local_mean_jacobian(img, np.ones((5, 5, 2)), 3)


@settings(max_examples=25, deadline=None)
@given(
    arrays(np.float32, (9, 13), elements=st.floats(0.125, 10.0, width=32)),
    arrays(np.int8, (9, 13), elements=st.integers(0, 3)),
    st.sampled_from([1, 3, 5]),
)
def test_label_normalisation_is_the_brute_force_mean_within_each_region(img, labels, window):
    out = normalize_local_mean_labels(img, labels, window)
    expected = np.zeros(img.shape)
    for k in (1, 2, 3):
        region = labels == k
        expected[region] = _brute_force(img, region, window)[region]
    np.testing.assert_allclose(out, expected, rtol=2e-5, atol=1e-6)
    assert np.all(out[labels == 0] == 0)


def test_label_normalisation_jacobian_matches_finite_differences():
    rng = np.random.default_rng(4)
    img = (rng.random((30, 40)) + 0.2).astype(np.float32)
    jac = rng.standard_normal((2, 30, 40)).astype(np.float32)
    labels = np.zeros((30, 40), dtype=np.int8)
    labels[3:20, 2:28] = 1
    labels[12:28, 18:38] = 4
    out, jout = normalize_local_mean_labels_jacobian(img, jac, labels, 7)
    np.testing.assert_allclose(out, normalize_local_mean_labels(img, labels, 7), atol=1e-6)
    h = 1e-3
    for k in range(2):
        plus = normalize_local_mean_labels(img + h * jac[k], labels, 7)
        minus = normalize_local_mean_labels(img - h * jac[k], labels, 7)
        np.testing.assert_allclose(jout[k], (plus - minus) / (2 * h), atol=2e-3)
    assert np.all(jout[:, labels == 0] == 0)


def test_label_normalisation_rejects_bad_labels():
    img = np.ones((4, 5), dtype=np.float32)
    with pytest.raises(ValueError, match="labels shape"):
        normalize_local_mean_labels(img, np.ones((5, 4), dtype=np.int8))
    with pytest.raises(ValueError, match="labels shape"):
        normalize_local_mean_labels_jacobian(img, np.ones((1, 4, 5)), np.ones((5, 4)))
    with pytest.raises(ValueError, match=">= 0"):
        normalize_local_mean_labels(img, -np.ones((4, 5), dtype=np.int8))
