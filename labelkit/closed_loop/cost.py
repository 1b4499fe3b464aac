"""What an evaluation will cost, before it runs: ``labelkit eval --plan`` and ``study --plan``.

``EvalCost`` (``[eval.cost]``) holds measured figures per episode; ``estimate`` turns an
``EvalConfig`` into episodes per cell, CPU-hours, wall time on the given workers and disk.

CPU model, per policy kind (``policy_kind``):

- ``gt``: the privileged heuristics (``sph``, ``random``, ``distance``, ``height``) read
  true boxes and render nothing, so their cost does not depend on the image size:
  ``cpu_s_gt[difficulty]``.
- ``image``: every other policy (``fit:*``, ``model:*``, ``vlm*``) renders a frame per
  decision and reads it. ``cpu_s_image`` was measured with Fit+SPH at
  ``reference_width`` x ``reference_height``; the part above the GT figure (rendering,
  segmentation, fitting) is scaled by the pixel count, the physics part is not. That
  scaling is an assumption (rendering and fitting are about linear in pixels), and a
  model or VLM policy adds its own inference, which these figures do not hold: set
  ``[eval.cost]`` from a short run of that policy for a better estimate.

Wall time assumes the episodes spread evenly over the workers (one episode per worker at
a time), so it is CPU time / workers, rounded up to whole waves of episodes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from schemas.records import DIFFICULTIES

MEASURED_GT_CPU_S = {"easy": 2.7, "moderate": 7.7, "hard": 27.6}
"""CPU-s per GT+SPH episode (scene from the cache, default protocol), measured on the
2-core development machine, 2026-12-22 (BENCHMARKS.md, "closed-loop cost per episode")."""

MEASURED_IMAGE_CPU_S = {"easy": 12.6, "moderate": 32.6, "hard": 70.5}
"""CPU-s per Fit+SPH episode at 352 x 256, same machine and date (BENCHMARKS.md)."""


@dataclass
class EvalCost:
    """``[eval.cost]``: per-episode figures ``eval --plan`` estimates from.

    cpu_s_gt / cpu_s_image: CPU seconds per episode by difficulty, for GT policies and for
    image policies at ``reference_width`` x ``reference_height`` (see the module
    docstring). log_bytes_per_object: the JSONL log per object of the scene at the start
    (a log grows with the attempts, about one and a half per object). frame_bytes_per_pixel:
    one saved plan frame (PNG) per image pixel; a frame is saved per decision of the
    first ``frames_episodes`` episodes. recording_bytes_per_object: a Rerun recording
    (``[eval.record]``) per object of the scene.

    Sizes measured on the 20-episode runs of BENCHMARKS.md (2026-12-22): logs take 1.2 kB
    per object for GT+SPH, 1.4-2.1 kB for GT+random and about 8 kB for a vision model's
    policy, whose plans list every detection (the 2.5 kB default sits between the GT
    policies and under the vision one); a 352 x 256 plan frame takes 0.54 bytes per
    pixel (median of 488). The recording size is not measured yet.
    """

    cpu_s_gt: dict[str, float] = field(default_factory=lambda: dict(MEASURED_GT_CPU_S))
    cpu_s_image: dict[str, float] = field(default_factory=lambda: dict(MEASURED_IMAGE_CPU_S))
    reference_width: int = 352
    reference_height: int = 256
    log_bytes_per_object: float = 2.5e3
    frame_bytes_per_pixel: float = 0.54
    recording_bytes_per_object: float = 60e3

    def __post_init__(self) -> None:
        for name in ("cpu_s_gt", "cpu_s_image"):
            table = getattr(self, name)
            missing = [d for d in DIFFICULTIES if d not in table]
            bad = [d for d, v in table.items() if not isinstance(v, int | float) or v <= 0]
            if missing or bad or set(table) - set(DIFFICULTIES):
                raise ValueError(
                    f"cost.{name}: expected positive seconds for each of {DIFFICULTIES}, "
                    f"got {table!r}"
                )
        for name in ("reference_width", "reference_height"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) <= 0:
                raise ValueError(f"cost.{name} must be a positive integer")
        for name in ("log_bytes_per_object", "frame_bytes_per_pixel", "recording_bytes_per_object"):
            if not isinstance(getattr(self, name), int | float) or getattr(self, name) < 0:
                raise ValueError(f"cost.{name} must be >= 0, got {getattr(self, name)!r}")


GT_KINDS = ("sph", "random", "distance", "height")
"""Policies that read true boxes and render nothing (cost ``cpu_s_gt``)."""


def policy_kind(spec: str) -> str:
    """``gt`` for the privileged heuristics, ``image`` for every policy that renders."""
    return "gt" if spec in GT_KINDS else "image"


def episode_cpu_s(cost: EvalCost, spec: str, difficulty: str, width: int, height: int) -> float:
    """Estimated CPU seconds of one episode of policy ``spec`` on ``difficulty`` at
    ``width`` x ``height`` pixels (the module docstring's model)."""
    gt = float(cost.cpu_s_gt[difficulty])
    if policy_kind(spec) == "gt":
        return gt
    scale = width * height / (cost.reference_width * cost.reference_height)
    return gt + max(float(cost.cpu_s_image[difficulty]) - gt, 0.0) * scale


@dataclass
class CellEstimate:
    """One (policy, difficulty) of a plan: episodes to run, of how many, and their cost."""

    policy: str
    difficulty: str
    episodes: int
    committed: int
    cpu_s: float
    log_bytes: float
    frame_bytes: float
    recording_bytes: float


def estimate(cfg, committed: dict[tuple[str, str], int] | None = None) -> list[CellEstimate]:
    """One ``CellEstimate`` per (policy, difficulty) of ``cfg`` (an ``EvalConfig``), the
    episodes ``committed`` already ((policy, difficulty) -> count) left out of the cost."""
    committed = committed or {}
    cost, scene = cfg.cost, cfg.scene
    pixels = scene.width * scene.height
    cells = []
    for policy in cfg.policies:
        for d in cfg.difficulties:
            done = min(committed.get((policy, d), 0), cfg.episodes)
            todo = cfg.episodes - done
            objects = scene.num_objects(d)
            framed = max(min(cfg.frames_episodes, cfg.episodes) - done, 0)
            decisions = 1.5 * objects / cfg.interval
            image = policy_kind(policy) == "image"
            cells.append(
                CellEstimate(
                    policy,
                    d,
                    cfg.episodes,
                    done,
                    todo * episode_cpu_s(cost, policy, d, scene.width, scene.height),
                    todo * objects * cost.log_bytes_per_object,
                    framed * decisions * pixels * cost.frame_bytes_per_pixel if image else 0.0,
                    todo * objects * cost.recording_bytes_per_object if cfg.record.enabled else 0.0,
                )
            )
    return cells


def wall_seconds(cells: list[CellEstimate], workers: int) -> float:
    """Wall time of ``cells`` on ``workers`` (even spread; whole waves per cell)."""
    total = 0.0
    for c in cells:
        todo = c.episodes - c.committed
        if todo:
            total += math.ceil(todo / workers) * c.cpu_s / todo
    return total


def format_plan(title: str, cells: list[CellEstimate], workers: int, executor: str) -> str:
    """The plan's lines: a row per cell, then the totals."""
    lines = [title, f"  {'policy':24s} {'difficulty':10s} {'episodes':>9s} {'to run':>7s} "
             f"{'CPU-h':>7s} {'logs MB':>8s}"]  # fmt: skip
    for c in cells:
        lines.append(
            f"  {c.policy:24s} {c.difficulty:10s} {c.episodes:9d} {c.episodes - c.committed:7d} "
            f"{c.cpu_s / 3600:7.3f} {c.log_bytes / 1e6:8.2f}"
        )
    todo = sum(c.episodes - c.committed for c in cells)
    cpu = sum(c.cpu_s for c in cells)
    disk = {
        "logs": sum(c.log_bytes for c in cells),
        "frames": sum(c.frame_bytes for c in cells),
        "recordings": sum(c.recording_bytes for c in cells),
    }
    wall = wall_seconds(cells, workers)
    lines += [
        f"  episodes: {sum(c.episodes for c in cells)} in {len(cells)} cell(s), {todo} to run "
        f"({sum(c.committed for c in cells)} committed)",
        f"  CPU: {cpu / 3600:.2f} core-h; wall: {_duration(wall)} on {workers} worker(s) "
        f"({executor})",
        "  disk: " + ", ".join(f"{k} {v / 1e6:.1f} MB" for k, v in disk.items()),
        "  estimates from [eval.cost] (measured per episode; see labelkit.closed_loop.cost)",
    ]
    return "\n".join(lines)


def executor_text(cfg) -> str:
    """Where an ``EvalConfig``'s episodes run, for a plan (None: the local pool)."""
    if cfg is None or cfg.executor != "ray":
        return "local pool"
    return f"ray at {cfg.address or 'a local cluster'}"


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"
