"""The training cache: decoded, resized images in memory-mapped Arrow IPC files.

``labelkit cache BENCH --scale S --out DIR`` (the ``cache`` stage,
``labelkit.stages.cache``) writes, for every benchmark shard
``data/<split>/<difficulty>/shard-XXXXX.parquet``, the file
``DIR/data/<split>/<difficulty>/shard-XXXXX.arrow`` and a ``DIR/manifest.json`` (stage
``cache``: scale, codec, the benchmark's path and each shard's rows, bytes and sha256).

A cache file is an Arrow IPC file with one record batch per sample (random access
reads one sample's buffers only). Its columns are the benchmark's non-image columns,
already resized (``width``, ``height``, ``intrinsics`` and every ``bbox_2d`` follow the
images), and three ``binary`` columns holding the raw pixel buffers, C order:
``rgb`` (H, W, 3) uint8, ``depth`` (H, W) uint16 in units of ``depth_scale`` (0 =
missing) and ``instances`` (H, W) uint16. Buffers are compressed with lz4 by default
(Arrow's per-buffer IPC compression, ``CODECS``). Measured on rendered 1408 x 1024 scenes
cached at scale 0.5 (704 x 512), process CPU per sample to read a sample back, on the
shared 2-core VM (load 6): uncompressed 2.54 MB and 1.1 ms, lz4 0.41 MB and 2.3 ms,
zstd 0.32 MB and 3.8 ms, while decoding the three PNGs at that size takes 22-35 ms.
lz4 is 6x smaller than raw arrays (161,722 samples: 66 GB instead of 410 GB) for
about 1 ms more per sample; zstd saves another 20 % of disk for 1.5 ms more.

A cached sample equals the PNG path's ``resize_sample(decode_row(row), scale)`` exactly:
RGB is resized with area averaging, depth and instances with nearest neighbour, and the
depth's 16-bit quantisation survives the resize.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc

from schemas.arrow import (
    IMAGE_COLUMNS,
    SAMPLE_SCHEMA,
    SCHEMA_VERSION,
    SCHEMA_VERSION_KEY,
    TABLE_KIND_KEY,
)
from schemas.codec import decode_row, encode_sample_fields, quantise_depth
from schemas.errors import InputError
from schemas.io import ShardInfo, _relative_to_stage, iter_rows, sha256_file, verify_listed
from schemas.records import Sample

CACHE_STAGE = "cache"
CACHE_SUFFIX = ".arrow"
MANIFEST = "manifest.json"
CODECS = ("zstd", "lz4", "none")
DEFAULT_CODEC = "lz4"
SCALE_KEY = b"labelkit.cache_scale"

CACHE_SCHEMA = pa.schema(
    [
        *[f for f in SAMPLE_SCHEMA if f.name not in IMAGE_COLUMNS],
        *[pa.field(name, pa.binary()) for name in IMAGE_COLUMNS],
    ],
    metadata={SCHEMA_VERSION_KEY: SCHEMA_VERSION.encode(), TABLE_KIND_KEY: CACHE_STAGE.encode()},
)


class CacheError(InputError):
    """A cache folder is incomplete, of another scale or version, or fails verification."""


def resize_sample(sample: Sample, scale: float) -> Sample:
    """Downscale images by ``scale`` (area for RGB, nearest for depth and ids); K and boxes follow."""
    if scale == 1.0:
        return sample
    h, w = sample.height, sample.width
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    sx, sy = nw / w, nh / h
    k = sample.intrinsics.copy()
    k[0] *= sx
    k[1] *= sy
    objects = [
        dataclasses.replace(
            o, bbox_2d=(o.bbox_2d[0] * sx, o.bbox_2d[1] * sy, o.bbox_2d[2] * sx, o.bbox_2d[3] * sy)
        )
        for o in sample.objects
    ]
    return dataclasses.replace(
        sample,
        rgb=cv2.resize(sample.rgb, (nw, nh), interpolation=cv2.INTER_AREA),
        depth=cv2.resize(sample.depth, (nw, nh), interpolation=cv2.INTER_NEAREST),
        instances=cv2.resize(sample.instances, (nw, nh), interpolation=cv2.INTER_NEAREST),
        intrinsics=k,
        objects=objects,
    )


def cache_file_name(source_file: str) -> str:
    """``data/train/easy/shard-00000.parquet`` -> ``data/train/easy/shard-00000.arrow``."""
    return str(Path(source_file).with_suffix(CACHE_SUFFIX))


def _schema(scale: float) -> pa.Schema:
    return CACHE_SCHEMA.with_metadata({**CACHE_SCHEMA.metadata, SCALE_KEY: repr(scale).encode()})


def cache_row(sample: Sample, depth_scale: float) -> dict:
    """A resized ``Sample`` -> a dict row of ``CACHE_SCHEMA`` (raw pixel buffers)."""
    row = encode_sample_fields(sample, depth_scale)
    row["rgb"] = np.ascontiguousarray(sample.rgb, np.uint8).tobytes()
    row["depth"] = quantise_depth(sample.depth, depth_scale).tobytes()
    row["instances"] = np.ascontiguousarray(sample.instances, np.uint16).tobytes()
    return row


def write_cache_file(src: str | os.PathLike, dst: str | os.PathLike, scale: float, codec: str):
    """Decode, resize and write one benchmark shard ``src`` to ``dst`` atomically.

    Returns the ``ShardInfo`` of ``dst`` (``file`` relative to the cache folder).
    """
    if codec not in CODECS:
        raise ValueError(f"codec: one of {CODECS}, got {codec!r}")
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    schema = _schema(scale)
    options = ipc.IpcWriteOptions(compression=None if codec == "none" else codec)
    rows = 0
    try:
        with pa.OSFile(str(tmp), "wb") as sink, ipc.new_file(sink, schema, options=options) as w:
            for row in iter_rows(src, batch_size=4):
                sample = resize_sample(decode_row(row), scale)
                cached = cache_row(sample, row["depth_scale"])
                cached["label_flagged"] = bool(row.get("label_flagged"))
                batch = pa.RecordBatch.from_pylist([cached], schema)
                w.write_batch(batch)
                rows += 1
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, dst)
    return ShardInfo(_relative_to_stage(dst), rows, dst.stat().st_size, sha256_file(dst))


# ----------------------------------------------------------------------------- reading


def find_cache_root(path: str | os.PathLike) -> Path | None:
    """The cache folder holding ``path`` (itself, or a parent of a ``data/...`` subfolder)."""
    p = Path(path).resolve()
    for candidate in (p, *p.parents):
        manifest = candidate / MANIFEST
        if manifest.is_file():
            try:
                data = json.loads(manifest.read_bytes().decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError):
                return None
            is_cache = isinstance(data, dict) and data.get("stage") == CACHE_STAGE
            return candidate if is_cache else None
    return None


def is_cache(path: str | os.PathLike) -> bool:
    return find_cache_root(path) is not None


def read_cache_manifest(root: Path) -> dict:
    """The manifest of a complete cache; raises ``CacheError`` when shards are missing."""
    data = json.loads((root / MANIFEST).read_text())
    if data.get("schema_version", "").split(".")[0] != SCHEMA_VERSION.split(".")[0]:
        raise CacheError(
            f"{root}: cache of schema {data.get('schema_version')}, this labelkit reads "
            f"{SCHEMA_VERSION}; rebuild it with labelkit cache"
        )
    shards = data.get("shards", {})
    missing = [
        k
        for k in range(int(data.get("num_shards", 0)))
        if shards.get(str(k), {}).get("status") != "done"
    ]
    if missing:
        raise CacheError(
            f"{root}: {len(missing)} of {data['num_shards']} cache shards are not written "
            f"(first: {missing[0]}); rerun labelkit cache to finish it"
        )
    for k, entry in shards.items():
        f = root / entry["file"]
        if not f.is_file() or f.stat().st_size != entry["bytes"]:
            raise CacheError(f"{f}: missing or of another size than recorded (shard {k})")
    return data


def cache_files(path: str | os.PathLike, verify: bool = True) -> tuple[list[Path], float]:
    """The cache files under ``path`` (a cache folder or one of its ``data`` subfolders),
    in manifest order, and the cache's scale. Checks that the cache is complete and
    (``verify``) each file's sha256 against the manifest, once per process
    (``schemas.io.verify_listed``; ``DamagedFile`` names a changed file)."""
    root = find_cache_root(path)
    if root is None:
        raise CacheError(f"{path}: not inside a cache folder (no cache manifest.json)")
    data = read_cache_manifest(root)
    want = Path(path).resolve()
    files = [
        root / e["file"]
        for _, e in sorted(data["shards"].items(), key=lambda kv: int(kv[0]))
        if want == root or want in (root / e["file"]).resolve().parents
    ]
    if verify:
        entries = {str(root / e["file"]): e for e in data["shards"].values()}
        for f in files:
            verify_listed(f, entries[str(f)])
    return files, float(data["scale"])


def verify_cache(root: str | os.PathLike) -> list[str]:
    """Recompute every cache file's sha256; returns the problems found (empty = verified)."""
    root = Path(root)
    data = json.loads((root / MANIFEST).read_text())
    problems = []
    for k, entry in sorted(data.get("shards", {}).items(), key=lambda kv: int(kv[0])):
        f = root / entry.get("file", "")
        if entry.get("status") != "done":
            problems.append(f"shard {k}: not written")
        elif not f.is_file():
            problems.append(f"shard {k}: {f} is missing")
        elif sha256_file(f) != entry["sha256"]:
            problems.append(f"shard {k}: {f} does not match its recorded sha256")
    return problems


class CacheFile:
    """One memory-mapped cache file; ``len()`` samples, ``sample(i)`` decodes one."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = str(path)
        self._source = pa.memory_map(self.path, "r")
        self._reader = ipc.open_file(self._source)
        meta = self._reader.schema.metadata or {}
        if meta.get(TABLE_KIND_KEY) != CACHE_STAGE.encode():
            raise CacheError(f"{path}: not a labelkit cache file")
        found = meta.get(SCHEMA_VERSION_KEY, b"").decode()
        if found.split(".")[0] != SCHEMA_VERSION.split(".")[0]:
            raise CacheError(f"{path}: cache of schema {found}; rebuild it with labelkit cache")
        self.scale = float(meta.get(SCALE_KEY, b"1.0"))

    def __len__(self) -> int:
        return self._reader.num_record_batches

    def sample(self, index: int) -> Sample:
        """The cached (resized, un-augmented) sample ``index`` of this file.

        ``rgb`` and ``instances`` are read-only views of the file's buffers (copy them
        before writing in place); ``depth`` is a new float32 array in metres.
        """
        batch = self._reader.get_batch(index)
        row = {
            name: batch.column(name)[0].as_py()
            for name in batch.schema.names
            if name not in IMAGE_COLUMNS
        }
        sample = decode_row(row, images=False)
        h, w = int(row["height"]), int(row["width"])

        def pixels(name: str, dtype: type, shape: tuple) -> np.ndarray:
            # a read-only view of the (mapped or decompressed) buffer: no copy
            return np.frombuffer(batch.column(name)[0].as_buffer(), dtype=dtype).reshape(shape)

        depth_q = pixels("depth", np.uint16, (h, w))
        return dataclasses.replace(
            sample,
            rgb=pixels("rgb", np.uint8, (h, w, 3)),
            depth=np.multiply(depth_q, np.float32(row["depth_scale"]), dtype=np.float32),
            instances=pixels("instances", np.uint16, (h, w)),
        )

    def __iter__(self) -> Iterator[Sample]:
        for i in range(len(self)):
            yield self.sample(i)
