"""Compare two folders of closed-loop episodes (before / after a change), cell by cell.

    PYTHONPATH=. .venv/bin/python benchmarks/eval_episodes.py --out runs/before --legacy
    PYTHONPATH=. .venv/bin/python benchmarks/eval_episodes.py --out runs/after
    PYTHONPATH=. .venv/bin/python benchmarks/eval_compare.py runs/before runs/after

Each folder holds ``episodes.jsonl`` (one line per episode: policy, difficulty, episode,
CPU and wall seconds, metrics; written by ``eval_episodes.py``) and the episode logs under
``episodes/<policy>/<difficulty>/``. Prints, per difficulty and policy: SR and OD (mean
± std over episodes), the failures by outcome code, median physics steps and CPU seconds
per episode, and the ratios; then the episodes paired by seed (how often SR matches).
"""

from __future__ import annotations

import argparse
import collections
import json
import statistics
from pathlib import Path


def load(folder: Path) -> dict[tuple[str, str], dict[int, dict]]:
    cells: dict[tuple[str, str], dict[int, dict]] = collections.defaultdict(dict)
    for line in (folder / "episodes.jsonl").read_text().splitlines():
        r = json.loads(line)
        cells[(r["difficulty"], r["policy"])][r["episode"]] = r
    return cells


def log_stats(
    folder: Path, policy: str, difficulty: str, episode: int
) -> tuple[collections.Counter, int]:
    """Attempt outcomes and physics steps (first settle, picks, settles) of one episode."""
    counts: collections.Counter = collections.Counter()
    steps = 0
    log = folder / "episodes" / policy / difficulty / f"ep{episode:05d}.jsonl"
    for line in log.read_text().splitlines():
        r = json.loads(line)
        if r["event"] == "start":
            steps += r.get("settle_steps", 0)
        elif r["event"] == "attempt":
            steps += r["steps"] + r["settle_steps"]
            counts[r["outcome"]] += 1
    return counts, steps


def _ms(values: list[float], digits: int = 1) -> str:
    if not values:
        return "—"
    sd = statistics.pstdev(values) if len(values) > 1 else 0.0
    return f"{statistics.fmean(values):.{digits}f} ± {sd:.{digits}f}"


def _causes(counts: collections.Counter, episodes: int) -> str:
    fails = {k: v for k, v in sorted(counts.items()) if k != "success"}
    return ", ".join(f"{k} {v / episodes:.2f}" for k, v in fails.items()) or "none"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    args = ap.parse_args()
    before, after = load(args.before), load(args.after)
    print("| difficulty | policy | episodes | SR before | SR after | ΔSR | OD before (cm) | OD after | OD ratio "
          "| failures / episode before | after | steps / ep before | after | CPU-s / ep before | after | CPU ratio |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    order = {"easy": 0, "moderate": 1, "hard": 2}
    for key in sorted(before, key=lambda k: (order.get(k[0], 9), k[1])):
        if key not in after:
            continue
        eps = sorted(set(before[key]) & set(after[key]))
        if not eps:
            continue
        b = [before[key][e] for e in eps]
        a = [after[key][e] for e in eps]
        stats_b = [log_stats(args.before, key[1], key[0], e) for e in eps]
        stats_a = [log_stats(args.after, key[1], key[0], e) for e in eps]
        fb = sum((c for c, _ in stats_b), collections.Counter())
        fa = sum((c for c, _ in stats_a), collections.Counter())
        sr_b, sr_a = [r["sr"] for r in b], [r["sr"] for r in a]
        od_b, od_a = [r["od"] for r in b], [r["od"] for r in a]
        cpu_b = statistics.median(r["cpu"] for r in b)
        cpu_a = statistics.median(r["cpu"] for r in a)
        od_ratio = (
            statistics.fmean(od_a) / statistics.fmean(od_b)
            if statistics.fmean(od_b)
            else float("nan")
        )
        print(
            f"| {key[0]} | {key[1]} | {len(eps)} | {_ms(sr_b)} | {_ms(sr_a)} | "
            f"{statistics.fmean(sr_a) - statistics.fmean(sr_b):+.1f} | {_ms(od_b, 2)} | {_ms(od_a, 2)} | "
            f"{od_ratio:.2f} | {_causes(fb, len(eps))} | {_causes(fa, len(eps))} | "
            f"{statistics.median(s for _, s in stats_b):.0f} | {statistics.median(s for _, s in stats_a):.0f} | "
            f"{cpu_b:.1f} | {cpu_a:.1f} | {cpu_b / cpu_a:.2f}x |"
        )


if __name__ == "__main__":
    main()
