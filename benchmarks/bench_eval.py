"""Closed-loop evaluation suite: GT+SPH, GT+random and distance on generated scenes.

    .venv/bin/python benchmarks/bench_eval.py                      # the full suite
    .venv/bin/python benchmarks/bench_eval.py --episodes 3 --difficulty easy

Runs ``labelkit.closed_loop.run_eval`` (the default protocol: 6D approach, covered picks
attempted physically, every object in reach at the start, physical success rule; the
default ``SimConfig`` scenes, held-out base seed) and prints one Markdown table: our SR /
RC / OD / Succ / Fail / LD / FPS (mean ± std over episodes), refusals and seconds per
episode, with the paper's numbers per difficulty beside ours. The random policy is the
in-run baseline the others are compared with (SR difference in points). Non-image
policies render nothing, so the render size only matters for frames.
"""

from __future__ import annotations

import argparse
import datetime
import tempfile
import time
from pathlib import Path

from generators.sim.config import SimConfig
from labelkit.closed_loop import EvalConfig, run_eval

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
    return p.parse_args()


def _paper(policy: str, difficulty: str, interval: int) -> str:
    if policy == "sph" and difficulty == "moderate" and interval in PAPER_SPH_TABLE2:
        ld, sr = PAPER_SPH_TABLE2[interval]
        return f"{sr:.1f} (LD {ld})"
    sr = PAPER_SR.get((policy, difficulty)) if interval == 1 else None
    return "—" if sr is None else f"{sr:.1f}"


def main() -> None:
    args = _args()
    cfg = EvalConfig(
        policies=args.policy or ["sph", "random", "distance"],
        difficulties=args.difficulty or ["easy", "moderate", "hard"],
        episodes=args.episodes,
        interval=args.interval,
        workers=args.workers,
        scene=SimConfig(width=352, height=256),
    )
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
