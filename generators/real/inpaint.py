"""Depth hole filling: the NYU Depth toolbox's colorization fill, and fast OpenCV / nearest fills.

``colorization`` follows ``fill_depth_colorization.m`` of the NYU Depth V2 toolbox
(Silberman et al., ECCV 2012), which applies Levin et al.'s colorization: each missing
depth is the affinity-weighted mean of its 8 neighbours, with weights from the gray
guide image, ``w_n ∝ exp(-(g_n - g_i)^2 / sigma_i^2)`` where ``sigma_i^2`` is 0.6 x the
variance of the 3 x 3 window (at least what gives the most similar neighbour a
weight of 0.01, and at least 2e-6). Unlike the toolbox, valid pixels are hard
constraints (kept exactly), so only holes are unknowns of the sparse system.

Speed at 1408 x 1024: solving every hole pixel at full resolution is a large sparse
system when holes are large (the far background of a tabletop frame, a black bin). So
the fill runs on two levels: the whole problem is first solved on a grid downsampled
by a power of two until it has at most ``max_unknowns`` holes; then at full
resolution only hole pixels within ``band_px`` of valid depth are unknowns, and the
rest of each hole takes the (bilinearly upsampled) coarse solution as fixed values.
Small holes (speckle, edges, specular spots) are solved exactly at full resolution.

``opencv`` is ``cv2.inpaint`` with the Navier-Stokes method (radius 3 px); Telea's
method is not used because on float32 depth with a slope it returned fills off by
more than a metre (OpenCV 5.1, measured). ``nearest`` copies the nearest valid pixel
(Euclidean distance transform). ``none`` leaves the depth as it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.ndimage as ndi
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from generators.real.fitconfig import INPAINT_METHODS  # noqa: F401  (re-exported)

OPENCV_RADIUS_PX = 3

_MIN_SIGMA2 = 2e-6
_VAR_FACTOR = 0.6
_MIN_WEIGHT = 0.01
_OFFSETS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]


@dataclass
class InpaintResult:
    """depth: (H, W) float32 metres, holes filled; filled_fraction: filled pixels / all pixels."""

    depth: np.ndarray
    filled_fraction: float
    method: str


def inpaint_depth(
    depth: np.ndarray,
    rgb: np.ndarray,
    method: str,
    band_px: int = 8,
    max_unknowns: int = 40_000,
) -> InpaintResult:
    """Fill the holes (0) of (H, W) float32 metres ``depth`` guided by (H, W, 3) uint8 ``rgb``.

    Valid pixels are returned unchanged. ``band_px`` / ``max_unknowns`` tune the
    colorization's two levels (module docstring).
    """
    if method not in INPAINT_METHODS:
        raise ValueError(f"method must be one of {INPAINT_METHODS}, got {method!r}")
    depth = np.asarray(depth, dtype=np.float32)
    holes = ~(depth > 0)
    if method == "none" or not holes.any() or holes.all():
        return InpaintResult(depth=depth.copy(), filled_fraction=0.0, method=method)
    if method == "colorization":
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64) / 255.0
        filled = fill_colorization(depth, gray, band_px, max_unknowns)
    elif method == "opencv":
        filled = cv2.inpaint(depth, holes.astype(np.uint8), OPENCV_RADIUS_PX, cv2.INPAINT_NS)
    else:
        filled = fill_nearest(depth)
    out = np.where(holes, filled, depth).astype(np.float32)
    return InpaintResult(
        depth=out, filled_fraction=float((out[holes] > 0).sum() / depth.size), method=method
    )


def fill_nearest(depth: np.ndarray) -> np.ndarray:
    """(H, W) metres: each hole (0) takes the value of the nearest valid pixel."""
    _, (rows, cols) = ndi.distance_transform_edt(~(depth > 0), return_indices=True)
    return depth[rows, cols]


def fill_colorization(
    depth: np.ndarray, gray: np.ndarray, band_px: int, max_unknowns: int
) -> np.ndarray:
    """(H, W) float64 metres with holes filled; ``gray`` (H, W) float64 in [0, 1] guides the weights."""
    depth = depth.astype(np.float64)
    known = depth > 0
    holes = ~known
    if holes.sum() <= max_unknowns:
        return solve_colorization(depth, gray, holes)
    factor = _coarse_factor(known, max_unknowns)
    coarse = _coarse_fill(depth, known, gray, factor)
    distance = ndi.distance_transform_edt(holes)
    band = holes & (distance <= band_px)
    fixed = np.where(known, depth, coarse)
    return solve_colorization(fixed, gray, band)


def solve_colorization(values: np.ndarray, gray: np.ndarray, unknown: np.ndarray) -> np.ndarray:
    """Solve x_i = sum_n w_in x_n for the ``unknown`` pixels; the others keep ``values``.

    values: (H, W) float64 metres (read at the fixed pixels). gray: (H, W) float64 in [0, 1].
    unknown: (H, W) bool. Returns (H, W) float64.
    """
    h, w = values.shape
    out = values.copy()
    rows_px, cols_px = np.nonzero(unknown)
    count = rows_px.size
    if count == 0:
        return out
    index = np.full((h, w), -1, dtype=np.int64)
    index[rows_px, cols_px] = np.arange(count)
    weights, n_rows, n_cols, inside = _affinities(gray, rows_px, cols_px)
    n_index = np.where(inside, index[np.clip(n_rows, 0, h - 1), np.clip(n_cols, 0, w - 1)], -1)
    n_value = np.where(inside, values[np.clip(n_rows, 0, h - 1), np.clip(n_cols, 0, w - 1)], 0.0)
    is_unknown = n_index >= 0
    b = (weights * n_value * ~is_unknown).sum(axis=0)  # (U,) known neighbours to the right side
    eq = np.broadcast_to(np.arange(count), weights.shape)
    a = sp.csr_matrix(
        (
            np.concatenate([np.ones(count), -weights[is_unknown]]),
            (
                np.concatenate([np.arange(count), eq[is_unknown]]),
                np.concatenate([np.arange(count), n_index[is_unknown]]),
            ),
        ),
        shape=(count, count),
    )
    out[rows_px, cols_px] = spla.spsolve(a.tocsc(), b)
    return out


def _affinities(
    gray: np.ndarray, rows: np.ndarray, cols: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Normalised neighbour weights (8, U) of the U pixels, their neighbour rows / cols, in-image flags."""
    h, w = gray.shape
    dy = np.array([o[0] for o in _OFFSETS])[:, None]
    dx = np.array([o[1] for o in _OFFSETS])[:, None]
    n_rows, n_cols = rows[None] + dy, cols[None] + dx  # (8, U)
    inside = (n_rows >= 0) & (n_rows < h) & (n_cols >= 0) & (n_cols < w)
    g_n = np.where(inside, gray[np.clip(n_rows, 0, h - 1), np.clip(n_cols, 0, w - 1)], np.nan)
    g_c = gray[rows, cols]
    window = np.vstack([g_n, g_c[None]])  # (9, U), NaN outside the image
    var = np.nanvar(window, axis=0)
    diff2 = (g_n - g_c[None]) ** 2
    sigma2 = np.maximum(_VAR_FACTOR * var, np.nanmin(diff2, axis=0) / -math.log(_MIN_WEIGHT))
    sigma2 = np.maximum(sigma2, _MIN_SIGMA2)
    weights = np.where(inside, np.exp(-np.nan_to_num(diff2) / sigma2), 0.0)
    weights /= weights.sum(axis=0, keepdims=True)
    return weights, n_rows, n_cols, inside


def _coarse_factor(known: np.ndarray, max_unknowns: int) -> int:
    factor = 2
    while True:
        h, w = -(-known.shape[0] // factor), -(-known.shape[1] // factor)
        holes = h * w - _block_any(known, factor).sum()
        if holes <= max_unknowns or min(h, w) <= 8:
            return factor
        factor *= 2


def _coarse_fill(depth: np.ndarray, known: np.ndarray, gray: np.ndarray, factor: int) -> np.ndarray:
    """The fill solved on a grid ``factor`` x coarser, upsampled to (H, W) float64 metres."""
    h, w = depth.shape
    sums = _block_sum(depth * known, factor)
    counts = _block_sum(known.astype(np.float64), factor)
    coarse_depth = np.where(counts > 0, sums / np.maximum(counts, 1.0), 0.0)
    coarse_gray = _block_sum(gray, factor) / _block_sum(np.ones_like(gray), factor)
    solved = solve_colorization(coarse_depth, coarse_gray, counts == 0)
    ch, cw = solved.shape
    return cv2.resize(solved, (cw * factor, ch * factor), interpolation=cv2.INTER_LINEAR)[:h, :w]


def _block_sum(values: np.ndarray, factor: int) -> np.ndarray:
    h, w = values.shape
    ph, pw = -(-h // factor) * factor, -(-w // factor) * factor
    padded = np.zeros((ph, pw), dtype=np.float64)
    padded[:h, :w] = values
    return padded.reshape(ph // factor, factor, pw // factor, factor).sum(axis=(1, 3))


def _block_any(mask: np.ndarray, factor: int) -> np.ndarray:
    return _block_sum(mask.astype(np.float64), factor) > 0
