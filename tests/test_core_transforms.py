"""core.transforms: Rodrigues against OpenCV, rotvec round trips (near 0 and π), rigid maps."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.transforms import RigidTransform, is_rotation, matrix_to_rotvec, rotvec_to_matrix

SETTINGS = settings(max_examples=60, deadline=None)
UNIT = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
    lambda v: np.linalg.norm(v) > 1e-3
)


def rotvec(axis, angle) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    return a / np.linalg.norm(a) * angle


@SETTINGS
@given(UNIT, st.floats(0.0, np.pi - 1e-3))
def test_rotvec_round_trip(axis, angle):
    w = rotvec(axis, angle)
    r = rotvec_to_matrix(w)
    assert is_rotation(r, tol=1e-12)
    np.testing.assert_allclose(matrix_to_rotvec(r), w, atol=1e-9)


@SETTINGS
@given(UNIT, st.floats(0.0, np.pi))
def test_rodrigues_matches_opencv(axis, angle):
    w = rotvec(axis, angle)
    ref, _ = cv2.Rodrigues(w.reshape(3, 1))
    np.testing.assert_allclose(rotvec_to_matrix(w), ref, atol=1e-12)


@SETTINGS
@given(UNIT, st.floats(0.0, 1e-4))
def test_rotation_near_pi(axis, eps):
    """Within 1e-4 of π the axis is read from R + I; the rotation must be the same."""
    w = rotvec(axis, np.pi - eps)
    r = rotvec_to_matrix(w)
    back = matrix_to_rotvec(r)
    assert np.linalg.norm(back) == pytest.approx(np.pi - eps, abs=1e-9)
    np.testing.assert_allclose(rotvec_to_matrix(back), r, atol=1e-9)
    if eps > 1e-6:  # away from π itself the sign of the axis is determined
        np.testing.assert_allclose(back, w, atol=1e-6)


@SETTINGS
@given(UNIT, st.floats(1e-4, 1e-2))
def test_rotvec_just_below_pi_stays_accurate(axis, eps):
    """θ from arccos alone, divided by sin θ, loses ~1e-7 here; atan2 keeps ~1e-12."""
    w = rotvec(axis, np.pi - eps)
    np.testing.assert_allclose(matrix_to_rotvec(rotvec_to_matrix(w)), w, atol=1e-10)


@pytest.mark.parametrize("scale", [0.0, 1e-12, 1e-9, 3e-9])
def test_tiny_rotations_are_smooth(scale):
    w = np.array([1.0, -2.0, 0.5]) * scale
    r = rotvec_to_matrix(w)
    ref, _ = cv2.Rodrigues(w.reshape(3, 1))
    np.testing.assert_allclose(r, ref, atol=1e-15)
    np.testing.assert_allclose(matrix_to_rotvec(r), w, atol=1e-18)


def test_half_turns_about_the_axes():
    for i in range(3):
        w = np.zeros(3)
        w[i] = np.pi
        r = rotvec_to_matrix(w)
        np.testing.assert_allclose(np.abs(matrix_to_rotvec(r)), np.abs(w), atol=1e-12)


def test_is_rotation():
    assert is_rotation(np.eye(3))
    assert not is_rotation(np.diag([1.0, 1.0, -1.0]))  # a reflection
    assert not is_rotation(np.eye(3) * 1.01)
    assert not is_rotation(np.eye(2))
    bad = np.eye(3)
    bad[0, 0] = np.nan
    assert not is_rotation(bad)


@SETTINGS
@given(UNIT, st.floats(0, 3.0), UNIT, UNIT, st.floats(0, 3.0), UNIT)
def test_rigid_transform_algebra(ax1, an1, t1, ax2, an2, t2):
    a = RigidTransform.from_rotvec(rotvec(ax1, an1), np.array(t1))
    b = RigidTransform.from_rotvec(rotvec(ax2, an2), np.array(t2))
    pts = np.random.default_rng(0).normal(size=(7, 3))
    # inverse undoes apply; compose is "first, then self"
    np.testing.assert_allclose(a.inverse().apply(a.apply(pts)), pts, atol=1e-12)
    np.testing.assert_allclose(b.compose(a).apply(pts), b.apply(a.apply(pts)), atol=1e-12)
    # directions ignore the translation; distances are preserved
    np.testing.assert_allclose(a.apply_direction(pts), a.apply(pts) - a.translation_m, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(a.apply_direction(pts), axis=1),
                               np.linalg.norm(pts, axis=1))
    # the origin of frame b, seen from a, maps to b's origin
    np.testing.assert_allclose(a.apply(a.center_in_a), 0.0, atol=1e-12)
    np.testing.assert_allclose(RigidTransform.from_rotvec(a.rotvec, a.translation_m).rotation,
                               a.rotation, atol=1e-9)


def test_rigid_transform_by_hand_and_dict():
    t = RigidTransform(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
                       [0.075, 0.0, 0.0])
    np.testing.assert_allclose(t.apply([1.0, 0.0, 2.0]), [0.075, 1.0, 2.0])
    np.testing.assert_allclose(t.center_in_a, [0.0, 0.075, 0.0])
    np.testing.assert_allclose(t.rotvec, [0.0, 0.0, np.pi / 2])
    assert t.to_dict() == {"rotation": [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
                           "translation_m": [0.075, 0.0, 0.0]}
    ident = RigidTransform()
    np.testing.assert_array_equal(ident.apply(np.ones((2, 2, 3))), np.ones((2, 2, 3)))
    with pytest.raises(ValueError):
        t.rotation[0, 0] = 2.0  # frozen arrays
    with pytest.raises(ValueError):
        t.translation_m[0] = 2.0


@pytest.mark.parametrize(("rotation", "translation", "pattern"), [
    (np.eye(2), np.zeros(3), "rotation must be 3x3"),
    (np.eye(3), np.zeros(2), "translation must have 3 elements, got 2"),
    (np.diag([1.0, -1.0, 1.0]), np.zeros(3), "not orthonormal with determinant"),
    (np.eye(3), [0.0, np.inf, 0.0], "translation must be finite"),
])
def test_rigid_transform_errors(rotation, translation, pattern):
    with pytest.raises(ValueError, match=pattern):
        RigidTransform(rotation, translation)
