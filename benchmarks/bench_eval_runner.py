"""Per-episode overhead of running evaluation episodes through the runner.

    python benchmarks/bench_eval_runner.py [--episodes 20] [--baseline 17d8113]

Times ``--episodes`` easy GT+SPH episodes (one worker, default protocol, scene snapshots
built once beforehand so both sides restore the same cached scenes) twice: through this
checkout's runner (``labelkit.evaluation.run_eval``: a manifest commit, sha256 and
lock per episode) and through the previous evaluator's own loop, a checkout of commit
``--baseline`` in a temporary ``git worktree``, each in a fresh process; and, to tell the runner's own cost from the changes to the
episode code since ``--baseline``, this checkout's ``run_one`` in the same plain loop
("loop"). Prints each
side's per-episode wall seconds (from the manifest for the runner, measured by the
process around each episode for the baseline: both include the scene restore, the
episode and its log) and the median over episodes of runner / baseline, paired by
episode index (same scene, same log bytes), with the load average beside it.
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

REPO = Path(__file__).resolve().parents[1]

CONFIG = """
[eval]
policies = ["sph"]
difficulties = ["easy"]
episodes = {episodes}
progress = false
[eval.scene]
width = 352
height = 256
renderer = "tiny"
"""

TIMED = r"""
import json, sys, time
from pathlib import Path
from labelkit.closed_loop.config import EvalConfig
from labelkit.config import load_config
cfg = load_config(EvalConfig, Path(sys.argv[1]), section="eval", overrides=[])
out = Path(sys.argv[2])
mode = sys.argv[3]
if mode == "runner":
    from labelkit.evaluation import run_eval
    run_eval(cfg, out)
    shards = json.loads((out / "manifest.json").read_text())["shards"]
    print(json.dumps([shards[str(i)]["stats"]["seconds"] for i in range(cfg.episodes)]))
else:  # the previous evaluator: its in-process loop, timed around each episode
    from labelkit.closed_loop import run as r
    from labelkit.closed_loop.scenes import GeneratedScenes
    scenes = GeneratedScenes(cfg.scene, cfg.base_seed, cfg.fill_rounds, str(out / "scenes"))
    seconds = []
    for task in r.tasks_of(cfg):
        t0 = time.perf_counter()
        r.run_one(cfg, scenes, task, out)
        seconds.append(time.perf_counter() - t0)
    print(json.dumps(seconds))
"""


def _run(code_root: Path, config: Path, out: Path, mode: str) -> list[float]:
    env = {**os.environ, "PYTHONPATH": str(code_root), "TQDM_DISABLE": "1"}
    done = subprocess.run([sys.executable, "-c", TIMED, str(config), str(out), mode], env=env,
                          capture_output=True, text=True, check=True, cwd=code_root)  # fmt: skip
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--baseline", default="17d8113", help="commit of the previous evaluator")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        config = tmp / "eval.toml"
        config.write_text(CONFIG.format(episodes=args.episodes))
        base = tmp / "baseline"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(base),
                        args.baseline], check=True, capture_output=True)  # fmt: skip
        try:
            warm = tmp / "warm"  # build the scene snapshots once; both sides restore them
            _run(REPO, config, warm, "runner")
            runs = {}
            sides = (("baseline", base, "baseline"), ("loop", REPO, "baseline"),
                     ("runner", REPO, "runner"))  # fmt: skip
            for name, root, mode in sides:
                out = tmp / f"out-{name}"
                out.mkdir()
                os.symlink(warm / "scenes", out / "scenes")
                runs[name] = _run(root, config, out, mode)
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)],
                           check=False, capture_output=True)  # fmt: skip

    def overhead(a: str, b: str) -> float:
        return statistics.median(x / y for x, y in zip(runs[a], runs[b], strict=True)) - 1

    load = os.getloadavg()
    for name, seconds in runs.items():
        print(f"{name:9s} median {statistics.median(seconds):.3f} s/episode, "
              f"total {sum(seconds):.1f} s over {len(seconds)} episodes")  # fmt: skip
    print(f"per-episode overhead (median runner / baseline): {overhead('runner', 'baseline'):+.1%}")
    print(
        f"  of which this checkout's episode code (loop / baseline): "
        f"{overhead('loop', 'baseline'):+.1%}"
    )
    print(f"  and the runner itself (runner / loop, same code): {overhead('runner', 'loop'):+.1%}")
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} CPUs"
          + (" (busy machine: figures inflated and noisy)" if load[0] > 2 else ""))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
