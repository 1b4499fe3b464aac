"""A training run's logs and their readers: ``metrics.csv``, ``steps.csv``, ``summary.json``.

Rank 0 alone writes them into the run folder: ``metrics.csv`` (per epoch: the mean loss
parts, lr, rows per second), ``steps.csv`` (the loss of every step) and ``summary.json``
(what ``TrainResult`` prints, written at the end). Studies and benchmarks read a run
through ``read_summary``, ``read_steps`` and ``steady_rate`` without importing the loop.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from labelkit.ordermind.checkpoint import RunState
from labelkit.ordermind.scoring import pick_of
from labelkit.ordermind.train_config import Validation

METRICS_CSV = "metrics.csv"
STEPS_CSV = "steps.csv"
SUMMARY_JSON = "summary.json"


@dataclass
class TrainResult:
    """What a run did; ``str()`` is the summary a person reads (``labelkit train`` prints it).

    losses: the total loss of every step of this call (of the global batch); final: the
    mean loss parts of the last epoch logged (``loss``, ``order``, detection heads);
    seconds: wall time of this call's steps; samples_per_s: global batch rows per second;
    world_size: the processes that trained; validation: None when the benchmark has no
    val rows (or on a rank other than 0, which does not validate).
    """

    run_dir: Path
    steps: int
    last_checkpoint: Path | None
    losses: list[float]
    metrics_csv: Path
    variant: str = "privileged"
    size: str = "mini"
    final: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0
    samples_per_s: float = 0.0
    validation: Validation | None = None
    world_size: int = 1

    def __str__(self) -> str:
        rate = f", {rate_text(self.samples_per_s)} samples/s" if self.samples_per_s else ""
        procs = f" on {self.world_size} processes" if self.world_size > 1 else ""
        lines = [
            f"trained OrderMind {self.size} ({self.variant}): {self.steps} steps in all, "
            f"{len(self.losses)} in this run{procs} ({self.seconds:.0f} s{rate})"
        ]
        if self.final:
            parts = ", ".join(f"{k} {v:.4f}" for k, v in self.final.items())
            lines.append(f"  final losses  {parts}")
        lines.append(f"  checkpoint    {self.last_checkpoint or '(none written)'}")
        if self.metrics_csv.is_file():
            lines.append(f"  metrics       {self.metrics_csv}")
        else:  # rows are written as epochs end: a run of a few steps may end none
            lines.append(
                "  metrics       none written (no epoch ended; metrics.csv has a row per epoch)"
            )
        v = self.validation
        if v is None:
            lines.append("  validation    no val rows in this benchmark")
        else:
            bev = "" if math.isnan(v.map50) else f", BEV mAP@50 {v.map50:.3f}"
            if math.isnan(v.kendall_tau):
                why = v.tau_note or "no sample scored"
                tau = f"Kendall tau n/a ({why})" + (", top-1 n/a" if math.isnan(v.top1) else "")
            else:
                tau = f"Kendall tau {v.kendall_tau:.3f}"
            if not math.isnan(v.top1):
                tau += f", top-1 {v.top1:.3f}"
            at = ""
            if not math.isnan(v.score_threshold) and not math.isnan(v.map50):
                chosen = (
                    ""
                    if math.isnan(v.threshold_f1)
                    else f", chosen on val: F1 {v.threshold_f1:.3f}"
                )
                at = f" at score threshold {v.score_threshold:g}{chosen}"
            lines.append(f"  validation    {v.samples} val samples: {tau}{bev}{at}")
            if not math.isnan(v.map50):
                lines.append(f"  pick face     {pick_of(v).text()}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        """The summary as plain data (``summary.json``; the per-step losses are in steps.csv)."""
        v = self.validation
        return {
            "run_dir": str(self.run_dir),
            "steps": self.steps,
            "steps_this_run": len(self.losses),
            "last_checkpoint": str(self.last_checkpoint) if self.last_checkpoint else None,
            "metrics_csv": str(self.metrics_csv),
            "variant": self.variant,
            "size": self.size,
            "final": self.final,
            "seconds": self.seconds,
            "samples_per_s": self.samples_per_s,
            "world_size": self.world_size,
            "validation": None if v is None else {k: _json_float(x) for k, x in vars(v).items()},
        }


def rate_text(per_s: float) -> str:
    """A rate with three significant digits or more: 0.42, 4.20, 42.0, 420."""
    if per_s >= 100:
        return f"{per_s:.0f}"
    return f"{per_s:.1f}" if per_s >= 10 else f"{per_s:.2f}"


def _json_float(x):
    return None if isinstance(x, float) and not math.isfinite(x) else x


def read_summary(run_dir: str | os.PathLike) -> TrainResult:
    """The ``TrainResult`` rank 0 wrote to ``RUN_DIR/summary.json`` (its losses from
    steps.csv: the steps of the run that wrote the summary)."""
    path = Path(run_dir) / SUMMARY_JSON
    data = json.loads(path.read_text())
    v = data.get("validation")
    val = None
    if v is not None:
        val = Validation(**{k: math.nan if x is None else x for k, x in v.items()})
    losses = [loss for _, loss in read_steps(run_dir)][-data["steps_this_run"] :]
    last = data["last_checkpoint"]
    return TrainResult(
        Path(data["run_dir"]), data["steps"], Path(last) if last else None,
        losses if data["steps_this_run"] else [], Path(data["metrics_csv"]),
        variant=data["variant"], size=data["size"], final=data["final"],
        seconds=data["seconds"], samples_per_s=data["samples_per_s"], validation=val,
        world_size=data["world_size"],
    )  # fmt: skip


def write_summary(run_dir: Path, result: TrainResult) -> Path:
    """``RUN_DIR/summary.json`` (temp file, then rename)."""
    path = run_dir / SUMMARY_JSON
    tmp = run_dir / f".{SUMMARY_JSON}.tmp"
    tmp.write_text(json.dumps(result.to_json(), indent=2) + "\n")
    os.replace(tmp, path)
    return path


def read_steps(run_dir: str | os.PathLike) -> list[tuple[int, float]]:
    """(step, loss) of every step in ``RUN_DIR/steps.csv``, in order."""
    return [(int(r["step"]), float(r["loss"])) for r in read_step_rows(run_dir)]


def read_step_rows(run_dir: str | os.PathLike) -> list[dict]:
    """The rows of ``RUN_DIR/steps.csv`` as dicts of strings (none when it is missing)."""
    path = Path(run_dir) / STEPS_CSV
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def steady_rate(run_dir: str | os.PathLike, skip: int = 5) -> float:
    """Global rows per second over the last call's steps after its first ``skip``
    (warm-up: allocation, cuDNN autotuning, compilation), from ``steps.csv``; NaN when
    there are too few."""
    rows = read_step_rows(run_dir)
    starts = [i for i in range(1, len(rows))
              if float(rows[i]["seconds"]) < float(rows[i - 1]["seconds"])]  # fmt: skip
    rows = rows[starts[-1] if starts else 0 :]  # a resumed call's clock starts again
    if len(rows) <= skip + 1:
        return math.nan
    t = float(rows[-1]["seconds"]) - float(rows[skip]["seconds"])
    n = sum(int(r["rows"]) for r in rows[skip + 1 :])
    return n / t if t > 0 else math.nan


class StepsLog:
    """``steps.csv``: step, stage, epoch, loss (of the global batch), lr, rows per step,
    and seconds (wall time from the start of the call that ran the step to its end).

    Opened at ``resume_step``: rows after it (steps redone after a crash) are dropped
    first, so the file holds each step once."""

    FIELDS = ("step", "stage", "epoch", "loss", "lr", "rows", "seconds")

    def __init__(self, path: Path, resume_step: int, enabled: bool = True) -> None:
        self.path, self.enabled = path, enabled
        self.rows_this_run: list[int] = []
        self.t0 = time.perf_counter()
        if not enabled:
            return
        kept = []
        if path.is_file():
            with open(path, newline="") as f:
                kept = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.FIELDS)
            w.writeheader()
            w.writerows(kept)
        os.replace(tmp, path)

    def write(self, state: RunState, stage: str, loss: float, lr: float, rows: int) -> None:
        self.rows_this_run.append(rows)
        if not self.enabled:
            return
        row = dict(step=state.step, stage=stage, epoch=state.epoch, loss=repr(loss), lr=repr(lr),
                   rows=rows, seconds=f"{time.perf_counter() - self.t0:.4f}")  # fmt: skip
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.FIELDS).writerow(row)


class MetricsLog:
    """Per-epoch metrics appended to a CSV (and TensorBoard when it is installed);
    ``enabled=False`` (ranks other than 0) keeps ``last_parts`` and writes nothing."""

    def __init__(self, path: Path, enabled: bool = True) -> None:
        self.path, self.enabled = path, enabled
        self.last_parts: dict[str, float] = {}
        self.tb = None
        if not enabled:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(path.parent / "tb"))
        except ImportError:
            self.tb = None

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        keys = ["stage", "epoch", "step", "lr", "samples_per_s", "loss", "heatmap", "offset",
                "depth", "log_size", "rot6", "order"]  # fmt: skip
        new = not self.path.exists()
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)
        if self.tb is not None:
            for k, v in row.items():
                if isinstance(v, float):
                    self.tb.add_scalar(f"{row['stage']}/{k}", v, row["step"])
