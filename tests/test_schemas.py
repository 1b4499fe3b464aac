"""Schema round trips in memory, writer atomicity and determinism, version checks."""

from __future__ import annotations

import io

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from schemas.arrow import SAMPLE_SCHEMA, SCHEMA_VERSION_KEY
from schemas.codec import decode_png, decode_row, encode_png, encode_sample, quantise_depth
from schemas.io import (
    SchemaVersionError,
    ShardWriter,
    check_schema,
    iter_samples,
    read_sample,
    sha256_file,
    shard_path,
)
from schemas.records import DEPTH_SCALE, NO_BOX, ObjectRecord
from tests.fixtures.samples import make_sample


def test_sample_round_trip_in_memory():
    s = make_sample()
    row = encode_sample(s)
    table = pa.Table.from_pylist([row], schema=SAMPLE_SCHEMA)
    buf = io.BytesIO()
    pq.write_table(table, buf)
    back = decode_row(pq.read_table(io.BytesIO(buf.getvalue())).to_pylist()[0])
    assert np.array_equal(back.rgb, s.rgb)
    assert np.array_equal(back.instances, s.instances)
    assert np.abs(back.depth - s.depth).max() <= DEPTH_SCALE / 2 + 1e-6
    assert back.objects == s.objects
    assert back.labels == s.labels
    assert back.order == s.order and back.order_scores == s.order_scores
    assert np.array_equal(back.ee_pose, s.ee_pose)


def test_depth_quantisation_marks_missing():
    d = np.array([[np.nan, -1.0, 0.0, 1.0, 100.0]])
    q = quantise_depth(d)
    assert q.tolist() == [[0, 0, 0, 10000, 0]]


def test_png_rgb_order_preserved():
    img = np.zeros((4, 4, 3), np.uint8)
    img[..., 0] = 255
    assert decode_png(encode_png(img))[0, 0].tolist() == [255, 0, 0]


def test_writer_is_atomic(tmp_path):
    path = shard_path(tmp_path, 0)
    rows = [encode_sample(make_sample(i)) for i in range(3)]
    with (
        pytest.raises(RuntimeError),
        ShardWriter(path, SAMPLE_SCHEMA, target_row_group_bytes=1) as w,
    ):
        w.write_rows(rows[:2])
        raise RuntimeError("crash mid-write")
    assert not path.exists()
    assert list(path.parent.iterdir()) == []


def test_writer_is_deterministic_and_groups_rows(tmp_path):
    rows = [encode_sample(make_sample(i)) for i in range(5)]
    infos = []
    for k in range(2):
        with ShardWriter(shard_path(tmp_path / str(k), 0), SAMPLE_SCHEMA, 20_000) as w:
            w.write_rows(rows)
        infos.append(w.info)
    assert infos[0].sha256 == infos[1].sha256 == sha256_file(shard_path(tmp_path / "0", 0))
    pf = pq.ParquetFile(shard_path(tmp_path / "0", 0))
    assert pf.metadata.num_rows == 5
    assert pf.metadata.num_row_groups > 1  # small row groups: one sample is cheap to read


def test_readers(tmp_path):
    rows = [encode_sample(make_sample(i)) for i in range(3)]
    with ShardWriter(shard_path(tmp_path, 0), SAMPLE_SCHEMA) as w:
        w.write_rows(rows)
    ids = [s.sample_id for s in iter_samples(tmp_path)]
    assert ids == [r["sample_id"] for r in rows]
    light = next(iter_samples(tmp_path, images=False))
    assert light.rgb.size == 0 and len(light.objects) == 2
    s = read_sample(tmp_path, rows[1]["sample_id"])
    assert s.seed == rows[1]["seed"]
    with pytest.raises(KeyError):
        read_sample(tmp_path, "nope")


def test_other_schema_version_refused(tmp_path):
    schema = SAMPLE_SCHEMA.with_metadata({SCHEMA_VERSION_KEY: b"0.3", b"labelkit.table": b"sample"})
    path = tmp_path / "data" / "shard-00000.parquet"
    path.parent.mkdir()
    pq.write_table(pa.Table.from_pylist([encode_sample(make_sample())], schema=schema), path)
    with pytest.raises(SchemaVersionError, match="schema version 0.3.*Rebuild"):
        check_schema(path)
    with pytest.raises(SchemaVersionError):
        list(iter_samples(tmp_path))


def test_schemas_import_without_simulator_network_or_torch():
    import subprocess
    import sys

    code = (
        "import importlib, pkgutil, sys\n"
        "for name in ('pybullet', 'torch', 'httpx', 'datasets', 'labelkit'):\n"
        "    sys.modules[name] = None\n"
        "import schemas\n"
        "names = [m.name for m in pkgutil.iter_modules(schemas.__path__)]\n"
        "for name in names:\n"
        "    if name != 'torch_dataset':\n"
        "        importlib.import_module('schemas.' + name)\n"
        "print(len(names))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert int(done.stdout) >= 7


def test_no_box_is_every_box_field_and_nan():
    """``NO_BOX`` covers each pose and size field of a record, at its length, all NaN,
    and a record built with it keeps its mask fields."""
    obj = make_sample().objects[0]
    box_fields = ("center_world", "quat_world", "euler_world", "extent", "center_cam")
    assert tuple(NO_BOX) == box_fields
    for name, value in NO_BOX.items():
        assert len(value) == len(getattr(obj, name)) and np.isnan(value).all(), name
    unfitted = ObjectRecord(**{**obj.to_dict(), "fit_quality": None, "attributes": None, **NO_BOX})
    row = unfitted.to_dict()
    assert all(np.isnan(row[name]).all() for name in box_fields)
    assert row["bbox_2d"] == list(obj.bbox_2d)
