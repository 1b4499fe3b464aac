"""``labelkit study ablation CONFIG --out DIR``: the module ablation, the paper's Table 5.

Seven models of the first variant of ``[study] variants``, one per row of Table 5,
evaluated in closed loop on ``[study.ablation] difficulty`` (default moderate):

- SCU (spatial context understanding): ``model_overrides.spatial_graph`` (the kNN
  graph and the robot-relative embedding);
- TPS (temporal priority structuring): ``model_overrides.priority_tokens`` (the global
  token and the self- / cross-attention blocks);
- SPOL (spatial priors order labelling): ``label_order = "consensus"`` (the benchmark's
  labels, made with the spatial priors); off, the model learns the nearest-first order
  that a labeller without the isolation and topmost priors would give.

Writes ``DIR/table5.{md,csv,json,png}``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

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
class AblationSettings:
    """``[study.ablation]``: the difficulty of the closed-loop evaluation (the paper's
    Table 5: moderate)."""

    difficulty: str = "moderate"

    def __post_init__(self) -> None:
        check_difficulty(self.difficulty)


SETTINGS = AblationSettings

ROWS = [
    (False, False, False),
    (True, False, False),
    (False, True, False),
    (True, True, False),
    (True, False, True),
    (False, True, True),
    (True, True, True),
]
"""(SCU, TPS, SPOL) of Table 5's rows, in the paper's order."""


def main(args: argparse.Namespace) -> int:
    study = load_study(args)
    variant, difficulty = study.settings.variants[0], study.own.difficulty
    bench = build_benchmark(study)
    base = study.data.get("train", {}).get("model_overrides", {})
    rows, sr, names = [], [], []
    for scu, tps, spol in ROWS:
        key = f"ablation-scu{int(scu)}-tps{int(tps)}-spol{int(spol)}-{variant}"
        overrides = {**base, "spatial_graph": scu, "priority_tokens": tps}
        cfg = study.train_config(variant, model_overrides=overrides,
                                 label_order="consensus" if spol else "distance")  # fmt: skip
        trained = train_cell(study, key, cfg, bench)
        ev = eval_cell(study, f"model-{key}", f"model:{trained['checkpoint']}", [difficulty])
        row = ev["rows"].get(difficulty)
        mark = lambda on: "✓" if on else ""  # noqa: E731
        rows.append([mark(scu), mark(tps), mark(spol), cell_text(row, "rc"), cell_text(row, "od"),
                     cell_text(row, "sr"), trained["parameters"]])  # fmt: skip
        sr.append(sr_point(row))
        names.append(
            "+".join(
                n for n, on in zip(("SCU", "TPS", "SPOL"), (scu, tps, spol), strict=True) if on
            )
            or "none"
        )
    columns = ["SCU", "TPS", "SPOL", "RC ↓", "OD (cm) ↓", "SR (%) ↑", "#Param."]
    notes = [f"OrderMind ({variant}) on {difficulty} scenes; SPOL off = nearest-first labels."]
    table = Table("Table 5: ablation of the proposed modules", columns, rows, notes)
    paths = write_table(study.out, "table5", table)
    plot = plot_series(study.out / "table5.png", "module ablation", "modules", "SR (%)", names,
                       {difficulty: sr})  # fmt: skip
    print(table.markdown())
    print("wrote " + ", ".join(str(p) for p in [*paths, plot] if p))
    return EXIT_OK
