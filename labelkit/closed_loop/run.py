"""One closed-loop episode of an evaluation (``run_one``) and the evaluation folder's layout;
``labelkit.stages.evaluate.run_eval`` runs every (policy, difficulty, episode) of an
``EvalConfig`` through the runner.

Output folder::

    OUT/config.json                               the config, pybullet and renderer
    OUT/episodes/<policy>/<difficulty>/ep00000.jsonl       deterministic episode log
    OUT/episodes/<policy>/<difficulty>/ep00000.timing.json policy wall times (s), FPS
    OUT/frames/<policy>/<difficulty>/ep00000/d000.png      optional, plan drawn on frames
    OUT/recordings/<policy>/<difficulty>/ep00000.rrd       optional, Rerun ([eval.record])
    OUT/results.md, results.csv, results.json     one row per (policy, difficulty)
    OUT/failures.png                              failed attempts per episode by cause

    OUT/manifest.json                             every committed episode log: file,
                                                  bytes, sha256, wall and CPU seconds
    OUT/scenes/<difficulty>/ep00000-<key>.npz     scene snapshots (``scene_cache``)

Each episode runs in its own pybullet client, as one shard of the runner's ``eval``
stage (``labelkit.stages.evaluate``): in this process for one local worker, else in the
runner's local pool or on Ray (``cfg.executor``). An episode's log is committed in the
manifest once it is whole; a rerun (after a kill, a Ctrl-C, a failed episode) skips the
committed ones and rebuilds the tables from the logs, ordered by (policy, difficulty,
episode), so outputs depend neither on ``workers`` nor on how the run was split.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from generators.bullet import BulletClient
from labelkit.closed_loop.config import EvalConfig
from labelkit.closed_loop.episode import EpisodeResult, run_episode
from labelkit.closed_loop.frames import FrameWriter
from labelkit.closed_loop.policies import make_policy, refine_mode
from labelkit.closed_loop.report import ResultRow, markdown
from labelkit.closed_loop.scenes import SceneSource
from labelkit.config import to_dict
from labelkit.errors import UsageError
from labelkit.viz.episode import recorder_for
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
class EvalReport:
    """The results of ``run_eval``: one row per (policy, difficulty), where they went, and
    the runner's summary (episodes run and already done, core-hours, wall time)."""

    rows: list[ResultRow]
    out_dir: Path
    summary: str = ""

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


def write_config(cfg: EvalConfig, out: Path) -> None:
    import os

    import pybullet

    info = {
        "config": to_dict(cfg),
        "pybullet_api_version": pybullet.getAPIVersion(),
        "numpy": np.__version__,
    }
    tmp = out / f".config.json.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, out / "config.json")
