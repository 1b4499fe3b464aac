"""``aggregate``: Plackett-Luce consensus per sample and the self-contained benchmark.

Reads a ``label`` folder and, through the manifests, the ``annotate`` and ``generate``
folders behind it (no extra arguments). Writes::

    OUT/data/<split>/<difficulty>/shard-XXXXX.parquet   SAMPLE_SCHEMA, one row per sample
    OUT/manifest.json, OUT/splits.json, OUT/README.md (dataset card), OUT/figures/*.png,
    OUT/label_audit.json (agreement by labeller, physics audit: ``labelkit.audit``)

Each row goes under its own split and difficulty: output shard ``k`` is the part of
input shard ``i`` in one (split, difficulty) cell, so a shard that mixes difficulties
is exported under each of their folders. Real frames keep the split they were imported
with (``real_split = "keep"``, the default: ``test`` frames form a ``test`` split);
``real_split = "resplit"`` splits them with the simulated scenes.

Splits are made by scene, never by sample, so no rollout state of a validation scene
is in training, and they are stratified by difficulty: each difficulty gets its share
of ``val_samples`` (see ``assign_splits``). The split is exact whenever
``val_samples`` is a multiple of the rollout length, and at least one scene always
stays in ``train``. An output file keeps its input shard's index, so the export is a
pure function of the inputs and the config and reruns are byte-identical.

Every image column is decoded once before export (``check_images``), so an image that
does not decode never reaches a benchmark.

Low-agreement samples (``fusion.min_agreement``) are flagged (``label_flagged``) or,
with ``fusion.low_agreement = "exclude"``, left out; either way they are counted in
the manifest and the card. A sample of two or more objects with no usable label gets
no made-up order: it is left out and counted (``no_valid_label``) in both. Objects held
by the robot (real frames) are left out of the order; their ``order_scores`` are NaN.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from labelkit.config import HASH_IF_SET, ConfigError
from labelkit.errors import DamagedShard
from labelkit.fusion import FusionConfig, fuse_labels
from labelkit.images import scene_rows
from labelkit.manifest import manifest_input, read_manifest
from labelkit.stages.base import StagePlan, StageSpec, input_shards, require_input
from schemas.arrow import IMAGE_COLUMNS, SAMPLE_SCHEMA, SCHEMA_VERSION
from schemas.codec import decode_png, label_from_dict
from schemas.io import iter_rows, iter_samples, read_table
from schemas.records import FIT_FLAGS, SPLITS, ObjectRecord

SCHEMA = SAMPLE_SCHEMA
REAL_SPLIT_MODES = ("keep", "resplit")
MAX_FLAGGED_EXAMPLES = 20
"""The card names at most this many flagged real objects (all are counted)."""


@dataclass
class AggregateConfig:
    """The ``[aggregate]`` section.

    val_samples: samples in the validation split (whole scenes; the paper: 1,500).
    split_seed: seed of the scene shuffle that picks validation scenes.
    fusion: Plackett-Luce settings (``labelkit.fusion.FusionConfig``).
    labelers: names of the labellers whose labels enter the benchmark (and its
        consensus); empty = all. One label folder can so give several benchmarks, e.g.
        offline-only, physics-only and fused (``labelkit study labels``).
    """

    val_samples: int = 1500
    split_seed: int = 0
    fusion: FusionConfig = field(default_factory=FusionConfig)
    labelers: list[str] = field(default_factory=list, metadata=HASH_IF_SET)
    real_split: str = field(default="keep", metadata=HASH_IF_SET)
    """``keep``: a real frame keeps the split it was imported with (``[generate.real]
    split``; ``test`` frames form a ``test`` split); ``resplit``: real scenes are split
    into train / val with the simulated ones."""
    license: str = field(default="", metadata=HASH_IF_SET)
    """The dataset card's license, a Hugging Face license id (``cc-by-4.0``, ``mit``,
    ``other``...); empty: ``unknown``. Set it before publishing a benchmark."""

    def __post_init__(self) -> None:
        if self.val_samples < 0:
            raise ValueError(f"val_samples: must be >= 0, got {self.val_samples}")
        if self.real_split not in REAL_SPLIT_MODES:
            raise ValueError(
                f"real_split: must be one of {REAL_SPLIT_MODES}, got {self.real_split!r}"
            )


SET_EXAMPLE = "val_samples=2"
"""The ``--set`` example of ``labelkit aggregate --help`` (a test runs it)."""

STAGE = StageSpec(
    "aggregate",
    "aggregate",
    AggregateConfig,
    reads={"labels": "label"},
    output="benchmark",
    sharding="gather",
    help="Plackett-Luce consensus and the benchmark export",
)


def stage_inputs(labels_dir: Path) -> dict[str, str]:
    """The label, annotate and generate folders behind a label folder (from manifests)."""
    labels_dir = Path(labels_dir)
    lab = read_manifest(labels_dir)
    if lab is None or lab.get("stage") != "label":
        raise FileNotFoundError(f"{labels_dir}: not a label stage folder (no label manifest.json)")
    annotated = manifest_input(labels_dir, "annotated")
    ann = read_manifest(annotated)
    if ann is None:
        raise FileNotFoundError(
            f"{annotated}: the annotate folder named by {labels_dir} is missing"
        )
    scenes = manifest_input(annotated, "scenes")
    if read_manifest(scenes) is None:
        raise FileNotFoundError(f"{scenes}: the generate folder named by {annotated} is missing")
    return {
        "labels": str(labels_dir.absolute()),
        "annotated": str(annotated),
        "scenes": str(scenes),
    }


def assign_splits(
    scene_samples: dict[str, int],
    val_samples: int,
    seed: int,
    difficulty_of: dict[str, str] | None = None,
) -> dict[str, str]:
    """scene_id -> split, stratified by difficulty. Deterministic in its arguments.

    The scene ids are shuffled with ``seed``. Each difficulty gets a quota of the
    validation samples proportional to its share of all samples (largest remainder, so
    the quotas add up to ``val_samples``); first, whole scenes of the common rollout
    length go to ``val`` while they fit their difficulty's quota; then the rest
    (``val_samples`` minus what was taken) is filled one whole scene at a time, each
    from the difficulty furthest below its quota that has a scene that fits,
    common-length scenes before the shorter last scenes. The split is therefore exact whenever ``val_samples`` is a
    multiple of the rollout length (or the short scenes make up the rest), and at least
    one scene always stays in ``train``. ``difficulty_of``: scene_id -> difficulty
    (None: one stratum).
    """
    scenes = sorted(scene_samples)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5C1]))
    shuffled = [scenes[k] for k in rng.permutation(len(scenes))]
    common = max(scene_samples.values(), default=0)
    shuffled.sort(key=lambda s: scene_samples[s] != common)  # stable: keeps the shuffle
    stratum = difficulty_of or {}
    groups: dict[str, list[str]] = defaultdict(list)
    for scene in shuffled:
        groups[stratum.get(scene, "")].append(scene)
    quota = _quotas({g: sum(scene_samples[s] for s in v) for g, v in groups.items()}, val_samples)
    split = {s: "train" for s in scenes}
    taken = dict.fromkeys(groups, 0)
    budget = [max(0, len(scenes) - 1)]  # scenes that may still go to val

    def take(scene: str, group: str) -> None:
        split[scene] = "val"
        taken[group] += scene_samples[scene]
        budget[0] -= 1

    for group, members in sorted(groups.items()):
        for scene in members:
            size = scene_samples[scene]
            if budget[0] and size == common and taken[group] + size <= quota[group]:
                take(scene, group)
    while budget[0]:  # one scene at a time, to the difficulty furthest below its quota
        left = val_samples - sum(taken.values())
        fits = {
            g: next((x for x in v if split[x] == "train" and 0 < scene_samples[x] <= left), None)
            for g, v in groups.items()
        }
        open_groups = sorted(
            (g for g, x in fits.items() if x), key=lambda g: (taken[g] - quota[g], g)
        )
        if not open_groups:
            break
        take(fits[open_groups[0]], open_groups[0])
    return split


def _quotas(samples: dict[str, int], val_samples: int) -> dict[str, int]:
    """val_samples shared in proportion to ``samples`` (largest remainder), capped by them."""
    total = sum(samples.values())
    if total == 0:
        return dict.fromkeys(samples, 0)
    want = min(val_samples, total)
    exact = {g: want * n / total for g, n in samples.items()}
    quota = {g: int(v) for g, v in exact.items()}
    for g in sorted(exact, key=lambda g: (-(exact[g] - quota[g]), g))[: want - sum(quota.values())]:
        quota[g] += 1
    return quota


def prepare(cfg: AggregateConfig, out_dir: Path, inputs: dict[str, Path]) -> StagePlan:
    paths = stage_inputs(Path(inputs["labels"]))
    check_labelers(cfg, Path(paths["labels"]))
    num_in = input_shards(Path(paths["labels"]), "label")
    per_shard: list[Counter] = []  # (scene_id, difficulty) -> samples, per input shard
    scene_samples: Counter = Counter()
    difficulty_of: dict[str, str] = {}
    kept: dict[str, str] = {}  # scene_id -> imported split, for real scenes that keep it
    for i in range(num_in):
        cols = ["scene_id", "difficulty", "source"]
        rows = read_table(require_input(paths["annotated"], i), cols).to_pylist()
        if any(r["source"] == "real" for r in rows):  # the imported split is the scenes'
            scenes_rows = read_table(require_input(paths["scenes"], i), ["scene_id", "split"])
            imported = dict(
                zip(
                    *(scenes_rows.column(c).to_pylist() for c in ("scene_id", "split")), strict=True
                )
            )
            for r in rows:
                r["split"] = imported.get(r["scene_id"], "")
        per_shard.append(Counter((r["scene_id"], r["difficulty"]) for r in rows))
        for r in rows:
            difficulty_of[r["scene_id"]] = r["difficulty"]
            if r["source"] == "real" and cfg.real_split == "keep" and r["split"] in SPLITS:
                kept[r["scene_id"]] = r["split"]
            else:
                scene_samples[r["scene_id"]] += 1
    check_valid_labels(Path(paths["labels"]))
    split_of = assign_splits(dict(scene_samples), cfg.val_samples, cfg.split_seed, difficulty_of)
    split_of.update(kept)
    table = []
    for i, scenes in enumerate(per_shard):
        cells: Counter = Counter()
        for (scene, difficulty), n in scenes.items():
            cells[(split_of[scene], difficulty)] += n
        for split in SPLITS:  # one output shard per (input shard, split, difficulty)
            for difficulty in sorted(d for s, d in cells if s == split):
                table.append((i, split, difficulty, cells[(split, difficulty)]))
    return StagePlan(
        num_shards=len(table),
        inputs=paths,
        rows_per_shard=[n for *_, n in table],
        extra={"_table": table, "_split_of": split_of},
    )


def check_valid_labels(labels_dir: Path) -> None:
    """A label folder whose manifest counts labels but not one valid label gives no sample
    an order: refused before anything is written (exit 2)."""
    from labelkit.errors import EmptyOutput

    shards = (read_manifest(labels_dir) or {}).get("shards") or {}
    stats = [s.get("stats") or {} for s in shards.values()]
    labels = sum(int(s.get("labels", 0)) for s in stats)
    if labels and not any("valid" not in s for s in stats) and not sum(s["valid"] for s in stats):
        raise EmptyOutput(
            f"{labels_dir}: 0 of {labels} labels valid, so no sample would get an order "
            f"(`labelkit info {labels_dir}` lists the labellers; each label's error is in "
            "its `error` column)"
        )


def check_labelers(cfg: AggregateConfig, labels_dir: Path) -> None:
    """Every ``[aggregate] labelers`` name must be a labeller of the label folder (a typo
    would otherwise keep no label at all and give an empty benchmark)."""
    if not cfg.labelers:
        return
    config = (read_manifest(labels_dir) or {}).get("config") or {}
    known = [d.get("name") for d in config.get("labelers") or [] if isinstance(d, dict)]
    unknown = [name for name in cfg.labelers if name not in known]
    if known and unknown:
        raise ConfigError(
            f"[aggregate] labelers: {unknown[0]!r} matches no labeller of {labels_dir} "
            f"(it has: {', '.join(str(k) for k in known)})"
        )


def shard_file(plan: StagePlan, index: int) -> str:
    i, split, difficulty, _ = plan.extra["_table"][index]
    return f"data/{split}/{difficulty}/shard-{i:05d}.parquet"


def shard_rows(cfg: AggregateConfig, plan: StagePlan, index: int, stats: dict):
    i, split, difficulty, _ = plan.extra["_table"][index]
    split_of = plan.extra["_split_of"]
    annotations = {
        r["sample_id"]: r
        for r in read_table(require_input(plan.inputs["annotated"], i)).to_pylist()
    }
    labels: dict[str, list] = defaultdict(list)
    keep = set(cfg.labelers)
    for r in read_table(require_input(plan.inputs["labels"], i)).to_pylist():
        if not keep or r["labeler"] in keep:
            labels[r.pop("sample_id")].append(r)
    counts = Counter()
    for row in scene_rows(plan.inputs["scenes"], i, batch_size=4):
        if split_of[row["scene_id"]] != split or row["difficulty"] != difficulty:
            continue
        check_images(row, plan.inputs["scenes"], i)
        ann = annotations.get(row["sample_id"])
        if ann is None:
            raise KeyError(f"{row['sample_id']}: missing from {plan.inputs['annotated']} shard {i}")
        sample_labels = sorted(
            labels.get(row["sample_id"], []), key=lambda d: (d["labeler"], d["sample_index"])
        )
        ids = pickable_ids(ann["objects"])
        if unfitted := sum(not ObjectRecord.from_dict(o).fitted for o in ann["objects"]):
            counts["unfitted"] += unfitted  # left out of the order and the prompt, counted
        fusion = fuse_labels([label_from_dict(d) for d in sample_labels], ids, cfg.fusion)
        score_of = dict(zip(ids, fusion.scores, strict=True))
        counts["samples"] += 1
        if fusion.num_rankings == 0 and len(ids) > 1:
            counts["no_valid_label"] += 1  # no order is made up for it: left out, counted
            continue
        counts["flagged"] += int(fusion.flagged)
        if fusion.excluded:
            counts["excluded"] += 1
            continue
        row.update(
            split=split,
            cam_to_world=ann["cam_to_world"],  # real frames: the fitted table frame
            ee_pose=ann["ee_pose"],
            objects=ann["objects"],
            labels=sample_labels,
            order=[int(x) for x in fusion.order],
            order_scores=[float(score_of.get(o["id"], np.nan)) for o in ann["objects"]],
            label_agreement=float(fusion.agreement),
            label_flagged=bool(fusion.flagged),
        )
        yield row
    stats.update(counts)


def pickable_ids(objects: list[dict]) -> list[int]:
    """Ids of the objects that take part in the order (``ObjectRecord.in_order``: they
    carry a fit and are not held by the robot). The others' ``order_scores`` are NaN."""
    return [o["id"] for o in objects if ObjectRecord.from_dict(o).in_order]


def check_images(row: dict, scenes: str, index: int) -> None:
    """Decode every image column of a row before it is exported; a row that does not
    decode stops the shard with a message naming the sample and the generate shard."""
    for column in IMAGE_COLUMNS:
        try:
            decode_png(row[column], f"{row['sample_id']} {column}")
        except Exception as e:
            raise DamagedShard(
                f"{scenes} shard {index}: {e}; rerun the generate stage for this shard"
            ) from None


# --- the dataset card, once every shard is committed --------------------------------------


def finalize(cfg: AggregateConfig, plan: StagePlan, out_dir: Path) -> Path:
    """Write ``splits.json`` and the dataset card (``README.md``, figures and
    ``label_audit.json``)."""
    from labelkit.card import write_card

    check_exported(out_dir)
    split_of = plan.extra["_split_of"]
    splits = {s: sorted(k for k, v in split_of.items() if v == s) for s in SPLITS}
    (out_dir / "splits.json").write_text(json.dumps(splits, indent=1, sort_keys=True) + "\n")
    stats = collect_card_stats(out_dir)
    manifest = read_manifest(out_dir)
    stats.config_hash = manifest["config_hash"]
    stats.fusion_weights = dict(cfg.fusion.weights)
    shard_stats = [s.get("stats", {}) for s in manifest["shards"].values()]
    stats.excluded = sum(int(s.get("excluded", 0)) for s in shard_stats)
    stats.no_valid_label = sum(int(s.get("no_valid_label", 0)) for s in shard_stats)
    stats.rollout_pick = rollout_pick_settings(Path(plan.inputs["scenes"]))
    stats.license = cfg.license
    example = preview = None
    for sample in iter_samples(out_dir):
        from labelkit.draw import render_preview_png
        from labelkit.show import render_sample_png

        example = render_sample_png(sample)
        preview = render_preview_png(sample)
        break
    card = write_card(out_dir, stats, example, preview_png=preview)
    (out_dir / "manifest.lock").unlink(missing_ok=True)  # no part of the export
    return card


def check_exported(out_dir: Path) -> None:
    """A benchmark of 0 samples gets no card: exit 2 naming why every sample was left out
    (the shard stats: ``no_valid_label``, ``excluded``)."""
    from labelkit.errors import EmptyOutput

    shards = (read_manifest(out_dir) or {}).get("shards") or {}
    if not shards or sum(int(s.get("rows", 0)) for s in shards.values()):
        return
    stats: Counter = Counter()
    for s in shards.values():
        given = s.get("stats") or {}
        stats.update({k: int(given[k]) for k in ("samples", *_LEFT_OUT) if k in given})
    why = ", ".join(f"{n} {text}" for k, text in _LEFT_OUT.items() if (n := stats[k]))
    read = stats.pop("samples", 0)
    raise EmptyOutput(
        f"{out_dir}: 0 of {read} samples exported ({why or 'the label folder had none'}); "
        "no dataset card written"
    )


_LEFT_OUT = {
    "no_valid_label": "without a valid label",
    "excluded": "excluded by low label agreement (fusion.low_agreement)",
}


def rollout_pick_settings(scenes: Path) -> dict:
    """The generate manifest's ``[generate.pick]`` when its rollout picked, else {}."""
    from labelkit.manifest import read_manifest

    gen = (read_manifest(scenes) or {}).get("config") or {}
    picked = (
        gen.get("source", "sim") == "sim" and (gen.get("sim") or {}).get("rollout_mode") == "pick"
    )
    return dict(gen.get("pick") or {}) if picked else {}


def collect_card_stats(out_dir: Path):
    """Counts for the card from the export itself (non-image columns only), with the
    agreement by labeller and the physics audit (``labelkit.audit``)."""
    from labelkit import __version__
    from labelkit.audit import LabelAudit
    from labelkit.card import CardStats
    from labelkit.card_stats import ReachCounts

    counts: Counter = Counter()
    categories: Counter = Counter()
    agreement, objects_per_sample = [], []
    labelers, versions = set(), set()
    scenes: dict[str, set] = defaultdict(set)
    flagged = labels_total = labels_invalid = 0
    sources: Counter = Counter()
    audit = LabelAudit()
    reach: dict[str, ReachCounts] = {}
    cols = [
        "split",
        "difficulty",
        "scene_id",
        "source",
        "objects",
        "labels",
        "label_agreement",
        "label_flagged",
        "order",
    ]
    fit_flags: Counter = Counter()
    flagged_examples: list[str] = []
    for row in iter_rows(out_dir, columns=[*cols, "sample_id"], batch_size=256):
        for obj in row["objects"]:
            if obj.get("fit_flags"):
                fit_flags.update(obj["fit_flags"])
                fit_flags["_objects"] += 1
                if len(flagged_examples) < MAX_FLAGGED_EXAMPLES:
                    names = ", ".join(obj["fit_flags"])
                    flagged_examples.append(f"{row['sample_id']}:{obj['id']} ({names})")
        counts[(row["split"], row["difficulty"])] += 1
        scenes[row["split"]].add(row["scene_id"])
        objects_per_sample.append(len(row["objects"]))
        categories.update(o["category"] for o in row["objects"])
        agreement.append(row["label_agreement"])
        flagged += int(bool(row["label_flagged"]))
        sources[row["source"]] += 1
        labels_total += len(row["labels"])
        labels_invalid += sum(1 for lab in row["labels"] if not lab["valid"])
        for lab in row["labels"]:
            labelers.add(
                f"{lab['labeler']} ({lab['model'] or 'n/a'})"
                + (" simulated" if lab["simulated"] else "")
            )
            versions.add(lab["prompt_version"])
        audit.add_sample(row["source"], [label_from_dict(d) for d in row["labels"]], row["order"])
        reach.setdefault(row["difficulty"], ReachCounts()).add_sample(row["objects"], row["order"])
    return CardStats(
        counts={f"{s}/{d}": n for (s, d), n in sorted(counts.items())},
        scenes_per_split={s: len(v) for s, v in sorted(scenes.items())},
        objects_per_sample=np.asarray(objects_per_sample, dtype=np.int64),
        agreement=np.asarray(agreement, dtype=np.float64),
        category_counts=dict(sorted(categories.items())),
        labelers=sorted(labelers),
        prompt_versions=sorted(versions),
        flagged=flagged,
        labels_total=labels_total,
        labels_invalid=labels_invalid,
        sources=dict(sorted(sources.items())),
        schema_version=SCHEMA_VERSION,
        package_version=__version__,
        label_audit=audit,
        fit_flags={f: fit_flags[f] for f in FIT_FLAGS if fit_flags[f]},
        flagged_objects=fit_flags["_objects"],
        flagged_examples=flagged_examples,
        reach={d: r for d, r in sorted(reach.items()) if r.objects},
    )
