"""Priors against brute-force references written independently of ``priors`` (the oracle
in ``tests/fixtures/priors_oracle.py``, which ``benchmarks/bench_priors.py`` shares).

The references use scipy's rotation and convex hull, box corners and edges built from
scratch, a vertical-line slab test for "is (x, y) in a box's footprint", exact
segment-to-segment distances, dense point sampling of the footprints, and a sampled
point grid of each box for the prism test. Scenes are random clutter with several boxes
each, mixed with exact ties (axis-aligned boxes on dyadic coordinates, so the float
arithmetic is exact), upside-down, tilted, nested and touching boxes.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from priors import PriorsConfig, compute_priors
from priors.geometry import box_corners, box_geometry
from schemas.records import ObjectArrays
from tests.fixtures.priors_oracle import (
    YCB_EXTENTS,
    ref_blocked,
    ref_corners,
    ref_distance_exact,
    ref_distance_sampled,
    reference_priors,
)

EE_POSE = np.array([0.5, -0.4, 0.5, 0.0, 0.0, 0.0, 1.0])
SETTINGS = settings(max_examples=120, deadline=None, derandomize=True)


# ----------------------------------------------------------------------------- scenes


def random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 4) xyzw: a mix of uniform rotations, resting poses (any face up, random yaw,
    upside down included) and small tilts."""
    kind = rng.integers(0, 3, size=n)
    uniform = Rotation.random(n, random_state=rng.integers(1 << 31)).as_quat()
    face_up = Rotation.from_euler(
        "xyz",
        np.c_[rng.integers(0, 4, (n, 2)) * np.pi / 2, rng.uniform(0, 2 * np.pi, n)],
    ).as_quat()
    tilted = Rotation.from_euler("xyz", np.c_[rng.normal(0, 0.3, (n, 2)), rng.uniform(0, 7, n)])
    out = np.where((kind == 0)[:, None], uniform, face_up)
    return np.where((kind == 2)[:, None], tilted.as_quat(), out)


def random_scene(rng: np.random.Generator, n: int, spread: float) -> ObjectArrays:
    """n boxes of YCB or random sizes, centres in a square of half-width ``spread``."""
    ycb = YCB_EXTENTS[rng.integers(0, 5, n)]
    ycb = np.take_along_axis(ycb, rng.permuted(np.tile(np.arange(3), (n, 1)), axis=1), axis=1)
    extents = np.where(rng.random((n, 1)) < 0.6, ycb, rng.uniform(0.01, 0.2, (n, 3)))
    centers = np.c_[rng.uniform(-spread, spread, (n, 2)), rng.uniform(0.0, 0.25, n)]
    return ObjectArrays(
        ids=rng.permutation(np.arange(1, n + 1)).astype(np.int32),
        centers=centers,
        quats=random_quats(rng, n),
        extents=extents,
    )


def dyadic_scene(rng: np.random.Generator, n: int) -> ObjectArrays:
    """Axis-aligned (or 180-degree turned) boxes on a 1/64 m grid: touching faces,
    equal heights, nested footprints and exact gaps all occur and are exact in floats."""
    unit = 1.0 / 64.0
    half = rng.integers(1, 6, (n, 3)) * unit
    centers = np.c_[rng.integers(-8, 9, (n, 2)) * unit, rng.integers(0, 12, n) * unit]
    flips = np.array([[0, 0, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], float)
    return ObjectArrays(
        ids=np.arange(1, n + 1, dtype=np.int32),
        centers=centers,
        quats=flips[rng.integers(0, 4, n)],
        extents=2.0 * half,
    )


scene_seeds = st.integers(min_value=0, max_value=2**32 - 1)


# ---------------------------------------------------------------------------- tests


@SETTINGS
@given(seed=scene_seeds, n=st.integers(1, 7))
def test_corners_and_footprint_match_scipy_hull(seed, n):
    objects = random_scene(np.random.default_rng(seed), n, spread=0.3)
    geometry = box_geometry(objects)
    corners = ref_corners(objects)
    np.testing.assert_allclose(box_corners(geometry), corners, atol=1e-12)
    np.testing.assert_allclose(geometry.z_max, corners[:, :, 2].max(axis=1), atol=1e-12)
    result = compute_priors(objects, EE_POSE, PriorsConfig())
    for b in range(n):
        hull = ConvexHull(corners[b, :, :2])
        assert result.footprint_area[b] == pytest.approx(hull.volume, rel=1e-9, abs=1e-15)
        # Every footprint vertex lies inside or on the hull, every hull vertex is one of them.
        assert np.all(
            hull.equations[:, :2] @ geometry.footprints[b].T + hull.equations[:, 2:] <= 1e-12
        )
        hull_pts = corners[b, hull.vertices, :2]
        gaps = np.linalg.norm(hull_pts[:, None] - geometry.footprints[b][None], axis=2).min(axis=1)
        assert gaps.max() <= 1e-12


@settings(max_examples=80, deadline=None, derandomize=True)
@given(seed=scene_seeds, n=st.integers(2, 6), spread=st.sampled_from([0.08, 0.2, 0.3]))
def test_footprint_distance_matches_exact_edge_reference(seed, n, spread):
    objects = random_scene(np.random.default_rng(seed), n, spread)
    corners = ref_corners(objects)
    d = compute_priors(objects, EE_POSE, PriorsConfig()).footprint_distances
    np.testing.assert_array_equal(d, d.T)
    assert np.all(np.isinf(np.diag(d)))
    for i in range(n):
        for j in range(i + 1, n):
            assert d[i, j] == pytest.approx(ref_distance_exact(objects, corners, i, j), abs=1e-9)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(seed=scene_seeds, n=st.integers(2, 5))
def test_footprint_distance_matches_dense_sampling(seed, n):
    objects = random_scene(np.random.default_rng(seed), n, spread=0.25)
    corners = ref_corners(objects)
    d = compute_priors(objects, EE_POSE, PriorsConfig()).footprint_distances
    for i in range(n):
        for j in range(i + 1, n):
            sampled, tol = ref_distance_sampled(objects, corners, i, j, per_edge=200)
            # Sampling only over-estimates a distance, and under-detects thin overlaps.
            assert d[i, j] <= sampled + 1e-12
            assert sampled - d[i, j] <= tol + 1e-12


@SETTINGS
@given(seed=scene_seeds, n=st.integers(2, 8))
def test_dyadic_ties_are_exact(seed, n):
    """Axis-aligned boxes on a dyadic grid: the distance is a closed form, touching is 0,
    and a gap of exactly tau is isolated."""
    objects = dyadic_scene(np.random.default_rng(seed), n)
    lo = objects.centers[:, :2] - objects.extents[:, :2] / 2
    hi = objects.centers[:, :2] + objects.extents[:, :2] / 2
    gap = np.maximum(0.0, np.maximum(lo[:, None] - hi[None], lo[None] - hi[:, None]))  # (N, N, 2)
    expected = np.hypot(gap[..., 0], gap[..., 1])
    np.fill_diagonal(expected, np.inf)
    result = compute_priors(objects, EE_POSE, PriorsConfig())
    np.testing.assert_allclose(result.footprint_distances, expected, rtol=1e-15, atol=0.0)
    np.testing.assert_array_equal(result.footprint_distances == 0.0, expected == 0.0)
    nearest = expected.min(axis=1)
    # Gaps along one axis are exact multiples of 1/64: every such value is an exact tie.
    ties = nearest[np.isfinite(nearest) & (nearest > 0) & (np.mod(nearest * 64, 1) == 0)]
    for tau in ties:
        isolated = compute_priors(
            objects, EE_POSE, PriorsConfig(isolation_threshold=tau)
        ).is_isolated
        np.testing.assert_array_equal(isolated, nearest >= tau)


def test_dyadic_topmost_closed_form():
    """Axis-aligned boxes: k blocks i iff the open footprint rectangles overlap and k's top
    is above i's top. Many seeds in one test, exact arithmetic."""
    for seed in range(1000):
        objects = dyadic_scene(np.random.default_rng(seed), 8)
        lo = objects.centers - objects.extents / 2
        hi = objects.centers + objects.extents / 2
        open_overlap = np.all(
            (lo[:, None, :2] < hi[None, :, :2]) & (lo[None, :, :2] < hi[:, None, :2]), axis=2
        )
        expected = open_overlap & (hi[None, :, 2] > hi[:, None, 2])
        np.fill_diagonal(expected, False)
        result = compute_priors(objects, EE_POSE, PriorsConfig())
        np.testing.assert_array_equal(result.blocked, expected, err_msg=f"seed {seed}")


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=scene_seeds, n=st.integers(2, 6), spread=st.sampled_from([0.05, 0.12, 0.25]))
def test_blocked_matches_point_sampling(seed, n, spread):
    objects = random_scene(np.random.default_rng(seed), n, spread)
    blocked = compute_priors(objects, EE_POSE, PriorsConfig()).blocked
    for i in range(n):
        for k in range(n):
            if i == k:
                continue
            if ref_blocked(objects, i, k, n=9, margin_sign=-1.0):
                assert blocked[i, k], (i, k)
            if blocked[i, k]:
                assert ref_blocked(objects, i, k, n=9, margin_sign=+1.0), (i, k)


@SETTINGS
@given(seed=scene_seeds, n=st.integers(1, 12), spread=st.sampled_from([0.1, 0.3]))
def test_isolated_implies_topmost_and_a_topmost_exists(seed, n, spread):
    objects = random_scene(np.random.default_rng(seed), n, spread)
    result = compute_priors(objects, EE_POSE, PriorsConfig(isolation_threshold=1e-6))
    assert np.all(result.is_local_highest[result.is_isolated])
    assert result.is_local_highest[np.argmax(result.z_max)]
    np.testing.assert_array_equal(result.is_local_highest, ~result.blocked.any(axis=1))
    np.testing.assert_array_equal(
        result.min_footprint_distance, result.footprint_distances.min(axis=1, initial=np.inf)
    )


def test_isolated_implies_topmost_in_many_dense_scenes():
    """2000 scenes of 2-24 boxes at default tau: every isolated object is topmost."""
    rng = np.random.default_rng(11)
    isolated = 0
    for _ in range(2000):
        objects = random_scene(rng, int(rng.integers(2, 25)), spread=float(rng.uniform(0.05, 0.35)))
        result = compute_priors(objects, EE_POSE, PriorsConfig())
        assert np.all(result.is_local_highest[result.is_isolated])
        assert result.is_local_highest.any()
        isolated += int(result.is_isolated.sum())
    assert isolated > 500  # the property was exercised


def test_two_crossed_boxes_are_not_isolated():
    """A plus sign: a long box across another, lying on it. No corner of either lies in
    the other's footprint, but their edges cross, so the footprints are 0 apart: neither
    box is isolated, and the lower one is not topmost. The oracle agrees with the priors."""
    extent = (0.2, 0.04, 0.03)
    yaw90 = Rotation.from_euler("z", 90, degrees=True).as_quat()
    objects = ObjectArrays(
        ids=np.array([1, 2], np.int32),
        centers=np.array([[0.0, 0.0, 0.015], [0.0, 0.0, 0.045]]),
        quats=np.array([[0.0, 0.0, 0.0, 1.0], yaw90]),
        extents=np.array([extent, extent]),
    )
    corners = ref_corners(objects)
    assert ref_distance_exact(objects, corners, 0, 1) == 0.0
    cfg = PriorsConfig()
    result = compute_priors(objects, EE_POSE, cfg)
    isolated, highest = reference_priors(objects, cfg.isolation_threshold)
    assert result.footprint_distances[0, 1] == 0.0
    np.testing.assert_array_equal(result.is_isolated, [False, False])
    np.testing.assert_array_equal(result.is_local_highest, [False, True])
    np.testing.assert_array_equal(isolated, result.is_isolated)
    np.testing.assert_array_equal(highest, result.is_local_highest)


@settings(max_examples=30, deadline=None, derandomize=True)
@given(seed=scene_seeds, n=st.integers(2, 8), spread=st.sampled_from([0.08, 0.2, 0.3]))
def test_the_oracle_isolates_as_the_priors_do(seed, n, spread):
    """The benchmark's baseline (``reference_priors``, exact distances, pruned pairs)
    gives the priors' isolation flags."""
    objects = random_scene(np.random.default_rng(seed), n, spread)
    cfg = PriorsConfig()
    isolated, _ = reference_priors(objects, cfg.isolation_threshold)
    result = compute_priors(objects, EE_POSE, cfg)
    np.testing.assert_array_equal(isolated, result.is_isolated)
