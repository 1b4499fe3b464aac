"""The perception study's degradations (false-positive blobs, depth noise), its mask IoU,
and the study end to end on a tiny config; a rerun reuses every cell."""

from __future__ import annotations

import json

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


TINY = """
[study.perception.levels]
clean = {}
eroded = { grow_px = -2, merge_q = 0.5, fp_blobs = 1, depth_noise = 1.0 }

[eval]
difficulties = ["easy"]
episodes = 1
workers = 1
frames_episodes = 0
fill_rounds = 0

[eval.scene]
renderer = "tiny"
width = 128
height = 96
difficulty_objects = { easy = 4 }
"""


def test_tiny_perception_study_writes_its_table_and_plot_and_a_rerun_reuses_cells(
    tmp_path, monkeypatch, capsys
) -> None:
    pytest.importorskip("pybullet")
    pytest.importorskip("matplotlib")
    from labelkit.cli import main
    from labelkit.studies import perception

    cfg = tmp_path / "perception.toml"
    cfg.write_text(TINY)
    out = tmp_path / "study"
    assert main(["study", "perception", str(cfg), "--out", str(out)]) == 0
    for ext in ("md", "csv", "json", "png"):
        assert (out / f"perception.{ext}").is_file()
    data = json.loads((out / "perception.json").read_text())
    rows = {r[""]: r for r in data["rows"]}
    assert set(data["rows"][0]) == {"", "clean", "eroded", "GT+SPH", "GT+random"}
    header = (out / "perception.csv").read_text().splitlines()[0]
    assert header == ",clean,eroded,GT+SPH,GT+random"  # a column per level, then references
    assert rows["mask IoU"]["clean"] == "1.000"
    assert float(rows["mask IoU"]["eroded"]) < 1.0
    assert float(rows["depth error (mm)"]["eroded"]) > 0.0
    assert rows["degradation"]["eroded"].startswith("erode 2 px")
    assert all(rows["SR (%) ↑"][c] != "" for c in ("clean", "eroded", "GT+SPH", "GT+random"))
    assert "Why picks fail" not in data and "Failed / ep." in rows
    assert rows["episodes ended"]["GT+SPH"] and rows["left / ep."]["clean"]  # SR's context
    cells = sorted(p.name for p in (out / "cells").iterdir())
    assert len(cells) == 6  # 2 levels x (eval, quality) + 2 references
    assert (out / "scenes").is_dir() and not list((out / "runs").glob("*/scenes"))  # built once

    def boom(*args, **kwargs):
        raise AssertionError("a reused cell was recomputed")

    monkeypatch.setattr(perception, "run_eval", boom)
    monkeypatch.setattr(perception, "first_frame", boom)
    before = (out / "perception.md").read_text()
    capsys.readouterr()
    assert main(["study", "perception", str(cfg), "--out", str(out)]) == 0
    assert (out / "perception.md").read_text() == before
    assert sorted(p.name for p in (out / "cells").iterdir()) == cells


def test_a_bad_level_is_one_line_before_any_work(tmp_path, capsys) -> None:
    from labelkit.cli import main

    cfg = tmp_path / "perception.toml"
    cfg.write_text(TINY.replace("clean = {}", "clean = { grow = 1 }"))
    assert main(["study", "perception", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "levels.clean" in err and "grow" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_the_study_config_is_the_eval_paper_protocol_on_moderate_clean_to_harsh() -> None:
    import argparse
    from pathlib import Path

    from labelkit.config import load_config
    from labelkit.studies import settings_registry
    from labelkit.studies.perception import load

    root = Path(__file__).resolve().parents[1] / "configs"
    args = argparse.Namespace(config=root / "study-perception.toml", out="unused", overrides=[],
                              workers=None, study_settings=settings_registry())  # fmt: skip
    study = load(args)
    paper = load_config(EvalConfig, root / "eval-paper.toml", section="eval")
    cfg = study.cfg
    assert cfg.difficulties == ["moderate"] and cfg.episodes == 20
    assert (cfg.scene.width, cfg.scene.height) == (352, 256)
    assert cfg.pick == paper.pick and cfg.sim == paper.sim and cfg.base_seed == paper.base_seed
    names = list(study.levels)
    assert names[0] == "clean" and names[-1] == "harsh"
    assert study.levels["clean"] == PerceptionConfig()
    ladder = [study.levels[n] for n in names if n != "dilate-2"]
    for a, b in zip(ladder, ladder[1:], strict=False):  # each level no milder than the last
        assert b.grow_px <= a.grow_px and b.drop_p >= a.drop_p and b.merge_q >= a.merge_q
        assert b.fp_blobs >= a.fp_blobs and b.depth_noise >= a.depth_noise
