"""Closed-loop attempts per object category: successes, attempts and failure causes.

    PYTHONPATH=. .venv/bin/python benchmarks/attempts_by_category.py runs/tray-tool [...]

Reads the committed episode logs of ``labelkit eval`` runs (``RUN/episodes/POLICY/
DIFFICULTY/ep*.jsonl``) and prints, per run, policy and difficulty, one Markdown row per
category (the believed box's ``label``: the object set's category for a GT policy;
detections carry none and count as ``detection``): successes / executed attempts, and the
three commonest failure causes per episode. A wrong grip counts under the category aimed
at.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter, defaultdict
from pathlib import Path

DIFFICULTIES = ("easy", "moderate", "hard")


def tally(run: Path) -> dict[tuple[str, str], dict]:
    """(policy, difficulty) -> {episodes, per category: successes, attempts, causes}."""
    out: dict[tuple[str, str], dict] = {}
    for log in sorted(run.glob("episodes/*/*/ep*.jsonl")):
        policy, difficulty = log.parent.parent.name, log.parent.name
        cell = out.setdefault(
            (policy, difficulty),
            {"episodes": 0, "cats": defaultdict(lambda: {"ok": 0, "n": 0, "why": Counter()})},
        )
        cell["episodes"] += 1
        for line in log.read_text().splitlines():
            record = json.loads(line)
            if record.get("event") != "attempt" or not record.get("executed"):
                continue
            category = (record.get("believed") or {}).get("label") or "detection"
            cat = cell["cats"][category]
            cat["n"] += 1
            if record["outcome"] == "success":
                cat["ok"] += 1
            else:
                reason = record.get("reason") or ""
                cat["why"][record["outcome"] + (f":{reason}" if reason else "")] += 1
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="labelkit eval output folders")
    args = p.parse_args()
    for run in args.runs:
        cells = tally(run)
        order = sorted(cells, key=lambda k: (k[0], DIFFICULTIES.index(k[1])))
        for policy, difficulty in order:
            cell = cells[policy, difficulty]
            n = cell["episodes"]
            print(f"\n{run} · {policy} · {difficulty} ({n} episodes)\n")
            print("| category | successes / attempts | commonest failures per episode |")
            print("|---|---|---|")
            for category, cat in sorted(cell["cats"].items()):
                why = ", ".join(f"{k} {v / n:.2f}" for k, v in cat["why"].most_common(3))
                print(f"| {category} | {cat['ok']} / {cat['n']} | {why or '-'} |")


if __name__ == "__main__":
    main()
