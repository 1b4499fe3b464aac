"""The training config of the reference OrderMind model, and the validation it reports.

Kept apart from the trainer so that checkpoints, the predictor and the studies can read
a config without importing the training loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, Literal

from labelkit.ordermind.data import DataConfig
from labelkit.ordermind.matching import DEFAULT_MAX_DISTANCE
from labelkit.ordermind.model import OrderMindConfig

STAGES = ("detector", "end_to_end")

SCORE_THRESHOLDS = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.6, 0.7)
"""The score thresholds ``choose_score_threshold`` tries on the val split."""


@dataclass
class TrainConfig:
    """One training run. ``size`` picks the preset, ``model_overrides`` replaces preset fields.

    label_order: the order the model learns: ``consensus`` (the benchmark's labels, made
    with the spatial priors) or ``distance`` (planar distance to the end effector, nearest
    first: the order without the priors' isolation and topmost criteria; the SPOL-off
    row of the ablation study, Table 5).
    detector_epochs / end_to_end_epochs: the paper's 50 + 10 (the detector stage is
    skipped for the privileged variant). validate / val_samples: after training, measure
    Kendall tau and top-1 on (at most this many rows of) the val split. cpu_threads:
    torch intra-op threads when training on CPU (0 = torch's default, one per core); 1
    by default because OpenMP threads spin-wait when the cores are shared: on the 2-core
    dev VM at load 5 a privileged step took 3.6 s with 2 threads and 0.37 s with 1
    (BENCHMARKS.md). amp: ``auto`` = bf16 (or fp16) on CUDA, off on
    CPU; compile: ``auto`` = ``torch.compile`` the backbone on CUDA only.
    first_pick_weight / first_pick_k: labelkit's addition to the paper's order loss (0 =
    the paper's loss exactly): the order term becomes order_weight * (pairwise loss +
    first_pick_weight * top-k ListMLE of the first first_pick_k picks), see
    ``loss.first_pick_loss``; it makes the first pick, which Eq. 3 weights least,
    count on its own.
    end_to_end_lr: the end-to-end stage's peak learning rate (0 = ``lr``, the paper's
    one schedule); a lower one keeps the detector stage's boxes: with the smoke recipe's
    restart at 7.5e-4 and order_weight 5 the heatmap loss went 0.086 -> 0.167 between the
    stages' ends (DESIGN.md, the vision smoke model's errors). end_to_end_freeze:
    ``detector``: in the end-to-end stage the backbone and the dense heads are frozen
    (no gradient, batch-norm statistics kept), so the detections are those of the
    detector stage and only the ordering head (and its token projections) learns;
    ``none``: everything trains (the paper). choose_score_threshold: after the last step,
    on the val split, the score threshold among ``SCORE_THRESHOLDS`` that maximises the
    F1 of detections (a true positive as for mAP: same class, BEV IoU >= 0.5) is written
    into the checkpoint's model config (``evaluation.choose_score_threshold``; where none
    finds a true positive, the configured one stays), and the validation is measured at
    it; never on evaluation episodes.
    """

    size: Literal["mini", "full"] = "mini"
    variant: Literal["vision", "privileged"] = "vision"
    model_overrides: dict[str, Any] = field(default_factory=dict)
    data: DataConfig = field(default_factory=DataConfig)
    lr: float = 2e-4
    warmup_fraction: float = 0.0
    weight_decay: float = 0.01
    order_weight: float = 5.0
    order_loss_reduction: Literal["mean", "sum"] = "mean"
    first_pick_weight: float = 0.0
    first_pick_k: int = 1
    order_tokens: Literal["detections", "gt"] = "detections"
    label_order: Literal["consensus", "distance"] = "consensus"
    match_distance: float = DEFAULT_MAX_DISTANCE
    detection_weights: dict[str, float] = field(
        default_factory=lambda: {
            "heatmap": 1.0,
            "offset": 1.0,
            "depth": 1.0,
            "log_size": 1.0,
            "rot6": 1.0,
        }
    )
    detector_epochs: int = 50
    end_to_end_epochs: int = 10
    end_to_end_lr: float = 0.0
    end_to_end_freeze: Literal["none", "detector"] = "none"
    choose_score_threshold: bool = False
    grad_clip: float = 10.0
    seed: int = 0
    amp: Literal["auto", "off", "bf16", "fp16"] = "auto"
    compile: Literal["auto", "on", "off"] = "auto"
    checkpoint_every: int = 1000
    progress: bool = True
    validate: bool = True
    val_samples: int = 512
    cpu_threads: int = 1

    def __post_init__(self) -> None:
        for name in ("lr", "order_weight", "match_distance", "grad_clip"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.warmup_fraction < 1.0:
            raise ValueError(f"warmup_fraction must be in [0, 1), got {self.warmup_fraction}")
        if self.end_to_end_lr < 0:
            raise ValueError(f"end_to_end_lr must be >= 0 (0 = lr), got {self.end_to_end_lr}")
        if self.weight_decay < 0:
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay}")
        for name in ("detector_epochs", "end_to_end_epochs"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.first_pick_weight < 0:
            raise ValueError(f"first_pick_weight must be >= 0, got {self.first_pick_weight}")
        if self.first_pick_k < 1:
            raise ValueError(f"first_pick_k must be >= 1, got {self.first_pick_k}")
        if self.cpu_threads < 0:
            raise ValueError(f"cpu_threads must be >= 0, got {self.cpu_threads}")
        if self.val_samples < 1:
            raise ValueError(f"val_samples must be >= 1, got {self.val_samples}")
        if self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be >= 1, got {self.checkpoint_every}")
        unknown = set(self.detection_weights) - {"heatmap", "offset", "depth", "log_size", "rot6"}
        if unknown:
            raise ValueError(f"detection_weights: unknown head {sorted(unknown)[0]!r}")
        known = sorted(f.name for f in fields(OrderMindConfig))
        unknown = sorted(set(self.model_overrides) - set(known))
        if unknown:
            raise ValueError(
                f"model_overrides: unknown key {unknown[0]!r}; expected some of {', '.join(known)}"
            )
        try:
            self.model_config()
        except (TypeError, ValueError) as e:
            raise ValueError(f"model_overrides: {e}") from None

    def model_config(self) -> OrderMindConfig:
        return OrderMindConfig.preset(self.size, variant=self.variant, **self.model_overrides)

    def stage_lr(self, stage: str) -> float:
        """The peak learning rate of ``stage`` (``end_to_end_lr`` where set)."""
        return self.end_to_end_lr if stage == "end_to_end" and self.end_to_end_lr > 0 else self.lr

    def stage_epochs(self) -> list[tuple[str, int]]:
        stages = [("detector", self.detector_epochs), ("end_to_end", self.end_to_end_epochs)]
        if self.variant == "privileged":
            stages = stages[1:]
        return [(s, e) for s, e in stages if e > 0]


@dataclass
class Validation:
    """Order agreement of a trained model with the consensus on the val split (means), and
    for the vision variant its bird's-eye detection mAP at IoU 0.5 and the pick-face
    errors (NaN: privileged)."""

    samples: int
    kendall_tau: float
    top1: float
    map50: float = math.nan
    tau_note: str = ""
    """Why ``kendall_tau`` is NaN ('' when it is a number), e.g. no predicted order shares
    two objects with its label order."""
    score_threshold: float = math.nan
    """The vision model's score threshold the figures were measured at (chosen on this
    split when ``choose_score_threshold``); NaN: privileged."""
    threshold_f1: float = math.nan
    """The val F1 of detections at ``score_threshold`` when it was chosen (NaN: not chosen)."""
    pick_matched: int = 0
    """The pick-face errors of the vision variant's matched detections
    (``scoring.PickErrors``, flat: ``scoring.pick_of`` reads them back): how many were
    matched, the face centre error's median (m) and share within 1.5 cm, the face height
    error's median (m), the up-normal error's median (degrees) and share within 14."""
    pick_centre_median: float = math.nan
    pick_centre_within: float = math.nan
    pick_height_median: float = math.nan
    pick_normal_median_deg: float = math.nan
    pick_normal_within: float = math.nan
