"""Training end to end on tiny shards: two steps, exact resume, overfitting, predict / evaluate."""

import csv
import dataclasses
import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from labelkit.config import load_config  # noqa: E402
from labelkit.ordermind import OrderMindPolicy, TrainConfig, evaluate, predict, train  # noqa: E402
from labelkit.ordermind.data import DataConfig  # noqa: E402
from labelkit.ordermind.predict import PredictResult  # noqa: E402
from labelkit.ordermind.run_log import TrainResult, read_summary, write_summary  # noqa: E402
from labelkit.ordermind.train_config import Validation  # noqa: E402
from schemas.arrow import SAMPLE_SCHEMA  # noqa: E402
from schemas.codec import encode_sample  # noqa: E402
from schemas.io import ShardWriter, shard_path  # noqa: E402
from schemas.torch_dataset import Augment  # noqa: E402
from tests.fixtures.synthetic_samples import synthetic_sample  # noqa: E402

W, H = 64, 48
TINY = dict(stem_channels=8, stage_channels=[8, 16, 16, 32], stage_blocks=[1, 1, 1, 1], neck_channels=16,
            head_channels=16, d_model=32, n_heads=4, order_layers=1, knn_k=3, memory_size=[2, 3],
            max_objects=8)  # fmt: skip


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    rng = np.random.default_rng(0)
    with ShardWriter(shard_path(root, 0), SAMPLE_SCHEMA, target_row_group_bytes=1) as w:
        w.write_rows(encode_sample(synthetic_sample(rng, W, H, 5, i)) for i in range(6))
    return root


def tiny_cfg(**kw) -> TrainConfig:
    data = DataConfig(scale=1.0, batch_size=2, max_objects=8, augment=Augment())
    base = dict(
        model_overrides=TINY, data=data, detector_epochs=1, end_to_end_epochs=2, progress=False
    )
    return TrainConfig(**{**base, **kw})


def test_two_step_train_writes_checkpoint_and_metrics(bench, tmp_path):
    res = train(bench, tmp_path / "run", tiny_cfg(), max_steps=2)
    assert res.steps == 2 and len(res.losses) == 2 and all(np.isfinite(res.losses))
    assert (tmp_path / "run" / "last.pt").is_file()
    full = train(bench, tmp_path / "run", tiny_cfg())  # resumes to the end of both stages
    assert full.steps == 3 * 3 and len(full.losses) == 7
    rows = list(csv.DictReader(full.metrics_csv.read_text().splitlines()))
    assert [r["stage"] for r in rows][-2:] == ["end_to_end", "end_to_end"]
    assert float(rows[-1]["order"]) >= 0.0


def test_resume_reproduces_the_next_steps_exactly(bench, tmp_path):
    cfg = tiny_cfg(order_tokens="gt")
    straight = train(bench, tmp_path / "a", cfg, max_steps=5)
    train(bench, tmp_path / "b", cfg, max_steps=4)
    resumed = train(bench, tmp_path / "b", cfg, max_steps=5)  # crosses into stage 2
    assert resumed.losses == straight.losses[4:5]
    with pytest.raises(ValueError, match="another config"):
        train(bench, tmp_path / "b", tiny_cfg(lr=1e-3), max_steps=6)


def test_privileged_model_overfits_to_kendall_tau_09(bench, tmp_path):
    data = DataConfig(scale=1.0, batch_size=6, max_objects=8)  # one step per epoch
    cfg = tiny_cfg(variant="privileged", lr=3e-3, end_to_end_epochs=80, data=data)
    res = train(bench, tmp_path / "p", cfg)
    assert res.losses[-1] < 0.5 * res.losses[0]
    ev = evaluate(res.last_checkpoint, bench)
    assert ev.samples == 6 and ev.kendall_tau >= 0.9 and np.isnan(ev.map50)
    sample = synthetic_sample(np.random.default_rng(0), W, H, 5, 0)  # the first training sample
    obs = {"rgb": sample.rgb, "depth": sample.depth, "intrinsics": sample.intrinsics,
           "cam_to_world": sample.cam_to_world, "ee_pose": sample.ee_pose, "objects": sample.objects}  # fmt: skip
    plan = OrderMindPolicy(res.last_checkpoint).plan(obs)
    assert sorted(plan) == sorted(o.id for o in sample.objects)


def test_predict_and_evaluate_vision_checkpoint(bench, tmp_path):
    res = train(bench, tmp_path / "v", tiny_cfg(), max_steps=2)
    paths = predict(res.last_checkpoint, bench, tmp_path / "pred", limit=2)
    assert len(paths) == 2 and paths[0].with_suffix(".png").is_file()
    out = json.loads(paths[0].read_text())
    assert set(out) == {"sample_id", "order", "seconds", "boxes"}
    ev = evaluate(res.last_checkpoint, bench, limit=2)
    assert ev.samples == 2 and ev.fps > 0
    if math.isnan(ev.kendall_tau):  # two steps rarely detect anything: the reason is given
        assert ev.tau_note
    assert (
        set(paths.scores) == {"train"} and paths.scores["train"].samples == 2
    )  # scored: they hold objects
    stored = json.loads((tmp_path / "pred" / "scores.json").read_text())["train"]
    assert set(stored["pick"]) == {"matched", "centre_median", "centre_within", "height_median",
                                   "normal_median_deg", "normal_within"}  # fmt: skip
    boxes = sum(len(json.loads(p.read_text())["boxes"]) for p in paths)
    assert paths.detections == [len(json.loads(p.read_text())["boxes"]) for p in paths]
    assert "above the score threshold 0.3" in str(paths)
    assert ("warning: every prediction is empty" in str(paths)) == (boxes == 0)


def test_summaries_say_rates_with_digits_and_why_tau_is_missing(tmp_path):
    v = Validation(4, math.nan, math.nan, tau_note="no predicted order shares 2 or more objects")
    res = TrainResult(tmp_path, 2, None, [1.0, 0.5], tmp_path / "metrics.csv", seconds=9.5,
                      samples_per_s=0.42, validation=v)  # fmt: skip
    text = str(res)
    assert "0.42 samples/s" in text and "nan" not in text
    assert "metrics       none written (no epoch ended" in text  # no metrics.csv in tmp_path
    (tmp_path / "metrics.csv").write_text("stage,epoch\n")
    assert f"metrics       {tmp_path / 'metrics.csv'}" in str(res)
    assert "Kendall tau n/a (no predicted order shares 2 or more objects), top-1 n/a" in text
    assert "123 samples/s" in str(dataclasses.replace(res, samples_per_s=123.4))
    picked = Validation(4, 0.5, 1.0, 0.6, pick_matched=12, pick_centre_median=0.0375,
                        pick_centre_within=0.125, pick_height_median=0.0293,
                        pick_normal_median_deg=10.8, pick_normal_within=0.62)  # fmt: skip
    text = str(dataclasses.replace(res, validation=picked))
    assert ("pick face     12 matched: centre 3.75 cm median (12 % within 1.5 cm), height "
            "2.93 cm, up-normal 10.8 deg (62 % within 14 deg)") in text  # fmt: skip
    write_summary(tmp_path, dataclasses.replace(res, validation=picked))
    assert read_summary(tmp_path).validation == picked
    empty = PredictResult(tmp_path, threshold=0.3)
    empty += [tmp_path / "a.json", tmp_path / "b.json"]
    empty.detections = [0, 0]
    assert "0 detections above the score threshold 0.3" in str(empty)
    assert "warning: every prediction is empty" in str(empty)
    empty.detections = [0, 3]
    assert "3 detections above the score threshold 0.3 (1 of 2 predictions with none)" in str(empty)
    assert "warning" not in str(empty)


def test_train_config_from_toml_rejects_unknown_keys(tmp_path):
    p = tmp_path / "train.toml"
    p.write_text('size = "full"\nlr = 1e-4\n[data]\nscale = 0.25\nbatch_size = 8\n')
    cfg = load_config(TrainConfig, p)
    assert cfg.size == "full" and cfg.data.scale == 0.25 and cfg.model_config().neck_channels == 128
    p.write_text("learning_rate = 1.0\n")
    with pytest.raises(ValueError, match="learning_rate"):
        load_config(TrainConfig, p)
    with pytest.raises(ValueError, match="model_overrides"):
        TrainConfig(model_overrides={"d_model": 30})


def test_tau_note_says_why_the_mean_tau_is_undefined():
    from labelkit.ordermind.evaluation import tau_note

    nan = math.nan
    assert tau_note([0.5, nan], 2, 2) == ""
    assert tau_note([], 0, 0) == "no sample"
    assert tau_note([], 0, 3) == "none of the 3 samples has a label order of 2 or more objects"
    assert "none of the 2 predicted orders shares 2 or more objects" in tau_note([nan, nan], 2, 2)


def test_frozen_detector_keeps_its_weights_in_the_end_to_end_stage(bench, tmp_path):
    cfg = tiny_cfg(end_to_end_freeze="detector", end_to_end_lr=1e-5, order_tokens="gt")
    first = train(bench, tmp_path / "f", cfg, max_steps=3)  # the detector stage: 3 steps
    before = torch.load(first.last_checkpoint, weights_only=True)["model"]
    full = train(bench, tmp_path / "f", cfg)
    after = torch.load(full.last_checkpoint, weights_only=True)["model"]
    frozen = [k for k in before if k.startswith(("backbone.", "heads."))]
    assert frozen and all(torch.equal(before[k], after[k]) for k in frozen)  # BN stats too
    order = [k for k in before if k.startswith("order_head.") and before[k].is_floating_point()]
    assert any(not torch.equal(before[k], after[k]) for k in order)
    rows = list(csv.DictReader((tmp_path / "f" / "steps.csv").read_text().splitlines()))
    lrs = [float(r["lr"]) for r in rows if r["stage"] == "end_to_end"]
    assert lrs and max(lrs) <= 1e-5 < max(float(r["lr"]) for r in rows if r["stage"] == "detector")


def test_score_threshold_chosen_on_val_is_written_into_the_checkpoint(bench, tmp_path):
    from labelkit.ordermind.checkpoint import load_checkpoint
    from labelkit.ordermind.evaluation import choose_score_threshold, validate
    from labelkit.ordermind.train_config import SCORE_THRESHOLDS

    cfg = tiny_cfg(choose_score_threshold=True, lr=3e-3, detector_epochs=6)
    res = train(bench, tmp_path / "t", cfg)
    threshold, f1 = choose_score_threshold(res.last_checkpoint, bench)
    assert threshold in SCORE_THRESHOLDS and 0.0 <= f1 <= 1.0
    rng = np.random.default_rng(0)  # a benchmark whose val split holds the training samples
    val = [dataclasses.replace(synthetic_sample(rng, W, H, 5, i), split="val") for i in range(6)]
    with ShardWriter(shard_path(tmp_path / "b" / "data" / "val", 0), SAMPLE_SCHEMA) as w:
        w.write_rows(encode_sample(x) for x in val)
    model, _ = load_checkpoint(res.last_checkpoint)
    v = validate(model, tmp_path / "b", cfg, torch.device("cpu"), res.last_checkpoint, choose=True)
    assert v.score_threshold == threshold and v.threshold_f1 == pytest.approx(f1)
    assert load_checkpoint(res.last_checkpoint)[0].cfg.score_threshold == threshold
    assert train(bench, tmp_path / "t", cfg).steps == res.steps  # the run still resumes
