"""The privileged model learns an order it has not seen, and ``labelkit train`` reads like a report."""

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from labelkit.cli import main  # noqa: E402
from labelkit.errors import UsageError  # noqa: E402
from labelkit.ordermind import TrainConfig, evaluate, train  # noqa: E402
from labelkit.ordermind.data import DataConfig  # noqa: E402
from labelkit.ordermind.privileged import ObjectBatches, ObjectTable  # noqa: E402
from schemas.arrow import SAMPLE_SCHEMA  # noqa: E402
from schemas.codec import encode_sample  # noqa: E402
from schemas.io import ShardWriter, shard_path  # noqa: E402
from tests.fixtures.synthetic_samples import synthetic_sample  # noqa: E402

SMALL = dict(d_model=32, n_heads=4, order_layers=1, knn_k=4, max_objects=16)


def write_bench(root, n_train: int, n_val: int, n_objects: int = 8):
    """A benchmark folder of synthetic samples (nearest-to-the-end-effector order)."""
    rng = np.random.default_rng(0)
    samples = [synthetic_sample(rng, 32, 24, n_objects, i) for i in range(n_train + n_val)]
    samples = [
        dataclasses.replace(s, split="val") if i >= n_train else s for i, s in enumerate(samples)
    ]
    with ShardWriter(shard_path(root, 0), SAMPLE_SCHEMA) as w:
        w.write_rows(encode_sample(s) for s in samples)
    return root


def cfg(**kw) -> TrainConfig:
    base = dict(variant="privileged", lr=2e-3, end_to_end_epochs=12, progress=False,
                model_overrides=SMALL, data=DataConfig(batch_size=24, max_objects=16))  # fmt: skip
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    return write_bench(tmp_path_factory.mktemp("learn"), n_train=240, n_val=48)


def test_privileged_model_reaches_val_tau_08_on_unseen_scenes(bench, tmp_path):
    res = train(bench, tmp_path / "run", cfg())
    assert res.steps == 12 * 10
    v = res.validation
    assert v is not None and v.samples == 48
    assert v.kendall_tau >= 0.8, str(res)
    ev = evaluate(res.last_checkpoint, bench / "data", limit=8)  # the slow per-sample path agrees
    assert ev.kendall_tau > 0.6


def test_privileged_path_never_reads_an_image_column(bench, monkeypatch):
    import pyarrow.parquet as pq

    seen = []
    real = pq.read_table

    def spy(source, columns=None, **kw):
        seen.append(columns)
        return real(source, columns=columns, **kw)

    monkeypatch.setattr(pq, "read_table", spy)
    table = ObjectTable.from_benchmark(bench, "train")
    assert (
        len(table) == 240
        and seen
        and all(c and not {"rgb", "depth", "instances"} & set(c) for c in seen)
    )


def test_batches_resume_mid_epoch_and_pad_to_the_batch_maximum(bench):
    table = ObjectTable.from_benchmark(bench, "train")
    full = list(ObjectBatches(table, 24, 16, seed=3, shuffle=True))
    resumed = ObjectBatches(table, 24, 16, seed=3, shuffle=True)
    resumed.set_epoch(0, start=48)
    again = list(resumed)
    assert len(again) == len(full) - 2
    torch.testing.assert_close(again[0]["obj_rank"], full[2]["obj_rank"])
    assert full[0]["obj_mask"].shape == (24, 8)  # 8 objects per sample, not max_objects


def test_train_command_prints_a_summary_not_a_repr(bench, tmp_path, capsys):
    conf = tmp_path / "t.toml"
    conf.write_text(
        '[train]\nvariant = "privileged"\nend_to_end_epochs = 1\nprogress = false\n'
        "model_overrides = { d_model = 32, n_heads = 4, order_layers = 1 }\n"
        "[train.data]\nbatch_size = 24\n"
    )
    assert main(["train", str(bench), str(conf), "--out", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert "TrainResult(" not in out and "PosixPath(" not in out and "[" not in out
    assert "steps" in out and "last.pt" in out and "Kendall tau" in out and "top-1" in out
    assert main(["predict", str(tmp_path / "r" / "last.pt"), str(bench), "--out",
                 str(tmp_path / "p"), "--limit", "3"]) == 0  # fmt: skip
    out = capsys.readouterr().out.strip().splitlines()
    assert out[0] == f"3 predictions in {tmp_path / 'p'}"
    assert "given boxes ordered" in out[1] and "warning" not in "\n".join(out)


def test_benchmark_without_train_rows_exits_2_and_writes_nothing(tmp_path, capsys):
    bench = write_bench(tmp_path / "b", n_train=0, n_val=4)
    with pytest.raises(UsageError, match="no 'train' rows"):
        train(bench, tmp_path / "run", cfg())
    with pytest.raises(UsageError, match="no 'train' rows"):
        train(bench, tmp_path / "run", cfg(variant="vision", model_overrides={}))
    assert main(["train", str(bench), "--out", str(tmp_path / "cli")]) == 2
    assert "no 'train' rows" in capsys.readouterr().err
    assert not (tmp_path / "run").exists() and not (tmp_path / "cli").exists()
