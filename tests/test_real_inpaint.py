"""Depth hole filling: every method fills, keeps valid pixels, and colorization follows the guide."""

from __future__ import annotations

import numpy as np
import pytest

from generators.real.inpaint import INPAINT_METHODS, fill_colorization, inpaint_depth

H, W = 48, 64


def _ramp() -> np.ndarray:
    rows, cols = np.mgrid[0:H, 0:W]
    return (0.8 + 0.002 * cols + 0.001 * rows).astype(np.float32)


def _holes(rng: np.random.Generator) -> np.ndarray:
    holes = rng.random((H, W)) < 0.05
    holes[10:20, 20:35] = True
    return holes


@pytest.mark.parametrize("method", [m for m in INPAINT_METHODS if m != "none"])
def test_methods_fill_holes_and_keep_valid_depth(method):
    rng = np.random.default_rng(0)
    truth = _ramp()
    holes = _holes(rng)
    depth = np.where(holes, 0.0, truth).astype(np.float32)
    rgb = np.full((H, W, 3), 128, np.uint8)
    out = inpaint_depth(depth, rgb, method)
    assert out.depth.dtype == np.float32 and out.method == method
    assert (out.depth > 0).all()
    assert out.filled_fraction == pytest.approx(holes.mean())
    np.testing.assert_array_equal(out.depth[~holes], truth[~holes])
    tolerance = {"nearest": 0.03, "opencv": 0.01, "colorization": 0.005}[method]
    assert np.abs(out.depth - truth)[holes].max() < tolerance


def test_colorization_solves_a_uniform_guide_to_a_harmonic_fill():
    truth = _ramp()  # linear: harmonic everywhere, so the fill must reproduce it
    holes = np.zeros((H, W), bool)
    holes[5:40, 8:50] = True
    depth = np.where(holes, 0.0, truth)
    out = fill_colorization(depth, np.full((H, W), 0.5), band_px=4, max_unknowns=10**6)
    assert np.abs(out - truth)[holes].max() < 1e-3


def test_two_level_fill_is_close_to_the_direct_solve():
    truth = _ramp()
    holes = np.zeros((H, W), bool)
    holes[8:40, 10:50] = True  # deeper than the band: its middle comes from the coarse level
    depth = np.where(holes, 0.0, truth)
    gray = np.full((H, W), 0.5)
    direct = fill_colorization(depth, gray, band_px=2, max_unknowns=10**6)
    two_level = fill_colorization(depth, gray, band_px=2, max_unknowns=200)
    assert np.abs(direct - truth)[holes].max() < 1e-6
    assert 0 < np.abs(direct - two_level)[holes].max() < 3e-3


def test_colorization_keeps_depth_edges_that_the_image_shows():
    # two surfaces, 5 cm apart, meeting at column 32; the image edge is at the same place
    depth = np.where(np.arange(W)[None] < 32, 0.80, 0.85).repeat(H, axis=0).astype(np.float32)
    gray = np.where(np.arange(W)[None] < 32, 0.2, 0.8).repeat(H, axis=0)
    holes = np.zeros((H, W), bool)
    holes[10:30, 24:40] = True
    out = fill_colorization(np.where(holes, 0.0, depth), gray, band_px=8, max_unknowns=10**6)
    blurred = fill_colorization(np.where(holes, 0.0, depth), np.full((H, W), 0.5), 8, 10**6)
    err_guided = np.abs(out - depth)[holes].mean()
    err_plain = np.abs(blurred - depth)[holes].mean()
    assert err_guided < 0.3 * err_plain


def test_none_and_nothing_to_fill():
    depth = _ramp()
    rgb = np.zeros((H, W, 3), np.uint8)
    assert inpaint_depth(depth, rgb, "colorization").filled_fraction == 0.0
    holed = depth.copy()
    holed[0, 0] = 0
    out = inpaint_depth(holed, rgb, "none")
    assert out.filled_fraction == 0.0 and out.depth[0, 0] == 0
    with pytest.raises(ValueError, match="method"):
        inpaint_depth(depth, rgb, "bilateral")
