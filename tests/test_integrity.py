"""Nothing corrupt gets into a benchmark, build folders are portable, orphans are cleaned,
and ``info --verify`` names what is missing or damaged."""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import pytest

from labelkit.cli import main
from labelkit.manifest import ORPHAN_AGE_S, clean_orphans
from tests.fixtures import copy_build, digest_tree, tiny_config


def labelkit(*args) -> int:
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def reference(tiny_build, tmp_path_factory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("integrity")
    return tmp, copy_build(tiny_build, tmp / "ref")


def _flip_bytes(path: Path, offset: int = 64, count: int = 256) -> None:
    """Invert ``count`` bytes in the middle of a file, keeping its size."""
    data = bytearray(path.read_bytes())
    start = min(len(data) // 2, max(offset, len(data) // 3))
    for k in range(start, min(len(data), start + count)):
        data[k] ^= 0xFF
    path.write_bytes(bytes(data))


def test_same_size_corruption_of_a_generate_shard_is_redone(reference, tmp_path):
    tmp, ref = reference
    cfg = tiny_config(tmp_path)
    out = tmp_path / "out"
    assert labelkit("build", cfg, "--out", out, "--workers", "1", "--stages", "generate") == 0
    shard = out / "generate" / "data" / "shard-00001.parquet"
    size = shard.stat().st_size
    _flip_bytes(shard)
    assert shard.stat().st_size == size
    assert labelkit("build", cfg, "--out", out, "--workers", "1") == 0
    assert digest_tree(out) == digest_tree(ref)


def test_damaged_input_of_a_stage_command_names_the_stage(reference, tmp_path, capsys):
    tmp, ref = reference
    gen = tmp_path / "generate"
    shutil.copytree(ref / "generate", gen)
    _flip_bytes(gen / "data" / "shard-00000.parquet")
    cfg = tiny_config(tmp_path)
    assert labelkit("annotate", gen, cfg, "--out", tmp_path / "ann", "--shard", "0") == 1
    out = capsys.readouterr().out
    assert "sha256 does not match" in out and "'generate' stage" in out


def test_a_copied_build_folder_reads_its_own_data(reference, tmp_path):
    tmp, ref = reference
    cfg = tiny_config(tmp_path)
    first = tmp_path / "first"
    assert (
        labelkit("build", cfg, "--out", first, "--workers", "1", "--stages", "generate,annotate")
        == 0
    )
    copy = tmp_path / "copy"
    shutil.copytree(first, copy)
    shutil.rmtree(first / "generate" / "data")  # the original can no longer be read
    assert labelkit("build", cfg, "--out", copy, "--workers", "1") == 0
    assert digest_tree(copy) == digest_tree(ref)
    label = json.loads((copy / "label" / "manifest.json").read_text())
    assert label["inputs"] == {"annotated": "../annotate", "scenes": "../generate"}


def test_a_moved_build_folder_resumes(reference, tmp_path):
    tmp, ref = reference
    cfg = tiny_config(tmp_path)
    before = tmp_path / "before"
    assert (
        labelkit("build", cfg, "--out", before, "--workers", "1", "--stages", "generate,annotate")
        == 0
    )
    moved = tmp_path / "elsewhere" / "moved"
    moved.parent.mkdir()
    before.rename(moved)
    assert labelkit("build", cfg, "--out", moved, "--workers", "1") == 0
    assert digest_tree(moved) == digest_tree(ref)


def test_orphaned_temporary_files_are_cleaned(tmp_path):
    data = tmp_path / "stage" / "data"
    data.mkdir(parents=True)
    dead = data / ".shard-00000.parquet.999999999.tmp"  # no such pid
    young = data / ".shard-00001.parquet.999999998.tmp"
    live = data / f".shard-00002.parquet.{os.getpid()}.tmp"
    for f in (dead, young, live):
        f.write_bytes(b"partial")
    old = time.time() - ORPHAN_AGE_S - 5
    os.utime(dead, (old, old))
    os.utime(live, (old, old))
    assert clean_orphans(tmp_path / "stage") == 1
    assert not dead.exists() and young.exists() and live.exists()


def test_info_verify_names_missing_and_damaged_shards(reference, tmp_path, capsys):
    tmp, ref = reference
    copy = tmp_path / "copy"
    shutil.copytree(ref, copy)
    assert labelkit("info", copy, "--verify") == 0
    assert "verified: every shard" in capsys.readouterr().out
    (copy / "label" / "data" / "shard-00002.parquet").unlink()
    _flip_bytes(copy / "annotate" / "data" / "shard-00001.parquet")
    assert labelkit("info", copy, "--verify") == 1
    text = capsys.readouterr().out
    assert "shard-00002.parquet: missing" in text
    assert "annotate/data/shard-00001.parquet: sha256 does not match" in text


def test_a_truncated_committed_input_shard_is_named_as_damaged(tiny_build, tmp_path, capsys):
    out = copy_build(tiny_build, tmp_path / "out")
    shard = out / "generate" / "data" / "shard-00001.parquet"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    assert labelkit("annotate", out / "generate", "--out", tmp_path / "a") == 1
    text = capsys.readouterr().out
    assert "shard 1 failed:" in text and "bytes, the manifest says" in text, text
    assert "not committed yet" not in text and "DamagedShard" not in text
    assert "failed on their inputs" in text and "retry them" not in text


def test_a_deleted_benchmark_shard_is_one_line_for_cache(tiny_build, tmp_path, capsys):
    from tests.fixtures import one_line_error

    out = copy_build(tiny_build, tmp_path / "out")
    (gone,) = list((out / "benchmark" / "data" / "train" / "easy").glob("shard-00001.parquet"))
    gone.unlink()
    assert labelkit("cache", out / "benchmark", "--out", tmp_path / "c") == 2
    err = one_line_error(capsys, "shard-00001.parquet", "listed in the manifest but missing")
    assert "Errno" not in err and not (tmp_path / "c").exists()
