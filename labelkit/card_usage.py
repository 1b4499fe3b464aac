"""The dataset card's closing sections: how to load the benchmark (pyarrow, labelkit's
readers and torch Dataset, Hugging Face ``datasets``, DuckDB), its limitations, and the
paper to cite.
"""

from __future__ import annotations

from labelkit.card_header import ordered_keys
from labelkit.card_stats import CardStats
from schemas.records import SPLITS

TORCH_LOADER = ("schemas.torch_dataset", "BenchmarkDataset", "StreamingBenchmark")
"""Module, map-style and iterable Dataset classes named in the card's loading section."""


def loading_section(stats: CardStats) -> list[str]:
    module, map_style, iterable = TORCH_LOADER
    glob = stats.default_glob
    hf_split = next(iter(ordered_keys(stats.data_globs, SPLITS)), "train")
    return [
        "## Loading",
        "",
        "Paths are relative to this folder. pyarrow (non-image columns, filtered):",
        "",
        "```python",
        "import pyarrow.dataset as ds",
        f'data = ds.dataset("{glob.split("/")[0]}", format="parquet")',
        'val = data.to_table(columns=["sample_id", "order", "label_agreement"],',
        '                    filter=ds.field("split") == "val")',
        "```",
        "",
        "labelkit's readers (decoded images) and torch Dataset (lazy decoding, sharded",
        "across DataLoader workers):",
        "",
        "```python",
        "from schemas.io import iter_samples",
        f"from {module} import {map_style}, {iterable}",
        'sample = next(iter_samples("."))  # a decoded Sample: rgb, depth, instances, order',
        f'train = {map_style}("data/train")  # or {iterable}("data/train") to stream',
        "```",
        "",
        "For training, `labelkit cache . --scale 0.5 --out CACHE` writes the images decoded",
        f"and resized (memory-mapped lz4 Arrow files); `{map_style}(CACHE)` reads them with",
        "no PNG decoding, several times faster.",
        "",
        "Hugging Face `datasets` (the splits come from this card's `configs` block; `rgb`,",
        "`depth` and `instances` are `Image()` features, decoded to PIL images; depth is",
        "16-bit, metres = value * `depth_scale`):",
        "",
        "```python",
        "import numpy as np",
        "from datasets import load_dataset",
        'bench = load_dataset("path/to/this/folder")',
        f'row = bench["{hf_split}"][0]',
        'rgb = row["rgb"]  # PIL RGB image, width x height',
        'depth_m = np.asarray(row["depth"], dtype=np.float32) * row["depth_scale"]',
        "```",
        "",
        "DuckDB (or pandas / polars on the same files):",
        "",
        "```sql",
        "SELECT difficulty, count(*), avg(label_agreement)",
        f"FROM read_parquet('{glob}') GROUP BY difficulty;",
        "```",
        "",
        '`order` is an SQL keyword: quote the column, `"order"` (lists count from 1):',
        "",
        "```sql",
        'SELECT sample_id, "order"[1] AS first_pick, len("order") AS picks',
        f"FROM read_parquet('{glob}') ORDER BY sample_id LIMIT 5;",
        "```",
        "",
    ]


def limitations_section(stats: CardStats) -> list[str]:
    simulated = any(x.endswith(" simulated") for x in stats.labelers)
    lines = ["## Limitations", ""]
    if simulated:
        lines.append(
            "- Labels marked `simulated` come from the offline labeller: they follow the "
            "spatial-priors heuristic with noise and carry no model's judgement."
        )
    lines += [
        "- Orders are what labellers rank as a good pick order, not measured outcomes; the "
        "closed-loop evaluation (`labelkit eval`) is the measured check.",
        "- Simulated scenes are PyBullet renders of box-like objects on a table: lighting, "
        "textures, depth noise and object shapes are simpler than a real cell's.",
        "- Real objects that could not be fitted (e.g. a mask of a few pixels) and objects "
        "held by the robot are not in the order (their `order_scores` are NaN).",
        "- The split is by scene within one generator; it says nothing about other cameras, "
        "object sets or robots.",
        "",
        "## Citation",
        "",
        "```bibtex",
        CITATION,
        "```",
        "",
    ]
    return lines


CITATION = """@inproceedings{yan2025ordermind,
  title     = {Learning Spatial-Aware Manipulation Ordering},
  author    = {Yan, Yuxiang and Zhou, Zhiyuan and Gao, Xin and Li, Guanghao and Li, Shenglin
               and Chen, Jiaqi and Pu, Qunyan and Pu, Jian},
  booktitle = {Advances in Neural Information Processing Systems (NeurIPS)},
  year      = {2025}
}"""
"""The OrderMind paper, whose benchmark this is (the card's Citation section)."""
