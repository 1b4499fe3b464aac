"""Data-parallel training throughput of the privileged model on CPU: 1 against N gloo processes.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_ddp.py [--nproc 2] [--repeats 3] [--steps 30]

Writes a synthetic benchmark (``tests.fixtures.synthetic_samples``; 24, 36 and 60 objects per
scene, the paper's difficulty mix), then runs ``labelkit train`` on it alternately on
1 process and on ``--nproc`` processes (``--nproc N``: torchrun, gloo), the same global
batch of 24 and the privileged model of ``configs/study-cpu.toml`` (d_model 128, one
torch thread per process). Each run's rate is ``train.steady_rate`` (global samples/s
after 5 warm-up steps, from ``steps.csv``, so process start-up is not counted). Prints
every run with the 1-minute load average before it, then the medians and their ratio.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # tests.fixtures
TOML = """\
[train]
variant = "privileged"
lr = 1e-3
end_to_end_epochs = 100
progress = false
validate = false
checkpoint_every = 100000
model_overrides = {{ d_model = 128, n_heads = 4, dropout = 0.1, knn_k = 12 }}

[train.data]
batch_size = {batch}
"""


def write_benchmark(root: Path, samples: int) -> None:
    from schemas.arrow import SAMPLE_SCHEMA
    from schemas.codec import encode_sample
    from schemas.io import ShardWriter
    from tests.fixtures.synthetic_samples import synthetic_sample

    rng = np.random.default_rng(0)
    counts = [24, 36, 60]
    path = root / "data" / "train" / "mixed" / "shard-00000.parquet"
    with ShardWriter(path, SAMPLE_SCHEMA) as w:
        w.write_rows(
            encode_sample(synthetic_sample(rng, 128, 96, counts[i % 3], i)) for i in range(samples)
        )


def run(bench: Path, cfg: Path, out: Path, nproc: int, steps: int) -> float:
    from labelkit.ordermind.run_log import steady_rate

    cmd = [sys.executable, "-m", "labelkit", "train", str(bench), str(cfg), "--out", str(out),
           "--max-steps", str(steps)]  # fmt: skip
    if nproc > 1:
        cmd += ["--nproc", str(nproc)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
    return steady_rate(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nproc", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--batch", type=int, default=24)
    ap.add_argument("--samples", type=int, default=480)
    args = ap.parse_args()
    rates: dict[int, list[float]] = {1: [], args.nproc: []}
    with tempfile.TemporaryDirectory() as tmp:
        bench, cfg = Path(tmp) / "bench", Path(tmp) / "train.toml"
        write_benchmark(bench, args.samples)
        cfg.write_text(TOML.format(batch=args.batch))
        for r in range(args.repeats):
            for n in (1, args.nproc):
                load = os.getloadavg()[0]
                t0 = time.perf_counter()
                rate = run(bench, cfg, Path(tmp) / f"run-{r}-{n}", n, args.steps)
                rates[n].append(rate)
                print(f"repeat {r} nproc {n}: {rate:6.1f} samples/s (load {load:.2f}, "
                      f"{time.perf_counter() - t0:.0f} s with start-up)", flush=True)  # fmt: skip
    one, many = statistics.median(rates[1]), statistics.median(rates[args.nproc])
    print(
        f"median samples/s: 1 process {one:.1f}, {args.nproc} processes {many:.1f} "
        f"(x{many / one:.2f}); batch {args.batch}, {args.steps} steps per run"
    )


if __name__ == "__main__":
    main()
