"""What the dataset card reports: ``CardStats``, and ``CardStatsBuilder`` that fills it
one exported sample at a time (nothing holds the dataset in memory)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from labelkit.audit import LabelAudit
from schemas.records import Label


@dataclass
class ReachCounts:
    """Reachability over the samples of one difficulty (``ObjectAttributes.reachable``).

    objects / unreachable: objects whose ``reachable`` is known, and those of them out of
    reach. first_picks / first_unreachable: samples with a consensus order whose first
    object's ``reachable`` is known, and those whose first pick is out of reach.
    """

    objects: int = 0
    unreachable: int = 0
    first_picks: int = 0
    first_unreachable: int = 0

    def add_sample(self, objects: Sequence[dict], order: Sequence[int] | None) -> None:
        """Count one sample's object dicts (``attributes.reachable``) and its ``order``."""
        reach = {}
        for o in objects:
            value = (o.get("attributes") or {}).get("reachable")
            if value is not None:
                reach[int(o["id"])] = bool(value)
        self.objects += len(reach)
        self.unreachable += sum(1 for v in reach.values() if not v)
        if order and int(order[0]) in reach:
            self.first_picks += 1
            self.first_unreachable += int(not reach[int(order[0])])


@dataclass
class CardStats:
    """What the card reports; the export stage fills it.

    counts: ``"split/difficulty"`` -> samples exported.
    objects_per_sample: (S,) int64 objects in each exported sample.
    agreement: (S,) float64 label agreement (mean Kendall tau to the consensus) per
        sample, nan where undefined; aligned with ``objects_per_sample``.
    category_counts: category -> objects over all samples.
    labelers / prompt_versions: one entry per labeller (free text, e.g. ``provider
        (model)``) and per prompt version used.
    scenes_per_split: split -> scenes. flagged / excluded: samples flagged for low
        agreement (kept) and left out. labels_total / labels_invalid: label counts.
    data_globs: split -> glob of its Parquet files relative to the benchmark folder, for
        the Hugging Face ``configs`` block; when empty, ``split_glob`` is filled in for
        every split in ``counts``.
    label_audit: agreement by labeller and the physics audit (``labelkit.audit``), or
        None when not computed (the card then leaves both tables out).
    fusion_weights: labeller name -> its weight in the fusion (``FusionConfig.weights``).
    fit_flags: fit flag -> real objects carrying it (``schemas.records.FIT_FLAGS``), with
        ``flagged_objects`` (objects with any flag) and ``flagged_examples`` (the first
        few as ``sample_id:id (flags)``).
    reach: difficulty -> ``ReachCounts`` (objects out of the arm's reach, and consensus
        first picks that are); empty when no object carries ``reachable`` (schema < 2.2).
    rollout_pick: see the field.
    difficulty_glob: the Parquet files of one (split, difficulty), for the per-difficulty
        ``configs``. license: the hub license id (``[aggregate] license``; "" = unknown).
    """

    counts: dict[str, int]
    objects_per_sample: np.ndarray
    agreement: np.ndarray
    category_counts: dict[str, int]
    labelers: list[str]
    prompt_versions: list[str]
    schema_version: str
    config_hash: str = ""
    scenes_per_split: dict[str, int] = field(default_factory=dict)
    flagged: int = 0
    excluded: int = 0
    no_valid_label: int = 0
    labels_total: int = 0
    labels_invalid: int = 0
    sources: dict[str, int] = field(default_factory=dict)
    data_globs: dict[str, str] = field(default_factory=dict)
    split_glob: str = "data/{split}/**/*.parquet"
    default_glob: str = "data/**/*.parquet"
    difficulty_glob: str = "data/{split}/{difficulty}/*.parquet"
    license: str = ""
    package_version: str = ""
    label_audit: LabelAudit | None = None
    fusion_weights: dict[str, float] = field(default_factory=dict)
    fit_flags: dict[str, int] = field(default_factory=dict)
    flagged_objects: int = 0
    flagged_examples: list[str] = field(default_factory=list)
    reach: dict[str, ReachCounts] = field(default_factory=dict)
    rollout_pick: dict = field(default_factory=dict)
    """The generator's ``[generate.pick]`` settings when its rollout picked
    (``rollout_mode = "pick"``); empty otherwise (the card then says nothing of them)."""

    def __post_init__(self) -> None:
        self.objects_per_sample = np.asarray(self.objects_per_sample, dtype=np.int64).reshape(-1)
        self.agreement = np.asarray(self.agreement, dtype=np.float64).reshape(-1)
        self.schema_version = str(self.schema_version)
        for key, value in self.counts.items():
            if key.count("/") != 1 or value < 0:
                raise ValueError(
                    f"counts: keys are 'split/difficulty' with counts >= 0, got {key!r}"
                )
        total = self.num_samples
        if self.objects_per_sample.size != total:
            raise ValueError(
                f"objects_per_sample has {self.objects_per_sample.size} entries, "
                f"counts total {total}"
            )
        if self.agreement.size != total:
            raise ValueError(f"agreement has {self.agreement.size} entries, counts total {total}")
        if not 0 <= self.labels_invalid <= max(self.labels_total, 0):
            raise ValueError("labels_invalid must lie in [0, labels_total]")
        if not self.data_globs:
            self.data_globs = {s: self.split_glob.format(split=s) for s in self.samples}
        for split, glob in self.data_globs.items():
            if glob.startswith("/") or ".." in Path(glob).parts:
                raise ValueError(f"data_globs[{split!r}] must be relative to the benchmark dir")

    @property
    def samples(self) -> dict[str, dict[str, int]]:
        """split -> difficulty -> samples (``counts`` unfolded)."""
        out: dict[str, dict[str, int]] = {}
        for key, value in self.counts.items():
            split, difficulty = key.split("/")
            out.setdefault(split, {})[difficulty] = value
        return out

    @property
    def num_samples(self) -> int:
        return sum(self.counts.values())

    @property
    def num_scenes(self) -> int:
        return sum(self.scenes_per_split.values())


@dataclass
class CardStatsBuilder:
    """Accumulates ``CardStats`` one exported sample at a time."""

    counts: dict[str, int] = field(default_factory=dict)
    scene_ids: dict[str, set[str]] = field(default_factory=dict)
    objects: list[int] = field(default_factory=list)
    agreement: list[float] = field(default_factory=list)
    categories: dict[str, int] = field(default_factory=dict)
    labelers: set[str] = field(default_factory=set)
    prompt_versions: set[str] = field(default_factory=set)
    sources: dict[str, int] = field(default_factory=dict)
    labels_total: int = 0
    labels_invalid: int = 0
    flagged: int = 0
    excluded: int = 0
    label_audit: LabelAudit = field(default_factory=LabelAudit)
    audited: bool = False

    def add(
        self,
        split: str,
        difficulty: str,
        scene_id: str,
        source: str,
        categories: Iterable[str],
        labels: Sequence[Label],
        agreement: float,
        flagged: bool = False,
        order: Sequence[int] | None = None,
    ) -> None:
        """Count one exported sample (its objects' categories, its labels); with its
        consensus ``order`` (ids, first pick first), also in the label audit."""
        key = f"{split}/{difficulty}"
        self.counts[key] = self.counts.get(key, 0) + 1
        self.scene_ids.setdefault(split, set()).add(scene_id)
        cats = list(categories)
        self.objects.append(len(cats))
        for c in cats:
            self.categories[c] = self.categories.get(c, 0) + 1
        self.agreement.append(float(agreement))
        self.sources[source] = self.sources.get(source, 0) + 1
        for lab in labels:
            self.labelers.add(f"{lab.labeler} ({lab.model})" if lab.model else lab.labeler)
            self.prompt_versions.add(lab.prompt_version)
        self.labels_total += len(labels)
        self.labels_invalid += sum(1 for lab in labels if not lab.valid)
        self.flagged += bool(flagged)
        if order is not None:
            self.audited = True
            self.label_audit.add_sample(source, labels, order)

    def add_excluded(self, count: int = 1) -> None:
        """Count samples left out for low agreement."""
        self.excluded += count

    def finish(
        self,
        schema_version: str,
        config_hash: str,
        data_globs: dict[str, str] | None = None,
        package_version: str = "",
    ) -> CardStats:
        return CardStats(
            counts=dict(sorted(self.counts.items())),
            scenes_per_split={s: len(v) for s, v in sorted(self.scene_ids.items())},
            objects_per_sample=np.asarray(self.objects, dtype=np.int64),
            agreement=np.asarray(self.agreement, dtype=np.float64),
            category_counts=dict(sorted(self.categories.items())),
            labelers=sorted(self.labelers),
            prompt_versions=sorted(self.prompt_versions),
            schema_version=schema_version,
            config_hash=config_hash,
            labels_total=self.labels_total,
            labels_invalid=self.labels_invalid,
            flagged=self.flagged,
            excluded=self.excluded,
            sources=dict(sorted(self.sources.items())),
            data_globs=data_globs or {},
            package_version=package_version,
            label_audit=self.label_audit if self.audited else None,
        )
