"""Export (aggregate) throughput and torch-loader decode throughput at 1408 x 1024.

    .venv/bin/python benchmarks/bench_export.py [--samples 16]

Builds a small full-resolution benchmark (easy scenes, offline labeller), then times
(1) `aggregate` alone, rebuilt from the label stage into fresh folders, and (2) decoding
every sample through `schemas.torch_dataset.BenchmarkDataset` with a DataLoader of 2
workers, against 0 workers (decoding in the main process) as the same-run baseline.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CONFIG = """
[generate]
seed = 5
scenes_per_shard = 1
samples = {{ easy = {samples} }}
[generate.sim]
states_per_scene = 4
[label]
[[label.labelers]]
name = "offline"
provider = "offline"
samples = 5
[aggregate]
val_samples = 4
"""


def run(*args: str) -> float:
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "labelkit.cli", *args], check=True, capture_output=True, cwd=REPO
    )
    return time.perf_counter() - t0


def loader_rate(bench: Path, workers: int, epochs: int = 3) -> float:
    import torch

    from schemas.torch_dataset import BenchmarkDataset

    ds = BenchmarkDataset(bench)
    dl = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=workers)
    rates = []
    for _ in range(epochs):
        t0 = time.perf_counter()
        n = sum(1 for _ in dl)
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--samples", type=int, default=16)
    args = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-export-"))
    cfg = tmp / "c.toml"
    cfg.write_text(CONFIG.format(samples=args.samples))
    run("build", str(cfg), "--out", str(tmp / "b"), "--workers", "2")
    agg = [
        run("aggregate", str(tmp / "b" / "label"), str(cfg), "--out", str(tmp / f"a{k}"))
        for k in range(3)
    ]
    size = sum(f.stat().st_size for f in (tmp / "a0" / "data").rglob("*.parquet"))
    print(
        f"\n{args.samples} samples at 1408 x 1024, {size / args.samples / 1e6:.2f} MB per sample\n"
    )
    print("| step | median | per sample |")
    print("|---|---|---|")
    print(
        f"| aggregate (fusion + export + card), 1 process | {statistics.median(agg):.2f} s | "
        f"{args.samples / statistics.median(agg):.1f} samples/s |"
    )
    r0 = loader_rate(tmp / "a0", 0)
    r2 = loader_rate(tmp / "a0", 2)
    print(f"| torch loader decode, 0 workers (baseline) | | {r0:.1f} samples/s |")
    print(f"| torch loader decode, 2 workers | | {r2:.1f} samples/s ({r2 / r0:.2f}x) |")


if __name__ == "__main__":
    main()
