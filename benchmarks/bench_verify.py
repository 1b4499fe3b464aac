"""Cost of read verification: DataLoader samples/s with this tree against another tree.

    .venv/bin/python benchmarks/bench_verify.py --baseline OLD_TREE [--bench DIR] [--rounds 3]

Readers now check every listed shard's sha256 once per process and every Parquet
page's checksum, and validate each decoded order. This measures what that costs the
training loader: ``bench_cache.loader_rate`` (2 workers, batch 8, 4 passes per epoch,
median of 3 epochs after a warm-up) on the same benchmark and cache, run in a fresh
process by this tree and by ``--baseline`` (a checkout of the code before the
change, e.g. ``git archive COMMIT | tar -x -C OLD_TREE``), alternating rounds so both
see the same machine load. It also times building the dataset (where the sha256 of
every file is checked) and reports the ratio of the medians.

On a shared machine the wall rates move by more than the effect, so ``--micro``
also measures the verification work itself in process CPU, in one process,
alternating: reading every row group with and without page-checksum verification,
decoding the rows (``decode_row``, which validates orders) against the same decode
without the order check, and hashing the files (once per process), each per sample.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent

PROBE = """
import json, sys, time
from bench_cache import loader_rate
from schemas.torch_dataset import BenchmarkDataset
path, scale, compact = sys.argv[1], (None if sys.argv[2] == "none" else float(sys.argv[2])), sys.argv[3] == "1"
t0 = time.perf_counter()
BenchmarkDataset(path, scale=scale)
open_s = time.perf_counter() - t0
rate, cpu_ms = loader_rate(path, scale, compact)
print(json.dumps({"rate": rate, "cpu_ms": cpu_ms, "open_s": open_s}))
"""


def probe(tree: Path, path: Path, scale: float | None, compact: bool) -> dict:
    env = {**os.environ, "PYTHONPATH": f"{tree}:{tree / 'benchmarks'}"}
    out = subprocess.run(
        [sys.executable, "-c", PROBE, str(path), "none" if scale is None else str(scale),
         "1" if compact else "0"],
        check=True, capture_output=True, text=True, cwd=tree, env=env,
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--baseline", type=Path, required=True, help="tree of the code before")
    p.add_argument("--bench", type=Path, help="an existing benchmark folder")
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--scale", type=float, default=0.5)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--micro", action="store_true", help="also the CPU cost per sample")
    p.add_argument("--micro-only", action="store_true", help="only that (needs --bench)")
    args = p.parse_args()
    if args.micro_only:
        micro(args.bench)
        return
    sys.path.insert(0, str(HERE))
    from bench_export import CONFIG, run

    tmp = Path(tempfile.mkdtemp(prefix="bench-verify-"))
    bench = args.bench
    if bench is None:
        cfg = tmp / "c.toml"
        cfg.write_text(CONFIG.format(samples=args.samples))
        run("build", str(cfg), "--out", str(tmp / "b"), "--workers", "2")
        bench = tmp / "b" / "benchmark"
    run("cache", str(bench), "--scale", str(args.scale), "--out", str(tmp / "cache"),
        "--workers", "2")  # fmt: skip
    cases = {"PNG shards": (bench, args.scale, True), "cache": (tmp / "cache", None, True)}
    results: dict = {(c, t): [] for c in cases for t in ("baseline", "verified")}
    load0 = os.getloadavg()[0]
    for _ in range(args.rounds):
        for case, (path, scale, compact) in cases.items():
            for tag, tree in (("baseline", args.baseline), ("verified", REPO)):
                results[(case, tag)].append(probe(tree, path, scale, compact))
    load1 = os.getloadavg()[0]
    total_mb = sum(f.stat().st_size for f in (bench / "data").rglob("*.parquet")) / 1e6
    print(f"\n{bench}: {total_mb:.1f} MB of shards; {args.rounds} rounds; "
          f"load {load0:.1f} -> {load1:.1f}\n")  # fmt: skip
    print("| loader (compact tensors) | baseline samples/s | verified samples/s | ratio | "
          "dataset open s (baseline / verified) |")  # fmt: skip
    print("|---|---|---|---|---|")
    for case in cases:
        base = [r["rate"] for r in results[(case, "baseline")]]
        ver = [r["rate"] for r in results[(case, "verified")]]
        ob = statistics.median(r["open_s"] for r in results[(case, "baseline")])
        ov = statistics.median(r["open_s"] for r in results[(case, "verified")])
        mb, mv = statistics.median(base), statistics.median(ver)
        print(f"| {case} | {mb:.1f} ({', '.join(f'{x:.1f}' for x in base)}) | {mv:.1f} "
              f"({', '.join(f'{x:.1f}' for x in ver)}) | {mv / mb:.3f} | {ob:.2f} / {ov:.2f} |")  # fmt: skip
    if args.micro:
        micro(bench)


def micro(bench: Path, reps: int = 5) -> None:
    """Process CPU ms per sample of each verification step (see the module docstring)."""
    import time

    import pyarrow.parquet as pq

    import schemas.codec as codec
    from schemas.io import sha256_file, shard_files

    files = shard_files(bench)
    n = sum(pq.ParquetFile(f).metadata.num_rows for f in files)

    def read(verify: bool) -> list:
        rows = []
        for f in files:
            pf = pq.ParquetFile(f, page_checksum_verification=verify)
            for i in range(pf.num_row_groups):
                rows += pf.read_row_group(i).to_pylist()
        return rows

    def timed(fn) -> float:
        t0 = time.process_time()
        fn()
        return time.process_time() - t0

    rows = read(False)
    real_check = codec.check_order
    plain = lambda order, ids, where: [int(x) for x in order]  # noqa: E731
    t = {k: [] for k in ("read", "read+crc", "decode", "decode+order", "sha256")}
    for _ in range(reps):
        t["read"].append(timed(lambda: read(False)))
        t["read+crc"].append(timed(lambda: read(True)))
        codec.check_order = plain
        t["decode"].append(timed(lambda: [codec.decode_row(r) for r in rows]))
        codec.check_order = real_check
        t["decode+order"].append(timed(lambda: [codec.decode_row(r) for r in rows]))
        t["sha256"].append(timed(lambda: [sha256_file(f) for f in files]))
    med = {k: 1e3 * statistics.median(v) / n for k, v in t.items()}
    print(
        f"\nprocess CPU per sample ({n} samples, median of {reps}; load {os.getloadavg()[0]:.1f})"
    )
    print("| step | ms per sample |\n|---|---|")
    for k, v in med.items():
        print(f"| {k} | {v:.3f} |")
    print(f"| page checksums (read+crc - read) | {med['read+crc'] - med['read']:.3f} |")
    print(f"| order check (decode+order - decode) | {med['decode+order'] - med['decode']:.3f} |")


if __name__ == "__main__":
    main()
