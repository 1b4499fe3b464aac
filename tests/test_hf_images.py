"""Image columns as Hugging Face ``Image()`` features: datasets decodes them, values exact;
pyarrow readers and the schema 1.x upgrade keep working; the card's DuckDB query runs."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from labelkit.card import CardStatsBuilder, write_card
from schemas.arrow import (
    HF_METADATA_KEY,
    IMAGE_COLUMNS,
    IMAGE_STRUCT,
    SAMPLE_SCHEMA,
    SCHEMA_VERSION,
    SCHEMA_VERSION_KEY,
)
from schemas.codec import decode_png, encode_sample, quantise_depth
from schemas.hf import features_yaml, hf_features
from schemas.io import SchemaVersionError, ShardWriter, check_schema, iter_samples
from schemas.upgrade import Upgraded, upgrade_folder
from schemas.upgrade import main as upgrade_main
from tests.fixtures.samples import make_sample

H, W = 24, 32


def _write_export(root, n_train: int = 3, n_val: int = 1) -> list:
    """A tiny benchmark in the export layout with full SAMPLE_SCHEMA rows and its card."""
    builder = CardStatsBuilder()
    samples = []
    for split, n, offset in (("train", n_train, 0), ("val", n_val, 100)):
        rows = []
        for i in range(n):
            s = make_sample(offset + i, h=H, w=W)
            s.split = split
            s.depth[0, 0] = 6.5  # near the top of the 16-bit range: 65000
            samples.append(s)
            rows.append(encode_sample(s))
            builder.add(split, "easy", s.scene_id, "sim", ["sugar_box"] * 2, s.labels, 1.0)
        path = root / "data" / split / "easy" / "shard-00000.parquet"
        with ShardWriter(path, SAMPLE_SCHEMA, target_row_group_bytes=1) as w:
            w.write_rows(rows)
    write_card(root, builder.finish(SCHEMA_VERSION, "x"), None, figure_backend="cv2")
    return samples


def test_image_columns_are_hf_image_storage():
    for name in IMAGE_COLUMNS:
        assert SAMPLE_SCHEMA.field(name).type == IMAGE_STRUCT
    meta = json.loads(SAMPLE_SCHEMA.metadata[HF_METADATA_KEY])
    assert meta["info"]["features"]["rgb"] == {"_type": "Image"}


def test_card_features_match_what_datasets_derives():
    datasets = pytest.importorskip("datasets")
    features = datasets.Features.from_arrow_schema(SAMPLE_SCHEMA)
    assert isinstance(features["rgb"], datasets.Image)
    expected = datasets.DatasetInfo(features=features)._to_yaml_dict()["features"]
    assert hf_features(SAMPLE_SCHEMA) == expected
    yaml = pytest.importorskip("yaml")
    parsed = yaml.safe_load("\n".join(features_yaml(SAMPLE_SCHEMA)))
    assert parsed["dataset_info"]["features"] == expected


def test_load_dataset_decodes_images_exactly(tmp_path):
    datasets = pytest.importorskip("datasets")
    samples = _write_export(tmp_path)
    bench = datasets.load_dataset(str(tmp_path), cache_dir=str(tmp_path / "hf-cache"))
    assert bench["train"].num_rows == 3 and bench["val"].num_rows == 1
    assert isinstance(bench["train"].features["depth"], datasets.Image)
    row = bench["train"][0]
    s = samples[0]
    assert row["rgb"].size == (W, H) and row["rgb"].mode == "RGB"
    assert np.array_equal(np.asarray(row["rgb"]), s.rgb)
    depth = np.asarray(row["depth"])
    assert depth.dtype == np.uint16 and depth[0, 0] == 65000
    assert np.array_equal(depth, quantise_depth(s.depth))
    assert np.array_equal(np.asarray(row["instances"]), s.instances)
    assert row["objects"][0]["id"] == 1 and row["order"] == s.order


def test_pyarrow_and_labelkit_readers_still_read(tmp_path):
    samples = _write_export(tmp_path)
    table = pq.read_table(tmp_path / "data" / "train" / "easy" / "shard-00000.parquet")
    png = table.column("depth")[0].as_py()["bytes"]
    assert np.array_equal(decode_png(png), quantise_depth(samples[0].depth))
    back = next(iter_samples(tmp_path / "data" / "train"))
    assert np.array_equal(back.instances, samples[0].instances)


def _downgrade(path) -> None:
    """Rewrite a shard as schema 1.0 wrote it: bare binary image columns."""
    table = pq.read_table(path)
    fields = [pa.field(f.name, pa.binary()) if f.name in IMAGE_COLUMNS else f for f in table.schema]
    cols = [
        pa.array([v["bytes"] for v in table.column(f.name).to_pylist()], pa.binary())
        if f.name in IMAGE_COLUMNS
        else table.column(f.name)
        for f in table.schema
    ]
    meta = {**SAMPLE_SCHEMA.metadata, SCHEMA_VERSION_KEY: b"1.0"}
    del meta[HF_METADATA_KEY]
    pq.write_table(pa.Table.from_arrays(cols, schema=pa.schema(fields, metadata=meta)), path)


def test_old_export_is_refused_with_the_upgrade_command_then_upgraded(tmp_path):
    old = tmp_path / "old"
    samples = _write_export(old)
    shard = old / "data" / "train" / "easy" / "shard-00000.parquet"
    _downgrade(shard)
    with pytest.raises(SchemaVersionError, match="schemas.upgrade"):
        check_schema(shard)
    files = ["data/train/easy/shard-00000.parquet", "data/val/easy/shard-00000.parquet"]
    shards = {str(i): {"file": f, "status": "done"} for i, f in enumerate(files)}
    (old / "manifest.json").write_text(
        json.dumps({"stage": "aggregate", "schema_version": "1.0", "shards": shards})
    )
    card = (old / "README.md").read_text()  # as 1.0 wrote it: no dataset_info block
    head, rest = card.split("dataset_info:", 1)
    old_card = head + rest[rest.index("---") :]
    (old / "README.md").write_text(old_card.replace(f"`{SCHEMA_VERSION}`", "`1.0`"))
    new = tmp_path / "new"
    assert upgrade_folder(old, new) == Upgraded(files=2, rewritten=1)
    check_schema(new / "data" / "train" / "easy" / "shard-00000.parquet", "sample")
    back = list(iter_samples(new / "data" / "train"))
    assert [s.sample_id for s in back] == [s.sample_id for s in samples[:3]]
    assert np.array_equal(back[2].rgb, samples[2].rgb)
    manifest = json.loads((new / "manifest.json").read_text())
    assert manifest["schema_version"] == SCHEMA_VERSION and "sha256" in manifest["shards"]["0"]
    head, rest = card.split("  splits:\n", 1)  # split sizes: the card's, not upgrade's
    without_splits = head + rest[rest.index("---") :]
    assert (new / "README.md").read_text() == without_splits  # else the card as 2.x writes it


def test_an_older_minor_version_is_rewritten_to_the_version_reported(tmp_path, capsys):
    old = tmp_path / "old"
    _write_export(old)
    files = ["data/train/easy/shard-00000.parquet", "data/val/easy/shard-00000.parquet"]
    for rel in files:  # as 2.0 wrote them (their rows hold nothing 2.1-2.3 added)
        table = pq.read_table(old / rel)
        meta = {**table.schema.metadata, SCHEMA_VERSION_KEY: b"2.0"}
        pq.write_table(table.replace_schema_metadata(meta), old / rel)
    shards = {str(i): {"file": f, "status": "done"} for i, f in enumerate(files)}
    (old / "manifest.json").write_text(
        json.dumps({"stage": "aggregate", "schema_version": "2.0", "shards": shards})
    )
    assert upgrade_main([str(old), str(tmp_path / "new")]) == 0
    out = capsys.readouterr().out
    assert f"rewrote 2 of 2 Parquet files to schema {SCHEMA_VERSION}" in out, out
    for rel in files:
        meta = pq.read_schema(tmp_path / "new" / rel).metadata
        assert meta[SCHEMA_VERSION_KEY] == SCHEMA_VERSION.encode()
        check_schema(tmp_path / "new" / rel, "sample")
    assert len(list(iter_samples(tmp_path / "new" / "data" / "train"))) == 3


def test_readme_duckdb_query_runs(tmp_path, monkeypatch):
    duckdb = pytest.importorskip("duckdb")
    _write_export(tmp_path / "out" / "demo" / "benchmark")
    monkeypatch.chdir(tmp_path)
    query = (
        "SELECT difficulty, avg(label_agreement) "
        "FROM 'out/demo/benchmark/data/*/*/*.parquet' GROUP BY 1"
    )
    assert duckdb.sql(query).fetchall() == [("easy", 1.0)]
    card = (tmp_path / "out" / "demo" / "benchmark" / "README.md").read_text()
    sql = card.split("```sql\n")[1].split("```")[0]
    monkeypatch.chdir(tmp_path / "out" / "demo" / "benchmark")
    assert duckdb.sql(sql).fetchall()[0][1] == 4
