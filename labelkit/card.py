"""The benchmark's dataset card: ``README.md`` plus PNG figures, written by ``aggregate``.

The export stage fills a ``CardStats`` (``CardStatsBuilder`` accumulates it one sample at
a time, so nothing holds the dataset in memory) and calls ``write_card``. The card says
what the benchmark is, its counts per split and difficulty, object and category counts,
the labellers and prompt versions, label agreement statistics (overall and by
labeller), the physics audit when a physics labeller ran, and how to load the data
(pyarrow.dataset, labelkit's readers and torch Dataset, Hugging Face ``datasets``,
DuckDB). Its YAML front matter lists the Parquet files per split in the Hugging Face
``configs`` form, so ``datasets.load_dataset(BENCHMARK_DIR)`` finds them, and declares
every column in ``dataset_info`` (``schemas.hf``), with ``rgb``, ``depth`` and
``instances`` as ``Image()`` features so that ``datasets`` and the hub viewer show them
as pictures (16-bit depth and instance PNGs decode to PIL mode ``I;16``, values exact).

Figures go to ``figures/``: the histogram of objects per sample and of label agreement
(matplotlib's Agg canvas when matplotlib imports, else drawn with cv2) and, when given,
an example sample with its pick order drawn (``labelkit.draw.render_order_png``). The
agreement by labeller and the physics audit (``labelkit.audit``) are also written as
``label_audit.json`` beside the card, which ``labelkit info`` reads. The same stats give
byte-identical files (no dates or library versions are written).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from labelkit.audit import AUDIT_FILE, agreement_table, audit_json_text, audit_summary, audit_table
from labelkit.card_figures import (  # noqa: F401  (figure names are part of the card's API)
    FIGURE_SIZE_PX,
    Histogram,
    agreement_histogram,
    histogram_png,
    objects_histogram,
    resolve_backend,
)
from labelkit.card_stats import CardStats, CardStatsBuilder  # noqa: F401  (re-exported)
from schemas.arrow import SAMPLE_SCHEMA
from schemas.records import DIFFICULTIES, SPLITS

CARD_NAME = "README.md"
FIGURE_DIR = "figures"
EXAMPLE_FIGURE = "example_order.png"
OBJECTS_FIGURE = "objects_per_sample.png"
AGREEMENT_FIGURE = "label_agreement.png"
PREVIEW_FIGURE = "depth_instances_preview.png"

TORCH_LOADER = ("schemas.torch_dataset", "BenchmarkDataset", "StreamingBenchmark")
"""Module, map-style and iterable Dataset classes named in the card's loading section."""

BENCHMARK_NAME = "Manipulation Ordering Benchmark"


# --------------------------------------------------------------------------- text


def _fmt(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{x:.3f}"


def _ordered_keys(keys: Iterable[str], canonical: Sequence[str]) -> list[str]:
    keys = set(keys)
    return [k for k in canonical if k in keys] + sorted(keys - set(canonical))


def _count_table(counts: dict[str, dict[str, int]], what: str) -> list[str]:
    splits = _ordered_keys(counts, SPLITS)
    diffs = _ordered_keys({d for by in counts.values() for d in by}, DIFFICULTIES)
    lines = [
        f"| {what} | " + " | ".join(diffs) + " | total |",
        "|---" * (len(diffs) + 2) + "|",
    ]
    for split in splits:
        row = [counts[split].get(d, 0) for d in diffs]
        lines.append(f"| {split} | " + " | ".join(str(v) for v in row) + f" | {sum(row)} |")
    col = [sum(counts[s].get(d, 0) for s in splits) for d in diffs]
    lines.append("| total | " + " | ".join(str(v) for v in col) + f" | {sum(col)} |")
    return lines


SIZE_CATEGORIES = ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"),
                   (1_000_000, "100K<n<1M"), (10_000_000, "1M<n<10M"))  # fmt: skip
"""The hub's ``size_categories`` bins (upper bound exclusive); above: ``10M<n<100M``."""

CITATION = """@inproceedings{yan2025ordermind,
  title     = {Learning Spatial-Aware Manipulation Ordering},
  author    = {Yan, Yuxiang and Zhou, Zhiyuan and Gao, Xin and Li, Guanghao and Li, Shenglin
               and Chen, Jiaqi and Pu, Qunyan and Pu, Jian},
  booktitle = {Advances in Neural Information Processing Systems (NeurIPS)},
  year      = {2025}
}"""
"""The OrderMind paper, whose benchmark this is (the card's Citation section)."""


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

    splits = _ordered_keys(stats.data_globs, SPLITS)
    configs = [
        {
            "config_name": "all",
            "default": True,
            "data_files": [{"split": s, "path": stats.data_globs[s]} for s in splits],
        }
    ]
    samples = stats.samples
    for difficulty in _ordered_keys({d for by in samples.values() for d in by}, DIFFICULTIES):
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


def _front_matter(stats: CardStats, out_dir: Path | str) -> list[str]:
    return ["---", *card_data(stats, out_dir).to_yaml().splitlines(), "---", ""]


def labellers_sentence(stats: CardStats) -> str:
    """Who ranked the objects, as the labels say: the offline stand-in (simulated), a
    physics labeller, or vision-language models by name."""
    simulated = [x for x in stats.labelers if x.endswith(" simulated")]
    models = [x for x in stats.labelers if not x.endswith(" simulated")]
    parts = []
    if simulated:
        parts.append(
            "the offline labeller, a stand-in that needs no network (rankings drawn around "
            "the spatial-priors heuristic, marked `simulated`: "
            + ", ".join(f"`{x.removesuffix(' simulated')}`" for x in simulated)
            + ")"
        )
    if models:
        parts.append("labellers " + ", ".join(f"`{x}`" for x in models))
    if not parts:
        return "No labeller's ranking is recorded."
    return (
        "The rankings come from "
        + " and ".join(parts)
        + "; several rankings per sample are fused with a Plackett-Luce model into the"
        " consensus `order` (first pick first) with a log-strength score per object"
        " (`order_scores`)."
    )


def _intro(stats: CardStats) -> list[str]:
    return [
        f"# {BENCHMARK_NAME}",
        "",
        "Cluttered tabletop scenes seen by a top-down RGB-D camera, each object with its",
        "3D box, attributes and spatial priors, and the order in which a suction robot",
        "should pick the objects (the OrderMind paper's benchmark).",
        labellers_sentence(stats),
        "A scene yields several samples: the full scene (step 0) and the states after each",
        "pick. The train/val split is made by scene, so no state of a validation scene is",
        "in training. Each difficulty is a config (`easy`, `moderate`, `hard`; `all` is the",
        "default).",
        "",
        f"- samples: **{stats.num_samples}**"
        + (f" from **{stats.num_scenes}** scenes" if stats.scenes_per_split else ""),
        "- sources: " + (", ".join(f"{k} {v}" for k, v in stats.sources.items()) or "n/a"),
        f"- license: {stats.license or 'not set (`[aggregate] license`)'}",
        f"- schema version: `{stats.schema_version}`; config hash: `{stats.config_hash}`"
        + (f"; labelkit {stats.package_version}" if stats.package_version else ""),
        *_rollout_pick_lines(stats.rollout_pick),
        "",
    ]


def _rollout_pick_lines(settings: dict) -> list[str]:
    """The header's line on the generator's pick rollout (none for a teleport rollout)."""
    if not settings:
        return []
    flat = {k: v for k, v in settings.items() if not isinstance(v, dict)}
    flat.update(
        {f"{k}.{n}": w for k, v in settings.items() if isinstance(v, dict) for n, w in v.items()}
    )
    return [
        '- states after each pick are simulated suction picks (`rollout_mode = "pick"`), '
        "with the `[generate.pick]` settings: "
        + ", ".join(f"`{k} = {v!r}`" for k, v in sorted(flat.items()))
    ]


def _counts_section(stats: CardStats) -> list[str]:
    lines = ["## Samples per split and difficulty", ""] + _count_table(stats.samples, "split")
    if stats.scenes_per_split:
        splits = _ordered_keys(stats.scenes_per_split, SPLITS)
        lines += [
            "",
            "Scenes per split: "
            + ", ".join(f"{s} {stats.scenes_per_split[s]}" for s in splits)
            + ".",
        ]
    return lines + [""]


def _objects_section(stats: CardStats) -> list[str]:
    per = stats.objects_per_sample
    total = int(per.sum())
    lines = ["## Objects", ""]
    if per.size:
        lines.append(
            f"{total} object instances; per sample: mean {per.mean():.2f}, median "
            f"{float(np.median(per)):g}, min {int(per.min())}, max {int(per.max())}."
        )
    lines += ["", "| category | objects | share |", "|---|---|---|"]
    cat_total = sum(stats.category_counts.values()) or 1
    for cat, count in sorted(stats.category_counts.items(), key=lambda kv: (-kv[1], kv[0])):
        lines.append(f"| {cat} | {count} | {count / cat_total:.1%} |")
    lines += ["", f"![objects per sample]({FIGURE_DIR}/{OBJECTS_FIGURE})", ""]
    return lines + _fit_flags_section(stats)


def _fit_flags_section(stats: CardStats) -> list[str]:
    """Real objects whose fitted box carries a fit flag ("" when none do)."""
    if not stats.flagged_objects:
        return []
    lines = [
        "## Fit flags (real frames)",
        "",
        f"{stats.flagged_objects} real objects carry a fit flag (`objects[].fit_flags`; "
        "their notes are in `objects[].fit_quality.note`). Objects flagged `held` are in the "
        "robot's gripper and are not in the order.",
        "",
        "| flag | objects |",
        "|---|---|",
    ]
    lines += [f"| {flag} | {n} |" for flag, n in stats.fit_flags.items()]
    if stats.flagged_examples:
        lines += ["", "Flagged objects (sample:id):", ""]
        lines += [f"- {example}" for example in stats.flagged_examples]
    return lines + [""]


def _reach_section(stats: CardStats) -> list[str]:
    """Per difficulty: the share of objects out of the arm's reach (centre outside the
    workspace W or pick face past the approach limit) and of consensus first picks that
    are; nothing when the export predates the ``reachable`` attribute."""
    if not stats.reach:
        return []
    lines = [
        "## Reach",
        "",
        "Objects out of the arm's reach: centre outside the workspace W (|x|, |y| <= 0.35 m)",
        "or pick face tilted past the approach limit. Scenes start with every object in",
        "reach; objects pushed out during picking stay, and SPH ranks them last.",
        "",
        "| difficulty | objects | unreachable | samples | first pick unreachable |",
        "|---|---|---|---|---|",
    ]
    for difficulty in _ordered_keys(set(stats.reach), DIFFICULTIES):
        r = stats.reach[difficulty]
        share = r.unreachable / r.objects if r.objects else 0.0
        first = r.first_unreachable / r.first_picks if r.first_picks else 0.0
        lines.append(
            f"| {difficulty} | {r.objects} | {r.unreachable} ({share:.1%}) | {r.first_picks} "
            f"| {r.first_unreachable} ({first:.1%}) |"
        )
    return lines + [""]


def agreement_summary(agreement: np.ndarray) -> dict[str, float]:
    """mean, median, p10, p90 of the finite agreement values, and how many are finite."""
    finite = agreement[np.isfinite(agreement)]
    if not finite.size:
        nan = float("nan")
        return {"mean": nan, "median": nan, "p10": nan, "p90": nan, "defined": 0.0}
    return {
        "mean": float(finite.mean()),
        "median": float(np.median(finite)),
        "p10": float(np.percentile(finite, 10)),
        "p90": float(np.percentile(finite, 90)),
        "defined": float(finite.size),
    }


def _labels_section(stats: CardStats) -> list[str]:
    summary = agreement_summary(stats.agreement)
    invalid = stats.labels_invalid / stats.labels_total if stats.labels_total else 0.0
    return [
        "## Labels",
        "",
        "- labellers: " + (", ".join(f"`{x}`" for x in stats.labelers) or "none"),
        "- prompt versions: " + (", ".join(f"`{x}`" for x in stats.prompt_versions) or "none"),
        (
            f"- labels: {stats.labels_total}, invalid: {stats.labels_invalid} ({invalid:.1%})"
            if stats.labels_total
            else "- labels: not counted"
        ),
        f"- label agreement (mean Kendall tau of each label to the consensus) over "
        f"{int(summary['defined'])} samples: mean {_fmt(summary['mean'])}, median "
        f"{_fmt(summary['median'])}, p10 {_fmt(summary['p10'])}, p90 {_fmt(summary['p90'])}",
        *_weights_line(stats),
        f"- samples flagged for low agreement (kept, `label_agreement` tells): {stats.flagged}",
        f"- samples excluded for low agreement (not in the files): {stats.excluded}",
        f"- samples excluded for having no valid label (not in the files): {stats.no_valid_label}",
        "",
        f"![label agreement]({FIGURE_DIR}/{AGREEMENT_FIGURE})",
        "",
    ] + _audit_sections(stats)


def _weights_line(stats: CardStats) -> list[str]:
    """The fusion weights, each labeller named that has no valid label marked."""
    if not stats.fusion_weights:
        return []
    seen = stats.label_audit.agreement if stats.label_audit is not None else None
    parts = []
    for name, weight in sorted(stats.fusion_weights.items()):
        unused = seen is not None and name not in seen
        parts.append(f"`{name}` {weight:g}" + (" (no valid label by this name)" if unused else ""))
    return ["- fusion weights (weighted likelihood; other labellers 1): " + ", ".join(parts)]


def _audit_sections(stats: CardStats) -> list[str]:
    audit = stats.label_audit
    if audit is None:
        return []
    lines = [
        "### Agreement by labeller",
        "",
        "Kendall tau of each valid ranking to the sample's consensus `order`, averaged",
        "over the rankings where it is defined (two or more ids in common).",
        "",
        *agreement_table(audit),
        "",
    ]
    if not audit.has_physics:
        return lines
    return lines + [
        "### Physics audit",
        "",
        "The physics labeller tried picks in simulation from each sim sample's own state.",
        "For each labeller's valid rankings and for the consensus, the first `audit_k` picks",
        "(from the physics row) are checked against those outcomes: a pick is bad when it",
        "failed or disturbed the others (moved beyond the threshold, fell, left the",
        "workspace). *mean bad in first k*: bad picks per ranking; *bad / failed /",
        "disturbing*: shares of the picks with an outcome; *coverage*: picks with an outcome",
        "over k per ranking.",
        "",
        f"{audit_summary(audit)}.",
        "",
        *audit_table(audit),
        "",
    ]


def _loading_section(stats: CardStats) -> list[str]:
    module, map_style, iterable = TORCH_LOADER
    glob = stats.default_glob
    hf_split = next(iter(_ordered_keys(stats.data_globs, SPLITS)), "train")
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


def _limitations_section(stats: CardStats) -> list[str]:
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


def render_card(
    stats: CardStats, has_example: bool, has_previews: bool = False, out_dir: Path | str = "."
) -> str:
    """The card's Markdown text (``out_dir``: the benchmark folder, for the split sizes)."""
    lines = _front_matter(stats, out_dir) + _intro(stats)
    if has_example:
        lines += [
            f"![a sample with its pick order drawn]({FIGURE_DIR}/{EXAMPLE_FIGURE})",
            "",
            "Numbers are the consensus pick order (1 = first); arrows go from each pick",
            "to the next; colour runs from green (early) to red (late).",
            "",
        ]
    if has_previews:
        lines += [
            f"![depth and instances of that sample, colourised]({FIGURE_DIR}/{PREVIEW_FIGURE})",
            "",
            "`depth` and `instances` are 16-bit PNGs (depth in units of `depth_scale` metres,",
            "instances as object ids), which image viewers, the hub's included, show almost",
            "black. The picture above colourises them for one sample (depth: near is bright;",
            "instances: one colour per id); the columns themselves keep the exact values.",
            "",
        ]
    lines += _counts_section(stats) + _objects_section(stats) + _reach_section(stats)
    lines += _labels_section(stats) + _loading_section(stats) + _limitations_section(stats)
    return "\n".join(lines)


def write_card(
    out_dir: Path | str,
    stats: CardStats,
    example_png: bytes | None = None,
    figure_backend: str = "auto",
    preview_png: bytes | None = None,
) -> Path:
    """Write ``README.md`` and ``figures/*.png`` into ``out_dir``; returns the card path.

    example_png: PNG bytes of a sample with its order drawn (``render_order_png``), or
    None to leave the example out. preview_png: that sample's depth and instances,
    colourised (``labelkit.draw.render_preview_png``), or None. figure_backend: ``auto``
    (matplotlib if importable, else cv2), ``matplotlib`` or ``cv2``.

    All or nothing: every file is written under a temporary name first, and only when
    all are complete are they renamed, the card last. A failed write (a full disk)
    removes the temporary files and leaves the previous card and figures as they were
    (``UsageError``, exit 2); the same command then writes the same bytes.
    """
    out = Path(out_dir)
    figures = out / FIGURE_DIR
    backend = resolve_backend(figure_backend)
    files = [
        (
            figures / OBJECTS_FIGURE,
            histogram_png(objects_histogram(stats.objects_per_sample), backend),
        ),
        (figures / AGREEMENT_FIGURE, histogram_png(agreement_histogram(stats.agreement), backend)),
    ]
    if example_png is not None:
        files.append((figures / EXAMPLE_FIGURE, example_png))
    if preview_png is not None:
        files.append((figures / PREVIEW_FIGURE, preview_png))
    if stats.label_audit is not None:
        files.append((out / AUDIT_FILE, audit_json_text(stats.label_audit).encode("utf-8")))
    card = out / CARD_NAME
    text = render_card(stats, example_png is not None, preview_png is not None, out)
    files.append((card, text.encode("utf-8")))
    _write_all(files, out)
    return card


def _write_all(files: list[tuple[Path, bytes]], out: Path) -> None:
    """Write every (path, bytes) under ``path.tmp``, then rename them in order; on an
    ``OSError`` nothing is renamed and the temporary files are removed."""
    from labelkit.errors import UsageError

    tmps = [path.with_name(path.name + ".tmp") for path, _ in files]
    try:
        for (path, data), tmp in zip(files, tmps, strict=True):
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
    except OSError as e:
        for tmp in tmps:
            tmp.unlink(missing_ok=True)
        raise UsageError(
            f"{out}: the dataset card could not be written ({e.strerror or e}); the previous "
            "card is unchanged: free space and rerun the same command to finish it"
        ) from None
    for (path, _), tmp in zip(files, tmps, strict=True):
        tmp.replace(path)
