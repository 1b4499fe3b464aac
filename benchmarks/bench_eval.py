"""Closed-loop evaluation suite: GT+SPH, GT+random and distance on generated scenes.

    .venv/bin/python benchmarks/bench_eval.py                      # the full suite
    .venv/bin/python benchmarks/bench_eval.py --episodes 3 --difficulty easy
    .venv/bin/python benchmarks/bench_eval.py --profile --difficulty hard   # where time goes
    .venv/bin/python benchmarks/bench_eval.py --compare --policy sph --policy random

``--profile`` runs one episode per difficulty and policy under
``labelkit.closed_loop.profile.PhaseProfiler``, once with the earlier settings
(``LEGACY_PICK`` / ``LEGACY_SIM``) and once with the current ones, and prints the physics
steps, step seconds and Python seconds per phase, the cost of a step against the number
of bodies, and the CPU ratio. ``--compare`` runs the whole suite with both settings on
the same held-out seeds and prints, per difficulty and policy, SR, OD, failure causes,
physics steps and CPU seconds per episode before and after.

Runs ``labelkit.evaluation.run_eval`` (the default protocol: 6D approach, covered picks
attempted physically, every object in reach at the start, physical success rule; the
default ``SimConfig`` scenes, held-out base seed) and prints one Markdown table: our SR /
RC / OD / Succ / Fail / LD / FPS (mean ± std over episodes), refusals and seconds per
episode, with the paper's numbers per difficulty beside ours. The random policy is the
in-run baseline the others are compared with (SR difference in points). Non-image
policies render nothing, so the render size only matters for frames.
"""

from __future__ import annotations

import argparse
import collections
import datetime
import os
import statistics
import tempfile
import time
from pathlib import Path

from generators.sim.config import SimConfig
from labelkit.closed_loop import EvalConfig
from labelkit.closed_loop.config import legacy_config as legacy
from labelkit.evaluation import run_eval

PAPER_SR = {
    ("random", "easy"): 75.50,
    ("random", "moderate"): 75.58,
    ("random", "hard"): 68.88,
    ("sph", "moderate"): 96.3,
}
"""The paper's closed-loop SR (%) per difficulty: GT+random from its label-noise table;
GT+SPH only on moderate, from its order-stability table (Table 2), whose interval-1 rows
equal the moderate column of its Table 1 (so 96.3 % is moderate, not pooled)."""

PAPER_SPH_TABLE2 = {1: (1.5, 96.3), 5: (5.2, 85.5), 10: (7.5, 85.5)}
"""Interval -> the paper's GT+SPH (LD, SR %) on moderate scenes (Table 2)."""


def _args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--difficulty", action="append", choices=("easy", "moderate", "hard"))
    p.add_argument("--policy", action="append", help="default: sph, random, distance")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--interval", type=int, default=1)
    p.add_argument("--out", type=Path, help="keep the logs here (default: a temp folder)")
    p.add_argument("--profile", action="store_true", help="per-phase profile, before / after")
    p.add_argument("--compare", action="store_true", help="suite before / after, same seeds")
    p.add_argument("--episode", type=int, default=0, help="--profile: the episode index")
    return p.parse_args()


def profile(args: argparse.Namespace) -> None:
    from labelkit.closed_loop.profile import PhaseProfiler
    from labelkit.closed_loop.run import EpisodeTask, run_one
    from labelkit.closed_loop.scenes import GeneratedScenes

    print(f"closed-loop profile, {datetime.date.today()}, episode {args.episode}, "
          f"load average {os.getloadavg()[0]:.2f}")  # fmt: skip
    for difficulty in args.difficulty or ["hard"]:
        for policy in args.policy or ["sph"]:
            cpu = {}
            for label, cfg in (("before", legacy(_cfg(args))), ("after", _cfg(args))):
                cache = tempfile.mkdtemp(prefix="bench-eval-scenes-") if cfg.scene_cache else ""
                scenes = GeneratedScenes(cfg.scene, cfg.base_seed, cfg.fill_rounds, cache)
                prof = PhaseProfiler()
                c0 = time.process_time()
                with prof.patched():
                    result, _ = run_one(cfg, scenes, EpisodeTask(policy, difficulty, args.episode, False), None)  # fmt: skip
                cpu[label] = time.process_time() - c0
                m = result.metrics
                print(
                    f"\n#### {difficulty}, {policy}, {label}: SR {m.sr:.1f} %, OD {m.od:.2f} cm\n"
                )
                print(prof.table(cpu[label]))
                print()
                print(prof.step_cost_table())
            print(f"\n{difficulty} {policy}: {cpu['before']:.1f} -> {cpu['after']:.1f} CPU-s, "
                  f"{cpu['before'] / cpu['after']:.2f}x cheaper")  # fmt: skip


def _outcomes(out: Path, policy: str, difficulty: str) -> tuple[collections.Counter, list[int]]:
    """Attempt outcomes and physics steps per episode from a run's episode logs."""
    from eval_compare import log_stats

    from labelkit.closed_loop.run import policy_slug

    counts: collections.Counter = collections.Counter()
    steps = []
    for log in sorted((out / "episodes" / policy_slug(policy) / difficulty).glob("*.jsonl")):
        c, n = log_stats(out, policy_slug(policy), difficulty, int(log.stem[2:]))
        counts += c
        steps.append(n)
    return counts, steps


def compare(args: argparse.Namespace) -> None:
    out = args.out or Path(tempfile.mkdtemp(prefix="bench-eval-compare-"))
    cfg = _cfg(args)
    reports = {}
    walls = {}
    for label, c in (("before", legacy(cfg)), ("after", cfg)):
        t0 = time.perf_counter()
        reports[label] = {(r.policy, r.difficulty): r for r in run_eval(c, out / label).rows}
        walls[label] = time.perf_counter() - t0
    print(f"\nclosed-loop before / after, {datetime.date.today()}, {cfg.episodes} episodes per "
          f"cell, {cfg.workers} workers, load average {os.getloadavg()[0]:.2f}; wall "
          f"{walls['before']:.0f} s / {walls['after']:.0f} s; logs in {out}\n")  # fmt: skip
    print("| difficulty | policy | SR before | SR after | ΔSR | OD before | OD after | OD ratio "
          "| failures before | failures after | steps / ep before | after | CPU-s / ep before "
          "| after | CPU ratio |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for key, b in reports["before"].items():
        a = reports["after"][key]
        fb, sb = _outcomes(out / "before", *key)
        fa, sa = _outcomes(out / "after", *key)
        sr_b, sr_a = b.values["sr"].mean, a.values["sr"].mean
        od_b, od_a = b.values["od"].mean, a.values["od"].mean
        print(
            f"| {key[1]} | {key[0]} | {b.values['sr'].format()} | {a.values['sr'].format()} | "
            f"{sr_a - sr_b:+.1f} | {od_b:.2f} | {od_a:.2f} | {od_a / od_b if od_b else float('nan'):.2f} | "
            f"{_causes(fb)} | {_causes(fa)} | {statistics.median(sb):.0f} | "
            f"{statistics.median(sa):.0f} | {b.cpu_seconds_per_episode:.1f} | "
            f"{a.cpu_seconds_per_episode:.1f} | "
            f"{b.cpu_seconds_per_episode / a.cpu_seconds_per_episode:.2f}x |"
        )


def _causes(counts: collections.Counter) -> str:
    fails = {k: v for k, v in counts.items() if k != "success"}
    return ", ".join(f"{k} {v}" for k, v in sorted(fails.items())) or "none"


def _cfg(args: argparse.Namespace) -> EvalConfig:
    return EvalConfig(
        policies=args.policy or ["sph", "random", "distance"],
        difficulties=args.difficulty or ["easy", "moderate", "hard"],
        episodes=args.episodes,
        interval=args.interval,
        workers=args.workers,
        scene=SimConfig(width=352, height=256),
        progress=True,
    )


def _paper(policy: str, difficulty: str, interval: int) -> str:
    if policy == "sph" and difficulty == "moderate" and interval in PAPER_SPH_TABLE2:
        ld, sr = PAPER_SPH_TABLE2[interval]
        return f"{sr:.1f} (LD {ld})"
    sr = PAPER_SR.get((policy, difficulty)) if interval == 1 else None
    return "—" if sr is None else f"{sr:.1f}"


def main() -> None:
    args = _args()
    if args.profile:
        return profile(args)
    if args.compare:
        return compare(args)
    cfg = _cfg(args)
    out = args.out or Path(tempfile.mkdtemp(prefix="bench-eval-"))
    t0 = time.perf_counter()
    report = run_eval(cfg, out)
    wall = time.perf_counter() - t0
    baseline = {r.difficulty: r.values["sr"].mean for r in report.rows if r.policy == "random"}
    print(f"\nclosed-loop suite, {datetime.date.today()}, interval {cfg.interval}, "
          f"{cfg.episodes} episodes per cell, {cfg.workers} workers, {wall:.0f} s wall; logs in {out}")  # fmt: skip
    print(f"success rule {cfg.pick.success_rule}, approach {cfg.pick.approach}\n")
    print("| difficulty | policy | SR (%) | ΔSR vs random | paper SR | RC | left | OD (cm) "
          "| Succ | Fail | refusals | LD | FPS (median-based) | s / episode |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in report.rows:
        v = r.values
        delta = v["sr"].mean - baseline[r.difficulty] if r.difficulty in baseline else float("nan")
        print(
            f"| {r.difficulty} | {r.policy} | {v['sr'].format()} | {delta:+.1f} | "
            f"{_paper(r.policy, r.difficulty, cfg.interval)} | {v['rc'].format()} | "
            f"{v['left'].format()} | {v['od'].format(2)} | {v['succ'].format()} | "
            f"{v['fail'].format()} | {v['refusals'].mean:.1f} | "
            f"{v['ld'].format(2)} | {v['fps'].mean:.0f} | {r.seconds_per_episode:.1f} |"
        )


if __name__ == "__main__":
    main()
