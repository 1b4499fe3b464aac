"""Training-cache benchmark: samples/s into a torch DataLoader, cache vs PNG, same run.

    .venv/bin/python benchmarks/bench_cache.py [--samples 32] [--bench DIR] [--scale 0.5]

Builds a small 1408 x 1024 benchmark (easy scenes, offline labeller; or takes
``--bench``), writes ``labelkit cache --scale S`` and reports its time and size per
sample. Then it feeds both into a DataLoader (2 workers, batch 8, default collate,
no augmentation, persistent workers): the benchmark's PNG path
(``BenchmarkDataset(bench, scale=S)``: decode three PNGs, resize) as the baseline, and
the cache (``BenchmarkDataset(cache)``), each with the default ``sample_arrays`` tensors
(float32 image) and with ``sample_arrays(compact=True)`` (uint8 RGB, float32 depth; the
trainer makes the float image on the device). Each epoch walks the samples 4 times in
order; one warm-up epoch, then the median of 3. CPU per sample counts the main process
and both workers (``/proc``); "2 idle cores" is 2 / that, the CPU-bound ceiling on this
machine when nothing else runs. Last, the codecs: the first benchmark shard cached with
each of ``schemas.cache.CODECS``, its size and the process CPU to read a sample back
(``CacheFile.sample``, median over the shard's samples, 3 passes).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

from bench_export import CONFIG, REPO, run

BATCH = 8
WORKERS = 2
REPEAT = 4


def _cpu_s(pids: list[int]) -> float:
    """User + system CPU seconds of processes (Linux ``/proc/PID/stat``)."""
    total = 0
    for pid in pids:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        total += int(fields[11]) + int(fields[12])  # utime, stime in clock ticks
    return total / os.sysconf("SC_CLK_TCK")


def loader_rate(
    path: Path, scale: float | None, compact: bool, epochs: int = 3
) -> tuple[float, float]:
    """(median samples/s, CPU ms per sample of main process + workers in timed epochs)."""
    import torch

    from schemas.torch_dataset import BenchmarkDataset, sample_arrays

    ds = BenchmarkDataset(path, scale=scale, transform=partial(sample_arrays, compact=compact))
    order = [i for _ in range(REPEAT) for i in range(len(ds))]
    dl = torch.utils.data.DataLoader(
        ds, batch_size=BATCH, sampler=order, num_workers=WORKERS, persistent_workers=True
    )
    rates, cpu, total = [], 0.0, 0
    for epoch in range(epochs + 1):
        if epoch:
            pids = [w.pid for w in dl._iterator._workers]
            c0 = _cpu_s(pids) + time.process_time()
        t0 = time.perf_counter()
        n = sum(len(batch["sample_id"]) for batch in dl)
        if epoch:  # the first epoch starts the workers
            rates.append(n / (time.perf_counter() - t0))
            cpu += _cpu_s(pids) + time.process_time() - c0
            total += n
    return statistics.median(rates), 1e3 * cpu / total


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--bench", type=Path, help="an existing benchmark folder")
    p.add_argument("--scale", type=float, default=0.5)
    args = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-cache-"))
    bench = args.bench
    if bench is None:
        cfg = tmp / "c.toml"
        cfg.write_text(CONFIG.format(samples=args.samples))
        run("build", str(cfg), "--out", str(tmp / "b"), "--workers", "2")
        bench = tmp / "b" / "benchmark"
    cache = tmp / "cache"
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "labelkit.cli", "cache", str(bench), "--scale", str(args.scale)]
        + ["--out", str(cache), "--workers", "2"],
        check=True,
        capture_output=True,
        cwd=REPO,
    )
    t_cache = time.perf_counter() - t0
    n = sum(1 for _ in _samples(bench))
    png_bytes = sum(f.stat().st_size for f in (bench / "data").rglob("*.parquet"))
    cache_bytes = sum(f.stat().st_size for f in (cache / "data").rglob("*.arrow"))
    load = os.getloadavg()[0]
    rates = {
        (what, compact): loader_rate(path, scale, compact)
        for what, path, scale in (("PNG", bench, args.scale), ("cache", cache, None))
        for compact in (False, True)
    }
    load_end = os.getloadavg()[0]
    print(
        f"\n{n} samples at 1408 x 1024, cache at scale {args.scale}; load {load:.1f} -> {load_end:.1f}\n"
    )
    print(f"export (PNG in Parquet): {png_bytes / n / 1e6:.2f} MB per sample")
    print(
        f"labelkit cache, 2 workers: {t_cache:.1f} s ({n / t_cache:.1f} samples/s), "
        f"{cache_bytes / n / 1e6:.2f} MB per sample\n"
    )
    print("| DataLoader, 2 workers | samples/s (wall) | CPU ms per sample | 2 idle cores |")
    print("|---|---|---|---|")
    base = rates[("PNG", False)][0]
    for (what, compact), (rate, cpu_ms) in rates.items():
        source = "PNG shards" if what == "PNG" else "cache"
        tensors = "compact (uint8 RGB)" if compact else "float32 image"
        print(
            f"| {source}, {tensors} | {rate:.1f} ({rate / base:.1f}x) | {cpu_ms:.1f} | "
            f"{2000 / cpu_ms:.0f} samples/s |"
        )
    codec_table(bench, args.scale, tmp)


def codec_table(bench: Path, scale: float, tmp: Path) -> None:
    from schemas.cache import CODECS, CacheFile, write_cache_file

    src = sorted((bench / "data").rglob("*.parquet"))[0]
    print("\n| codec | MB per sample | read ms per sample (process CPU) |")
    print("|---|---|---|")
    for codec in CODECS:
        dst = tmp / f"codec-{codec}" / "data" / "shard.arrow"
        info = write_cache_file(src, dst, scale, codec)
        f = CacheFile(dst)
        times = []
        for _ in range(3):
            for i in range(len(f)):
                t0 = time.process_time()
                f.sample(i)
                times.append(time.process_time() - t0)
        print(
            f"| {codec} | {info.bytes / info.rows / 1e6:.2f} | {statistics.median(times) * 1e3:.1f} |"
        )


def _samples(bench: Path):
    from schemas.io import iter_rows

    yield from iter_rows(bench, columns=["sample_id"], batch_size=256)


if __name__ == "__main__":
    main()
