"""Dot patterns and the depth engine on synthetic inputs with known answers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import scipy.io

import drivers.sim.pattern as pattern_mod
from drivers.sim.depth_engine import DepthEngine
from drivers.sim.pattern import binary_pattern, dot_pattern
from drivers.sim.presets import PRESETS


def test_kinect_pattern_is_the_real_one():
    p = PRESETS["kinect"]
    b = binary_pattern(p)
    assert b.shape == (495, 633)
    assert int(b.sum()) == 34749  # the dot count of the KinectSimulator data (data/README)
    assert (p.pattern_size[0], p.pattern_size[1]) == (633, 495)


def test_procedural_pattern_is_kinect_like():
    p = PRESETS["astra"]
    b = binary_pattern(p)
    tw, th = p.pattern_tile_px
    assert b.shape == (3 * th, 3 * tw)
    assert abs(b.mean() - 0.111) < 0.01  # the Kinect's dot density
    tile = b[:th, :tw]
    for ty in range(3):
        for tx in range(3):
            np.testing.assert_array_equal(b[ty * th:(ty + 1) * th, tx * tw:(tx + 1) * tw], tile)
    # no two dots 4-adjacent
    assert not np.any(tile[:, 1:] & tile[:, :-1]) and not np.any(tile[1:] & tile[:-1])


@pytest.mark.parametrize("name", ["astra", "kinect"])
def test_rendered_pattern(name):
    p = PRESETS[name]
    dp = dot_pattern(p, p.projector_f_nominal)
    s = dp.oversample
    assert dp.fine.shape == (dp.height * s, dp.width * s)
    # native = pixel-area average of the fine image
    block = dp.fine.reshape(dp.height, s, dp.width, s).mean(axis=(1, 3))
    np.testing.assert_allclose(dp.native, block, rtol=1e-5, atol=1e-6)
    # the registration dots (one near each tile centre) are the brightest spots
    # (the brightest spot within 40 px of the centre lies within 3 px of it)
    w, h = dp.width, dp.height
    tw, th = w // 3, h // 3
    for ty in range(3):
        for tx in range(3):
            cy, cx = ty * th + th // 2, tx * tw + tw // 2
            win = dp.native[cy - 40:cy + 41, cx - 40:cx + 41]
            py, px = np.unravel_index(np.argmax(win), win.shape)
            assert abs(py - 40) <= 3 and abs(px - 40) <= 3
    # vignetting: the corners are dimmer than the centre
    mid = dp.native[h // 3:2 * h // 3, w // 3:2 * w // 3].mean()
    corner = dp.native[:h // 6, :w // 6].mean()
    assert corner < 0.85 * mid


def test_bad_pattern_inputs(tmp_path, monkeypatch):
    bad = tmp_path / "bad.mat"
    scipy.io.savemat(str(bad), {"dotPattern": np.zeros((10, 10), np.uint8)})
    monkeypatch.setattr(pattern_mod, "KINECT_PATTERN_PATH", bad)
    with pytest.raises(ValueError, match=r"dotPattern is \(10, 10\)"):
        binary_pattern(PRESETS["kinect"])
    import dataclasses
    with pytest.raises(ValueError, match="unknown pattern kind"):
        binary_pattern(dataclasses.replace(PRESETS["astra"], pattern="hexagons"))


def _dots(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = (rng.random((h, w)) < 0.11).astype(np.float32) * 400
    return cv2.GaussianBlur(img, (5, 5), 0.8) + 5


def test_block_matching_recovers_a_known_disparity():
    h, w = 60, 200
    ref = _dots(h, w + 40, 1)
    fb, z0 = 42.0, 1.0
    engine = DepthEngine(ref[:, 20:20 + w], fb_px_m=fb, z0_m=z0, range_m=(0.6, 3.0),
                         speckle_px=0)
    for shift in (-7.0, 3.0, 5.5):
        # live(u) = ref(u + shift): shift the reference by a sub-pixel amount (bilinear)
        mapx = (np.arange(w, dtype=np.float32) + 20 + shift)[None].repeat(h, 0)
        mapy = np.arange(h, dtype=np.float32)[:, None].repeat(w, 1)
        live = cv2.remap(ref, mapx, mapy, cv2.INTER_LINEAR)
        res = engine.compute(live)
        inner = res.disparity_px[10:-10, 30:-30]
        assert np.isfinite(inner).mean() > 0.95
        # 1/8 px steps; the parabola is biased by under 1/4 px on these blurred dots
        assert np.allclose(np.nanmedian(inner), shift, atol=0.25)
        np.testing.assert_allclose(np.unique(inner[np.isfinite(inner)]) * 8 % 1, 0, atol=1e-4)
        z = 1.0 / (1.0 / z0 + shift / fb)
        np.testing.assert_allclose(np.nanmedian(res.depth_m[10:-10, 30:-30]), z, rtol=0.01)


def test_block_matching_invalid_without_texture_and_out_of_range():
    h, w = 40, 120
    ref = _dots(h, w, 2)
    engine = DepthEngine(ref, fb_px_m=42.0, z0_m=1.0, range_m=(0.8, 2.0))
    flat = engine.compute(np.full((h, w), 50, np.float32))
    assert np.isnan(flat.depth_m).all()
    other = engine.compute(_dots(h, w, 3))  # an unrelated pattern: nothing matches well
    assert np.isfinite(other.depth_m).mean() < 0.05
    np.testing.assert_allclose(engine.depth_from_disparity(np.array([0.0, 42.0])), [1.0, 0.5])


def test_depth_engine_argument_errors():
    ref = np.zeros((20, 20), np.float32)
    with pytest.raises(ValueError, match="2-D"):
        DepthEngine(np.zeros(5), fb_px_m=40, z0_m=1, range_m=(0.5, 2))
    with pytest.raises(ValueError, match="odd"):
        DepthEngine(ref, fb_px_m=40, z0_m=1, range_m=(0.5, 2), window_px=8)
    with pytest.raises(ValueError, match="range_m"):
        DepthEngine(ref, fb_px_m=40, z0_m=1, range_m=(2, 0.5))
    with pytest.raises(ValueError, match="window_sigma_px"):
        DepthEngine(ref, fb_px_m=40, z0_m=1, range_m=(0.5, 2), window_sigma_px=0)
    engine = DepthEngine(ref, fb_px_m=40, z0_m=1, range_m=(0.5, 2))
    with pytest.raises(ValueError, match="reference is"):
        engine.compute(np.zeros((10, 10)))


def test_depth_post_filter_drops_jumps_and_speckles_keeps_slopes():
    engine = DepthEngine(np.zeros((40, 60), np.float32), fb_px_m=42.0, z0_m=1.0,
                         range_m=(0.5, 3.0))
    disp = np.zeros((40, 60), np.float32)
    disp[:, 30:] = 3.0  # a depth step (an object's edge)
    disp[5:8, 5:8] = 6.0  # a 9-pixel speckle
    ramp = np.tile(np.arange(60, dtype=np.float32) * 0.1, (10, 1))  # a slanted floor
    disp[28:38] = ramp
    out = engine._filter(disp)
    assert np.isnan(out[15, 29]) and np.isnan(out[15, 30])  # both sides of the jump
    assert np.isfinite(out[15, 27]) and np.isfinite(out[15, 32])
    assert np.isnan(out[5:8, 5:8]).all()
    assert np.isfinite(out[30:36, 2:58]).all()
    speckles_only = DepthEngine(np.zeros((40, 60), np.float32), fb_px_m=42.0, z0_m=1.0,
                                range_m=(0.5, 3.0), edge_jump_px=None)._filter(disp)
    assert np.isnan(speckles_only[5:8, 5:8]).all()
    assert np.isfinite(speckles_only[15, 29]) and np.isfinite(speckles_only[15, 30])
    keep = DepthEngine(np.zeros((40, 60), np.float32), fb_px_m=42.0, z0_m=1.0,
                       range_m=(0.5, 3.0), edge_jump_px=None, speckle_px=0)._filter(disp)
    np.testing.assert_array_equal(keep, disp)
