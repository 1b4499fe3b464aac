"""``labelkit cache BENCH --scale S --out DIR``: the training cache of a benchmark.

One cache shard per benchmark shard (same index, same ``data/<split>/<difficulty>/``
path with ``.arrow``), written by ``schemas.cache.write_cache_file`` to a temporary name
and renamed, then committed in ``DIR/manifest.json`` under its file lock with rows,
bytes and sha256 (``labelkit.manifest``), like every stage output. A rerun skips
committed shards and redoes interrupted ones; a folder cached from another benchmark,
scale or codec is refused (exit 2) with both config hashes. ``--shard I [--num-shards
N]`` writes one shard (or every ``s % N == I``), for array jobs; ``--workers`` runs
shards in parallel processes. At the end every committed file is re-hashed against the
manifest and the size per sample is reported.

The torch datasets (``schemas.torch_dataset``) read the cache when given ``DIR`` (or a
``DIR/data/<split>`` folder) in place of the benchmark.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from tqdm import tqdm

from labelkit.config import config_hash
from labelkit.errors import EXIT_FAILED, EXIT_OK, UsageError
from labelkit.manifest import (
    ManifestMismatch,
    commit_shard,
    init_manifest,
    read_manifest,
    record_failure,
    shard_done,
)
from labelkit.orphans import exit_with_parent
from schemas.cache import (
    CACHE_STAGE,
    CODECS,
    DEFAULT_CODEC,
    cache_file_name,
    verify_cache,
    write_cache_file,
)
from schemas.io import SchemaVersionError, check_schema, shard_files


def source_shards(bench: Path) -> list[tuple[str, str]]:
    """(file relative to ``bench``, sha256 or "") per benchmark shard, in shard order."""
    manifest = read_manifest(bench)
    if manifest is not None and manifest.get("shards"):
        entries = sorted(manifest["shards"].items(), key=lambda kv: int(kv[0]))
        undone = [k for k, e in entries if e.get("status") != "done"]
        if undone or len(entries) != int(manifest.get("num_shards", len(entries))):
            raise UsageError(
                f"{bench}: the benchmark is not complete (shards {undone or 'missing'}); "
                "finish it with labelkit aggregate first"
            )
        return [(e["file"], e.get("sha256", "")) for _, e in entries]
    return [(str(f.relative_to(bench)), "") for f in shard_files(bench)]


def _check_args(args: argparse.Namespace, bench: Path) -> tuple[float, str]:
    scale, codec = float(args.scale), getattr(args, "codec", None) or DEFAULT_CODEC
    if not bench.is_dir():
        raise UsageError(f"{bench}: not a benchmark folder")
    if not 0.0 < scale <= 1.0:
        raise UsageError(f"--scale: expected a factor in (0, 1], got {args.scale}")
    if codec not in CODECS:
        raise UsageError(f"--codec: expected one of {', '.join(CODECS)}, got {codec}")
    workers = getattr(args, "workers", 1)
    if workers is not None and workers < 1:
        raise UsageError(f"--workers {workers}: expected a number of processes >= 1")
    return scale, codec


def _write_one(bench: str, out: str, index: int, file: str, scale: float, codec: str):
    src = Path(bench) / file
    return index, write_cache_file(src, Path(out) / cache_file_name(file), scale, codec)


def cmd_cache(args: argparse.Namespace) -> int:
    """Write (or finish) the cache; returns the exit code (0 done, 1 shards failed)."""
    bench, out = Path(args.input), Path(args.out)
    scale, codec = _check_args(args, bench)
    from labelkit.checks import check_out

    check_out(out, reads=[bench])
    stage = (read_manifest(bench) or {}).get("stage")
    if stage == CACHE_STAGE:
        raise UsageError(
            f"{bench}: is a training cache already; give the benchmark folder it was made from"
        )
    shards = source_shards(bench)
    try:
        for file, _ in shards:
            check_schema(bench / file, "sample")
    except (SchemaVersionError, OSError) as e:
        raise UsageError(str(e)) from None
    shard_files(bench)  # every listed shard against its manifest's sha256, before writing
    bench_manifest = read_manifest(bench) or {}
    config = {
        "scale": scale,
        "codec": codec,
        "benchmark_config_hash": bench_manifest.get("config_hash", ""),
        "benchmark_shards": [sha for _, sha in shards],
    }
    from labelkit.stages.base import select_shards

    try:
        selected = select_shards(
            len(shards), getattr(args, "shard", None), getattr(args, "num_shards", None)
        )
        manifest = init_manifest(
            out,
            CACHE_STAGE,
            config,
            config_hash(config),
            len(shards),
            inputs={"benchmark": str(bench.resolve())},
            extra={"scale": scale, "codec": codec},
        )
    except (ValueError, ManifestMismatch) as e:
        raise UsageError(str(e)) from None
    todo = [i for i in selected if not shard_done(out, i, manifest)]
    t0, failed = time.perf_counter(), []
    workers = min(getattr(args, "workers", 1) or 1, max(len(todo), 1))
    with (
        ProcessPoolExecutor(max_workers=workers, initializer=exit_with_parent) as pool,
        tqdm(total=len(todo), desc="cache", unit="shard") as bar,
    ):
        futures = {
            pool.submit(_write_one, str(bench), str(out), i, shards[i][0], scale, codec): i
            for i in todo
        }
        for fut in futures:
            i = futures[fut]
            try:
                _, info = fut.result()
                commit_shard(out, i, info, {"source": shards[i][0]})
            except Exception as e:  # a bad shard is reported and retried by a rerun
                record_failure(out, i, f"{type(e).__name__}: {e}")
                failed.append((i, str(e)))
            bar.update(1)
    text, verified = _summary(
        out, len(selected) - len(todo), len(todo), failed, time.perf_counter() - t0
    )
    print(text)
    return EXIT_FAILED if failed or not verified else EXIT_OK


def _summary(
    out: Path, skipped: int, written: int, failed: list, seconds: float
) -> tuple[str, bool]:
    """The readable end-of-run summary, and whether every committed file verified."""
    data = json.loads((out / "manifest.json").read_text())
    done = [e for e in data["shards"].values() if e.get("status") == "done"]
    rows = sum(e["rows"] for e in done)
    size = sum(e["bytes"] for e in done)
    problems = [p for p in verify_cache(out) if "not written" not in p]
    lines = [
        f"cache {out}: {len(done)} of {data['num_shards']} shards, {rows} samples at scale "
        f"{data['scale']} ({data['codec']}); {written - len(failed)} written, {skipped} "
        f"already done, {seconds:.1f} s",
        f"size: {size / 1e6:.1f} MB, {size / max(rows, 1) / 1e6:.2f} MB per sample",
        "verified: every committed file matches its sha256"
        if not problems
        else "verification FAILED: " + "; ".join(problems),
    ]
    for i, why in failed:
        lines.append(f"shard {i} failed: {why.splitlines()[-1] if why else ''}")
    if failed:
        lines.append("rerun the same command to retry the failed shards")
    if problems:
        lines.append("delete the files named above and rerun to rewrite them")
    return "\n".join(lines), not problems
