"""``labelkit build``: every stage of one config, shard by shard, resumable.

Layout: ``OUT/generate``, ``OUT/annotate``, ``OUT/label`` and the export in
``OUT/benchmark``. The per-shard stages keep generate's shard indices, so the graph
is a set of chains ``generate[i] -> annotate[i] -> label[i]``: a shard is submitted
as soon as the shard it reads is committed, and labelling starts while rendering
goes on. ``aggregate`` needs every label shard (splits are made over all scenes), so
its shards run last, then the dataset card is written.

Crash safety comes from the stages: a shard is renamed into place and then entered
in its manifest under a lock, and a rerun skips entries whose file is present. Kill
the driver or a worker at any point and run the same command again: interrupted
shards are redone, committed ones are kept, the result is byte-identical.

Executors:
- ``local`` (default): a process pool of ``--workers`` processes (default: the
  cores), each recycled after ``recycle_after`` shards (long-lived PyBullet / Mesa
  processes leak and slow down), one Mesa thread each.
- ``ray``: the same shard function as Ray tasks with ``num_cpus`` each, retried
  ``max_retries`` times when a worker or node dies and on application errors (every
  stage is idempotent); ``--address`` joins a cluster, default a local instance.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from labelkit.config import ConfigError, config_hash, load_toml, to_dict
from labelkit.executors import LocalExecutor, RayExecutor
from labelkit.manifest import done_shards
from labelkit.stages.base import SUMMARY_STATS, ShardResult, StagePlan, open_stage, stage_module

log = logging.getLogger("labelkit.build")

CHAIN = ("generate", "annotate", "label")
STAGES = (*CHAIN, "aggregate")
OUTPUT_DIRS = {
    "generate": "generate",
    "annotate": "annotate",
    "label": "label",
    "aggregate": "benchmark",
}
INPUT_OF = {"annotate": ("scenes", "generate"), "label": ("annotated", "annotate")}


@dataclass
class BuildConfig:
    """The ``[build]`` section (executor settings; none of them changes the output).

    workers: processes (0 = the machine's cores). recycle_after: shards per worker
    process before it is replaced. max_retries: Ray task retries.
    est_core_seconds_per_sample / est_bytes_per_sample: used by ``--plan`` before any
    shard has run (measured figures in BENCHMARKS.md); later plans use the manifests.
    """

    workers: int = 0
    recycle_after: int = 8
    max_retries: int = 3
    est_core_seconds_per_sample: float = 0.37
    est_bytes_per_sample: float = 0.85e6

    def __post_init__(self) -> None:
        if self.workers < 0:
            raise ValueError(f"workers: must be >= 0, got {self.workers}")
        if self.recycle_after < 1:
            raise ValueError(f"recycle_after: must be >= 1, got {self.recycle_after}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries: must be >= 0, got {self.max_retries}")


@dataclass
class BuildOptions:
    config: Path
    out: Path
    executor: str = "local"
    workers: int | None = None
    address: str | None = None
    stages: list[str] | None = None
    plan_only: bool = False
    overrides: list[str] = field(default_factory=list)
    on_change: str = "refuse"
    """What to do when OUT holds a build of another config: ``refuse`` (exit 2), or
    ``new`` to build into ``OUT-<config hash>`` instead."""
    progress: bool = True


@dataclass
class StageConfigs:
    generate: Any
    annotate: Any
    label: Any
    aggregate: Any
    build: BuildConfig


def load_stage_configs(path: Path, overrides: list[str]) -> StageConfigs:
    """All sections of a build config; ``--set generate.sim.width=320`` addresses one."""
    from labelkit.config import apply_override, from_dict
    from labelkit.stages.aggregate import AggregateConfig
    from labelkit.stages.annotate import AnnotateConfig
    from labelkit.stages.generate import GenerateConfig
    from labelkit.stages.label import LabelStageConfig

    data = load_toml(path)
    for item in overrides:
        apply_override(data, item)
    known = {"generate", "annotate", "label", "aggregate", "build", "train", "eval"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{path}: unknown section [{unknown[0]}]; expected {sorted(known)}")
    make = lambda cls, name: from_dict(cls, data.get(name, {}), where=f"{path} [{name}]")  # noqa: E731
    return StageConfigs(
        generate=make(GenerateConfig, "generate"),
        annotate=make(AnnotateConfig, "annotate"),
        label=make(LabelStageConfig, "label"),
        aggregate=make(AggregateConfig, "aggregate"),
        build=make(BuildConfig, "build"),
    )


# --- the driver --------------------------------------------------------------------------


@dataclass
class _StageState:
    name: str
    cfg: Any
    plan: StagePlan | None
    out: Path
    bar: Any = None
    done: set = field(default_factory=set)
    results: list = field(default_factory=list)


def _stage_dir(out: Path, stage: str) -> Path:
    return out / OUTPUT_DIRS[stage]


def run_build(opts: BuildOptions) -> int:
    cfgs = load_stage_configs(opts.config, opts.overrides)
    stages = opts.stages or list(STAGES)
    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise ConfigError(
            f"--stages: unknown stage {bad[0]!r}; expected some of {', '.join(STAGES)}"
        )
    if opts.plan_only:
        print(format_plan(cfgs, opts.out))
        return 0
    if opts.on_change == "new" and _holds_other_config(cfgs, opts.out):
        digest = config_hash(to_dict(cfgs))[:8]
        opts.out = opts.out.with_name(f"{opts.out.name}-{digest}")
        print(f"{opts.config}: config changed; building into {opts.out}")
    workers = opts.workers or cfgs.build.workers or os.cpu_count() or 1
    executor = (
        RayExecutor(workers, opts.address, cfgs.build.max_retries)
        if opts.executor == "ray"
        else LocalExecutor(workers, cfgs.build.recycle_after)
    )
    t0 = time.perf_counter()
    try:
        states = _run_chain(cfgs, opts, stages, executor)
        if "aggregate" in stages and not any(s.results and _failed(s) for s in states.values()):
            states["aggregate"] = _run_aggregate(cfgs, opts, executor)
    finally:
        executor.close()
    return _summarise(states, time.perf_counter() - t0, opts)


def _holds_other_config(cfgs: StageConfigs, out: Path) -> bool:
    from labelkit.manifest import read_manifest

    for stage in CHAIN:
        data = read_manifest(_stage_dir(out, stage))
        if data is not None and data.get("config_hash") != config_hash(getattr(cfgs, stage)):
            return True
    return False


def _failed(state: _StageState) -> list[ShardResult]:
    return [r for r in state.results if r.error]


def _open(stage: str, cfg: Any, out: Path) -> tuple[StagePlan, Path]:
    stage_out = _stage_dir(out, stage)
    inputs = {}
    if stage in INPUT_OF:
        key, upstream = INPUT_OF[stage]
        inputs[key] = _stage_dir(out, upstream)
    return open_stage(stage_module(stage), cfg, stage_out, inputs), stage_out


def _run_chain(cfgs: StageConfigs, opts: BuildOptions, stages: list[str], executor) -> dict:
    states: dict[str, _StageState] = {}
    rows: list[int] = []
    for name in CHAIN:
        if name not in stages:
            continue
        cfg = getattr(cfgs, name)
        plan, stage_out = _open(name, cfg, opts.out)
        # annotate and label shard i hold the samples of generate shard i
        rows = plan.rows_per_shard = plan.rows_per_shard or rows
        state = _StageState(name, cfg, plan, stage_out)
        state.done = done_shards(stage_out)
        total = sum(plan.rows_per_shard) if plan.rows_per_shard else None
        state.bar = tqdm(
            total=total or plan.num_shards,
            desc=f"{name:9s}",
            unit="sample" if total else "shard",
            disable=not opts.progress,
            initial=_rows_done(plan, state.done) if total else len(state.done),
        )
        states[name] = state
    active = [n for n in CHAIN if n in states]
    if not active:
        return states
    pending: dict = {}
    n_shards = states[active[0]].plan.num_shards

    def ready(name: str, i: int) -> bool:
        k = active.index(name)
        return k == 0 or i in states[active[k - 1]].done

    submitted: set[tuple[str, int]] = set()

    def submit_ready() -> None:
        for name in active:
            st = states[name]
            for i in range(n_shards):
                key = (name, i)
                if key in submitted or i in st.done or not ready(name, i):
                    continue
                submitted.add(key)
                pending[executor.submit(name, st.cfg, st.plan, st.out, i)] = key

    submit_ready()
    while pending:
        _collect_finished(executor, pending, states)
        submit_ready()
    for st in states.values():
        st.bar.close()
    return states


def _collect_finished(executor, pending: dict, states: dict[str, _StageState]) -> None:
    """Wait for at least one shard of ``pending`` (handle -> (stage, index)) and record it."""
    for handle in executor.wait_any(set(pending)):
        name, i = pending.pop(handle)
        result = executor.result(handle)
        result.index = i
        st = states[name]
        st.results.append(result)
        if result.error:
            log.error("%s shard %d failed: %s", name, i, result.error.strip().splitlines()[-1])
        else:
            st.done.add(i)
            st.bar.update(st.plan.rows_per_shard[i] if st.plan.rows_per_shard else 1)


def _rows_done(plan: StagePlan, done: set) -> int:
    return sum(plan.rows_per_shard[i] for i in done if i < len(plan.rows_per_shard))


def _run_aggregate(cfgs: StageConfigs, opts: BuildOptions, executor) -> _StageState:
    stage = stage_module("aggregate")
    plan = open_stage(
        stage,
        cfgs.aggregate,
        _stage_dir(opts.out, "aggregate"),
        {"labels": _stage_dir(opts.out, "label")},
    )
    out = _stage_dir(opts.out, "aggregate")
    st = _StageState("aggregate", cfgs.aggregate, plan, out, done=done_shards(out))
    st.bar = tqdm(
        total=sum(plan.rows_per_shard),
        initial=_rows_done(plan, st.done),
        desc="aggregate",
        unit="sample",
        disable=not opts.progress,
    )
    pending = {
        executor.submit("aggregate", cfgs.aggregate, plan, out, i): ("aggregate", i)
        for i in range(plan.num_shards)
        if i not in st.done
    }
    while pending:
        _collect_finished(executor, pending, {"aggregate": st})
    st.bar.close()
    if len(st.done) == plan.num_shards:
        stage.finalize(cfgs.aggregate, plan, out)
    return st


def _summarise(states: dict, wall: float, opts: BuildOptions) -> int:
    lines = ["", f"build summary ({opts.out})"]
    failures = 0
    for name, st in states.items():
        ran = [r for r in st.results if not r.error and not r.skipped]
        fails = _failed(st)
        failures += len(fails)
        rows = sum(r.rows for r in ran)
        cpu = sum(r.cpu_seconds for r in ran)
        size = sum(r.bytes for r in ran)
        cost = sum(float(r.stats.get("cost_usd", 0.0)) for r in ran)
        lines.append(
            f"  {name:9s} {len(st.done)}/{st.plan.num_shards} shards, {rows} new rows, "
            f"{len(fails)} failed, {cpu / 3600:.3f} core-h, {size / 1e6:.1f} MB"
            + (f", ${cost:.2f}" if cost else "")
        )
        counts = {
            k: sum(float(r.stats.get(k, 0)) for r in ran)
            for k in SUMMARY_STATS
            if k != "cost_usd" and any(k in r.stats for r in ran)
        }
        if counts:
            lines.append(
                "            "
                + ", ".join(f"{k.replace('_', ' ')} {v:g}" for k, v in counts.items())
            )
        for r in fails:
            lines.append(f"    shard {r.index}: {r.error.strip().splitlines()[-1]}")
    lines.append(f"  wall time {wall:.1f} s")
    if "aggregate" in states and (opts.out / "benchmark" / "README.md").is_file():
        lines.append(
            f"  benchmark: {opts.out / 'benchmark'} (dataset card: {opts.out / 'benchmark' / 'README.md'})"
        )
    if failures:
        lines.append(f"  {failures} shard(s) failed; rerun the same command to retry them")
    print("\n".join(lines))
    return 1 if failures else 0


def _measured_costs(out: Path, build: BuildConfig) -> tuple[float, float, str]:
    """(core-s, bytes) per sample from committed generate shards of ``out``, else the config's."""
    from labelkit.manifest import read_manifest

    data = read_manifest(_stage_dir(out, "generate")) or {}
    done = [s for s in data.get("shards", {}).values() if s.get("status") == "done"]
    rows = sum(s["rows"] for s in done)
    if rows:
        cpu = sum(s.get("stats", {}).get("cpu_seconds", 0.0) for s in done)
        size = sum(s["bytes"] for s in done)
        return cpu / rows, size / rows, f"measured over {rows} samples in {out}"
    return build.est_core_seconds_per_sample, build.est_bytes_per_sample, "[build] estimate"


def format_plan(cfgs: StageConfigs, out: Path) -> str:
    """Shards, samples, core-hours, disk and VLM cost of a config, without running anything."""
    from labelkit.stages.label import estimate_cost

    g = cfgs.generate
    table = g.shard_table()
    samples = g.num_samples()
    per_difficulty = {d: n for d, n in g.samples.items() if n}
    scenes = sum(g.num_scenes(d) for d in per_difficulty)
    per_sample, per_bytes, source = _measured_costs(out, cfgs.build)
    core_s = samples * per_sample
    disk = samples * per_bytes
    cost = estimate_cost(cfgs.label, samples)
    lines = [
        f"plan for {out} (config {config_hash(to_dict(cfgs.generate))[:8]})",
        f"  scenes        {scenes} ("
        + ", ".join(f"{d} {g.num_scenes(d)}" for d in per_difficulty)
        + f"; {g.sim.states_per_scene} rollout states per scene)",
        f"  samples       {samples} ("
        + ", ".join(f"{d} {n}" for d, n in per_difficulty.items())
        + ")",
        f"  split         val {cfgs.aggregate.val_samples} samples (whole scenes), train the rest",
        f"  shards        {len(table)} per stage ({g.scenes_per_shard} scenes each)",
        f"  core-hours    {core_s / 3600:.1f} (generate at {per_sample:.3f} core-s per sample, {source})",
        f"  wall time     {core_s / 3600 / (os.cpu_count() or 1):.1f} h on {os.cpu_count()} cores; "
        f"{core_s / 3600 / 64:.2f} h on 64",
        f"  disk          {disk / 1e9:.1f} GB benchmark + {disk / 1e9:.1f} GB generate/ "
        f"({per_bytes / 1e6:.2f} MB per sample, {source})",
        f"  VLM requests  {cost.requests} ({cost.describe()})",
    ]
    return "\n".join(lines)
