"""``cache``: the training cache of a benchmark -> decoded, resized Arrow IPC files.

``labelkit cache BENCH [CONFIG] --scale S --out DIR`` is a registered stage like the
others (not in ``labelkit build`` by default): one cache shard per benchmark shard, same
index, same ``data/<split>/<difficulty>/`` path with ``.arrow``, written by
``schemas.cache.write_cache_file`` to a temporary name, renamed, and committed in
``DIR/manifest.json`` by the runner (``labelkit.stages.base.run_shard``). So it shares
the runner's resume (a rerun skips committed shards and redoes interrupted or damaged
ones), ``--shard I [--num-shards N]``, ``--workers``, its progress bar and its summary,
and a folder cached from another benchmark, scale or codec is refused (exit 2).

The ``[cache]`` section holds ``scale`` and ``codec`` (``--scale`` and ``--codec``
override them). The torch datasets (``schemas.torch_dataset``) and ``labelkit train``
read the cache when given ``DIR`` (or a ``DIR/data/<split>`` folder) in place of the
benchmark.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from labelkit.errors import UsageError
from labelkit.manifest import read_manifest
from labelkit.stages.base import StagePlan, StageSpec
from schemas.cache import (
    CACHE_SCHEMA,
    CACHE_STAGE,
    CODECS,
    DEFAULT_CODEC,
    cache_file_name,
    verify_cache,
    write_cache_file,
)
from schemas.io import check_schema, shard_files

SCHEMA = CACHE_SCHEMA


@dataclass
class CacheConfig:
    """The ``[cache]`` section. scale: resize factor in (0, 1]. codec: Arrow IPC buffer
    compression, one of ``schemas.cache.CODECS`` (lz4 by default)."""

    scale: float = 0.5
    codec: str = DEFAULT_CODEC

    def __post_init__(self) -> None:
        if isinstance(self.scale, bool) or not 0.0 < float(self.scale) <= 1.0:
            raise ValueError(f"scale: expected a factor in (0, 1], got {self.scale}")
        self.scale = float(self.scale)
        if self.codec not in CODECS:
            raise ValueError(f"codec: expected one of {', '.join(CODECS)}, got {self.codec}")


SET_EXAMPLE = "scale=0.5"
"""The ``--set`` example of ``labelkit cache --help`` (a test runs it)."""

STAGE = StageSpec(
    CACHE_STAGE,
    CACHE_STAGE,
    CacheConfig,
    reads={"benchmark": "aggregate"},
    output="cache",
    sharding="follow",
    in_build=False,
    help="decoded, resized training arrays for fast loading",
    input_help="a benchmark folder",
)


def add_arguments(parser) -> None:
    parser.add_argument("--scale", type=float, help="resize factor (default 0.5)")
    parser.add_argument("--codec", choices=CODECS, help=f"compression (default {DEFAULT_CODEC})")


def apply_arguments(cfg: CacheConfig, args) -> CacheConfig:
    """``--scale`` and ``--codec`` override the ``[cache]`` section."""
    changes = {k: getattr(args, k) for k in ("scale", "codec") if getattr(args, k) is not None}
    return dataclasses.replace(cfg, **changes) if changes else cfg


def source_shards(bench: Path) -> list[tuple[str, int]]:
    """(file relative to ``bench``, rows) per benchmark shard, in shard order."""
    manifest = read_manifest(bench)
    if manifest is not None and manifest.get("shards"):
        entries = sorted(manifest["shards"].items(), key=lambda kv: int(kv[0]))
        undone = [k for k, e in entries if e.get("status") != "done"]
        if undone or len(entries) != int(manifest.get("num_shards", len(entries))):
            raise UsageError(
                f"{bench}: the benchmark is not complete (shards {undone or 'missing'}); "
                "finish it with labelkit aggregate first"
            )
        return [(e["file"], int(e.get("rows", 0))) for _, e in entries]
    return [(str(f.relative_to(bench)), 0) for f in shard_files(bench)]


def prepare(cfg: CacheConfig, out_dir: Path, inputs: dict[str, Path]) -> StagePlan:
    bench = Path(inputs["benchmark"])
    if not bench.is_dir():
        raise UsageError(f"{bench}: not a benchmark folder")
    if read_manifest(bench) is None:
        above = next((p for p in bench.absolute().parents if (p / "manifest.json").is_file()), None)
        if above is not None:
            raise UsageError(
                f"{bench}: is a folder inside the benchmark {above}; give the benchmark folder "
                "itself (the cache keeps its splits and shard names)"
            )
    if (read_manifest(bench) or {}).get("stage") == CACHE_STAGE:
        raise UsageError(
            f"{bench}: is a training cache already; give the benchmark folder it was made from"
        )
    shards = source_shards(bench)
    shard_files(bench)  # every listed shard there, with its manifest's size and sha256
    for file, _ in shards:
        check_schema(bench / file, "sample")
    rows = [n for _, n in shards]
    return StagePlan(
        num_shards=len(shards),
        inputs={"benchmark": str(bench.absolute())},
        rows_per_shard=rows if all(rows) else [],
        extra={"scale": cfg.scale, "codec": cfg.codec, "_files": [f for f, _ in shards]},
    )


def shard_file(plan: StagePlan, index: int) -> str:
    return cache_file_name(plan.extra["_files"][index])


def write_shard(cfg: CacheConfig, plan: StagePlan, index: int, path: Path, stats: dict):
    """Decode, resize and write benchmark shard ``index`` to ``path`` (Arrow IPC)."""
    source = plan.extra["_files"][index]
    stats["source"] = source
    return write_cache_file(Path(plan.inputs["benchmark"]) / source, path, cfg.scale, cfg.codec)


def report(cfg: CacheConfig, plan: StagePlan, out_dir: Path) -> list[str]:
    """The summary lines of a complete cache: samples, size per sample, verification."""
    data = read_manifest(out_dir) or {}
    done = [e for e in (data.get("shards") or {}).values() if e.get("status") == "done"]
    rows = sum(e["rows"] for e in done)
    size = sum(e["bytes"] for e in done)
    problems = verify_cache(out_dir)
    return [
        f"cache {out_dir}: {rows} samples at scale {cfg.scale} ({cfg.codec}), "
        f"{size / 1e6:.1f} MB, {size / max(rows, 1) / 1e6:.2f} MB per sample",
        "verified: every committed file matches its sha256"
        if not problems
        else "verification FAILED: " + "; ".join(problems),
    ]
