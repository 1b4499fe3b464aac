"""Check that a change kept behaviour: closed-loop episode logs and Parquet bytes, before and after.

    PYTHONPATH=. .venv/bin/python benchmarks/same_behaviour.py capture BEFORE   # on the old code
    PYTHONPATH=. .venv/bin/python benchmarks/same_behaviour.py check BEFORE     # on the new code

``capture OUT`` runs, each in its own folder under ``OUT``:

- ``eval``: ``labelkit eval configs/eval-smoke.toml --policy sph --difficulty easy
  --episodes 3 --frames 0`` (3 closed-loop episodes of the suction pick);
- ``demo``: ``labelkit build configs/demo.toml`` (the embedded demo, teleport rollout);
- ``pick``: ``labelkit generate configs/demo.toml`` with ``sim.rollout_mode = "pick"``
  and 8 easy samples (the generator's pick rollout).

``check BEFORE`` captures into a temporary folder (or ``--after DIR``, kept) and
compares: every record of every episode log field by field (fields that hold wall-clock
time, ``*_s`` / ``*seconds*``, apart; the logs keep none), the ``results.json`` rows
(less ``fps``), and the sha256 of every Parquet file. ``compare BEFORE AFTER`` compares
two captures. Prints each difference; exit 1 on any.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUNS = {
    "eval": ["eval", "configs/eval-smoke.toml", "--policy", "sph", "--difficulty", "easy",
             "--episodes", "3", "--frames", "0"],
    "demo": ["build", "configs/demo.toml"],
    "pick": ["generate", "configs/demo.toml", "--set", "sim.rollout_mode=pick",
             "--set", "samples={easy=8}"],
}  # fmt: skip


def capture(out: Path) -> None:
    """Run the three captures into ``out/eval``, ``out/demo`` and ``out/pick``."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TQDM_DISABLE": "1"}
    for name, args in RUNS.items():
        cmd = [sys.executable, "-m", "labelkit", *args, "--out", str(out / name)]
        done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
        print(f"captured {name}: {out / name}")


def _timing(key: str) -> bool:
    return key.endswith("_s") or "seconds" in key


def _fields(old, new, where: str) -> list[str]:
    """Differences between two JSON values, field by field (timing fields apart)."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in sorted(set(old) | set(new)):
            if _timing(key):
                continue
            if key not in new or key not in old:
                out.append(f"{where}.{key}: only {'before' if key in old else 'after'}")
            else:
                out += _fields(old[key], new[key], f"{where}.{key}")
        return out
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        return [d for k, (a, b) in enumerate(zip(old, new, strict=True))
                for d in _fields(a, b, f"{where}[{k}]")]  # fmt: skip
    return [] if old == new else [f"{where}: {old!r} -> {new!r}"]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def compare(before: Path, after: Path) -> list[str]:
    """Every difference between two captures (empty: the same behaviour)."""
    diffs, fields, records = [], 0, 0
    logs = sorted((before / "eval" / "episodes").rglob("*.jsonl"))
    if len(logs) < 3:
        diffs.append(f"{before}: {len(logs)} episode logs, expected 3")
    for log in logs:
        rel = log.relative_to(before)
        new_path = after / rel
        if not new_path.is_file():
            diffs.append(f"{rel}: missing after")
            continue
        old = [json.loads(line) for line in log.read_text().splitlines()]
        new = [json.loads(line) for line in new_path.read_text().splitlines()]
        if len(old) != len(new):
            diffs.append(f"{rel}: {len(old)} records before, {len(new)} after")
        for k, (a, b) in enumerate(zip(old, new, strict=False)):
            records += 1
            fields += len(a)
            diffs += _fields(a, b, f"{rel} record {k} ({a.get('event')})")
    rows = [json.loads((d / "eval" / "results.json").read_text()) for d in (before, after)]
    strip = [[{k: v for k, v in r.items() if k != "fps" and "fps" not in k} for r in _rows(x)]
             for x in rows]  # fmt: skip
    diffs += _fields(strip[0], strip[1], "eval/results.json")
    parquet = 0
    for name in ("demo", "pick"):
        old = {p.relative_to(before / name): _sha(p) for p in (before / name).rglob("*.parquet")}
        new = {p.relative_to(after / name): _sha(p) for p in (after / name).rglob("*.parquet")}
        parquet += len(old)
        for rel in sorted(set(old) | set(new)):
            if old.get(rel) != new.get(rel):
                diffs.append(f"{name}/{rel}: sha256 {old.get(rel)} -> {new.get(rel)}")
    print(f"{len(logs)} episode logs, {records} records, {fields} fields; {parquet} Parquet files")
    return diffs


def _rows(results) -> list[dict]:
    return results if isinstance(results, list) else results.get("rows", [results])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("capture").add_argument("out", type=Path)
    c = sub.add_parser("check")
    c.add_argument("before", type=Path)
    c.add_argument("--after", type=Path, help="keep the new capture here")
    m = sub.add_parser("compare")
    m.add_argument("before", type=Path)
    m.add_argument("after", type=Path)
    a = p.parse_args()
    if a.cmd == "capture":
        capture(a.out)
        return 0
    if a.cmd == "check":
        with tempfile.TemporaryDirectory() as tmp:
            after = a.after or Path(tmp)
            capture(after)
            diffs = compare(a.before, after)
    else:
        diffs = compare(a.before, a.after)
    for line in diffs[:40]:
        print("  " + line)
    print(f"{len(diffs)} differences" + ("" if diffs else ": the same behaviour"))
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
