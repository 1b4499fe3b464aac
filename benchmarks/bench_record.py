"""Cost of ``labelkit eval --record``: one episode with and without its Rerun recording.

    .venv/bin/python benchmarks/bench_record.py --difficulty hard --pairs 1

Runs ``labelkit.closed_loop.run.run_one`` on the same generated scene (GT+SPH, the
default protocol, 352 x 256, nothing rendered) alternately without and with
``[eval.record]`` (plain first), ``--pairs`` times, in this one process. Reports per run
the process CPU time (every thread: Rerun encodes and writes on its own threads) and
the wall time, the ratio recorded / plain (median over pairs), whether the JSONL log
bytes are identical, and the recording's size. Prints the load average beside it.

On a shared machine the pair's difference is within its noise, so the recorder's own
work is also timed directly: the CPU time of the episode's thread inside the
recorder's hooks (``time.thread_time``; Rerun's encoder and file threads are not in
it, but are in the process CPU time above).
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import tempfile
import time
from pathlib import Path

from generators.sim.config import SimConfig
from labelkit.closed_loop import EvalConfig
from labelkit.closed_loop.run import EpisodeTask, recording_path, run_one
from labelkit.closed_loop.scenes import GeneratedScenes
from labelkit.viz.config import RecordConfig
from labelkit.viz.episode import EpisodeRecorder

HOOKS = ("__init__", "begin", "on_step", "on_plan", "on_attempt", "end", "close")
hook_seconds: dict[str, float] = {}


def _timed(name, fn):
    def call(*args, **kwargs):
        t0 = time.thread_time()
        try:
            return fn(*args, **kwargs)
        finally:
            hook_seconds[name] = hook_seconds.get(name, 0.0) + time.thread_time() - t0

    return call


for _name in HOOKS:
    setattr(EpisodeRecorder, _name, _timed(_name, getattr(EpisodeRecorder, _name)))


def _args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--difficulty", default="hard", choices=("easy", "moderate", "hard"))
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--pairs", type=int, default=1)
    p.add_argument("--every-steps", type=int, default=RecordConfig().every_steps)
    return p.parse_args()


def _run(cfg: EvalConfig, task: EpisodeTask, out: Path) -> tuple[float, float, bytes]:
    scenes = GeneratedScenes(cfg.scene, cfg.base_seed, cfg.fill_rounds)
    c0, w0 = time.process_time(), time.perf_counter()
    result, _ = run_one(cfg, scenes, task, out)
    return time.process_time() - c0, time.perf_counter() - w0, result.log_bytes()


def main() -> None:
    args = _args()
    base = dict(
        policies=["sph"],
        difficulties=[args.difficulty],
        episodes=args.episode + 1,
        progress=False,
        scene=SimConfig(width=352, height=256),
    )
    plain = EvalConfig(**base)
    recorded = EvalConfig(**base, record=RecordConfig(enabled=True, every_steps=args.every_steps))
    task = EpisodeTask("sph", args.difficulty, args.episode, frames=False)
    out = Path(tempfile.mkdtemp(prefix="bench-record-"))
    load = os.getloadavg()
    rows, same = [], True
    for k in range(args.pairs):
        cpu_p, wall_p, log_p = _run(plain, task, out / f"plain{k}")
        hook_seconds.clear()
        cpu_r, wall_r, log_r = _run(recorded, task, out / f"rec{k}")
        hooks = sum(hook_seconds.values())
        parts = ", ".join(f"{n} {v:.2f}" for n, v in sorted(hook_seconds.items()))
        same &= log_p == log_r
        size = recording_path(out / f"rec{k}", task).stat().st_size
        rows.append((cpu_p, cpu_r, wall_p, wall_r, size))
        print(f"pair {k}: plain {cpu_p:.1f} CPU-s / {wall_p:.1f} s wall, recorded "
              f"{cpu_r:.1f} CPU-s / {wall_r:.1f} s wall ({cpu_r / cpu_p:.3f}x CPU), "
              f"{size / 1e6:.1f} MB; recorder hooks {hooks:.2f} CPU-s = "
              f"{100 * hooks / cpu_r:.1f} % of the recorded run ({parts})", flush=True)  # fmt: skip
    ratio = statistics.median(r[1] / r[0] for r in rows)
    wall_ratio = statistics.median(r[3] / r[2] for r in rows)
    attempts = log_p.count(b'"event": "attempt"')
    print(f"\n{datetime.date.today()}, {args.difficulty} GT+SPH episode {args.episode}, "
          f"{attempts} attempts, every_steps {args.every_steps}, {args.pairs} pair(s); "
          f"load average at start {load[0]:.2f}, {load[1]:.2f}, {load[2]:.2f}, at end "
          f"{', '.join(f'{x:.2f}' for x in os.getloadavg())}")  # fmt: skip
    print(f"recorded / plain: {ratio:.3f}x CPU, {wall_ratio:.3f}x wall (median over pairs); "
          f"JSONL log bytes identical: {same}; recording {rows[-1][4] / 1e6:.1f} MB")  # fmt: skip


if __name__ == "__main__":
    main()
