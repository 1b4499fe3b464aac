"""``labelkit study noise CONFIG --out DIR [--mode randomize|flip]``: the paper's Table 3.

For each ratio of ``[study.noise] ratios`` (default 0, 0.1, 0.2, 0.5, 0.7) a noisy copy
of the benchmark is made with the ``noise`` stage (``DIR/noise/<mode>-<ratio>``; ratio 0
is the clean benchmark), a model of the first variant of ``[study] variants`` is trained
on it, and evaluated in closed loop; GT+random is the reference row.

``--mode`` (default ``[study.noise] mode``, itself ``randomize``): ``randomize`` re-draws
each chosen pair of every label's ranking at random (E[tau] = 1 - r, so 0.7 keeps little
order: the reading that fits the paper's "0.7 degenerates into a random policy");
``flip`` reverses each chosen pair (0.5 is already a shuffle, 0.7 anti-correlated).
``target = "labels"`` (default) noises the VLM labels and re-fuses the consensus,
as the paper does; ``"order"`` noises the consensus itself. Writes
``DIR/table3.{md,csv,json,png}``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

from labelkit.errors import EXIT_OK, StepFailed, UsageError
from labelkit.studies.layout import cell_text
from labelkit.studies.library import (
    Study,
    build_benchmark,
    eval_cell,
    load_study,
    settings_hash,
    train_cell,
)
from labelkit.studies.report import Table, plot_series, sr_point, write_table


@dataclass
class NoiseSettings:
    """``[study.noise]``: the noise study (Table 3).

    ratios: the label-noise ratios, one model each (0: the clean benchmark). mode:
    ``randomize`` (default) re-draws each chosen pair, ``flip`` reverses it (``--mode``
    overrides it). target: ``labels`` (the labellers' rankings, re-fused) or ``order``
    (the consensus itself). seed: the seed of the noise (``labelkit.noise.NoiseConfig``).
    """

    ratios: list[float] = field(default_factory=lambda: [0.0, 0.1, 0.2, 0.5, 0.7])
    mode: str = "randomize"
    target: str = "labels"
    seed: int = 0

    def __post_init__(self) -> None:
        from labelkit.noise import NoiseConfig

        if self.mode not in ("randomize", "flip"):
            raise ValueError(f"mode must be 'randomize' or 'flip', got {self.mode!r}")
        if not self.ratios:
            raise ValueError("ratios must name at least one ratio")
        for i, ratio in enumerate(self.ratios):  # checked now, not after a build
            try:
                NoiseConfig(ratio=ratio, seed=self.seed, mode=self.mode, target=self.target)
            except ValueError as e:
                raise ValueError(f"ratios[{i}] = {ratio}: {e}") from None


SETTINGS = NoiseSettings


def noisy_benchmark(study: Study, bench: Path, ratio: float, mode: str) -> Path:
    """The benchmark with label noise ``ratio`` (``mode``), made once by the noise stage."""
    if ratio == 0:
        return bench
    from labelkit.noise import NoiseConfig
    from labelkit.runner import run_one
    from labelkit.stages.noise import NoiseStageConfig

    s = study.own
    lineage = json.loads((bench / "manifest.json").read_text()).get("lineage_hash", "")
    tag = settings_hash(s.seed, s.target, lineage)
    out = study.out / "noise" / f"{mode}-{ratio:g}-{tag}"
    cfg = NoiseStageConfig(NoiseConfig(ratio=ratio, seed=s.seed, target=s.target, mode=mode))
    report = run_one("noise", cfg, out, {"benchmark": bench}, workers=study.workers or 1)
    if report.failures:
        print(report.format())
        raise StepFailed(f"noise stage into {out} failed; rerun the study to resume it")
    return out


def main(args: argparse.Namespace) -> int:
    study = load_study(args)
    s = study.own
    mode = args.mode or s.mode
    if mode not in ("randomize", "flip"):
        raise UsageError(f"study noise: --mode {mode!r}; expected randomize or flip")
    variant = study.settings.variants[0]
    bench = build_benchmark(study)
    difficulties = study.eval_config(["sph"]).difficulties
    cells = {}
    for ratio in s.ratios:
        data = noisy_benchmark(study, bench, ratio, mode)
        key = f"noise-{mode}-{ratio:g}-{variant}"
        trained = train_cell(study, key, study.train_config(variant), data)
        cells[ratio] = (trained, eval_cell(study, f"model-{key}", f"model:{trained['checkpoint']}"))
    reference = eval_cell(study, "random", "random")
    columns = ["Noise Ratio", "Privilege", *(f"SR-{d} (%) ↑" for d in difficulties), "val tau"]
    rows: list[list[object]] = []
    for ratio, (trained, ev) in cells.items():
        tau = trained.get("val_kendall_tau")
        rows.append([f"{ratio:g}", "no" if variant == "vision" else "boxes",
                     *(cell_text(ev["rows"].get(d), "sr") for d in difficulties),
                     "" if tau is None else f"{tau:.3f}"])  # fmt: skip
    rows.append(
        ["GT+random", "yes", *(cell_text(reference["rows"].get(d), "sr") for d in difficulties), ""]
    )
    notes = [
        f"mode {mode}, target {s.target}, seed {s.seed}; model: OrderMind ({variant}); "
        "val tau is measured against the (noisy) labels of each benchmark's val split.",
    ]
    table = Table("Table 3: success rate under simulated label noise", columns, rows, notes)
    extra = {"mode": mode, "cells": {f"{r:g}": {"train": t, "eval": e} for r, (t, e) in cells.items()},
             "reference": reference}  # fmt: skip
    paths = write_table(study.out, "table3", table, extra=extra)
    series = {
        f"SR {d}": [sr_point(e["rows"].get(d)) for _, e in cells.values()] for d in difficulties
    }
    series.update(
        {f"GT+random {d}": [sr_point(reference["rows"].get(d))] * len(cells) for d in difficulties}
    )
    plot = plot_series(study.out / "table3.png", f"label noise ({mode})", "noise ratio", "SR (%)",
                       [float(r) for r in cells], series)  # fmt: skip
    print(table.markdown())
    print("wrote " + ", ".join(str(p) for p in [*paths, plot] if p))
    return EXIT_OK
