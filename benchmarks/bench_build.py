"""`labelkit build` throughput: the demo config with 1 and 2 local workers and with Ray.

    .venv/bin/python benchmarks/bench_build.py [--config configs/demo.toml] [--scale 3] [--no-ray]
    .venv/bin/python benchmarks/bench_build.py --relabel [--repeats 3]
    .venv/bin/python benchmarks/bench_build.py --plan-shards 15000

Each run builds the config from scratch into a temporary folder (all four stages; the
config's sample counts multiplied by ``--scale`` so that there are enough shards to
share) and reports samples per second of wall time; scaling efficiency = (2-worker rate) /
(2 x 1-worker rate). From the generate manifest's measured core-seconds per sample it
projects the wall time of the full paper benchmark (163,222 samples) on N cores.

``--relabel``: per repeat, a from-scratch build of the config (the baseline), then a
build of the same config with another ``[label]`` (K = 3 instead of the config's) into
the same folder, which reuses generate and annotate; medians of both wall times.

``--plan-shards N``: the setup cost of an N-shard build: wall time of ``--plan`` and of
planning every generate shard (``prepare``) for a config with N one-scene shards.
"""

from __future__ import annotations

import argparse
import contextlib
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
    p.add_argument("--relabel", action="store_true", help="relabel vs from-scratch instead")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--plan-shards", type=int, help="measure the setup cost of N shards instead")
    args = p.parse_args()
    if args.relabel:
        return bench_relabel(args.config, args.repeats)
    if args.plan_shards:
        return bench_plan(args.plan_shards)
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


RELABEL = 'label.labelers=[{name = "offline", provider = "offline", samples = 3}]'


def bench_relabel(config: Path, repeats: int) -> None:
    import statistics

    scratch, relabel = [], []
    tmp = Path(tempfile.mkdtemp(prefix="bench-relabel-"))
    for r in range(repeats):
        out = tmp / f"r{r}"
        scratch.append(build(config, out, "--workers", "2"))
        relabel.append(build(config, out, "--workers", "2", "--set", RELABEL))
        assert len(list(out.glob("benchmark@*"))) == 1
        shutil.rmtree(out)
    a, b = statistics.median(scratch), statistics.median(relabel)
    print(f"config: {config}, {repeats} repeats, 2 workers")
    print(f"  from scratch (baseline): median {a:.2f} s  {[round(x, 2) for x in scratch]}")
    print(f"  relabel ([label] K=3):   median {b:.2f} s  {[round(x, 2) for x in relabel]}")
    print(f"  relabel / scratch: {b / a:.2f}")
    shutil.rmtree(tmp, ignore_errors=True)


def bench_plan(num_shards: int) -> None:
    sys.path.insert(0, str(REPO))
    from labelkit.build import load_stage_configs
    from labelkit.plan import format_plan

    tmp = Path(tempfile.mkdtemp(prefix="bench-plan-"))
    cfg = tmp / "c.toml"
    cfg.write_text(
        (REPO / "configs" / "ordermind-sim.toml")
        .read_text()
        .replace("scenes_per_shard = 8", "scenes_per_shard = 1")
    )
    per = num_shards * 15 // 3
    overrides = [f"generate.samples={{easy = {per}, moderate = {per}, hard = {per}}}"]
    t0 = time.perf_counter()
    cfgs = load_stage_configs(cfg, overrides)
    format_plan(cfgs, tmp / "out")
    t_plan = time.perf_counter() - t0
    g = cfgs.generate
    t0 = time.perf_counter()
    rows = [g.shard_samples(i) for i in range(g.num_shards())]
    t_rows = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(g.num_shards()):  # what every shard task does before its work
        g.shard_range(i)
    t_each = time.perf_counter() - t0
    t_setup, submitted = _setup_until_first_wait(cfgs, tmp / "build")
    print(f"{g.num_shards()} shards, {sum(rows)} samples")
    print(
        f"  build setup until the first wait:   {t_setup * 1e3:.1f} ms ({submitted} shards submitted)"
    )
    print(f"  --plan (load config + plan):        {t_plan * 1e3:.1f} ms")
    print(f"  rows of every shard (prepare):      {t_rows * 1e3:.1f} ms")
    print(f"  every shard's own range, in total:  {t_each * 1e3:.1f} ms")
    shutil.rmtree(tmp, ignore_errors=True)


class _Stop(Exception):
    pass


class _CountingExecutor:
    """Accepts submissions and stops the runner at its first wait (no shard runs)."""

    def __init__(self) -> None:
        self.count = 0

    def submit(self, *args) -> int:
        self.count += 1
        return self.count

    def wait_any(self, handles):
        raise _Stop


def _setup_until_first_wait(cfgs, out: Path) -> tuple[float, int]:
    """Wall time of opening every stage and submitting every ready shard of a build."""
    from labelkit.build import stage_folders
    from labelkit.runner import StageRun, run_chain
    from labelkit.stages.registry import build_stages, spec

    t0 = time.perf_counter()
    folders = stage_folders(cfgs, out)
    runs = [
        StageRun(n, cfgs.sections[n], folders[n], {k: folders[u] for k, u in spec(n).reads.items()})
        for n in build_stages()
    ]
    executor = _CountingExecutor()
    with contextlib.suppress(_Stop):
        run_chain(runs, executor, progress=False)
    return time.perf_counter() - t0, executor.count


if __name__ == "__main__":
    main()
