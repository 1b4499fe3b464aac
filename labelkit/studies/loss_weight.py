"""``labelkit study loss-weight CONFIG --out DIR``: the order-loss weight, the paper's Table 11.

Trains the first variant of ``[study] variants`` once per weight of ``[study.loss-weight]
weights`` (default 3, 5, 7, 10; ``TrainConfig.order_weight``) and evaluates each in
closed loop on ``[study.loss-weight] difficulty`` (default moderate). Writes
``DIR/table11.{md,csv,json,png}``.

The weight balances the order loss against the detection losses, so it only matters
for the vision variant: the privileged model has the order loss alone, and AdamW is
invariant to a constant loss scale (up to its epsilon and gradient clipping), so its
rows differ by little more than run-to-run noise. The table says so in a note.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field

from labelkit.errors import EXIT_OK
from labelkit.studies.layout import cell_text
from labelkit.studies.library import (
    build_benchmark,
    check_difficulty,
    eval_cell,
    load_study,
    train_cell,
)
from labelkit.studies.report import Table, plot_series, sr_point, write_table


@dataclass
class LossWeightSettings:
    """``[study.loss-weight]``: the order-loss weights to train with (each > 0) and the
    difficulty of the closed-loop evaluation (the paper's Table 11: moderate)."""

    weights: list[float] = field(default_factory=lambda: [3.0, 5.0, 7.0, 10.0])
    difficulty: str = "moderate"

    def __post_init__(self) -> None:
        if not self.weights or any(not w > 0 for w in self.weights):
            raise ValueError(f"weights must be > 0 (at least one), got {self.weights}")
        check_difficulty(self.difficulty)


SETTINGS = LossWeightSettings


def main(args: argparse.Namespace) -> int:
    study = load_study(args)
    s = study.own
    variant, difficulty = study.settings.variants[0], s.difficulty
    bench = build_benchmark(study)
    rows, sr = [], []
    for w in s.weights:
        key = f"weight-{w:g}-{variant}"
        trained = train_cell(study, key, study.train_config(variant, order_weight=float(w)), bench)
        ev = eval_cell(study, f"model-{key}", f"model:{trained['checkpoint']}", [difficulty])
        row = ev["rows"].get(difficulty)
        rows.append([f"{w:g}", cell_text(row, "rc"), cell_text(row, "od"), cell_text(row, "sr")])
        sr.append(sr_point(row))
    notes = [f"OrderMind ({variant}) on {difficulty} scenes."]
    if variant == "privileged":
        notes.append(
            "privileged model: the order loss is its only loss, so its weight only rescales "
            "the gradient, which AdamW normalises away; expect equal rows up to noise."
        )
    table = Table(
        "Table 11: order-loss weight", ["Weight", "RC ↓", "OD (cm) ↓", "SR (%) ↑"], rows, notes
    )
    paths = write_table(study.out, "table11", table)
    plot = plot_series(study.out / "table11.png", "order-loss weight", "weight", "SR (%)",
                       [float(w) for w in s.weights], {difficulty: sr})  # fmt: skip
    print(table.markdown())
    print("wrote " + ", ".join(str(p) for p in [*paths, plot] if p))
    return EXIT_OK
