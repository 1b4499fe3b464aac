"""The dataset card's YAML header: the Hugging Face hub's card data (license, task and
size categories, one ``configs`` entry per difficulty plus ``all``, the features and
split sizes), and the benchmark's name.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

from labelkit.card_stats import CardStats
from schemas.arrow import SAMPLE_SCHEMA
from schemas.records import DIFFICULTIES, SPLITS

BENCHMARK_NAME = "Manipulation Ordering Benchmark"


def ordered_keys(keys: Iterable[str], canonical: Sequence[str]) -> list[str]:
    """``keys`` in ``canonical``'s order (splits, difficulties), then the others sorted."""
    keys = set(keys)
    return [k for k in canonical if k in keys] + sorted(keys - set(canonical))


SIZE_CATEGORIES = ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"),
                   (1_000_000, "100K<n<1M"), (10_000_000, "1M<n<10M"))  # fmt: skip
"""The hub's ``size_categories`` bins (upper bound exclusive); above: ``10M<n<100M``."""


def size_category(samples: int) -> str:
    """The hub's ``size_categories`` bin of ``samples`` rows."""
    return next((name for top, name in SIZE_CATEGORIES if samples < top), "10M<n<100M")


def card_data(stats: CardStats, out_dir: Path | str):
    """The YAML header as ``huggingface_hub.DatasetCardData``: license, task category, size
    category, one ``configs`` entry per difficulty plus ``all`` (the default), and the
    features (``schemas.hf``) with the split sizes of ``all`` (samples, and bytes of the
    split's Parquet files under ``out_dir``)."""
    from huggingface_hub import DatasetCardData

    from schemas.hf import hf_features

    splits = ordered_keys(stats.data_globs, SPLITS)
    configs = [
        {
            "config_name": "all",
            "default": True,
            "data_files": [{"split": s, "path": stats.data_globs[s]} for s in splits],
        }
    ]
    samples = stats.samples
    for difficulty in ordered_keys({d for by in samples.values() for d in by}, DIFFICULTIES):
        files = [
            {"split": s, "path": stats.difficulty_glob.format(split=s, difficulty=difficulty)}
            for s in splits
            if samples.get(s, {}).get(difficulty)
        ]
        configs.append({"config_name": difficulty, "data_files": files})
    split_sizes = [
        {
            "name": s,
            "num_bytes": sum(p.stat().st_size for p in Path(out_dir).glob(stats.data_globs[s])),
            "num_examples": sum(samples.get(s, {}).values()),
        }
        for s in splits
    ]
    return DatasetCardData(
        pretty_name=BENCHMARK_NAME,
        license=stats.license or "unknown",
        task_categories=["robotics"],
        size_categories=[size_category(stats.num_samples)],
        tags=["robotics", "manipulation", "pick-order", "rgb-d"],
        configs=configs,
        dataset_info={
            "config_name": "all",
            "features": hf_features(SAMPLE_SCHEMA),
            "splits": split_sizes,
        },
    )


def front_matter(stats: CardStats, out_dir: Path | str) -> list[str]:
    return ["---", *card_data(stats, out_dir).to_yaml().splitlines(), "---", ""]
