"""Manifests: create, refuse another config, commit shards from several processes."""

from __future__ import annotations

import multiprocessing as mp

import pytest

from labelkit.manifest import (
    ManifestMismatch,
    commit_shard,
    done_shards,
    format_manifest,
    init_manifest,
    read_manifest,
    shard_done,
)
from schemas.io import ShardInfo


def _commit(args):
    d, i = args
    p = d / "data" / f"shard-{i:05d}.parquet"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(b"x" * (i + 1))
    commit_shard(d, i, ShardInfo(f"data/{p.name}", i, i + 1, "0" * 64), {"seconds": 1.0})


def test_init_and_mismatch(tmp_path):
    init_manifest(tmp_path, "generate", {"a": 1}, "h1", 4)
    init_manifest(tmp_path, "generate", {"a": 1}, "h1", 4)  # same config: fine
    before = (tmp_path / "manifest.json").read_text()
    with pytest.raises(ManifestMismatch, match="config h1, not 'generate' of config h2"):
        init_manifest(tmp_path, "generate", {"a": 2}, "h2", 4)
    assert (tmp_path / "manifest.json").read_text() == before


def test_concurrent_commits(tmp_path):
    init_manifest(tmp_path, "generate", {}, "h", 8)
    with mp.get_context("fork").Pool(2) as pool:
        pool.map(_commit, [(tmp_path, i) for i in range(8)])
    assert done_shards(tmp_path) == set(range(8))
    (tmp_path / "data" / "shard-00003.parquet").unlink()
    assert not shard_done(tmp_path, 3)
    text = format_manifest(read_manifest(tmp_path), tmp_path)
    assert "shards           8 done / 8" in text


def test_resuming_a_folder_of_another_schema_major_is_refused(tmp_path):
    import json

    from labelkit.errors import ManifestMismatch
    from labelkit.manifest import init_manifest, manifest_path

    init_manifest(tmp_path, "generate", {"a": 1}, "h1", 2)
    path = manifest_path(tmp_path)
    data = json.loads(path.read_text())
    data["schema_version"] = "1.0"
    path.write_text(json.dumps(data))
    with pytest.raises(ManifestMismatch, match="schema 1.0"):
        init_manifest(tmp_path, "generate", {"a": 1}, "h1", 2)
    assert json.loads(path.read_text())["schema_version"] == "1.0"  # nothing rewritten
