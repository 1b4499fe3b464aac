"""Closed-loop evaluation suite: GT+SPH, GT+random and distance on generated scenes.

    .venv/bin/python benchmarks/bench_eval.py                      # the full suite
    .venv/bin/python benchmarks/bench_eval.py --episodes 3 --difficulty easy

Runs ``labelkit.closed_loop.run_eval`` (interval 1, the default ``SimConfig`` scenes,
held-out base seed) and prints one Markdown table: our SR / RC / OD / Succ / Fail / LD /
FPS (mean ± std over episodes) and seconds per episode, with the paper's numbers beside
ours. The random policy is the in-run baseline the others are compared with (SR
difference in points). Non-image policies render nothing, so the render size only
matters for frames.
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
}
"""The paper's closed-loop SR (%): GT+random per difficulty (noise table); GT+SPH is
reported only pooled over difficulties, 96.3% at interval 1 (order-stability table)."""

PAPER_SPH_POOLED = 96.3
PAPER_SPH_LD = 1.5


def _args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--difficulty", action="append", choices=("easy", "moderate", "hard"))
    p.add_argument("--policy", action="append", help="default: sph, random, distance")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--interval", type=int, default=1)
    p.add_argument("--out", type=Path, help="keep the logs here (default: a temp folder)")
    return p.parse_args()


def _paper(policy: str, difficulty: str) -> str:
    if policy == "sph":
        return f"{PAPER_SPH_POOLED} (pooled), LD {PAPER_SPH_LD}"
    sr = PAPER_SR.get((policy, difficulty))
    return "—" if sr is None else f"{sr:.1f}"


def main() -> None:
    args = _args()
    cfg = EvalConfig(
        policies=args.policy or ["sph", "random", "distance"],
        difficulties=args.difficulty or ["easy", "moderate", "hard"],
        episodes=args.episodes,
        interval=args.interval,
        workers=args.workers,
        scene=SimConfig(width=176, height=128),
    )
    out = args.out or Path(tempfile.mkdtemp(prefix="bench-eval-"))
    t0 = time.perf_counter()
    report = run_eval(cfg, out)
    wall = time.perf_counter() - t0
    baseline = {r.difficulty: r.values["sr"].mean for r in report.rows if r.policy == "random"}
    print(f"\nclosed-loop suite, {datetime.date.today()}, interval {cfg.interval}, "
          f"{cfg.episodes} episodes per cell, {cfg.workers} workers, {wall:.0f} s wall; logs in {out}\n")  # fmt: skip
    print("| difficulty | policy | SR (%) | ΔSR vs random | paper SR | RC | left | OD (cm) "
          "| Succ | Fail | LD | FPS (median-based) | s / episode |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in report.rows:
        v = r.values
        delta = v["sr"].mean - baseline[r.difficulty] if r.difficulty in baseline else float("nan")
        print(
            f"| {r.difficulty} | {r.policy} | {v['sr'].format()} | {delta:+.1f} | "
            f"{_paper(r.policy, r.difficulty)} | {v['rc'].format()} | {v['left'].format()} | "
            f"{v['od'].format(2)} | {v['succ'].format()} | {v['fail'].format()} | "
            f"{v['ld'].format(2)} | {v['fps'].mean:.0f} | {r.seconds_per_episode:.1f} |"
        )


if __name__ == "__main__":
    main()
