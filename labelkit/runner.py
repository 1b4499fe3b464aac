"""The shard runner: one or several chained stages on an executor, resumable.

Every command that writes shards goes through ``run_chain``: ``labelkit build`` with
the chain ``generate -> annotate -> label -> aggregate``, a single-stage command
(``labelkit label ...``, ``labelkit cache ...``, ``labelkit noise ...``) with a chain of
one (``run_one``, given the plan the command made). The runner

- opens each stage (``prepare`` + manifest check) before any shard runs, except a
  ``gather`` stage, which is opened once the stages it reads are complete;
- submits shard i of a ``follow`` stage as soon as shard i of the stage it reads is
  committed, so labelling starts while rendering goes on;
- never lets one failed shard stop the others (the executor retries where it can);
- shows one progress bar per stage and ends with one summary (``RunReport.format``);
- runs each stage's ``finalize`` (the dataset card) once all its shards are committed.

Crash safety comes from ``labelkit.stages.base.run_shard``: a shard is renamed into
place and then entered in its manifest under a lock, and a rerun skips entries whose
file is present. Kill the driver or a worker at any point and run the same command
again: interrupted shards are redone, committed ones are kept.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from tqdm import tqdm

from labelkit.manifest import clean_orphans, done_shards
from labelkit.stages.base import ShardResult, StagePlan, open_stage
from labelkit.stages.registry import stage_module
from schemas.progress import bars_enabled

log = logging.getLogger("labelkit.runner")

SUMMARY_STATS = (
    "scenes",
    "objects",
    "fallen",
    "settle_timeouts",
    "unfitted",
    "flagged_fits",
    "labels",
    "valid",
    "invalid",
    "sent",
    "cache_hits",
    "cost_usd",
    "flagged",
    "excluded",
    "no_valid_label",
    "physics_samples",
    "physics_trials",
    "frames",
    "skipped_frames",
    "ids_out_of_range",
)
"""Per-shard counters that summaries add up and print when a stage reports them."""


@dataclass
class StageRun:
    """One stage of a chain.

    name: registered stage name. cfg: its config. out: its output folder.
    inputs: input key -> folder (``STAGE.reads``'s keys). shards: the indices to run
    (None: all). The runner fills the rest.
    """

    name: str
    cfg: Any
    out: Path
    inputs: dict[str, Path] = field(default_factory=dict)
    shards: list[int] | None = None
    module: ModuleType | None = None
    plan: StagePlan | None = None
    done: set[int] = field(default_factory=set)
    results: list[ShardResult] = field(default_factory=list)
    bar: Any = None
    card: Path | None = None
    opened: bool = False

    @property
    def failed(self) -> list[ShardResult]:
        return [r for r in self.results if r.error]

    @property
    def complete(self) -> bool:
        return self.plan is not None and len(self.done) >= self.plan.num_shards

    def wanted(self) -> list[int]:
        n = self.plan.num_shards if self.plan else 0
        return list(range(n)) if self.shards is None else [i for i in self.shards if i < n]


def open_run(run: StageRun, upstream: StageRun | None, progress: bool) -> None:
    """Plan ``run`` unless planned, create (or check) its manifest, find its committed
    shards and start its progress bar."""
    run.module = stage_module(run.name)
    if run.opened:
        return
    run.plan = open_stage(run.module, run.cfg, run.out, run.inputs, plan=run.plan)
    run.opened = True
    up_rows = upstream.plan.rows_per_shard if upstream and upstream.plan else []
    if not run.plan.rows_per_shard and len(up_rows) == run.plan.num_shards:
        run.plan.rows_per_shard = list(up_rows)  # shard i holds the samples of shard i
    clean_orphans(run.out)
    run.done = done_shards(run.out, verify=True)  # a damaged committed shard is redone
    rows = run.plan.rows_per_shard
    wanted = run.wanted()
    by_rows = bool(rows) and len(rows) == run.plan.num_shards
    run.bar = tqdm(
        total=sum(rows[i] for i in wanted) if by_rows else len(wanted),
        initial=sum(rows[i] for i in wanted if i in run.done)
        if by_rows
        else len(run.done & set(wanted)),
        desc=f"{run.name:9s}",
        unit="sample" if by_rows else "shard",
        disable=not bars_enabled(progress),
    )


def run_one(
    stage_name: str,
    cfg,
    out: Path,
    inputs: dict[str, Path],
    shards: list[int] | None = None,
    workers: int = 1,
    progress: bool = True,
    plan: StagePlan | None = None,
) -> RunReport:
    """One stage as a chain of one, on the local pool (in-process for one worker).

    ``shards``: the shard indices to run (None: all of them); the stage's ``finalize``
    runs once every shard is committed. ``plan``: the stage's ``prepare`` result when
    the caller has it already (``labelkit.commands.cmd_stage`` plans once, to select
    the shards); otherwise it is planned here, before anything is written.
    """
    from labelkit.executors import make_executor

    run = StageRun(stage_name, cfg, Path(out), inputs)
    run.plan = plan or stage_module(stage_name).prepare(cfg, Path(out), inputs)
    if shards is not None:
        run.shards = shards
    open_run(run, None, progress=progress)  # the manifest, and a bar for the chosen shards
    executor = make_executor("local", workers, inline_one=True)
    try:
        return run_chain([run], executor, progress=progress)
    except KeyboardInterrupt:
        executor.terminate()  # Ctrl-C: end the workers now, not after their shards
        raise
    finally:
        executor.close()


def run_chain(
    runs: list[StageRun],
    executor,
    progress: bool = True,
    on_commit: Callable[[StageRun, int], None] | None = None,
) -> RunReport:
    """Run the stages of ``runs`` (each after the ones it reads) on ``executor``."""
    t0 = time.perf_counter()
    by_name = {r.name: r for r in runs}

    def upstream_of(run: StageRun) -> list[StageRun]:
        reads = stage_module(run.name).STAGE.reads.values()
        return [by_name[n] for n in reads if n in by_name]

    for run in runs:
        ups = upstream_of(run)
        if not run.opened and (stage_module(run.name).STAGE.sharding != "gather" or not ups):
            open_run(run, ups[0] if ups else None, progress)

    pending: dict[Any, tuple[StageRun, int]] = {}
    submitted: set[tuple[str, int]] = set()
    readers = {r.name: [d for d in runs if r in upstream_of(d)] for r in runs}
    wanted = {r.name: set(r.wanted()) for r in runs if r.plan is not None}

    def try_submit(run: StageRun, i: int) -> None:
        key = (run.name, i)
        if key in submitted or i in run.done or i not in wanted[run.name]:
            return
        ups = upstream_of(run)
        if stage_module(run.name).STAGE.sharding == "gather":
            ready = all(up.complete and not up.failed for up in ups)  # shard i reads them all
        else:
            ready = all(i in up.done for up in ups)  # shard i reads shard i of each input
        if ready:
            submitted.add(key)
            pending[executor.submit(run.name, run.cfg, run.plan, run.out, i)] = (run, i)

    def open_gathers() -> None:
        for run in runs:
            ups = upstream_of(run)
            if run.plan is not None or not ups:
                continue
            if all(u.plan is not None and u.complete and not u.failed for u in ups):
                open_run(run, ups[0], progress)
                wanted[run.name] = set(run.wanted())
                for i in run.wanted():
                    try_submit(run, i)

    for run in runs:  # everything ready now; later, only the readers of a committed shard
        if run.plan is not None:
            for i in run.wanted():
                try_submit(run, i)
    open_gathers()
    while pending:
        for handle in executor.wait_any(pending):
            run, i = pending.pop(handle)
            result = executor.result(handle)
            result.index = i
            run.results.append(result)
            if result.error:
                log.error(
                    "%s shard %d failed: %s", run.name, i, result.error.strip().splitlines()[-1]
                )
                continue
            run.done.add(i)
            rows = run.plan.rows_per_shard
            run.bar.update(rows[i] if rows and len(rows) == run.plan.num_shards else 1)
            if on_commit is not None:
                on_commit(run, i)
            for reader in readers[run.name]:
                if reader.plan is not None:
                    try_submit(reader, i)
            if run.complete:
                open_gathers()
    notes: list[str] = []
    for run in runs:
        if run.bar is not None:
            run.bar.close()
        finalize = getattr(run.module, "finalize", None)
        if finalize is not None and run.complete and not run.failed:
            run.card = finalize(run.cfg, run.plan, run.out)
        report = getattr(run.module, "report", None)
        if report is not None and run.complete and not run.failed:
            notes += report(run.cfg, run.plan, run.out)
    return RunReport(runs, time.perf_counter() - t0, notes=notes)


@dataclass
class RunReport:
    """What a chain did: per stage the shard results; ``format()`` is the summary."""

    runs: list[StageRun]
    wall_seconds: float
    title: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def failures(self) -> int:
        return sum(len(r.failed) for r in self.runs)

    def stat(self, stage: str, key: str) -> float:
        run = next(r for r in self.runs if r.name == stage)
        return sum(float(x.stats.get(key, 0.0)) for x in run.results if not x.error)

    def format(self) -> str:
        lines = [self.title] if self.title else []
        for run in self.runs:
            lines += _stage_lines(run)
        lines.append(f"  wall time {self.wall_seconds:.1f} s")
        for run in self.runs:
            if run.card is not None:
                folder = run.module.STAGE.folder
                lines.append(f"  {folder}: {run.out} (dataset card: {run.card})")
        lines += [f"  {n}" for n in self.notes]
        failed = [r for run in self.runs for r in run.failed]
        on_input = sum(r.bad_input for r in failed)
        if on_input:
            lines.append(
                f"  {on_input} shard(s) failed on their inputs (named above); repair or rebuild "
                "those inputs, then rerun the same command"
            )
        if len(failed) > on_input:
            lines.append(
                f"  {len(failed) - on_input} shard(s) failed; rerun the same command to retry them"
            )
        return "\n".join(lines)


def _stage_lines(run: StageRun) -> list[str]:
    if run.plan is None:
        return [f"  {run.name:9s} not run: the stages it reads are incomplete -> {run.out}"]
    ran = [r for r in run.results if not r.error and not r.skipped]
    fails = run.failed
    rows = sum(r.rows for r in ran)
    cpu = sum(r.cpu_seconds for r in ran)
    size = sum(r.bytes for r in ran)
    cost = sum(float(r.stats.get("cost_usd", 0.0)) for r in ran)
    unit = stage_module(run.name).STAGE.unit
    lines = [
        f"  {run.name:9s} {len(run.done)}/{run.plan.num_shards} {unit} ({len(ran)} written, "
        f"{len(run.done) - len(ran)} already done, {len(fails)} failed), {rows} new rows, {size / 1e6:.1f} MB, "
        f"{cpu / 3600:.3f} core-h" + (f", ${cost:.2f}" if cost else "") + f" -> {run.out}"
    ]
    counts = {
        k: sum(float(r.stats.get(k, 0)) for r in ran)
        for k in SUMMARY_STATS
        if k != "cost_usd" and any(k in r.stats for r in ran)
    }
    if counts:
        lines.append(
            "            "
            + ", ".join(f"{k.replace('_', ' ')} {_fmt(v)}" for k, v in counts.items())
        )
    for r in fails:
        lines.append(f"    {unit.rstrip('s')} {r.index} failed: {r.error.strip().splitlines()[-1]}")
    return lines


def _fmt(v: float) -> str:
    return f"{v:.2f}" if v != int(v) else str(int(v))
