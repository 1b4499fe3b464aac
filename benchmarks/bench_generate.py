"""Core-seconds per simulated sample at 1408 x 1024, per difficulty and over the paper's mix.

    .venv/bin/python benchmarks/bench_generate.py [--scenes 3] [--states 16] [--workers 2]

Measures process CPU time (all threads; Mesa's llvmpipe runs with ``LP_NUM_THREADS=1``)
and wall time, split into physics (scene build; rollout removals and settles), rendering,
records, PNG encoding (``schemas.codec.encode_sample``) and Parquet writing
(``schemas.io.ShardWriter``). Rollout states make samples cheap: one scene gives several;
the table reports the cost per sample for several ``states_per_scene`` values, computed
from the same runs (the cost of the first S states of each scene).

Baseline, measured in the same run: the naive generator (TinyRenderer, a fresh scene per
sample, no rollout). The paper's mix is equal scenes per difficulty (the paper gives no
weights). Figures are medians over scenes; the machine is shared, so compare ratios.
"""

from __future__ import annotations

import os

os.environ.setdefault("LP_NUM_THREADS", "1")  # before pybullet / Mesa load

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from contextlib import nullcontext  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from multiprocessing import get_context  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from generators.sim.config import SimConfig  # noqa: E402
from generators.sim.generate import GenerationStats, generate_scene_samples, scene_seed  # noqa: E402
from generators.sim.object_sets import load_object_set  # noqa: E402
from schemas.arrow import IMAGE_COLUMNS  # noqa: E402
from schemas.records import DIFFICULTIES  # noqa: E402

STATE_COUNTS = (1, 4, 8, 16)
BASE_SEED = 2026


@dataclass
class SceneCost:
    """CPU seconds of one scene: ``scene`` (build), and per state k the seconds spent on it
    (rollout physics before it, render, records, encode, write); bytes per state."""

    difficulty: str
    scene_cpu: float
    state_cpu: list[dict[str, float]] = field(default_factory=list)
    state_bytes: list[int] = field(default_factory=list)
    wall: float = 0.0

    def per_sample(self, states: int) -> tuple[float, dict[str, float]]:
        """(core-seconds per sample, per-phase core-seconds per sample) for the first S states."""
        used = self.state_cpu[:states]
        phases = {"physics": self.scene_cpu}
        for s in used:
            for k, v in s.items():
                phases[k] = phases.get(k, 0.0) + v
        n = len(used)
        return sum(phases.values()) / n, {k: v / n for k, v in phases.items()}


def _codec():
    """(encode_sample, SAMPLE_SCHEMA, ShardWriter) when the lead's schemas modules import."""
    try:
        from schemas.arrow import SAMPLE_SCHEMA
        from schemas.codec import encode_sample
        from schemas.io import ShardWriter
    except ImportError:
        return None
    return encode_sample, SAMPLE_SCHEMA, ShardWriter


def measure_scene(cfg: SimConfig, difficulty: str, index: int, specs, out_dir: Path) -> SceneCost:
    """Generate one scene's states, encoding and writing each; per-state CPU seconds."""
    codec = _codec()
    stats = GenerationStats()
    wall0 = time.perf_counter()
    cost = SceneCost(difficulty, 0.0)
    seed = scene_seed(BASE_SEED, difficulty, index)
    path = out_dir / f"{difficulty}-{index}-{cfg.renderer}.parquet"
    # One row group per sample (the size a reader of one sample wants): write cost per sample.
    sink = codec[2](path, codec[1], target_row_group_bytes=1) if codec else nullcontext()
    last: dict[str, float] = {}
    with sink as writer:
        states = generate_scene_samples(
            cfg, difficulty, index, seed, stats, specs=specs, picker=_picker(cfg)
        )
        for sample in states:
            now = {k: v.cpu_s for k, v in stats.phases.items()}
            delta = {k: now[k] - last.get(k, 0.0) for k in now}
            last = now
            cost.scene_cpu = now.get("physics_scene", 0.0)
            state = {
                "physics": delta.get("physics_rollout", 0.0),
                "render": delta.get("render", 0.0),
                "records": delta.get("records", 0.0),
            }
            if codec is not None:
                t = time.process_time()
                row = codec[0](sample)
                state["encode"] = time.process_time() - t
                t = time.process_time()
                writer.write_rows([row])
                state["write"] = time.process_time() - t
                cost.state_bytes.append(sum(len(row[c]["bytes"]) for c in IMAGE_COLUMNS))
            cost.state_cpu.append(state)
    cost.wall = time.perf_counter() - wall0
    return cost


def _median_table(costs: list[SceneCost], states: int) -> tuple[float, dict[str, float]]:
    totals, phases = [], {}
    for c in costs:
        total, ph = c.per_sample(states)
        totals.append(total)
        for k, v in ph.items():
            phases.setdefault(k, []).append(v)
    return statistics.median(totals), {k: statistics.median(v) for k, v in phases.items()}


def _mix(costs: list[SceneCost], states: int) -> float:
    """Core-seconds per sample over equal scenes per difficulty (medians per difficulty,
    weighted by the samples each difficulty yields)."""
    secs, samples = 0.0, 0
    for d in DIFFICULTIES:
        group = [c for c in costs if c.difficulty == d]
        per, _ = _median_table(group, states)
        n = statistics.median(min(states, len(c.state_cpu)) for c in group)
        secs += per * n
        samples += n
    return secs / samples


def _worker(job: tuple[SimConfig, str, int]) -> int:
    cfg, difficulty, index = job
    seed = scene_seed(BASE_SEED, difficulty, index)
    return sum(1 for _ in generate_scene_samples(cfg, difficulty, index, seed, picker=_picker(cfg)))


def _picker(cfg: SimConfig):
    """The closed-loop pick for ``rollout_mode = "pick"`` (None for teleport rollouts)."""
    from labelkit.picking.rollout import picker_for

    return picker_for(cfg)


def throughput(cfg: SimConfig, workers: int, scenes: int) -> float:
    """Samples per wall second with ``workers`` processes (spawned: EGL is per process)."""
    jobs = [(cfg, d, 100 + i) for i in range(scenes) for d in DIFFICULTIES]
    t = time.perf_counter()
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        total = sum(pool.map(_worker, jobs))
    return total / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=3, help="scenes per difficulty")
    ap.add_argument("--states", type=int, default=max(STATE_COUNTS), help="rollout states measured")
    ap.add_argument(
        "--workers", type=int, default=2, help="processes for the throughput line (0: skip)"
    )
    ap.add_argument("--width", type=int, default=1408)
    ap.add_argument("--height", type=int, default=1024)
    ap.add_argument("--rollout-settle-speed", type=float, default=SimConfig.rollout_settle_speed)
    ap.add_argument("--rollout-hold-steps", type=int, default=SimConfig.rollout_hold_steps)
    ap.add_argument("--rollout-mode", choices=("teleport", "pick"), default="teleport")
    ap.add_argument("--rollout-policy", default=SimConfig.rollout_policy)
    ap.add_argument(
        "--fill-rounds",
        type=int,
        default=SimConfig.workspace_fill_rounds,
        help="workspace_fill_rounds (0: the plain drop, objects outside W stay)",
    )
    args = ap.parse_args()

    settle = {
        "rollout_settle_speed": args.rollout_settle_speed,
        "rollout_hold_steps": args.rollout_hold_steps,
        "rollout_mode": args.rollout_mode,
        "rollout_policy": args.rollout_policy,
        "workspace_fill_rounds": args.fill_rounds,
    }
    cfg = SimConfig(width=args.width, height=args.height, states_per_scene=args.states, **settle)
    naive = SimConfig(
        width=args.width, height=args.height, states_per_scene=1, renderer="tiny", **settle
    )
    specs = load_object_set(cfg.object_set)
    with tempfile.TemporaryDirectory() as tmp:
        ours = [
            measure_scene(cfg, d, i, specs, Path(tmp))
            for d in DIFFICULTIES
            for i in range(args.scenes)
        ]
        base = [
            measure_scene(naive, d, 50 + i, specs, Path(tmp))
            for d in DIFFICULTIES
            for i in range(args.scenes)
        ]
    rate = throughput(cfg, args.workers, 1) if args.workers > 0 else float("nan")
    report(cfg, args, ours, base, rate)


def report(cfg: SimConfig, args, ours: list[SceneCost], base: list[SceneCost], rate: float) -> None:
    phases = ("physics", "render", "records", "encode", "write")
    print(f"## bench_generate — {time.strftime('%Y-%m-%d')}, {args.width}x{args.height}, "
          f"{args.scenes} scenes/difficulty, LP_NUM_THREADS={os.environ['LP_NUM_THREADS']}\n")  # fmt: skip
    print("Core-seconds (process CPU) per sample, medians over scenes.\n")
    print("| generator | difficulty | states/scene | total | " + " | ".join(phases) + " |")
    print("|---|---|---|---|" + "---|" * len(phases))
    for d in DIFFICULTIES:
        group = [c for c in base if c.difficulty == d]
        total, ph = _median_table(group, 1)
        cells = " | ".join(f"{ph.get(p, 0.0):.3f}" for p in phases)
        print(f"| naive (tiny, fresh scene) | {d} | 1 | {total:.3f} | {cells} |")
    for s in STATE_COUNTS:
        if s > args.states:
            continue
        for d in DIFFICULTIES:
            group = [c for c in ours if c.difficulty == d]
            total, ph = _median_table(group, s)
            cells = " | ".join(f"{ph.get(p, 0.0):.3f}" for p in phases)
            print(f"| labelkit (egl, rollouts) | {d} | {s} | {total:.3f} | {cells} |")
    print("\n| generator | states/scene | core-s/sample, paper mix | vs naive | 163,222 samples |")
    print("|---|---|---|---|---|")
    naive_mix = _mix(base, 1)
    print(f"| naive | 1 | {naive_mix:.3f} | 1.0x | {naive_mix * 163222 / 3600:.1f} core-h |")
    for s in STATE_COUNTS:
        if s <= args.states:
            m = _mix(ours, s)
            print(
                f"| labelkit | {s} | {m:.3f} | {naive_mix / m:.1f}x | {m * 163222 / 3600:.1f} core-h |"
            )
    sizes = [b for c in ours for b in c.state_bytes]
    if sizes:
        print(
            f"\nPNG bytes per sample (rgb + depth + instances): median {statistics.median(sizes) / 1e6:.2f} MB"
        )
    walls = [c.wall for c in ours]
    print(f"Wall seconds per scene ({args.states} states): median {statistics.median(walls):.2f}")
    if rate == rate:
        print(f"Throughput, {args.workers} worker processes, states_per_scene={cfg.states_per_scene}: "
              f"{rate:.2f} samples/s (wall, no encoding)")  # fmt: skip


if __name__ == "__main__":
    main()
