"""``labelkit build --plan``: shards, samples, core-hours, disk and VLM cost, running nothing.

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
    return "\n".join(lines)
