"""``run_eval``: every (policy, difficulty, episode) of an ``EvalConfig``, in worker processes.

Output folder::

    OUT/config.json                               the config, pybullet and renderer
    OUT/episodes/<policy>/<difficulty>/ep00000.jsonl       deterministic episode log
    OUT/episodes/<policy>/<difficulty>/ep00000.timing.json policy wall times (s), FPS
    OUT/frames/<policy>/<difficulty>/ep00000/d000.png      optional, plan drawn on frames
    OUT/recordings/<policy>/<difficulty>/ep00000.rrd       optional, Rerun ([eval.record])
    OUT/results.md, results.csv, results.json     one row per (policy, difficulty)
    OUT/failures.png                              failed attempts per episode by cause

Each episode runs in its own pybullet client, in the main process when ``workers`` is 1,
else in a ``spawn`` process pool (pybullet and torch are not fork-safe once threads
exist); results are collected and ordered by (policy, difficulty, episode) whatever
order the workers finish in, so outputs do not depend on ``workers``.
"""

from __future__ import annotations

import json
import multiprocessing
import re
import time
from collections.abc import Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, as_completed, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from generators.bullet import BulletClient
from labelkit.closed_loop.config import EvalConfig
from labelkit.closed_loop.episode import EpisodeResult, run_episode
from labelkit.closed_loop.failure_chart import write_failure_chart
from labelkit.closed_loop.frames import FrameWriter
from labelkit.closed_loop.metrics import EpisodeMetrics
from labelkit.closed_loop.policies import make_policy, refine_mode
from labelkit.closed_loop.report import ResultRow, aggregate, csv_text, markdown, results_json
from labelkit.closed_loop.scenes import GeneratedScenes, SceneSource
from labelkit.config import to_dict
from labelkit.errors import UsageError
from labelkit.orphans import exit_with_parent
from labelkit.viz.episode import recorder_for
from schemas.progress import bars_enabled
from schemas.records import DIFFICULTIES

PLANNER_STREAM = 1
"""Spawn key of the planner's generator, apart from the scene's (the generator's seed)."""


@dataclass(frozen=True)
class EpisodeTask:
    policy: str
    difficulty: str
    episode: int
    frames: bool


@dataclass
class EpisodeSummary:
    """What a worker sends back: metrics, wall and CPU seconds (the worker process's own,
    scene build included), and whether the policy is privileged."""

    task: EpisodeTask
    metrics: EpisodeMetrics
    seconds: float
    privileged: bool
    cpu_seconds: float = float("nan")


@dataclass
class EvalReport:
    """The results of ``run_eval``: one row per (policy, difficulty), and where they went."""

    rows: list[ResultRow]
    out_dir: Path

    def __str__(self) -> str:
        return f"closed-loop results in {self.out_dir}\n\n{markdown(self.rows)}"


def planner_rng(base_seed: int, difficulty: str, episode: int) -> np.random.Generator:
    """The planner's generator of one episode (same for every policy; only random uses it)."""
    seq = np.random.SeedSequence(
        [base_seed, DIFFICULTIES.index(difficulty), episode, PLANNER_STREAM]
    )
    return np.random.default_rng(seq)


def policy_slug(name: str) -> str:
    """A file-system-safe folder name for a policy spec (``model:a/b.pt`` -> ``model_a_b.pt``)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)


def episode_path(out_dir: Path, task: EpisodeTask) -> Path:
    return (
        out_dir
        / "episodes"
        / policy_slug(task.policy)
        / task.difficulty
        / f"ep{task.episode:05d}.jsonl"
    )


def recording_path(out_dir: Path | None, task: EpisodeTask) -> Path | None:
    """``OUT/recordings/<policy>/<difficulty>/ep00000.rrd`` (``[eval.record]``)."""
    if out_dir is None:
        return None
    name = f"ep{task.episode:05d}.rrd"
    return out_dir / "recordings" / policy_slug(task.policy) / task.difficulty / name


def run_one(
    cfg: EvalConfig, scenes: SceneSource, task: EpisodeTask, out_dir: Path | None
) -> tuple[EpisodeResult, bool]:
    """Build the scene, run the episode, write its log (when ``out_dir``); (result, privileged)."""
    policy = make_policy(task.policy, cfg)
    with BulletClient(cfg.scene.renderer) as client:
        world = scenes.build(client, task.difficulty, task.episode)
        seed = scenes.seed(task.difficulty, task.episode)
        header = {
            "policy": task.policy,
            "difficulty": task.difficulty,
            "episode": task.episode,
            "scene_seed": seed,
            "interval": cfg.interval,
            "renderer": client.renderer,
            "success_rule": cfg.pick.success_rule,
            "approach": cfg.pick.approach,
        }
        if not policy.privileged:
            header["refine"] = refine_mode(policy, cfg)
        sink = None
        if task.frames and out_dir is not None:
            folder = out_dir / "frames" / policy_slug(task.policy) / task.difficulty
            sink = FrameWriter(folder / f"ep{task.episode:05d}")
        rng = planner_rng(cfg.base_seed, task.difficulty, task.episode)
        key = f"{task.difficulty}-e{task.episode:05d}"
        with recorder_for(cfg.record, task.episode, recording_path(out_dir, task), header) as rec:
            result = run_episode(world, policy, cfg, rng, header, key, sink, rec)
    if out_dir is not None:
        result.write(episode_path(out_dir, task))
    return result, bool(policy.privileged)


def _worker(
    cfg: EvalConfig, scenes: SceneSource, task: EpisodeTask, out_dir: Path
) -> EpisodeSummary:
    t0, c0 = time.perf_counter(), time.process_time()
    result, privileged = run_one(cfg, scenes, task, out_dir)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return EpisodeSummary(task, result.metrics, wall, privileged, cpu)


MAX_EPISODES = 100_000
"""Most episodes per (policy, difficulty) one run accepts, as builds bound their samples
(a hard episode costs about a CPU-minute: 100,000 are some 1,800 core-hours)."""


def check_episodes(episodes: int, flag: str = "episodes") -> None:
    if episodes > MAX_EPISODES:
        raise UsageError(
            f"{flag} {episodes}: more than the {MAX_EPISODES:,} episodes per policy and "
            "difficulty one run accepts; split the evaluation into several runs"
        )


def tasks_of(cfg: EvalConfig) -> Iterator[EpisodeTask]:
    """Every episode of the run, in report order, made one at a time (never all in memory)."""
    for p in cfg.policies:
        for d in cfg.difficulties:
            for e in range(cfg.episodes):
                yield EpisodeTask(p, d, e, frames=e < cfg.frames_episodes)


def run_eval(cfg: EvalConfig, out_dir: str | Path, scenes: SceneSource | None = None) -> EvalReport:
    """Run the evaluation and write logs and tables under ``out_dir``.

    scenes: defaults to ``GeneratedScenes(cfg.scene, cfg.base_seed)``; tests pass
    hand-built ``BoxScenes``.
    """
    check_episodes(cfg.episodes)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if scenes is None:
        cache = str(out / "scenes") if cfg.scene_cache else ""
        scenes = GeneratedScenes(cfg.scene, cfg.base_seed, cfg.fill_rounds, cache)
    for name in cfg.policies:  # fail fast on an unknown or unavailable policy
        make_policy(name, cfg)
    _write_config(cfg, out)
    tasks = tasks_of(cfg)
    summaries = _run_tasks(cfg, scenes, tasks, out)  # tasks: a lazy iterator
    rows = _rows(cfg, summaries)
    (out / "results.md").write_text(markdown(rows))
    (out / "results.csv").write_text(csv_text(rows))
    (out / "results.json").write_text(results_json(rows))
    write_failure_chart(out / "failures.png", rows)
    return EvalReport(rows, out)


def _run_tasks(
    cfg: EvalConfig, scenes: SceneSource, tasks: Iterable[EpisodeTask], out: Path
) -> dict:
    done: dict[EpisodeTask, EpisodeSummary] = {}
    total = len(cfg.policies) * len(cfg.difficulties) * cfg.episodes
    bar = tqdm(total=total, desc="eval episodes", unit="ep", disable=not bars_enabled(cfg.progress))
    with bar:
        if cfg.workers == 1:
            for task in tasks:
                done[task] = _worker(cfg, scenes, task, out)
                bar.update(1)
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(
                max_workers=cfg.workers, mp_context=ctx, initializer=exit_with_parent
            ) as pool:
                for summary in _windowed(pool, cfg, scenes, tasks, out, 4 * cfg.workers):
                    done[summary.task] = summary
                    bar.update(1)
    return done


def _windowed(pool, cfg, scenes, tasks: Iterable[EpisodeTask], out: Path, window: int):
    """Summaries as they finish, with at most ``window`` episodes submitted at a time."""
    pending = set()
    for task in tasks:
        pending.add(pool.submit(_worker, cfg, scenes, task, out))
        if len(pending) >= window:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            yield from (f.result() for f in finished)
    for future in as_completed(pending):
        yield future.result()


def _rows(cfg: EvalConfig, summaries: dict[EpisodeTask, EpisodeSummary]) -> list[ResultRow]:
    rows = []
    protocol = {
        "success_rule": cfg.pick.success_rule,
        "approach": cfg.pick.approach,
        "interval": cfg.interval,
        "refine": cfg.pick.refine,
    }
    for policy in cfg.policies:
        for difficulty in cfg.difficulties:
            group = [
                s for t, s in summaries.items() if t.policy == policy and t.difficulty == difficulty
            ]
            group.sort(key=lambda s: s.task.episode)
            row = aggregate(
                policy,
                difficulty,
                group[0].privileged,
                [s.metrics for s in group],
                [s.seconds for s in group],
                [s.cpu_seconds for s in group],
            )
            row.protocol = dict(protocol)
            rows.append(row)
    return rows


def _write_config(cfg: EvalConfig, out: Path) -> None:
    import pybullet

    info = {
        "config": to_dict(cfg),
        "pybullet_api_version": pybullet.getAPIVersion(),
        "numpy": np.__version__,
    }
    (out / "config.json").write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")
