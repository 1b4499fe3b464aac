"""``labelkit build --plan``: shards, samples, core-hours, disk, VLM cost and the physics
labeller's core-hours, running nothing.

Disk model (bytes per sample ``b``: generate's rows, images included; ``m``: everything
else the build keeps per sample, i.e. annotate and label rows and, with
``drop_generate_images``, the slimmed generate rows):

- without ``drop_generate_images``: the images are stored twice, in ``generate/`` and
  in the benchmark, so peak = final = ``2 b + m`` per sample;
- with it, each generate shard loses its image bytes as soon as the benchmark shards
  holding its samples are committed and verified, so at any moment a sample's images
  are in one place except for the shards being aggregated: peak =
  ``b + m`` per sample plus ``workers`` generate shards, final = ``b + m`` per sample.
"""

from __future__ import annotations

import os
from pathlib import Path

from labelkit.config import config_hash, to_dict
from labelkit.manifest import read_manifest

META_BYTES_PER_SAMPLE = 8.0e3
"""Annotate + label (K = 5) + slim generate bytes per sample; measured on the demo (7.5 kB),
nearly independent of the image size."""


def measured_costs(out: Path, build) -> tuple[float, float, str]:
    """(core-s, bytes) per sample from committed generate shards of ``out``, else the config's."""
    data = read_manifest(out / "generate") or {}
    done = [s for s in data.get("shards", {}).values() if s.get("status") == "done"]
    rows = sum(s["rows"] for s in done)
    if rows:
        cpu = sum(s.get("stats", {}).get("cpu_seconds", 0.0) for s in done)
        size = sum(s.get("bytes_with_images", s["bytes"]) for s in done)  # images dropped or not
        return cpu / rows, size / rows, f"measured over {rows} samples in {out}"
    return build.est_core_seconds_per_sample, build.est_bytes_per_sample, "[build] estimate"


PHYSICS_TRIAL_CORE_S = {"easy": 0.33, "moderate": 0.63, "hard": 1.10}
"""Core-seconds per simulated pick (build the world, pick, settle), the scene's rebuild
from its seed included, per difficulty: ``benchmarks/bench_physics_labels.py``'s core-s
per sample over its trials per sample at the default settings (BENCHMARKS.md)."""


def physics_trials(physics) -> float:
    """Expected simulated picks per sample of a ``PhysicsConfig``: the candidates and the
    audited first picks (about half of them are new), times the depth of a greedy search."""
    per_state = physics.top_m + physics.random_m + 0.5 * physics.audit_k
    return per_state * (physics.depth if physics.search == "greedy" else 1)


def physics_costs(cfgs, out: Path) -> tuple[dict[str, float], str] | None:
    """Core-s per sample of the physics labeller per difficulty, or None without one.

    Measured per trial over committed label shards of ``out`` when there are any, else
    the constants above; either way scaled by ``physics_trials``.
    """
    label = cfgs.label
    if not any(lab.physical for lab in label.labelers):
        return None
    trials = physics_trials(label.physics)
    per_trial, source = dict(PHYSICS_TRIAL_CORE_S), "estimate"
    measured = _measured_trial_cost(out)
    if measured is not None:
        per_trial = dict.fromkeys(per_trial, measured[0])
        source = f"measured over {measured[1]} trials in {out}"
    return {d: trials * per_trial[d] for d in per_trial}, source


def _measured_trial_cost(out: Path) -> tuple[float, int] | None:
    cpu = trials = 0.0
    for folder in sorted(Path(out).glob("label*")):
        data = read_manifest(folder) or {}
        for shard in data.get("shards", {}).values():
            stats = shard.get("stats", {})
            cpu += float(stats.get("physics_cpu_s", 0.0))
            trials += int(stats.get("physics_trials", 0))
    return (cpu / trials, int(trials)) if trials else None


def disk_estimate(samples: int, per_bytes: float, shard_samples: int, workers: int, drop: bool):
    """(benchmark, peak, final) bytes of a build (see the module docstring)."""
    bench = samples * per_bytes
    meta = samples * META_BYTES_PER_SAMPLE
    if not drop:
        return bench, 2 * bench + meta, 2 * bench + meta
    in_flight = min(samples, workers * shard_samples) * per_bytes
    return bench, bench + meta + in_flight, bench + meta


def _size(n: float) -> str:
    return f"{n / 1e9:.1f} GB" if n >= 1e9 else f"{n / 1e6:.1f} MB"


def format_plan(cfgs, out: Path, workers: int | None = None) -> str:
    """The plan of a build config (``cfgs``: ``labelkit.build.StageConfigs``)."""
    from labelkit.stages.label import estimate_cost

    g = cfgs.generate
    samples = g.num_samples()
    per_difficulty = {d: n for d, n in g.samples.items() if n}
    scenes = sum(g.num_scenes(d) for d in per_difficulty)
    num_shards = g.num_shards()
    per_sample, per_bytes, source = measured_costs(out, cfgs.build)
    core_s = samples * per_sample
    cores = os.cpu_count() or 1
    workers = workers or cfgs.build.workers or cores
    shard_samples = g.scenes_per_shard * g.sim.states_per_scene
    bench, peak, final = disk_estimate(
        samples, per_bytes, shard_samples, workers, cfgs.build.drop_generate_images
    )
    cost = estimate_cost(cfgs.label, samples)
    drop = cfgs.build.drop_generate_images
    lines = [
        f"plan for {out} (config {config_hash(to_dict(cfgs.generate))[:8]})",
        f"  scenes        {scenes} ("
        + ", ".join(f"{d} {g.num_scenes(d)}" for d in per_difficulty)
        + f"; {g.sim.states_per_scene} rollout states per scene)",
        f"  samples       {samples} ("
        + ", ".join(f"{d} {n}" for d, n in per_difficulty.items())
        + ")",
        f"  split         val {cfgs.aggregate.val_samples} samples (whole scenes), train the rest",
        f"  shards        {num_shards} per stage ({g.scenes_per_shard} scenes each)",
        f"  core-hours    {core_s / 3600:.1f} (generate at {per_sample:.3f} core-s per sample, {source})",
        f"  wall time     {core_s / 3600 / cores:.1f} h on {cores} cores; "
        f"{core_s / 3600 / 64:.2f} h on 64",
        f"  disk          benchmark {_size(bench)} ({per_bytes / 1e6:.2f} MB per sample, {source})",
        f"  disk final    {_size(final)} ({final / max(bench, 1):.2f}x the benchmark; "
        + (
            "generate/ keeps no image bytes once they are in the benchmark)"
            if drop
            else "images in generate/ and in the benchmark; [build] drop_generate_images "
            "= true keeps one copy)"
        ),
        f"  disk peak     {_size(peak)}"
        + (
            f" (benchmark + metadata + {workers} generate shards being aggregated)"
            if drop
            else " (= final)"
        ),
        f"  VLM requests  {cost.requests} ({cost.describe()})",
    ]
    physics = physics_costs(cfgs, out)
    if physics is not None:
        per, why = physics
        core = sum(n * per[d] for d, n in per_difficulty.items())
        lines.append(
            f"  physics       {core / 3600:.1f} core-hours ("
            + ", ".join(f"{d} {per[d]:.1f}" for d in per_difficulty)
            + f" core-s per sample; {why}); {core / 3600 / cores:.1f} h on {cores} cores"
        )
    return "\n".join(lines)
