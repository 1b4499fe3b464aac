"""`labelkit build` throughput: the demo config with 1 and 2 local workers and with Ray.

    .venv/bin/python benchmarks/bench_build.py [--config configs/demo.toml] [--scale 3] [--no-ray]

Each run builds the config from scratch into a temporary folder (all four stages; the
config's sample counts multiplied by ``--scale`` so that there are enough shards to
share) and reports samples per second of wall time; scaling efficiency = (2-worker rate) /
(2 x 1-worker rate). From the generate manifest's measured core-seconds per sample it
projects the wall time of the full paper benchmark (163,222 samples) on N cores.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PAPER_SAMPLES = 163_222


def build(config: Path, out: Path, *extra: str) -> float:
    cmd = [sys.executable, "-m", "labelkit.cli", "build", str(config), "--out", str(out), *extra]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, cwd=REPO)
    return time.perf_counter() - t0


def samples_and_cost(out: Path) -> tuple[int, float]:
    m = json.loads((out / "generate" / "manifest.json").read_text())
    done = list(m["shards"].values())
    rows = sum(s["rows"] for s in done)
    cpu = sum(s["stats"]["cpu_seconds"] for s in done)
    return rows, cpu / rows


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--config", type=Path, default=REPO / "configs" / "demo.toml")
    p.add_argument("--scale", type=int, default=3, help="multiply the config's sample counts")
    p.add_argument("--no-ray", action="store_true")
    args = p.parse_args()
    from labelkit.config import load_toml

    counts = load_toml(args.config)["generate"]["samples"]
    scaled = "{" + ", ".join(f"{d} = {n * args.scale}" for d, n in counts.items()) + "}"
    common = ("--set", f"generate.samples={scaled}")
    tmp = Path(tempfile.mkdtemp(prefix="bench-build-"))
    runs = [("local, 1 worker", ("--workers", "1")), ("local, 2 workers", ("--workers", "2"))]
    if not args.no_ray:
        runs.append(("ray, 2 workers", ("--executor", "ray", "--workers", "2")))
    rows = []
    per_sample = None
    for name, extra in runs:
        out = tmp / name.replace(" ", "").replace(",", "-")
        wall = build(args.config, out, *extra, *common)
        n, cost = samples_and_cost(out)
        per_sample = per_sample or cost
        rows.append((name, n, wall, n / wall))
        shutil.rmtree(out)
    base = rows[0][3]
    print(f"\nconfig: {args.config.relative_to(REPO)}, samples {scaled}\n")
    print("| executor | samples | wall s | samples/s | vs 1 worker |")
    print("|---|---|---|---|---|")
    for name, n, wall, rate in rows:
        print(f"| {name} | {n} | {wall:.1f} | {rate:.3f} | {rate / base:.2f}x |")
    two = rows[1][3]
    print(f"\nscaling efficiency with 2 workers: {two / (2 * base):.2f}")
    print(f"generate cost (this config): {per_sample:.3f} core-s per sample")
    print("\nprojected generate wall time of the paper benchmark at this per-sample cost:")
    for cores in (2, 16, 64, 256):
        print(f"  {cores:4d} cores: {PAPER_SAMPLES * per_sample / cores / 3600:.2f} h")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
