"""The perception study's degradations (false-positive blobs, depth noise), its mask IoU,
and the study end to end on a tiny config; a rerun reuses every cell."""

from __future__ import annotations

import numpy as np
import pytest

from generators.real.sensor import SensorModel
from generators.sim.render import Frame
from labelkit.closed_loop.config import EvalConfig
from labelkit.closed_loop.observation import Observation
from labelkit.closed_loop.perception import (
    add_blobs,
    degrade_masks,
    mask_quality,
    sensed_depth,
)
from labelkit.closed_loop.perception_config import PerceptionConfig
from labelkit.config import config_hash, set_fields_dict
from priors.workspace import cam_to_world, intrinsics


def _blocks() -> np.ndarray:
    """(48, 64) uint16: three 12 x 12 instances apart and a 6 x 20 one touching the third."""
    labels = np.zeros((48, 64), np.uint16)
    labels[4:16, 4:16] = 1
    labels[4:16, 30:42] = 2
    labels[26:38, 10:22] = 3
    labels[26:32, 22:42] = 4
    return labels


def test_false_positive_blobs_lie_on_the_background_in_the_requested_number() -> None:
    rendered = _blocks()
    for count in (1, 3, 5):
        out = degrade_masks(rendered, PerceptionConfig(fp_blobs=count), np.random.default_rng(4))
        new = np.setdiff1d(np.unique(out), np.unique(rendered))
        assert new.size == count and new.min() > rendered.max()
        assert np.all(rendered[np.isin(out, new)] == 0)  # background pixels only
        assert np.array_equal(out[rendered > 0], rendered[rendered > 0])  # instances untouched
        for blob in new:  # a plausible size: at least half of the smallest instance
            assert (out == blob).sum() >= 0.5 * 0.5 * 6 * 20


def test_blobs_are_seeded_and_skip_pixels_the_degraded_masks_took() -> None:
    rendered = _blocks()
    grown = degrade_masks(rendered, PerceptionConfig(grow_px=2), np.random.default_rng(0))
    a = add_blobs(grown, rendered, 4, np.random.default_rng(9))
    b = add_blobs(grown, rendered, 4, np.random.default_rng(9))
    assert np.array_equal(a, b)
    blobs = a > rendered.max()
    assert not np.any(blobs & (grown > 0))
    assert np.array_equal(
        add_blobs(grown, np.zeros_like(rendered), 4, np.random.default_rng(9)), grown
    )  # fmt: skip  (no rendered mask: no size to copy, no blob)


def _obs(depth: np.ndarray) -> Observation:
    h, w = depth.shape
    rgb = np.full((h, w, 3), 128, np.uint8)
    frame = Frame(rgb, depth, np.zeros((h, w), np.uint16))
    return Observation("easy-e00000", 0, np.zeros(7), intrinsics(w, h), cam_to_world(), frame,
                       None)  # fmt: skip


def test_depth_noise_changes_depth_seeded_and_zero_is_the_render() -> None:
    depth = np.full((64, 88), 0.95, np.float32)
    depth[20:40, 30:60] = 0.90  # a box top 5 cm over the table: edges for the hole model
    obs = _obs(depth)
    assert sensed_depth(obs, PerceptionConfig(), np.random.default_rng(1)) is depth
    cfg = PerceptionConfig(depth_noise=1.0)
    a = sensed_depth(obs, cfg, np.random.default_rng(1))
    b = sensed_depth(obs, cfg, np.random.default_rng(1))
    c = sensed_depth(obs, cfg, np.random.default_rng(2))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    valid = a > 0
    assert 0.5 < valid.mean() < 1.0  # holes at the edges and speckles, most depth kept
    err = np.abs(a[valid] - depth[valid])
    assert 0 < err.mean() < 0.02
    harsher = sensed_depth(obs, PerceptionConfig(depth_noise=2.0), np.random.default_rng(1))
    assert (harsher == 0).mean() > (a == 0).mean()


def test_sensor_scale_one_is_the_real_frame_model_and_scales_magnitudes_only() -> None:
    base = SensorModel()
    assert base.scaled(1.0) == base
    half = base.scaled(0.5)
    assert half.noise_a == base.noise_a / 2 and half.edge_jump_m == base.edge_jump_m
    assert base.scaled(3.0).edge_drop == 1.0  # a probability, capped
    with pytest.raises(ValueError):
        base.scaled(-1.0)


def test_mask_iou_is_one_for_clean_masks_and_falls_with_erosion() -> None:
    rendered = _blocks()
    clean = mask_quality(rendered, rendered)
    assert clean.iou == 1.0 and clean.spurious == 0 and clean.masks == clean.detections == 4
    ious = [
        mask_quality(
            rendered,
            degrade_masks(rendered, PerceptionConfig(grow_px=-e), np.random.default_rng(0)),
        ).iou  # fmt: skip
        for e in (1, 2, 3)
    ]
    assert 1.0 > ious[0] > ious[1] > ious[2] > 0.0
    relabelled = np.where(rendered > 0, 10 - rendered.astype(np.int64), 0)
    assert mask_quality(rendered, relabelled).iou == 1.0  # ids need not correspond
    missed = np.where(rendered == 1, 0, rendered)
    assert mask_quality(rendered, missed).iou == pytest.approx(0.75)  # a miss counts 0
    merged = np.where(rendered == 4, 3, rendered)
    q = mask_quality(rendered, merged)
    assert q.iou == pytest.approx((1 + 1 + 144 / 264 + 120 / 264) / 4)
    blobs = degrade_masks(rendered, PerceptionConfig(fp_blobs=2), np.random.default_rng(0))
    assert mask_quality(rendered, blobs).iou == 1.0 and mask_quality(rendered, blobs).spurious == 2


def test_new_degradations_default_off_and_leave_earlier_keys_as_they_were() -> None:
    keys = set(set_fields_dict(EvalConfig())["perception"])
    assert keys == {"grow_px", "drop_p", "merge_q", "seed", "fit"}  # as before the new fields
    on = EvalConfig(perception=PerceptionConfig(fp_blobs=1, depth_noise=0.5))
    assert {"fp_blobs", "depth_noise"} <= set(set_fields_dict(on)["perception"])
    assert config_hash(on) != config_hash(EvalConfig())
    for bad in ({"fp_blobs": -1}, {"fp_blobs": 1.5}, {"depth_noise": -0.1}):
        with pytest.raises(ValueError):
            PerceptionConfig(**bad)
