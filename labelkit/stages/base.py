"""What every stage shares: shard commit, skip-if-done, a process pool, a summary.

A stage is a module with

- ``NAME`` and ``SCHEMA`` (the Arrow schema of its shards),
- ``prepare(cfg, out_dir, inputs) -> StagePlan``: how many shards, what it reads,
  checked before anything is written,
- ``shard_rows(cfg, plan, index, stats) -> Iterable[dict]``: the rows of one shard, a
  pure function of (config, shard index, committed inputs); it may add numbers to
  ``stats`` (seconds per phase, counts).

``run_stage`` runs a list of shard indices, skipping committed ones, each in a worker
process when ``workers > 1``, and never lets one failed shard stop the others.
"""

from __future__ import annotations

import importlib
import logging
import time
import traceback
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from tqdm import tqdm

from labelkit.config import config_hash, to_dict
from labelkit.manifest import commit_shard, init_manifest, read_manifest, record_failure, shard_done
from schemas.io import ShardWriter, shard_path

log = logging.getLogger("labelkit")


@dataclass
class StagePlan:
    """A stage's shard count and inputs, fixed before any shard runs."""

    num_shards: int
    inputs: dict[str, str] = field(default_factory=dict)
    rows_per_shard: list[int] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    """Manifest fields (e.g. ``renderer``) and data the shard functions need."""


@dataclass
class ShardResult:
    index: int
    rows: int = 0
    bytes: int = 0
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    skipped: bool = False
    error: str = ""
    stats: dict = field(default_factory=dict)


@dataclass
class StageSummary:
    stage: str
    out_dir: Path
    results: list[ShardResult]
    wall_seconds: float

    @property
    def failed(self) -> list[ShardResult]:
        return [r for r in self.results if r.error]

    def stat(self, key: str) -> float:
        return sum(float(r.stats.get(key, 0.0)) for r in self.results)

    def format(self) -> str:
        ran = [r for r in self.results if not r.skipped and not r.error]
        rows = sum(r.rows for r in ran)
        cpu = sum(r.cpu_seconds for r in ran)
        size = sum(r.bytes for r in ran)
        skipped = sum(r.skipped for r in self.results)
        lines = [
            f"{self.stage}: {len(ran)} shards written, {skipped} already done, "
            f"{len(self.failed)} failed -> {self.out_dir}",
            f"  rows {rows}, {size / 1e6:.1f} MB, wall {self.wall_seconds:.1f} s, "
            f"{cpu:.1f} core-s" + (f" ({cpu / rows:.3f} core-s per row)" if rows else ""),
        ]
        counts = {k: self.stat(k) for k in SUMMARY_STATS if any(k in r.stats for r in ran)}
        if counts:
            lines.append(
                "  " + ", ".join(f"{k.replace('_', ' ')} {_fmt(v)}" for k, v in counts.items())
            )
        for r in self.failed:
            lines.append(f"  shard {r.index} failed: {r.error.strip().splitlines()[-1]}")
        if self.failed:
            idx = ",".join(str(r.index) for r in self.failed)
            lines.append(f"  rerun the same command to retry them (failed shards: {idx})")
        return "\n".join(lines)


SUMMARY_STATS = (
    "scenes",
    "objects",
    "fallen",
    "settle_timeouts",
    "unfitted",
    "labels",
    "valid",
    "invalid",
    "sent",
    "cache_hits",
    "cost_usd",
    "flagged",
    "excluded",
)
"""Per-shard counters that stage summaries add up and print when a stage reports them."""


def _fmt(v: float) -> str:
    return f"{v:.2f}" if v != int(v) else str(int(v))


def open_stage(stage: ModuleType, cfg: Any, out_dir: Path, inputs: dict[str, Path]) -> StagePlan:
    """Plan the stage and create (or check) its manifest. Raises before writing on mismatch."""
    plan = stage.prepare(cfg, out_dir, inputs)
    extra = {k: v for k, v in plan.extra.items() if not k.startswith("_")}
    init_manifest(
        out_dir,
        stage.NAME,
        to_dict(cfg),
        config_hash(cfg),
        plan.num_shards,
        inputs=plan.inputs,
        extra=extra,
    )
    return plan


def input_shards(stage_dir: Path, expected_stage: str) -> int:
    """Shard count of an input stage folder; every shard must be committed.

    Stages downstream of ``generate`` keep its shard indices (shard i reads shard i), so
    a shard can start as soon as its input shard is committed.
    """
    data = read_manifest(stage_dir)
    if data is None:
        raise FileNotFoundError(f"{stage_dir}: no manifest.json (is this a labelkit stage folder?)")
    if data.get("stage") != expected_stage:
        raise FileNotFoundError(
            f"{stage_dir}: holds the '{data.get('stage')}' stage, expected '{expected_stage}'"
        )
    return int(data["num_shards"])


def require_input(stage_dir: str | Path, index: int) -> Path:
    """The committed input shard ``index`` of ``stage_dir``, or a clear error."""
    if not shard_done(stage_dir, index):
        raise FileNotFoundError(f"{stage_dir}: shard {index} is not committed yet")
    return shard_path(stage_dir, index)


def stage_module(stage: ModuleType | str) -> ModuleType:
    """A stage module, or its name (``"generate"``): names cross process boundaries."""
    if isinstance(stage, str):
        return importlib.import_module(f"labelkit.stages.{stage}")
    return stage


def run_shard(
    stage: ModuleType | str, cfg: Any, plan: StagePlan, out_dir: Path, index: int
) -> ShardResult:
    """Write one shard unless it is committed; failures are recorded, not raised."""
    stage = stage_module(stage)
    if shard_done(out_dir, index):
        entry = read_manifest(out_dir)["shards"][str(index)]
        return ShardResult(index, entry["rows"], entry["bytes"], skipped=True)
    t0, c0 = time.perf_counter(), time.process_time()
    stats: dict = {}
    shard_file = getattr(stage, "shard_file", None)
    path = out_dir / shard_file(plan, index) if shard_file else shard_path(out_dir, index)
    try:
        with ShardWriter(path, stage.SCHEMA) as writer:
            writer.write_rows(stage.shard_rows(cfg, plan, index, stats))
    except Exception:
        err = traceback.format_exc()
        record_failure(out_dir, index, err.strip().splitlines()[-1])
        return ShardResult(index, error=err)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    stats.update(seconds=round(seconds, 3), cpu_seconds=round(cpu, 3))
    commit_shard(out_dir, index, writer.info, stats)
    return ShardResult(index, writer.info.rows, writer.info.bytes, seconds, cpu, stats=stats)


def run_stage(
    stage: ModuleType,
    cfg: Any,
    plan: StagePlan,
    out_dir: Path,
    shards: Iterable[int] | None = None,
    workers: int = 1,
    progress: bool = True,
    recycle_after: int = 8,
) -> StageSummary:
    """Run ``shards`` (default: all) of a planned stage; returns the summary."""
    indices = list(range(plan.num_shards)) if shards is None else list(shards)
    t0 = time.perf_counter()
    results: list[ShardResult] = []
    bar = tqdm(total=len(indices), desc=stage.NAME, unit="shard", disable=not progress)
    if workers <= 1 or len(indices) <= 1:
        for i in indices:
            results.append(_report(run_shard(stage, cfg, plan, out_dir, i)))
            bar.update()
    else:
        from labelkit.executors import LocalExecutor

        executor = LocalExecutor(workers, recycle_after)
        try:
            handles = {executor.submit(stage.NAME, cfg, plan, out_dir, i): i for i in indices}
            while handles:
                for h in executor.wait_any(set(handles)):
                    handles.pop(h)
                    results.append(_report(executor.result(h)))
                    bar.update()
        finally:
            executor.close()
    bar.close()
    results.sort(key=lambda r: r.index)
    return StageSummary(stage.NAME, out_dir, results, time.perf_counter() - t0)


def _report(r: ShardResult) -> ShardResult:
    if r.error:
        log.error("shard %d failed: %s", r.index, r.error.strip().splitlines()[-1])
    return r


def select_shards(num_shards: int, shard: int | None, every: int | None) -> list[int]:
    """``--shard I`` alone: [I]; with ``--num-shards N``: every s with s % N == I; else all."""
    if shard is None:
        if every is not None:
            raise ValueError("--num-shards needs --shard")
        return list(range(num_shards))
    if shard < 0:
        raise ValueError(f"--shard must be >= 0, got {shard}")
    if every is None:
        if shard >= num_shards:
            raise ValueError(f"--shard {shard} is out of range: this stage has {num_shards} shards")
        return [shard]
    if every <= 0 or shard >= every:
        raise ValueError(f"--shard {shard} --num-shards {every}: need 0 <= shard < num-shards")
    return [s for s in range(num_shards) if s % every == shard]
