"""``labelkit noise``: a copy of a benchmark with a fraction of pairwise label orders flipped.

For the paper's label-noise study. Every shard of the input benchmark maps to the
same relative file in the output; each sample's noise comes from
``labelkit.noise.sample_rng(seed, sample_id)``, so the result does not depend on the
shard layout. The consensus is re-fused with the benchmark's own fusion settings.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from labelkit.config import from_dict
from labelkit.fusion import FusionConfig
from labelkit.manifest import read_manifest
from labelkit.noise import NoiseConfig, apply_noise, sample_rng
from labelkit.stages.aggregate import pickable_ids
from labelkit.stages.base import StagePlan, StageSpec
from schemas.arrow import SAMPLE_SCHEMA
from schemas.codec import label_from_dict, label_to_dict
from schemas.io import iter_rows

SCHEMA = SAMPLE_SCHEMA


@dataclass
class NoiseStageConfig:
    noise: NoiseConfig = field(default_factory=NoiseConfig)


STAGE = StageSpec(
    "noise",
    None,
    NoiseStageConfig,
    reads={"benchmark": "aggregate"},
    sharding="follow",
    in_build=False,
    help="perturb a fraction of pairwise orders of a benchmark's labels",
    input_help="a benchmark folder",
)


def add_arguments(parser) -> None:
    """``labelkit noise``'s settings are flags (the stage has no config section)."""
    parser.add_argument("--ratio", type=float, required=True, help="fraction of pairs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--mode",
        choices=("flip", "randomize"),
        default="flip",
        help="flip reverses each chosen pair; randomize re-draws it (the noise study's reading)",
    )


def apply_arguments(cfg: NoiseStageConfig | None, args) -> NoiseStageConfig:
    """The config of ``--ratio``, ``--seed`` and ``--mode``."""
    return NoiseStageConfig(noise=NoiseConfig(ratio=args.ratio, seed=args.seed, mode=args.mode))


def prepare(cfg: NoiseStageConfig, out_dir: Path, inputs: dict[str, Path]) -> StagePlan:
    bench = Path(inputs["benchmark"])
    data = read_manifest(bench)
    if data is None or data.get("stage") not in ("aggregate", "noise"):
        raise FileNotFoundError(f"{bench}: not a benchmark folder (no aggregate manifest.json)")
    files = [s["file"] for _, s in sorted(data["shards"].items(), key=lambda kv: int(kv[0]))]
    fusion = data["config"].get("fusion", {})
    return StagePlan(
        num_shards=len(files),
        inputs={"benchmark": str(bench.absolute())},
        extra={"_files": files, "_fusion": fusion},
    )


def shard_file(plan: StagePlan, index: int) -> str:
    return plan.extra["_files"][index]


def shard_rows(cfg: NoiseStageConfig, plan: StagePlan, index: int, stats: dict):
    fusion = from_dict(FusionConfig, plan.extra["_fusion"], where="benchmark manifest [fusion]")
    moved = []
    source = Path(plan.inputs["benchmark"]) / plan.extra["_files"][index]
    for row in iter_rows(source, batch_size=4):
        labels = [label_from_dict(d) for d in row["labels"]]
        ids = pickable_ids(row["objects"])  # held and unfitted objects stay out of the order
        rng = sample_rng(cfg.noise.seed, row["sample_id"])
        noisy = apply_noise(labels, ids, row["order"], cfg.noise, fusion, rng)
        score_of = dict(zip(ids, noisy.fusion.scores, strict=True))
        row.update(
            labels=[label_to_dict(lb) for lb in noisy.labels],
            order=[int(x) for x in noisy.fusion.order],
            order_scores=[float(score_of.get(o["id"], float("nan"))) for o in row["objects"]],
            label_agreement=float(noisy.fusion.agreement),
        )
        moved.append(noisy.consensus_discordance)
        yield row
    stats["mean_consensus_discordance"] = sum(moved) / len(moved) if moved else 0.0


def finalize(cfg: NoiseStageConfig, plan: StagePlan, out_dir: Path) -> Path:
    """The input's ``splits.json`` and a dataset card counted from the noisy copy."""
    import shutil

    from labelkit.card import write_card
    from labelkit.stages.aggregate import collect_card_stats

    splits = Path(plan.inputs["benchmark"]) / "splits.json"
    if splits.is_file():
        shutil.copyfile(splits, out_dir / "splits.json")
    stats = collect_card_stats(out_dir)
    stats.config_hash = read_manifest(out_dir)["config_hash"]
    return write_card(out_dir, stats, None)
