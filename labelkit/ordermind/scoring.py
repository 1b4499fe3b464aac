"""Scores of predictions against the truth of their samples, summed over samples:
order agreement (Kendall tau, top-1), bird's-eye mAP@50 and the pick-face errors.

``Scores`` is what ``evaluation.evaluate`` (``labelkit train``'s validation) and
``labelkit predict`` (on samples that hold their objects) accumulate; both print and
store the same figures (``EvalResult``).

The pick-face errors are the errors that decide a suction pick: every detection is
matched to a true object as the order agreement matches them (``match_boxes``: Hungarian
on 3D centres with a category cost, ``matching.hungarian_match``), then the centre of
the most upward face of the predicted box (``picking.geometry.pick_faces``, the face
the cup aims at) is compared with that of the true box:

- face centre error: the 3D distance of the two face centres (m);
- face height error: the absolute difference of their heights, world z (m);
- up-normal error: the angle between the two faces' outward normals (degrees).

World frame, z up, metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from labelkit.ordermind.geometry import quat_to_matrix_np
from labelkit.ordermind.matching import hungarian_match
from labelkit.ordermind.metrics import DetectionAccumulator, kendall_tau, top1_agreement
from labelkit.picking.geometry import pick_faces
from schemas.records import ObjectRecord, Sample

PICK_CENTRE_TOLERANCE = 0.015
"""m: a predicted pick-face centre within 1.5 cm of the true one counts as placing the
cup. The seal needs its sealing line (``PickTool.seal_radius``, 10.5 mm) on the face: on
the benchmark's 3-8 cm faces an aim 1.5 cm off the centre still keeps the line on most
of them, and the vision recipe's acceptance is stated at this figure (70 % within it).
The pick settings (``labelkit.picking.config``) hold no such field: they aim at a point,
they do not score one."""

PICK_NORMAL_TOLERANCE_DEG = 14.0
"""Degrees: an up-normal within 14 degrees of the true one still seals. On a static
slab the seal model (``labelkit.picking.seal``, the default tool) seals at 14 degrees
off the cup's axis and fails at 15 (the cup's body touches first), so a cup that follows
a predicted normal off by more leans on the true face beyond what seals."""


@dataclass
class PickErrors:
    """Pick-face errors of the matched detections: medians, and the share within the
    tolerances (``PICK_CENTRE_TOLERANCE``, ``PICK_NORMAL_TOLERANCE_DEG``). NaN when no
    detection was matched (``matched`` 0)."""

    matched: int = 0
    centre_median: float = math.nan
    """m."""
    centre_within: float = math.nan
    """Share (0-1) of matched detections within ``PICK_CENTRE_TOLERANCE``."""
    height_median: float = math.nan
    """m, absolute."""
    normal_median_deg: float = math.nan
    normal_within: float = math.nan
    """Share (0-1) within ``PICK_NORMAL_TOLERANCE_DEG``."""

    def text(self) -> str:
        """One line: 'N matched: centre 3.75 cm median (12 % within 1.5 cm), ...'."""
        if self.matched == 0:
            return "no detection matched a true object"
        return (
            f"{self.matched} matched: centre {100 * self.centre_median:.2f} cm median "
            f"({100 * self.centre_within:.0f} % within {100 * PICK_CENTRE_TOLERANCE:g} cm), "
            f"height {100 * self.height_median:.2f} cm, up-normal "
            f"{self.normal_median_deg:.1f} deg ({100 * self.normal_within:.0f} % within "
            f"{PICK_NORMAL_TOLERANCE_DEG:g} deg)"
        )


PICK_FIELDS = tuple(f"pick_{k}" for k in PickErrors.__dataclass_fields__)
"""The flat names ``train_config.Validation`` stores ``PickErrors`` under."""


def pick_fields(errors: PickErrors) -> dict:
    """``errors`` as ``Validation`` keyword arguments (``PICK_FIELDS``)."""
    return {f"pick_{k}": v for k, v in vars(errors).items()}


def pick_of(validation) -> PickErrors:
    """The ``PickErrors`` a ``Validation`` (or any object with ``PICK_FIELDS``) holds."""
    return PickErrors(
        **{k: getattr(validation, f"pick_{k}") for k in PickErrors.__dataclass_fields__}
    )


def pick_face_errors(
    pred_centers: np.ndarray,
    pred_rots: np.ndarray,
    pred_extents: np.ndarray,
    gt_centers: np.ndarray,
    gt_rots: np.ndarray,
    gt_extents: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per matched pair (N rows each: centres (N, 3) m, rotations (N, 3, 3), full extents
    (N, 3) m): face centre error (N,) m, face height error (N,) m, up-normal error (N,) deg."""
    pc, pn = pick_faces(pred_centers, pred_rots, pred_extents)
    gc, gn = pick_faces(gt_centers, gt_rots, gt_extents)
    centre = np.linalg.norm(pc - gc, axis=1)
    height = np.abs(pc[:, 2] - gc[:, 2])
    cos = np.clip(np.sum(pn * gn, axis=1), -1.0, 1.0)
    return centre, height, np.degrees(np.arccos(cos))


def summarise_pick_errors(centre, height, normal_deg) -> PickErrors:
    """``PickErrors`` of per-detection errors (any sequences of equal length)."""
    centre, height, normal = (np.asarray(x, dtype=np.float64) for x in (centre, height, normal_deg))
    if len(centre) == 0:
        return PickErrors()
    return PickErrors(
        matched=len(centre),
        centre_median=float(np.median(centre)),
        centre_within=float(np.mean(centre <= PICK_CENTRE_TOLERANCE)),
        height_median=float(np.median(height)),
        normal_median_deg=float(np.median(normal)),
        normal_within=float(np.mean(normal <= PICK_NORMAL_TOLERANCE_DEG)),
    )


# ----------------------------------------------------------------------------- matching


def match_boxes(pred, sample: Sample) -> tuple[np.ndarray, np.ndarray]:
    """(box_idx, object_idx) (M,) int64 each: ``pred.boxes`` matched to ``sample.objects``
    by centre (Hungarian, category mismatch penalised; ``matching.hungarian_match``)."""
    if not pred.boxes or not sample.objects:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    cats = sorted({o.category for o in sample.objects} | {b.category for b in pred.boxes})
    pc = np.array([b.center_world for b in pred.boxes])
    gc = np.array([o.center_world for o in sample.objects])
    pk = np.array([cats.index(b.category) for b in pred.boxes])
    gk = np.array([cats.index(o.category) for o in sample.objects])
    return hungarian_match(pc, pk, gc, gk)


def matched_order(pred, sample: Sample) -> list[int]:
    """The predicted order as ground-truth ids: each box (priority order) matched by centre."""
    return order_of_matches(pred, sample, *match_boxes(pred, sample))


def order_of_matches(pred, sample: Sample, box_idx: np.ndarray, obj_idx: np.ndarray) -> list[int]:
    """The ids of the objects matched to ``pred.boxes`` (``match_boxes``), in box order."""
    gt_of = dict(zip(box_idx.tolist(), obj_idx.tolist(), strict=True))
    return [sample.objects[gt_of[i]].id for i in range(len(pred.boxes)) if i in gt_of]


def box_arrays(items: list) -> dict:
    """centers (N, 3), extents (N, 3), rots (N, 3, 3) of boxes or ``ObjectRecord``s."""
    return {
        "centers": np.array([x.center_world for x in items], np.float64).reshape(-1, 3),
        "extents": np.array([x.extent for x in items], np.float64).reshape(-1, 3),
        "rots": quat_to_matrix_np(np.array([x.quat_world for x in items]).reshape(-1, 4)),
    }


def detection_arrays(pred, sample: Sample, categories) -> tuple[dict, dict]:
    """The predicted boxes and the visible true objects as ``DetectionAccumulator`` input."""

    def arrays(items: list, scores: list[float]) -> dict:
        classes = [categories.index(x.category) if x.category in categories else -1 for x in items]
        return {**box_arrays(items), "classes": np.array(classes), "scores": np.array(scores)}

    gt: list[ObjectRecord] = [o for o in sample.objects if o.visible_px > 0]
    return arrays(pred.boxes, [b.confidence for b in pred.boxes]), arrays(gt, [1.0] * len(gt))


# ----------------------------------------------------------------------------- summing


@dataclass
class EvalResult:
    """Means over samples; ``map50`` and ``pick`` are NaN / empty for the privileged
    model (it detects nothing: its boxes are the given ones)."""

    samples: int
    kendall_tau: float
    top1: float
    map50: float
    fps: float
    tau_note: str = ""
    """Why ``kendall_tau`` is NaN ('' when it is a number; ``tau_note``)."""
    pick: PickErrors = field(default_factory=PickErrors)

    def text(self) -> str:
        """Two lines a person reads: order and detection, then the pick-face errors."""
        if math.isnan(self.kendall_tau):
            tau = f"Kendall tau n/a ({self.tau_note or 'no sample scored'})"
        else:
            tau = f"Kendall tau {self.kendall_tau:.3f}"
        if not math.isnan(self.top1):
            tau += f", top-1 {self.top1:.3f}"
        bev = "" if math.isnan(self.map50) else f", BEV mAP@50 {self.map50:.3f}"
        lines = [f"{self.samples} samples: {tau}{bev}"]
        if not math.isnan(self.map50):
            lines.append(f"pick face: {self.pick.text()}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        """Plain data, NaN as None."""
        data = {k: v for k, v in vars(self).items() if k != "pick"}
        data["pick"] = dict(vars(self.pick))
        return json_floats(data)


def json_floats(x):
    """``x`` with every non-finite float (nested in dicts and lists) replaced by None."""
    if isinstance(x, dict):
        return {k: json_floats(v) for k, v in x.items()}
    if isinstance(x, list):
        return [json_floats(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x


class Scores:
    """Order agreement, BEV mAP@50 and pick-face errors summed over ``add``ed samples.

    ``categories``: the model's class names (the mAP's classes); ``privileged``: the
    boxes are the given ones, so only the order is scored.
    """

    def __init__(self, categories, privileged: bool = False) -> None:
        self.categories, self.privileged = list(categories), privileged
        self.detections = DetectionAccumulator(len(self.categories))
        self.taus: list[float] = []
        self.tops: list[float] = []
        self.samples = self.ranked = 0
        self.errors: tuple[list, list, list] = ([], [], [])

    def add(self, pred, sample: Sample) -> None:
        """Score one prediction (``predict.Prediction``) against ``sample``'s objects."""
        self.samples += 1
        if self.privileged:
            order = pred.order
        else:
            pi, gi = match_boxes(pred, sample)
            order = order_of_matches(pred, sample, pi, gi)
            self.detections.add(*detection_arrays(pred, sample, self.categories))
            if len(pi):
                p = box_arrays([pred.boxes[i] for i in pi])
                g = box_arrays([sample.objects[i] for i in gi])
                errs = pick_face_errors(p["centers"], p["rots"], p["extents"],
                                        g["centers"], g["rots"], g["extents"])  # fmt: skip
                for acc, e in zip(self.errors, errs, strict=True):
                    acc.extend(e.tolist())
        if sample.order:
            self.ranked += len(sample.order) >= 2
            self.taus.append(kendall_tau(order, sample.order))
            self.tops.append(top1_agreement(order, sample.order))

    def result(self, fps: float = math.nan) -> EvalResult:
        return EvalResult(
            samples=self.samples,
            kendall_tau=nanmean(self.taus),
            top1=nanmean(self.tops),
            map50=math.nan if self.privileged else self.detections.map(),
            fps=fps,
            tau_note=tau_note(self.taus, self.ranked, self.samples),
            pick=PickErrors() if self.privileged else summarise_pick_errors(*self.errors),
        )


def nanmean(values: list[float]) -> float:
    """The mean of the finite values; NaN when there is none."""
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else math.nan


def tau_note(taus: list[float], ranked: int, samples: int) -> str:
    """Why the mean of ``taus`` (per sample, NaN where undefined) is not a number, in
    words ('' when it is): ``ranked`` of the ``samples`` have a label order of 2+ ids."""
    if any(not math.isnan(t) for t in taus):
        return ""
    if samples == 0:
        return "no sample"
    if ranked == 0:
        return f"none of the {samples} samples has a label order of 2 or more objects"
    return f"none of the {ranked} predicted orders shares 2 or more objects with its label order"
