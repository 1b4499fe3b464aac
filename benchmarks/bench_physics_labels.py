"""Physics labeller cost: core-seconds per sample per difficulty, against the offline labeller.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_physics_labels.py [--scenes 2] [--out DIR]

For each difficulty, a small build (``--scenes`` scenes of 15 rollout states, 128 x 96,
primitives, workers 1) is labelled twice from the same generate and annotate folders:

- baseline: the offline labeller alone (K = 5), the label stage's CPU seconds;
- physics: the offline labeller plus ``provider = "physics"`` at the default
  ``[label.physics]`` (3 SPH + 2 random candidates, audit of each offline ranking's
  first 3 picks, one-step search); its cost is the label stage's CPU seconds less the
  baseline's, so it includes rebuilding each scene from its seed;
- greedy (``--greedy``): the same with ``search = "greedy"`` (depth 2);
- legacy (``--compare``): the physics labeller with the closed loop's earlier pick and
  settle settings (``LEGACY_PICK`` / ``LEGACY_SIM``: a 10 cm approach, the whole lift
  stepped, settles of at least 1 s at rest below 1 mm/s), beside the current ones, with
  the share of samples whose physics first pick is the same under both.

Prints core-s per sample, trials and physics steps per sample, and the first-pick
agreement of physics with SPH. CPU time, not wall time: the figures hold on a shared
machine; quote ``uptime`` with them.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from labelkit.build import BuildOptions, run_build

CONFIG = """
[generate]
seed = 77
scenes_per_shard = 1
samples = {{ {difficulty} = {samples} }}

[generate.sim]
width = 128
height = 96
renderer = "tiny"
states_per_scene = 15
rollout_policy = "sph"

[label]
[[label.labelers]]
name = "offline"
provider = "offline"
samples = 5
{physics}
[aggregate]
val_samples = 0

[build]
workers = 1
"""

PHYSICS = """
[[label.labelers]]
name = "physics"
provider = "physics"
samples = 1

[label.physics]
search = "{search}"
"""


def legacy_tables() -> str:
    """``[label.physics.pick]`` / ``[label.physics.sim]`` with the earlier settings."""
    from labelkit.closed_loop.config import LEGACY_PICK, LEGACY_SIM

    def table(name: str, values: dict) -> str:
        rows = "".join(f"{k} = {json.dumps(v)}\n" for k, v in values.items())
        return f"\n[label.physics.{name}]\n{rows}"

    return table("pick", LEGACY_PICK) + table("sim", LEGACY_SIM)


def physics_first_picks(folder: Path) -> dict[str, int]:
    import pyarrow.parquet as pq

    out = {}
    for f in sorted((folder / "data").glob("*.parquet")):
        for r in pq.read_table(f, columns=["sample_id", "labeler", "ranking"]).to_pylist():
            if r["labeler"] == "physics" and r["ranking"]:
                out[r["sample_id"]] = r["ranking"][0]
    return out


def label_stats(folder: Path) -> dict:
    data = json.loads((folder / "manifest.json").read_text())
    shards = [s for s in data["shards"].values() if s.get("status") == "done"]
    total: dict = {"rows": sum(s["rows"] for s in shards)}
    for s in shards:
        for k, v in s.get("stats", {}).items():
            if isinstance(v, int | float):
                total[k] = total.get(k, 0) + v
    return total


def build(work: Path, difficulty: str, samples: int, physics: str) -> dict:
    cfg = work / f"{difficulty}-{abs(hash(physics)) % 10**6}.toml"
    cfg.write_text(CONFIG.format(difficulty=difficulty, samples=samples, physics=physics))
    out = work / difficulty
    t0 = time.perf_counter()
    code = run_build(BuildOptions(config=cfg, out=out, stages=["generate", "annotate", "label"],
                                  progress=False))  # fmt: skip
    if code:
        raise SystemExit(f"build of {cfg} failed")
    folders = sorted(out.glob("label*"), key=lambda p: p.stat().st_mtime)
    stats = label_stats(folders[-1])
    stats["wall_s"] = time.perf_counter() - t0
    stats["folder"] = folders[-1]
    return stats


def first_pick_agreement(folder: Path) -> float:
    import pyarrow.parquet as pq

    agree = []
    ann_dir = json.loads((folder / "manifest.json").read_text())["inputs"]["annotated"]
    ann_dir = (folder / ann_dir).resolve() if not Path(ann_dir).is_absolute() else Path(ann_dir)
    sph = {}
    for f in sorted((ann_dir / "data").glob("*.parquet")):
        for r in pq.read_table(f, columns=["sample_id", "sph_order"]).to_pylist():
            sph[r["sample_id"]] = r["sph_order"]
    for f in sorted((folder / "data").glob("*.parquet")):
        for r in pq.read_table(f, columns=["sample_id", "labeler", "ranking"]).to_pylist():
            if r["labeler"] == "physics" and r["ranking"]:
                agree.append(float(r["ranking"][0] == sph[r["sample_id"]][0]))
    return statistics.fmean(agree) if agree else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--difficulties", nargs="+", default=["easy", "moderate", "hard"])
    ap.add_argument("--greedy", action="store_true", help="also measure search = greedy")
    ap.add_argument("--compare", action="store_true", help="also the earlier pick / settle")
    ap.add_argument("--out", type=Path, help="keep the builds here (default: a temp folder)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.out or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        print("difficulty  mode       samples  core-s/sample  trials/sample  steps/sample  "
              "first pick = SPH  (offline baseline core-s/sample)")  # fmt: skip
        for d in args.difficulties:
            samples = args.scenes * 15
            base = build(work, d, samples, "")
            base_cpu = base["cpu_seconds"] / samples
            modes = (["legacy"] if args.compare else []) + ["one_step"]
            modes += ["greedy"] if args.greedy else []
            folders = {}
            for mode in modes:
                physics = PHYSICS.format(search="one_step" if mode == "legacy" else mode)
                run = build(
                    work, d, samples, physics + (legacy_tables() if mode == "legacy" else "")
                )
                folders[mode] = run["folder"]
                n = run.get("physics_samples", 0) or 1
                cost = run["cpu_seconds"] / n - base_cpu
                print(
                    f"{d:<11} {mode:<10} {n:>7}  {cost:>13.2f}  "
                    f"{run.get('physics_trials', 0) / n:>13.1f}  "
                    f"{run.get('physics_steps', 0) / n:>12.0f}  "
                    f"{first_pick_agreement(run['folder']):>16.2f}  ({base_cpu:.4f})"
                )
            if args.compare:
                old, new = (
                    physics_first_picks(folders["legacy"]),
                    physics_first_picks(folders["one_step"]),
                )
                same = [old[k] == new[k] for k in old if k in new]
                print(f"{d:<11} first pick unchanged, legacy -> current: "
                      f"{sum(same)} of {len(same)} samples ({100 * statistics.fmean(same):.1f} %)")  # fmt: skip


if __name__ == "__main__":
    main()
