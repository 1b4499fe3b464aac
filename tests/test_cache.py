"""The training cache: same arrays as the PNG path, torch datasets read it, sharded,
resumable and verified."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from labelkit.cli import main  # noqa: E402
from schemas.arrow import SAMPLE_SCHEMA  # noqa: E402
from schemas.cache import CacheFile, verify_cache  # noqa: E402
from schemas.codec import encode_sample  # noqa: E402
from schemas.io import ShardWriter  # noqa: E402
from schemas.torch_dataset import BenchmarkDataset, StreamingBenchmark  # noqa: E402
from tests.fixtures.synthetic_samples import synthetic_sample  # noqa: E402

W, H, N_OBJ = 44, 32, 4


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """Three shards in the export layout (train/easy x 2, val/easy), 3 rows each."""
    root = tmp_path_factory.mktemp("bench")
    rng = np.random.default_rng(0)
    for shard, split in enumerate(("train", "train", "val")):
        path = root / "data" / split / "easy" / f"shard-{shard:05d}.parquet"
        with ShardWriter(path, SAMPLE_SCHEMA, target_row_group_bytes=1) as w:
            w.write_rows(
                encode_sample(synthetic_sample(rng, W, H, N_OBJ, 3 * shard + i)) for i in range(3)
            )
    return root


def _cache(bench, out, *extra) -> int:
    return main(["cache", str(bench), "--scale", "0.5", "--out", str(out), *extra])


def test_cached_items_equal_the_png_path_at_that_scale(bench, tmp_path, capsys):
    out = tmp_path / "cache"
    assert _cache(bench, out) == 0
    summary = capsys.readouterr().out
    assert "9 samples at scale 0.5" in summary and "MB per sample" in summary
    assert "verified" in summary
    cached, png = BenchmarkDataset(out), BenchmarkDataset(bench, scale=0.5)
    assert len(cached) == len(png) == 9
    for i in (0, 4, 8):
        a, b = cached[i], png[i]
        assert a["sample_id"] == b["sample_id"]
        assert a["image"].shape == (4, H // 2, W // 2)
        for key in ("image", "intrinsics", "obj_bbox_2d", "obj_rank", "obj_mask"):
            assert np.array_equal(a[key], b[key]), key
    assert len(BenchmarkDataset(out / "data" / "val")) == 3  # a split of the cache
    with pytest.raises(ValueError, match="scale 0.5"):
        BenchmarkDataset(out, scale=1.0)
    assert BenchmarkDataset(out, scale=0.25)[0]["image"].shape == (4, H // 4, W // 4)


def test_streaming_from_the_cache_with_two_workers(bench, tmp_path):
    out = tmp_path / "cache"
    assert _cache(bench, out) == 0
    ds = StreamingBenchmark(out, seed=1)
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2)
    ids = [item["sample_id"] for item in loader]
    assert sorted(ids) == sorted(BenchmarkDataset(bench).sample(i).sample_id for i in range(9))


def test_sharded_resumable_and_verified(bench, tmp_path, capsys):
    out = tmp_path / "cache"
    assert _cache(bench, out, "--shard", "1") == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert list(manifest["shards"]) == ["1"] and manifest["shards"]["1"]["rows"] == 3
    with pytest.raises(Exception, match="not written"):
        BenchmarkDataset(out)  # incomplete cache is refused
    capsys.readouterr()
    assert _cache(bench, out, "--workers", "2") == 0
    assert "2 written, 1 already done" in capsys.readouterr().out
    first = out / "data" / "train" / "easy" / "shard-00000.arrow"
    assert len(CacheFile(first)) == 3
    first.unlink()  # an interrupted or lost shard is redone
    assert _cache(bench, out) == 0
    assert "1 written, 2 already done" in capsys.readouterr().out
    raw = bytearray(first.read_bytes())
    raw[-100] ^= 0xFF
    first.write_bytes(bytes(raw))
    assert any("sha256" in p for p in verify_cache(out))
    assert _cache(bench, out) == 0  # a damaged committed shard is redone, like any stage's
    assert "1 written, 2 already done" in capsys.readouterr().out
    assert verify_cache(out) == []
    assert main(["cache", str(bench), "--scale", "0.25", "--out", str(out)]) == 2
    assert "config" in capsys.readouterr().err


TRAIN_TOML = """
[train]
detector_epochs = 1
end_to_end_epochs = 1
progress = false
validate = false

[train.data]
scale = 0.5
batch_size = 2
max_objects = 8
num_workers = 0

[train.model_overrides]
stem_channels = 8
stage_channels = [8, 16, 16, 32]
stage_blocks = [1, 1, 1, 1]
neck_channels = 16
head_channels = 16
d_model = 32
n_heads = 4
order_layers = 1
knn_k = 3
memory_size = [2, 3]
max_objects = 8
"""


def test_train_reads_a_cache_folder(bench, tmp_path, capsys):
    out = tmp_path / "cache"
    assert _cache(bench, out) == 0
    cfg = tmp_path / "train.toml"
    cfg.write_text(TRAIN_TOML)
    run = tmp_path / "run"
    code = main(["train", str(out), str(cfg), "--out", str(run), "--max-steps", "2"])
    assert code == 0, capsys.readouterr().err
    assert (run / "last.pt").is_file()


def test_train_on_a_cache_takes_its_scale_and_validates_on_its_val_split(bench, tmp_path, capsys):
    out = tmp_path / "cache"
    assert _cache(bench, out) == 0
    cfg = tmp_path / "train.toml"  # no data.scale: the cache's 0.5 is taken
    cfg.write_text(
        TRAIN_TOML.replace("validate = false", "validate = true").replace("scale = 0.5\n", "")
    )
    run = tmp_path / "run"
    code = main(["train", str(out), str(cfg), "--out", str(run), "--max-steps", "2"])
    printed = capsys.readouterr().out
    assert code == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["steps"] == 2
    assert summary["validation"]["samples"] == 3  # the cache's data/val, 3 rows
    assert "3 val samples" in printed
    ckpt = torch.load(run / "last.pt", weights_only=True)
    assert ckpt["train_config"]["data"]["scale"] == 0.5


def test_train_on_a_cache_of_another_scale_is_one_line(bench, tmp_path, capsys):
    out = tmp_path / "cache"
    assert _cache(bench, out) == 0
    cfg = tmp_path / "train.toml"
    cfg.write_text(TRAIN_TOML)
    run = tmp_path / "run"
    argv = ["train", str(out), str(cfg), "--out", str(run), "--set", "data.scale=0.25"]
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "data.scale = 0.25" in err and "scale 0.5" in err
    assert not (run / "last.pt").exists()


def test_a_folder_inside_a_benchmark_is_refused(tiny_build, tmp_path, capsys):
    from tests.fixtures import one_line_error

    inner = tiny_build / "benchmark" / "data" / "train"
    assert main(["cache", str(inner), "--out", str(tmp_path / "c")]) == 2
    one_line_error(capsys, "is a folder inside the benchmark", "give the benchmark folder")
    assert not (tmp_path / "c").exists()
