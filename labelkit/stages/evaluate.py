"""The closed-loop evaluation as a runner stage: one episode per shard.

``labelkit eval`` (``labelkit.evaluation.run_eval``) and every eval cell of a study
run through ``labelkit.runner`` like a build's stages, so they get its executors (the
local pool or Ray, ``--workers``, ``--executor``, ``--address``), its retries, its
progress bar, its orphan handling, its Ctrl-C and its summary.

Shard ``i`` is episode ``(policy, difficulty, episode)`` in report order (``task_of``);
its file is the episode's JSONL log, ``episodes/<policy>/<difficulty>/ep00000.jsonl``,
written to a temporary name and renamed (its ``.timing.json`` first), then entered with
its sha256 and its wall and CPU seconds in ``OUT/manifest.json``. A rerun skips committed
episodes and redoes interrupted ones; ``finalize`` rebuilds ``results.*`` and the
failure chart from the committed logs alone (``results_from_logs``), so a run split over
any number of kills, workers or executors gives the same logs and results (timing
fields apart: ``labelkit.closed_loop.report.TIMING_FIELDS``).

The manifest's config hash leaves out the fields that only say how the run is carried
out (``labelkit.config.RUN_ONLY``: workers, executor, progress, the plan's costs), so a
rerun with other workers resumes; another protocol in the same folder is refused.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

from threadpoolctl import ThreadpoolController

from labelkit.closed_loop.config import EvalConfig
from labelkit.closed_loop.failure_chart import write_failure_chart
from labelkit.closed_loop.metrics import EpisodeMetrics
from labelkit.closed_loop.report import ResultRow, aggregate, csv_text, markdown, results_json
from labelkit.closed_loop.run import (
    EpisodeTask,
    episode_path,
    run_one,
)
from labelkit.closed_loop.scenes import GeneratedScenes
from labelkit.manifest import read_manifest
from labelkit.stages.base import StagePlan, StageSpec
from schemas.io import ShardInfo, sha256_file

STAGE = StageSpec(
    name="eval",
    section="eval",
    config=EvalConfig,
    output="eval",
    sharding="source",
    in_build=False,
    help="closed-loop suction picking with replanning",
    unit="episodes",
)

RESULT_FILES = ("results.md", "results.csv", "results.json", "failures.png")
"""What ``finalize`` writes into the evaluation folder, from the committed logs."""


@dataclasses.dataclass(frozen=True)
class Layout:
    """How shard indices map to episodes: policy-major, then difficulty, then episode."""

    policies: tuple[str, ...]
    difficulties: tuple[str, ...]
    episodes: int
    frames_episodes: int

    @classmethod
    def of(cls, cfg: EvalConfig) -> Layout:
        return cls(tuple(cfg.policies), tuple(cfg.difficulties), cfg.episodes, cfg.frames_episodes)

    @property
    def size(self) -> int:
        return len(self.policies) * len(self.difficulties) * self.episodes

    def task(self, index: int) -> EpisodeTask:
        p, rest = divmod(index, len(self.difficulties) * self.episodes)
        d, e = divmod(rest, self.episodes)
        return EpisodeTask(self.policies[p], self.difficulties[d], e, e < self.frames_episodes)

    def index(self, policy: str, difficulty: str, episode: int) -> int:
        p, d = self.policies.index(policy), self.difficulties.index(difficulty)
        return (p * len(self.difficulties) + d) * self.episodes + episode


def default_scenes(cfg: EvalConfig, out_dir: Path) -> GeneratedScenes:
    """The generator's held-out scenes, kept in ``OUT/scenes`` (absolute, so that workers
    on other nodes of a shared file system find them) unless ``scene_cache`` is false."""
    cache = os.path.abspath(Path(out_dir) / "scenes") if cfg.scene_cache else ""
    return GeneratedScenes(cfg.scene, cfg.base_seed, cfg.fill_rounds, cache)


def prepare(cfg: EvalConfig, out_dir: Path, inputs: dict[str, Path]) -> StagePlan:
    """One shard per episode; every policy is made once here (an unknown or unavailable
    one fails before anything is written) to learn whether it is privileged."""
    from labelkit.closed_loop.policies import make_policy

    privileged = {name: bool(make_policy(name, cfg).privileged) for name in cfg.policies}
    layout = Layout.of(cfg)
    return StagePlan(
        num_shards=layout.size,
        extra={
            "privileged": privileged,
            "_layout": layout,
            "_scenes": default_scenes(cfg, out_dir),
        },
    )


def shard_file(plan: StagePlan, index: int) -> str:
    task = plan.extra["_layout"].task(index)
    return episode_path(Path("."), task).as_posix()


EPISODE_OPENBLAS_THREADS = 1
"""An episode runs numpy's and scipy's OpenBLAS on one thread. Its matrices are small
(the fit's and the contact point's SVDs and least squares), where OpenBLAS's threads
cost CPU and save no time: one hard Fit+SPH episode took 41.2 CPU-s with them and 30.1
under this limit, the same picks, the fit's wall time unchanged (BENCHMARKS.md, "The
fit's cost with one BLAS thread"). The pool's workers are the parallelism. Other BLAS libraries (a
model's, in torch) keep their threads."""


def write_shard(cfg: EvalConfig, plan: StagePlan, index: int, path: Path, stats: dict) -> ShardInfo:
    """Run episode ``index`` and write its log (``run_one``: timings, then the log, each
    renamed into place); the frames and the recording go beside it in the folder."""
    task = plan.extra["_layout"].task(index)
    out_dir = path.parents[3]  # OUT/episodes/<policy>/<difficulty>/epNNNNN.jsonl
    openblas = ThreadpoolController().select(internal_api="openblas")  # numpy's, scipy's
    with openblas.limit(limits=EPISODE_OPENBLAS_THREADS):
        result, _ = run_one(cfg, plan.extra["_scenes"], task, out_dir)
    stats["attempts"] = result.metrics.attempts
    rel = path.relative_to(out_dir).as_posix()
    return ShardInfo(rel, 1, path.stat().st_size, sha256_file(path))


def finalize(cfg: EvalConfig, plan: StagePlan, out_dir: Path) -> None:
    """``results.md``, ``results.csv``, ``results.json`` and ``failures.png`` from the
    committed logs; the rows are kept in ``plan.extra["_rows"]`` for the caller."""
    rows = results_from_logs(cfg, plan, out_dir)
    for name, text in (("results.md", markdown(rows)), ("results.csv", csv_text(rows)),
                       ("results.json", results_json(rows))):  # fmt: skip
        _write_text_atomic(out_dir / name, text)
    write_failure_chart(out_dir / "failures.png", rows)
    plan.extra["_rows"] = rows
    return None


def report(cfg: EvalConfig, plan: StagePlan, out_dir: Path) -> list[str]:
    return [f"results: {out_dir / 'results.md'} (.csv, .json) and {out_dir / 'failures.png'}"]


def results_from_logs(cfg: EvalConfig, plan: StagePlan, out_dir: Path) -> list[ResultRow]:
    """One row per (policy, difficulty), from each committed episode's ``end`` record, its
    ``.timing.json`` (FPS) and its manifest entry (wall and CPU seconds), one episode
    read at a time."""
    layout: Layout = plan.extra["_layout"]
    entries = (read_manifest(out_dir) or {}).get("shards", {})
    protocol = {
        "success_rule": cfg.pick.success_rule,
        "approach": cfg.pick.approach,
        "interval": cfg.interval,
        "refine": cfg.pick.refine,
        "point": cfg.pick.point,
    }
    rows = []
    for policy in layout.policies:
        for difficulty in layout.difficulties:
            metrics, seconds, cpu = [], [], []
            for e in range(layout.episodes):
                index = layout.index(policy, difficulty, e)
                entry = entries[str(index)]
                metrics.append(read_metrics(out_dir / entry["file"]))
                seconds.append(float(entry["stats"].get("seconds", math.nan)))
                cpu.append(float(entry["stats"].get("cpu_seconds", math.nan)))
            privileged = bool(plan.extra["privileged"][policy])
            row = aggregate(policy, difficulty, privileged, metrics, seconds, cpu)
            row.protocol = dict(protocol)
            rows.append(row)
    return rows


_FLOAT_FIELDS = {f.name for f in dataclasses.fields(EpisodeMetrics) if f.type in ("float", float)}


def read_metrics(log: Path) -> EpisodeMetrics:
    """An episode's metrics from its log's ``end`` record (null -> NaN) and its FPS from
    the ``.timing.json`` beside it."""
    last = log.read_bytes().rstrip(b"\n").rsplit(b"\n", 1)[-1]
    end = json.loads(last)
    timing = json.loads(log.with_suffix(".timing.json").read_text())
    values = {}
    for f in dataclasses.fields(EpisodeMetrics):
        if f.name == "fps":
            continue
        value = end[f.name]
        values[f.name] = math.nan if value is None and f.name in _FLOAT_FIELDS else value
    fps = timing.get("fps")
    return EpisodeMetrics(**values, fps=math.nan if fps is None else float(fps))


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def committed_episodes(cfg: EvalConfig, out_dir: Path) -> dict[tuple[str, str], int]:
    """(policy, difficulty) -> episodes of ``cfg`` committed in ``out_dir`` (read only;
    an evaluation of another protocol there counts nothing)."""
    from labelkit.config import config_hash
    from labelkit.manifest import done_shards

    data = read_manifest(out_dir) if Path(out_dir).is_dir() else None
    if not data or data.get("config_hash") != config_hash(cfg):
        return {}
    layout = Layout.of(cfg)
    counts: dict[tuple[str, str], int] = {}
    for index in done_shards(out_dir):
        if index < layout.size:
            task = layout.task(index)
            counts[task.policy, task.difficulty] = counts.get((task.policy, task.difficulty), 0) + 1
    return counts


def plan_text(cfg: EvalConfig, out_dir: Path, title: str = "") -> str:
    """The ``--plan`` of an evaluation into ``out_dir`` (``labelkit.closed_loop.cost``)."""
    from labelkit.closed_loop.cost import estimate, executor_text, format_plan

    cells = estimate(cfg, committed_episodes(cfg, out_dir))
    return format_plan(title or f"eval plan ({out_dir})", cells, cfg.workers, executor_text(cfg))


def print_plan(cfg: EvalConfig, inputs: dict[str, Path], out_dir: Path) -> None:
    """Print the evaluation's plan; nothing is run or written."""
    print(plan_text(cfg, Path(out_dir)))
