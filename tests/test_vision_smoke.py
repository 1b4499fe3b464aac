"""The vision OrderMind on CPU: the smoke recipe learns to detect, and a vision checkpoint
runs as ``model:CKPT`` in the closed loop."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("pybullet")

from generators.sim.config import SimConfig  # noqa: E402
from labelkit.cli import main  # noqa: E402
from labelkit.closed_loop.config import EvalConfig  # noqa: E402
from labelkit.closed_loop.episode import END_REASONS  # noqa: E402
from labelkit.closed_loop.run import EpisodeTask, run_one  # noqa: E402
from labelkit.closed_loop.scenes import GeneratedScenes  # noqa: E402
from labelkit.config import load_config  # noqa: E402
from labelkit.ordermind import TrainConfig, train  # noqa: E402
from labelkit.ordermind.data import DataConfig  # noqa: E402
from labelkit.picking.config import PickConfig  # noqa: E402

RECIPE = Path(__file__).resolve().parents[1] / "configs" / "vision-smoke.toml"
DETECTION = ("heatmap", "offset", "depth", "log_size", "rot6")

TINY = dict(
    stem_channels=8, stage_channels=(8, 16, 16, 16), stage_blocks=(1, 1, 1, 1), neck_channels=8,
    head_channels=8, d_model=16, n_heads=2, order_layers=1, knn_k=2, memory_size=(2, 2),
    max_objects=64, score_threshold=0.01,
)  # fmt: skip
"""A vision model of 28 k parameters; after 120 steps its heatmap peaks stay low, so the
threshold is low too and the policy still names (and plans) the objects it sees."""


TINY_BUILD = """
[generate]
seed = 7
scenes_per_shard = 2
samples = { easy = 16 }
[generate.sim]
width = 128
height = 96
renderer = "tiny"
states_per_scene = 4
rollout_policy = "sph"
difficulty_objects = { easy = 4, moderate = 6, hard = 8 }
[label]
[[label.labelers]]
name = "offline"
provider = "offline"
samples = 1
[aggregate]
val_samples = 0
[build]
workers = 1
"""
"""16 rendered samples of 4-object easy scenes at 128 x 96 (TinyRenderer, as the eval)."""


def tiny_vision_checkpoint(tmp: Path, scale: float = 1.0) -> Path:
    """A vision checkpoint trained briefly on renders of the closed loop's own generator,
    at ``scale`` times their resolution."""
    recipe = tmp / "tiny.toml"
    recipe.write_text(TINY_BUILD)
    assert main(["build", str(recipe), "--out", str(tmp / "build")]) == 0
    cfg = TrainConfig(variant="vision", lr=3e-3, detector_epochs=30, end_to_end_epochs=1,
                      progress=False, validate=False, model_overrides=TINY,
                      data=DataConfig(scale=scale, batch_size=4, max_objects=8))  # fmt: skip
    return train(tmp / "build" / "benchmark", tmp / "run", cfg).last_checkpoint


@pytest.mark.parametrize("scale", [1.0, 0.5])  # below 1: the model reads a resized image
def test_vision_checkpoint_runs_one_closed_loop_episode(tmp_path, capsys, scale):
    ckpt = tiny_vision_checkpoint(tmp_path, scale)
    bench = tmp_path / "build" / "benchmark"
    assert main(["predict", str(ckpt), str(bench), "--out", str(tmp_path / "pred"),
                 "--limit", "4"]) == 0  # fmt: skip
    printed = capsys.readouterr().out  # the samples hold their objects: the pick face is scored
    scores = json.loads((tmp_path / "pred" / "scores.json").read_text())["train"]
    # a 30-epoch detector on 16 samples may place no box within the matching distance:
    # the pick-face section is present either way and says which (the errors themselves
    # are checked on known boxes in test_ordermind_scoring)
    pick = scores["pick"]
    assert scores["samples"] == 4 and pick["matched"] >= 0, printed
    if pick["matched"]:
        assert math.isfinite(pick["centre_median"]) and pick["centre_median"] >= 0
        assert 0.0 <= pick["centre_within"] <= 1.0
        assert f"{pick['matched']} matched: centre " in printed
    else:
        assert "pick face: no detection matched a true object" in printed
    scene = SimConfig(width=128, height=96, renderer="tiny", states_per_scene=1,
                      difficulty_objects={"easy": 4, "moderate": 6, "hard": 8})  # fmt: skip
    cfg = EvalConfig(policies=[f"model:{ckpt}"], difficulties=["easy"], episodes=1,
                     progress=False, scene=scene, pick=PickConfig(lift_height=0.25))  # fmt: skip
    scenes = GeneratedScenes(cfg.scene, cfg.base_seed, cfg.fill_rounds)
    task = EpisodeTask(f"model:{ckpt}", "easy", 0, frames=False)
    result, privileged = run_one(cfg, scenes, task, tmp_path / "eval")
    assert privileged is False  # the vision checkpoint reads only RGB-D
    start, end = result.records[0], result.records[-1]
    assert start["event"] == "start" and end["event"] == "end"
    m = result.metrics
    assert m.end_reason in END_REASONS and end["end_reason"] == m.end_reason
    plans = [r for r in result.records if r["event"] == "plan"]
    assert plans and plans[0]["targets"], "the vision model detected nothing in the first render"
    assert all(t["object"] is None for p in plans for t in p["targets"])  # detections, unnamed
    attempts = [r for r in result.records if r["event"] == "attempt"]
    assert attempts and all("believed" in a and "pose_error_cm" in a for a in attempts)
    assert m.n0 == start["n0"] > 0 and m.attempts >= 1 and 0 <= m.succ <= m.attempts
    assert math.isfinite(m.sr) and 0.0 <= m.sr <= 100.0


def _epoch_rows(metrics_csv: Path) -> list[dict]:
    with open(metrics_csv) as f:
        return [r for r in csv.DictReader(f) if r["stage"] == "detector"]


@pytest.mark.slow
def test_smoke_recipe_detection_losses_fall_and_bev_map_rises_above_zero(tmp_path, capsys):
    """A reduced configs/vision-smoke.toml: 160 samples, 8 detector epochs (128 steps)."""
    bench = tmp_path / "build"
    reduce = ["--set", "generate.samples.easy=160", "--set", "aggregate.val_samples=32",
              "--set", "build.workers=1"]  # fmt: skip
    assert main(["build", str(RECIPE), "--out", str(bench), *reduce]) == 0
    cfg = load_config(TrainConfig, RECIPE, section="train",
                      overrides=["detector_epochs=8", "end_to_end_epochs=1", "progress=false"])  # fmt: skip
    assert cfg.variant == "vision" and cfg.data.scale == 0.25
    res = train(bench / "benchmark", tmp_path / "run", cfg)
    rows = _epoch_rows(res.metrics_csv)
    first, last = rows[0], rows[-1]
    for head in ("heatmap", "depth", "log_size"):
        assert float(last[head]) < 0.5 * float(first[head]), (head, first, last)
    total = [sum(float(r[h]) for h in DETECTION) for r in rows]
    assert total[-1] < 0.5 * total[0], total
    v = res.validation
    assert v is not None and v.samples == 32
    assert v.map50 > 0.0, str(res)
    assert "BEV mAP@50" in str(res)
    assert v.pick_matched > 0 and 0.0 <= v.pick_centre_within <= 1.0
    assert f"pick face     {v.pick_matched} matched: centre" in str(res)


def test_rot6_loss_scores_every_axis_flip_twin_alike():
    from labelkit.ordermind.loss import rot6_loss

    target = torch.tensor([[[0.6, 0.8, 0.0, -0.8, 0.6, 0.0]]])  # (B=1, M=1, 6)
    ind, mask = torch.zeros(1, 1, dtype=torch.long), torch.ones(1, 1, dtype=torch.bool)
    for s0, s1 in ((1, 1), (-1, -1), (1, -1), (-1, 1)):
        twin = torch.cat([s0 * target[..., :3], s1 * target[..., 3:]], dim=-1)
        pred_map = twin.reshape(1, 6, 1, 1)  # the head map of a 1 x 1 image
        assert rot6_loss(pred_map, ind, mask, target).item() == 0.0
        canonical = rot6_loss(pred_map, ind, mask, target, sign_free=False).item()
        assert canonical == 0.0 if (s0, s1) == (1, 1) else canonical > 0.1
