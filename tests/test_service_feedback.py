"""core.feedback: plane figures, shot coverage advice, canonical boxes, floor change."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.feedback import canonical_box, floor_change, plane_figures, shot_coverage
from core.primitives import Cuboid, Plane
from core.transforms import rotvec_to_matrix


def test_plane_figures_analytic():
    d, t = plane_figures(Plane([0, 0, 1], 1.2))
    assert d == pytest.approx(1.2) and t == pytest.approx(0.0)
    # tilted 30° about x, through (0, 0, 1.5)
    a = np.deg2rad(30)
    n = np.array([0, np.sin(a), np.cos(a)])
    d, t = plane_figures(Plane(n, float(n @ [0, 0, 1.5])))
    assert d == pytest.approx(1.5) and t == pytest.approx(a)
    d, t = plane_figures(Plane([1, 0, 0], 1.0))
    assert d == float("inf") and t == pytest.approx(np.pi / 2)


def test_coverage_advice_sequence():
    deg = np.deg2rad
    c = shot_coverage([], [])
    assert not c.ready and "first shot" in c.advice and c.n_shots == 0
    c = shot_coverage([0.7], [0.0])
    assert c.bin_counts == (1, 0, 0, 0) and "0.90–1.20 m" in c.advice
    c = shot_coverage([0.7, 1.0, 1.3, 1.7], [0.0] * 4)
    assert "tilt the board" in c.advice and not c.ready
    c = shot_coverage([0.7, 1.0, 1.3, 1.7], [deg(20), deg(25), 0, 0])
    assert "1 more shot" in c.advice and not c.ready
    c = shot_coverage([0.7, 1.0, 1.3, 1.7, 2.5], [deg(20), deg(25), 0, 0, 0])
    assert c.ready and "solve now" in c.advice and c.n_outside == 1
    j = c.to_json()
    assert [b["shots"] for b in j["bins"]] == [1, 1, 1, 1] and j["ready"] is True
    with pytest.raises(ValueError, match="differ in length"):
        shot_coverage([1.0], [])
    with pytest.raises(ValueError, match="range_m"):
        shot_coverage([1.0], [0.0], range_m=(2.0, 1.0))
    with pytest.raises(ValueError, match="n_bins"):
        shot_coverage([1.0], [0.0], n_bins=0)


@settings(max_examples=40, deadline=None)
@given(st.floats(0.05, 1.0), st.floats(0.05, 1.0), st.floats(0.05, 0.5),
       st.lists(st.floats(-3, 3), min_size=3, max_size=3))
def test_canonical_box_keeps_the_box(l, w, h, rv):
    box = Cuboid([0.1, -0.2, 1.5], rotvec_to_matrix(np.array(rv)), [l, w, h])
    c = canonical_box(box)
    assert c.size_m[0] >= c.size_m[1] and c.size_m[2] == pytest.approx(h)
    np.testing.assert_allclose(c.rotation[:, 2], box.rotation[:, 2], atol=1e-12)
    a = np.sort(np.round(box.corners(), 9), axis=0)
    b = np.sort(np.round(c.corners(), 9), axis=0)
    np.testing.assert_allclose(a, b, atol=1e-8)


def test_floor_change():
    tared = Plane([0, -0.6, 0.8], 1.0)
    assert floor_change(tared, tared) == pytest.approx((0.0, 0.0))
    a = np.deg2rad(2)
    r = rotvec_to_matrix(np.array([a, 0, 0]))
    moved = Plane(r @ tared.normal, 1.05)
    angle, dist = floor_change(tared, moved)
    assert angle == pytest.approx(a)
    assert dist == pytest.approx(1.05 / moved.normal[2] - 1.0 / 0.8)


def test_plane_depth_disagreement_analytic():
    from core.camera import CameraModel
    from core.feedback import plane_depth_disagreement

    cam = CameraModel(64, 48, 60.0, 60.0, 31.5, 23.5)
    plane = Plane([0, 0, 1], 1.0)
    px = np.array([[10.0, 10.0], [30.0, 20.0], [50.2, 40.4]])
    depth = np.full((48, 64), 1.0)
    assert plane_depth_disagreement(plane, depth, cam, px) == pytest.approx(0.0)
    assert plane_depth_disagreement(plane, depth + 0.05, cam, px) == pytest.approx(0.05)
    tilted = Plane([0, np.sin(0.3), np.cos(0.3)], np.cos(0.3))  # through (0, 0, 1)
    rays = cam.unproject(np.rint(px))
    z = (tilted.distance_m / (rays @ tilted.normal)) * rays[:, 2]
    assert plane_depth_disagreement(tilted, depth, cam, px, 0.5) == pytest.approx(
        np.median(np.abs(1.0 - z)))
    assert np.isnan(plane_depth_disagreement(plane, np.full((48, 64), np.nan), cam, px))
    assert np.isnan(plane_depth_disagreement(plane, depth, cam, np.array([[100.0, 5.0]])))
