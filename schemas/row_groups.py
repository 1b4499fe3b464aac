"""Row groups of a benchmark or a training cache and the reader that loads them.

``list_row_groups`` lists a benchmark's Parquet row groups (or a cache folder's samples,
one group each) from metadata alone; ``RowReader.rows`` reads one group's rows, keeping
a few cache files memory-mapped; ``decode_item`` turns a row into a ``Sample``. Used
by ``schemas.torch_dataset``'s datasets; numpy and pyarrow only.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass

import pyarrow as pa

from schemas.cache import CacheFile, cache_files, is_cache
from schemas.codec import decode_row
from schemas.errors import DamagedFile
from schemas.io import open_dataset, parquet_file
from schemas.records import Sample


@dataclass(frozen=True)
class RowGroup:
    """One Parquet row group (or one cached sample): ``file`` path, ``index`` in the file,
    ``rows``, ``start`` (global row)."""

    file: str
    index: int
    rows: int
    start: int


def source_scale(path: str | os.PathLike) -> float:
    """The scale of the images stored under ``path``: 1.0 for shards, a cache's own scale."""
    return cache_files(path)[1] if is_cache(path) else 1.0


def list_row_groups(path: str | os.PathLike) -> list[RowGroup]:
    """Row groups of a benchmark (folder or file) from Parquet metadata, in file order; for
    a cache folder one group per sample (a record batch of its Arrow files)."""
    groups, start = [], 0
    if is_cache(path):
        for f in cache_files(path)[0]:
            for i in range(len(CacheFile(f))):
                groups.append(RowGroup(str(f), i, 1, start))
                start += 1
        return groups
    for f in open_dataset(path, kind="sample").files:
        meta = parquet_file(f).metadata
        for i in range(meta.num_row_groups):
            rows = meta.row_group(i).num_rows
            groups.append(RowGroup(f, i, rows, start))
            start += rows
    return groups


@dataclass(frozen=True)
class CachedRow:
    """A sample in a cache file, decoded on demand (``decode``)."""

    file: CacheFile
    index: int


OPEN_CACHE_FILES = 32
"""Cache files a reader keeps open (memory-mapped), least recently used closed first."""


class RowReader:
    """Reads row groups; keeps up to ``OPEN_CACHE_FILES`` cache files open per process."""

    def __init__(self) -> None:
        self._files: OrderedDict[str, CacheFile] = OrderedDict()

    def __getstate__(self) -> dict:
        return {"_files": OrderedDict()}  # memory maps do not travel to DataLoader workers

    def rows(self, group: RowGroup) -> list:
        if group.file.endswith(".parquet"):
            return read_row_group(group.file, group.index)
        f = self._files.pop(group.file, None) or CacheFile(group.file)
        self._files[group.file] = f
        while len(self._files) > OPEN_CACHE_FILES:
            self._files.popitem(last=False)
        return [CachedRow(f, group.index)]


def read_row_group(file: str, index: int) -> list[dict]:
    """Rows of one row group, page checksums verified (``DamagedFile`` names the file)."""
    try:
        return parquet_file(file).read_row_group(index).to_pylist()
    except (pa.ArrowInvalid, OSError) as e:
        raise DamagedFile(f"{file}: damaged Parquet data in row group {index} ({e})") from None


def decode_item(row: dict | CachedRow) -> Sample:
    """The ``Sample`` of a Parquet row (dict) or a cached row."""
    if isinstance(row, CachedRow):
        return row.file.sample(row.index)
    return decode_row(row)
