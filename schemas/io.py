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

Integrity. Every reader here reads exactly the shards a stage folder's
``manifest.json`` lists as done, never a glob of ``data/`` (a stray or planted
``.parquet`` under ``data/`` is not read; ``labelkit info --verify`` names it), and
checks each listed file's size and sha256 against the manifest once per process
(``verify_listed``: the result is kept by path, size and mtime, so a file changed
later is hashed again). A folder without a manifest (shards written by hand or by a
test) is read by glob, as before. Every shard is written with Parquet page checksums
(CRC32 of each data page) and every reader here verifies them, so a flipped bit is
caught even where no manifest is at hand. Damage raises ``schemas.errors.DamagedFile``
naming the file.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from schemas.arrow import IMAGE_COLUMNS, SCHEMA_VERSION, SCHEMA_VERSION_KEY, TABLE_KIND_KEY
from schemas.codec import decode_row
from schemas.errors import DamagedFile, InputError
from schemas.records import Sample

DATA_DIR = "data"
MANIFEST = "manifest.json"
PAGE_CHECKSUMS = True
"""Shards are written with page checksums, and readers verify them (``read_options``)."""
TARGET_ROW_GROUP_BYTES = 16 << 20
UPGRADABLE_MAJORS = ("1",)
"""Schema majors that ``schemas.upgrade`` converts to the current one."""


class SchemaVersionError(InputError):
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
            write_page_checksum=PAGE_CHECKSUMS,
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
    try:
        schema = pq.read_schema(path)
    except (pa.ArrowInvalid, OSError) as e:
        if isinstance(e, FileNotFoundError):
            raise
        raise DamagedFile(f"{path}: not a readable Parquet file ({_first_line(e)})") from None
    meta = schema.metadata or {}
    found = meta.get(SCHEMA_VERSION_KEY, b"").decode(errors="replace") or "none"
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
    found_kind = meta.get(TABLE_KIND_KEY, b"").decode(errors="replace")
    if kind is not None and found_kind != kind:
        raise SchemaVersionError(f"{path}: holds a '{found_kind}' table, expected '{kind}'")
    return schema


def _first_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return text[:200] or type(e).__name__


# ----------------------------------------------------------------------------- listed files


def stage_root(path: str | os.PathLike) -> Path | None:
    """The stage folder whose manifest covers ``path``: ``path`` itself when it holds a
    ``manifest.json``, else the folder above ``path``'s last ``data`` part when that one
    does (``BENCH/data/train`` -> ``BENCH``); None for a loose folder or file."""
    p = Path(path)
    if p.is_dir() and (p / MANIFEST).is_file():
        return p
    parts = Path(os.path.abspath(p)).parts
    if DATA_DIR in parts:
        k = len(parts) - 1 - parts[::-1].index(DATA_DIR)
        root = Path(*parts[:k])
        if (root / MANIFEST).is_file():
            return root
    return None


def listed_shards(root: str | os.PathLike) -> list[tuple[Path, dict]]:
    """(file, manifest entry) of every done shard of stage folder ``root``, in shard order.

    Raises ``DamagedFile`` when the manifest is not readable JSON of a stage folder or
    names a file outside ``root``.
    """
    root = Path(root)
    manifest = root / MANIFEST
    try:
        data = json.loads(manifest.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DamagedFile(f"{manifest}: not a labelkit manifest ({_first_line(e)})") from None
    shards = data.get("shards") if isinstance(data, dict) else None
    if not isinstance(shards, dict) or not all(isinstance(e, dict) for e in shards.values()):
        raise DamagedFile(f"{manifest}: not a labelkit manifest (no 'shards' object)")
    out = []
    for key, entry in sorted(shards.items(), key=lambda kv: _shard_key(kv[0])):
        if entry.get("status") != "done":
            continue
        rel = Path(str(entry.get("file", "")))
        if rel.is_absolute() or ".." in rel.parts or not rel.parts:
            raise DamagedFile(f"{manifest}: shard {key} names the file {str(rel)!r}")
        out.append((root / rel, entry))
    return out


def _shard_key(key: str) -> tuple[int, str]:
    return (int(key), "") if str(key).isdigit() else (1 << 62, str(key))


_VERIFIED: dict[tuple[str, int, int], str] = {}
"""sha256 of files this process already verified, by (path, size, mtime_ns): a file is
hashed once per process however many readers open it, and again once it changes."""


def cached_sha256(path: str | os.PathLike) -> str:
    """``sha256_file(path)``, computed once per process for a given size and mtime."""
    st = os.stat(path)
    key = (os.path.realpath(path), st.st_size, st.st_mtime_ns)
    got = _VERIFIED.get(key)
    if got is None:
        got = _VERIFIED[key] = sha256_file(path)
    return got


def verify_listed(path: Path, entry: dict) -> None:
    """Check one listed shard's size and sha256 against its manifest entry (cached)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise DamagedFile(
            f"{path}: listed in the manifest but missing; rebuild the stage"
        ) from None
    want_size, want_sha = entry.get("bytes"), entry.get("sha256")
    if want_size is not None and st.st_size != want_size:
        raise DamagedFile(
            f"{path}: {st.st_size} bytes, the manifest says {want_size} (truncated or changed); "
            "rebuild the stage or restore the file"
        )
    if want_sha and cached_sha256(path) != want_sha:
        raise DamagedFile(
            f"{path}: sha256 does not match the manifest (the file was changed or damaged); "
            "rebuild the stage or restore the file"
        )


def shard_files(path: str | os.PathLike, verify: bool = True) -> list[Path]:
    """The Parquet shards of a stage folder, one of its ``data`` sub-folders, or one file.

    In a stage folder (or below its ``data``): exactly the done shards its manifest
    lists under ``path``, each checked against its size and sha256 (``verify``) once
    per process. Elsewhere: ``DIR/data/*.parquet`` (or ``DIR/**.parquet``) by glob.
    """
    p = Path(path)
    root = stage_root(p)
    if root is not None:
        want = Path(os.path.abspath(p))
        files = []
        for f, entry in listed_shards(root):
            if f.suffix != ".parquet":
                continue
            absf = Path(os.path.abspath(f))
            if absf == want or want in absf.parents:
                if verify:
                    verify_listed(f, entry)
                files.append(f)
        files.sort()  # path order, as a glob lists them (split / difficulty / index)
        if not files and p.is_file():
            raise DamagedFile(f"{p}: not a shard that {root / MANIFEST} lists")
        if not files:
            raise FileNotFoundError(f"{p}: no finished Parquet shards listed in {root / MANIFEST}")
        return files
    if p.is_file():
        return [p]
    data = p / DATA_DIR if (p / DATA_DIR).is_dir() else p
    files = sorted(f for f in data.rglob("*.parquet") if not f.name.startswith("."))
    if not files:
        raise FileNotFoundError(f"{p}: no Parquet shards found (expected {p}/{DATA_DIR}/*.parquet)")
    return files


def unlisted_files(root: str | os.PathLike) -> list[Path]:
    """Files under ``ROOT/data`` that the manifest of stage folder ``root`` does not list
    (temporary ``.*.tmp`` files of running writers excepted)."""
    root = Path(root)
    listed = {Path(os.path.abspath(f)) for f, _ in listed_shards(root)}
    data = root / DATA_DIR
    if not data.is_dir():
        return []
    return sorted(
        f
        for f in data.rglob("*")
        if not f.is_dir()
        and not (f.name.startswith(".") and f.name.endswith(".tmp"))
        and Path(os.path.abspath(f)) not in listed
    )


def parquet_file(path: str | os.PathLike) -> pq.ParquetFile:
    """``pq.ParquetFile`` that verifies page checksums; a damaged file raises ``DamagedFile``."""
    try:
        return pq.ParquetFile(path, page_checksum_verification=PAGE_CHECKSUMS)
    except pa.ArrowInvalid as e:
        raise DamagedFile(f"{path}: not a readable Parquet file ({_first_line(e)})") from None


def read_parquet(path: str | os.PathLike, columns: list[str] | None = None) -> pa.Table:
    """``pq.read_table`` of one file with page checksums verified (``DamagedFile`` if not)."""
    try:
        return pq.read_table(path, columns=columns, page_checksum_verification=PAGE_CHECKSUMS)
    except (pa.ArrowInvalid, OSError) as e:
        if isinstance(e, FileNotFoundError):
            raise
        raise DamagedFile(f"{path}: damaged Parquet data ({_first_line(e)})") from None


def _parquet_format() -> pads.ParquetFileFormat:
    options = pads.ParquetFragmentScanOptions(page_checksum_verification=PAGE_CHECKSUMS)
    return pads.ParquetFileFormat(default_fragment_scan_options=options)


def open_dataset(path: str | os.PathLike, kind: str | None = None) -> pads.Dataset:
    """A stage output (folder or file) as a ``pyarrow.dataset`` after checking schema versions."""
    files = shard_files(path)
    for f in files:
        check_schema(f, kind)
    return pads.dataset([str(f) for f in files], format=_parquet_format())


def iter_rows(
    path: str | os.PathLike, columns: list[str] | None = None, batch_size: int = 8
) -> Iterator[dict]:
    """Stream rows as dicts, one row group at a time (never the whole dataset in memory)."""
    for f in shard_files(path):
        check_schema(f)
        pf = parquet_file(f)
        try:
            for batch in pf.iter_batches(batch_size=batch_size, columns=columns):
                yield from batch.to_pylist()
        except (pa.ArrowInvalid, OSError) as e:
            raise DamagedFile(f"{f}: damaged Parquet data ({_first_line(e)})") from None


def iter_samples(path: str | os.PathLike, images: bool = True) -> Iterator[Sample]:
    """Decoded samples of a ``sample`` table (scenes or benchmark), in file order."""
    columns = None
    if not images:
        names = check_schema(shard_files(path)[0]).names
        columns = [n for n in names if n not in IMAGE_COLUMNS]
    for row in iter_rows(path, columns=columns):
        yield decode_row(row, images=images)


def read_sample(path: str | os.PathLike, sample_id: str) -> Sample:
    """One decoded sample by id; reads only the row groups whose statistics may hold it."""
    try:
        table = open_dataset(path).to_table(filter=pads.field("sample_id") == sample_id)
    except pa.ArrowInvalid as e:
        raise DamagedFile(f"{path}: damaged Parquet data ({_first_line(e)})") from None
    if table.num_rows == 0:
        raise KeyError(f"{path}: no sample with sample_id {sample_id!r}")
    return decode_row(table.slice(0, 1).to_pylist()[0])


def read_table(path: str | os.PathLike, columns: list[str] | None = None) -> pa.Table:
    """A narrow table (annotations, labels) fully read; not for image tables."""
    try:
        return open_dataset(path).to_table(columns=columns)
    except pa.ArrowInvalid as e:
        raise DamagedFile(f"{path}: damaged Parquet data ({_first_line(e)})") from None
