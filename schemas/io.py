"""Shard files: naming, an atomic deterministic writer, and readers.

A stage output folder looks like::

    OUT/<stage>/manifest.json
    OUT/<stage>/data/shard-00000.parquet

``ShardWriter`` writes ``shard-XXXXX.parquet`` under a temporary name in the same
folder and renames it on success, so a crash leaves no shard (only a ``.tmp`` file
that the next run replaces). The file holds no timestamp or host name: the same rows
give the same bytes.

Row groups: reading one sample should not read a hundred megabytes. Rows are buffered
and a row group is flushed once it holds ``target_row_group_bytes`` of data (16 MiB by
default, about four 1408 x 1024 samples); narrow tables (annotations, labels) end up
with one row group per shard.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from schemas.arrow import IMAGE_COLUMNS, SCHEMA_VERSION, SCHEMA_VERSION_KEY, TABLE_KIND_KEY
from schemas.codec import decode_row
from schemas.records import Sample

DATA_DIR = "data"
TARGET_ROW_GROUP_BYTES = 16 << 20
UPGRADABLE_MAJORS = ("1",)
"""Schema majors that ``schemas.upgrade`` converts to the current one."""


class SchemaVersionError(RuntimeError):
    """A file was written with another schema version than this labelkit reads."""


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.parquet"


def shard_path(stage_dir: str | os.PathLike, index: int) -> Path:
    return Path(stage_dir) / DATA_DIR / shard_name(index)


@dataclass(frozen=True)
class ShardInfo:
    """What a finished shard holds: ``file`` relative to the stage folder."""

    file: str
    rows: int
    bytes: int
    sha256: str


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class ShardWriter:
    """Write rows of one schema to ``path`` atomically.

    >>> with ShardWriter(path, SAMPLE_SCHEMA) as w:   # doctest: +SKIP
    ...     w.write_rows(rows)
    >>> w.info.rows                                    # doctest: +SKIP

    On an exception inside the ``with`` block the temporary file is removed and
    nothing appears at ``path``.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        schema: pa.Schema,
        target_row_group_bytes: int = TARGET_ROW_GROUP_BYTES,
    ) -> None:
        self.path = Path(path)
        self.schema = schema
        self.target_row_group_bytes = int(target_row_group_bytes)
        self.tmp_path = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self._buffer: list[dict] = []
        self._buffer_bytes = 0
        self._rows = 0
        self._writer: pq.ParquetWriter | None = None
        self.info: ShardInfo | None = None

    def __enter__(self) -> ShardWriter:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        names = [f.name for f in self.schema]
        plain = [n for n in names if n not in IMAGE_COLUMNS]
        self._writer = pq.ParquetWriter(
            self.tmp_path,
            self.schema,
            compression="zstd",
            use_dictionary=[n for n in plain if pa.types.is_string(self.schema.field(n).type)],
            write_statistics=plain,
        )
        return self

    def write_rows(self, rows: Iterable[dict]) -> None:
        for row in rows:
            self._buffer.append(row)
            self._buffer_bytes += _approx_bytes(row)
            if self._buffer_bytes >= self.target_row_group_bytes:
                self._flush()

    def end_row_group(self) -> None:
        """Write the buffered rows as one row group now (e.g. to keep an input's row groups)."""
        self._flush()

    def _flush(self) -> None:
        if not self._buffer:
            return
        assert self._writer is not None, "use ShardWriter as a context manager"
        table = pa.Table.from_pylist(self._buffer, schema=self.schema)
        self._writer.write_table(table, row_group_size=len(self._buffer))
        self._rows += len(self._buffer)
        self._buffer, self._buffer_bytes = [], 0

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                self._flush()
            if self._writer is not None:
                self._writer.close()
        finally:
            if exc_type is not None:
                self.tmp_path.unlink(missing_ok=True)
        if exc_type is None:
            os.replace(self.tmp_path, self.path)
            self.info = ShardInfo(
                file=_relative_to_stage(self.path),
                rows=self._rows,
                bytes=self.path.stat().st_size,
                sha256=sha256_file(self.path),
            )


def _relative_to_stage(path: Path) -> str:
    """``.../<stage>/data/a/b.parquet`` -> ``data/a/b.parquet`` (the manifest's ``file``)."""
    parts = path.parts
    if DATA_DIR in parts:
        k = len(parts) - 1 - parts[::-1].index(DATA_DIR)
        return str(Path(*parts[k:]))
    return path.name


def _approx_bytes(row: dict) -> int:
    n = 256
    for v in row.values():
        if isinstance(v, dict) and isinstance(v.get("bytes"), bytes):  # an image column
            v = v["bytes"]
        if isinstance(v, (bytes, str)):
            n += len(v)
        elif isinstance(v, list):
            n += 64 * len(v)
    return n


def check_schema(path: str | os.PathLike, kind: str | None = None) -> pa.Schema:
    """Read a Parquet file's schema and refuse another major schema version or table kind."""
    schema = pq.read_schema(path)
    meta = schema.metadata or {}
    found = meta.get(SCHEMA_VERSION_KEY, b"").decode() or "none"
    if found.split(".")[0] != SCHEMA_VERSION.split(".")[0]:
        how = (
            "Upgrade the folder with `python -m schemas.upgrade OLD_DIR NEW_DIR` (it rewrites "
            "the image columns, no re-rendering), rebuild it (labelkit build CONFIG)"
            if found.split(".")[0] in UPGRADABLE_MAJORS
            else "Rebuild the stage with this version (labelkit build CONFIG)"
        )
        raise SchemaVersionError(
            f"{path}: written with labelkit schema version {found}, this labelkit reads "
            f"{SCHEMA_VERSION}. {how}, or install the labelkit release that wrote it."
        )
    found_kind = meta.get(TABLE_KIND_KEY, b"").decode()
    if kind is not None and found_kind != kind:
        raise SchemaVersionError(f"{path}: holds a '{found_kind}' table, expected '{kind}'")
    return schema


def shard_files(path: str | os.PathLike) -> list[Path]:
    """The Parquet shards of a stage folder (``DIR/data/*.parquet``), a data folder, or one file."""
    p = Path(path)
    if p.is_file():
        return [p]
    data = p / DATA_DIR if (p / DATA_DIR).is_dir() else p
    files = sorted(f for f in data.rglob("*.parquet") if not f.name.startswith("."))
    if not files:
        raise FileNotFoundError(f"{p}: no Parquet shards found (expected {p}/{DATA_DIR}/*.parquet)")
    return files


def open_dataset(path: str | os.PathLike, kind: str | None = None) -> pads.Dataset:
    """A stage output (folder or file) as a ``pyarrow.dataset`` after checking schema versions."""
    files = shard_files(path)
    for f in files:
        check_schema(f, kind)
    return pads.dataset([str(f) for f in files], format="parquet")


def iter_rows(
    path: str | os.PathLike, columns: list[str] | None = None, batch_size: int = 8
) -> Iterator[dict]:
    """Stream rows as dicts, one row group at a time (never the whole dataset in memory)."""
    for f in shard_files(path):
        check_schema(f)
        pf = pq.ParquetFile(f)
        for batch in pf.iter_batches(batch_size=batch_size, columns=columns):
            yield from batch.to_pylist()


def iter_samples(path: str | os.PathLike, images: bool = True) -> Iterator[Sample]:
    """Decoded samples of a ``sample`` table (scenes or benchmark), in file order."""
    columns = None
    if not images:
        names = pq.read_schema(shard_files(path)[0]).names
        columns = [n for n in names if n not in IMAGE_COLUMNS]
    for row in iter_rows(path, columns=columns):
        yield decode_row(row, images=images)


def read_sample(path: str | os.PathLike, sample_id: str) -> Sample:
    """One decoded sample by id; reads only the row groups whose statistics may hold it."""
    table = open_dataset(path).to_table(filter=pads.field("sample_id") == sample_id)
    if table.num_rows == 0:
        raise KeyError(f"{path}: no sample with sample_id {sample_id!r}")
    return decode_row(table.slice(0, 1).to_pylist()[0])


def read_table(path: str | os.PathLike, columns: list[str] | None = None) -> pa.Table:
    """A narrow table (annotations, labels) fully read; not for image tables."""
    return open_dataset(path).to_table(columns=columns)
