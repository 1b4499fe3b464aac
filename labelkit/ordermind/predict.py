"""Inference: boxes, priority scores and the pick order, from a checkpoint.

- ``Predictor``: one loaded model; ``predict_sample(sample) -> Prediction``.
- ``predict(checkpoint, input_path, out_dir)``: benchmark shards or an RGB-D frame
  description (``*.json``, see ``read_frame``) -> ``<sample_id>.json`` (boxes,
  scores, order) and ``<sample_id>.png`` (projected 3D boxes numbered by pick order);
  for samples that hold their objects also ``scores.json``: per split, Kendall tau,
  top-1, BEV mAP@50 and the pick-face errors (``scoring``), printed in the summary.

Evaluation against the label order is ``evaluation``; the closed-loop policy ``policy``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from labelkit.ordermind.checkpoint import load_checkpoint
from labelkit.ordermind.data import CenterNetTargets, to_device
from labelkit.ordermind.geometry import box_corners_np, matrix_to_quat_np, quat_to_matrix_np
from labelkit.ordermind.privileged import ObjectTable
from labelkit.ordermind.scoring import EvalResult, Scores
from schemas.codec import decode_png
from schemas.io import iter_samples
from schemas.records import DEPTH_SCALE, Sample
from schemas.torch_dataset import resize_sample

BOX_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
"""The 12 edges of a box as pairs of ``geometry.BOX_CORNER_SIGNS`` corner indices."""

SCORES_JSON = "scores.json"
"""``predict``'s scores of the input samples that hold their objects, per split
(``scoring.EvalResult.to_json``)."""


@dataclass
class Box:
    """One predicted (or, privileged, given) object; world frame, metres, quaternion xyzw."""

    index: int
    object_id: int
    category: str
    confidence: float
    priority: float
    center_world: list[float]
    extent: list[float]
    quat_world: list[float]


@dataclass
class Prediction:
    """Boxes and the order (object ids where known, else box indices), first pick first."""

    sample_id: str
    boxes: list[Box]
    order: list[int]
    seconds: float

    def to_json(self) -> dict:
        return {"sample_id": self.sample_id, "order": self.order, "seconds": self.seconds,
                "boxes": [asdict(b) for b in self.boxes]}  # fmt: skip


class Predictor:
    """A checkpoint loaded once; predictions on decoded ``Sample`` objects."""

    def __init__(self, checkpoint: str | os.PathLike, device: str = "cpu") -> None:
        self.device = torch.device(device)
        self.model, self.cfg = load_checkpoint(checkpoint, device)
        self.targets = CenterNetTargets(self.cfg.data)
        self.categories = self.cfg.data.categories

    @property
    def privileged(self) -> bool:
        return self.model.cfg.variant == "privileged"

    @torch.no_grad()
    def predict_sample(self, sample: Sample, stored_scale: float = 1.0) -> Prediction:
        """The prediction on ``sample``, whose images are at ``stored_scale`` of the
        original (1.0: a benchmark's or a frame's; a training cache's own scale), resized
        to the checkpoint's ``data.scale`` first."""
        resize = self.cfg.data.scale / stored_scale
        resize = 1.0 if abs(resize - 1.0) <= 1e-9 else resize  # a cache at the model's scale
        if self.privileged:  # boxes only: no image is converted
            table = ObjectTable.from_samples([sample], self.categories)
            batch = to_device(table.batch(np.array([0]), max(len(sample.objects), 1)), self.device)
        else:
            arrays = self.targets(resize_sample(sample, resize))
            batch = {
                k: torch.as_tensor(v)[None].to(self.device)
                for k, v in arrays.items()
                if k != "sample_id"
            }
        t0 = time.perf_counter()
        if self.privileged:
            boxes = self._privileged(batch, sample)
        else:
            boxes = self._vision(batch, sample, resize)
        if self.device.type == "cuda":
            torch.cuda.synchronize()
        seconds = time.perf_counter() - t0
        boxes.sort(key=lambda b: -b.priority)
        order = [b.object_id if b.object_id >= 0 else b.index for b in boxes]
        return Prediction(sample.sample_id, boxes, order, seconds)

    def _privileged(self, batch: dict, sample: Sample) -> list[Box]:
        scores = self.model(batch["obj_center_world"], batch["obj_extent"], batch["obj_rot_world"],
                            batch["obj_class"], batch["obj_mask"], batch["ee_pose"])[0]  # fmt: skip
        return [
            Box(
                i,
                o.id,
                o.category,
                1.0,
                float(scores[i]),
                list(o.center_world),
                list(o.extent),
                list(o.quat_world),
            )
            for i, o in enumerate(sample.objects)
        ]

    def _vision(self, batch: dict, sample: Sample, resize: float) -> list[Box]:
        out = self.model(
            batch["image"], batch["ee_pose"], batch["intrinsics"], batch["cam_to_world"]
        )
        keep = out["mask"][0].nonzero().flatten().tolist()
        quats = matrix_to_quat_np(out["rot_world"][0, keep].cpu().numpy())
        ids = instance_ids_at(sample, out["uv"][0, keep].cpu().numpy() / resize)
        return [
            Box(j, int(ids[n]), self.categories[int(out["cls"][0, i])], float(out["score"][0, i]),
                float(out["scores"][0, i]), out["center_world"][0, i].tolist(),
                out["extent"][0, i].tolist(), quats[n].tolist())
            for n, (j, i) in enumerate(enumerate(keep))
        ]  # fmt: skip


def instance_ids_at(sample: Sample, uv: np.ndarray) -> np.ndarray:
    """(N,) int: the instance id under each pixel (u, v) (N, 2) at full resolution; -1 if none."""
    if sample.instances.size == 0 or len(uv) == 0:
        return np.full(len(uv), -1)
    h, w = sample.instances.shape
    u = np.clip(uv[:, 0].astype(int), 0, w - 1)
    v = np.clip(uv[:, 1].astype(int), 0, h - 1)
    ids = sample.instances[v, u].astype(int)
    return np.where(ids > 0, ids, -1)


# ----------------------------------------------------------------------------- files


def read_frame(path: str | os.PathLike) -> Sample:
    """An RGB-D frame described by a JSON file::

        {"rgb": "a.png", "depth": "a_depth.png", "depth_scale": 0.0001,
         "intrinsics": [9 floats], "cam_to_world": [16 floats], "ee_pose": [7 floats]}

    Image paths are relative to the JSON file; depth is a 16-bit PNG (metres = value *
    depth_scale, default ``DEPTH_SCALE``).
    """
    p = Path(path)
    meta = json.loads(p.read_text())
    missing = {"rgb", "depth", "intrinsics", "cam_to_world", "ee_pose"} - set(meta)
    if missing:
        raise ValueError(f"{p}: frame description lacks {sorted(missing)}")
    rgb = decode_png((p.parent / meta["rgb"]).read_bytes(), "rgb")
    depth = decode_png((p.parent / meta["depth"]).read_bytes(), "depth").astype(np.float32)
    depth *= np.float32(meta.get("depth_scale", DEPTH_SCALE))
    return Sample(
        sample_id=meta.get("sample_id", p.stem), scene_id=meta.get("scene_id", p.stem), step=0,
        source="real", difficulty="", split="", seed=0, rgb=rgb, depth=depth,
        instances=np.zeros((0, 0), np.uint16),
        intrinsics=np.asarray(meta["intrinsics"], np.float64).reshape(3, 3),
        cam_to_world=np.asarray(meta["cam_to_world"], np.float64).reshape(4, 4),
        ee_pose=np.asarray(meta["ee_pose"], np.float64).reshape(7), objects=[],
    )  # fmt: skip


def iter_inputs(input_path: str | os.PathLike):
    p = Path(input_path)
    if p.suffix == ".json":
        yield read_frame(p)
    else:
        yield from iter_samples(p)


def annotate(sample: Sample, pred: Prediction) -> np.ndarray:
    """(H, W, 3) uint8 RGB: projected box edges, coloured red (first) to blue (last), with ranks."""
    img = sample.rgb.copy()
    k, t_cw = sample.intrinsics, np.linalg.inv(sample.cam_to_world)
    n = max(len(pred.boxes), 1)
    thick = max(1, round(sample.width / 700))
    for rank, b in enumerate(pred.boxes):
        rot = quat_to_matrix_np(np.array([b.quat_world]))
        corners = box_corners_np(np.array([b.center_world]), np.array([b.extent]), rot)[0]  # (8, 3)
        cam = corners @ t_cw[:3, :3].T + t_cw[:3, 3]
        if np.any(cam[:, 2] <= 0):
            continue
        px = (cam @ k.T)[:, :2] / cam[:, 2:3]
        colour = (int(255 * (1 - rank / n)), 64, int(255 * rank / n))
        for a, c in BOX_EDGES:
            cv2.line(
                img,
                tuple(np.rint(px[a]).astype(int)),
                tuple(np.rint(px[c]).astype(int)),
                colour,
                thick,
            )
        centre = tuple(np.rint(px.mean(0)).astype(int))
        cv2.putText(
            img,
            str(rank + 1),
            centre,
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4 * thick,
            (255, 255, 255),
            thick,
        )
    return img


class PredictResult(list):
    """The JSON paths written by ``predict`` (a list) and the boxes they hold.

    ``detections``: boxes in each prediction (a vision model's: those scoring at least
    ``threshold``, the model's ``score_threshold``; a privileged model's: the given
    boxes, ``threshold`` None). ``str()`` is "N predictions in DIR" and the detection
    count, with a warning when no prediction holds a box.
    """

    def __init__(self, out_dir: Path, threshold: float | None = None) -> None:
        super().__init__()
        self.out_dir, self.threshold = out_dir, threshold
        self.detections: list[int] = []
        self.scores: dict[str, EvalResult] = {}
        """Per split of the input samples that hold their objects (the truth): order
        agreement, BEV mAP@50 and pick-face errors (``scoring``); empty for frames."""

    def __str__(self) -> str:
        noun = "prediction" if len(self) == 1 else "predictions"
        lines = [f"{len(self)} {noun} in {self.out_dir}"]
        total, empty = sum(self.detections), self.detections.count(0)
        if self.threshold is None:
            lines.append(f"  {total} given boxes ordered")
        else:
            none = f" ({empty} of {len(self)} predictions with none)" if empty else ""
            lines.append(f"  {total} detections above the score threshold {self.threshold:g}{none}")
        if self.detections and total == 0:
            why = (
                "the input samples hold no object boxes for the privileged model"
                if self.threshold is None
                else f"no detection scored {self.threshold:g} or more (an undertrained "
                "checkpoint, or images unlike its training data)"
            )
            lines.append(f"  warning: every prediction is empty: {why}")
        for split, result in self.scores.items():
            head, *rest = result.text().splitlines()
            lines.append(f"  {split or 'samples'}: {head}")
            lines += [f"    {line}" for line in rest]
        if self.scores:
            lines.append(f"  scores        {self.out_dir / SCORES_JSON}")
        return "\n".join(lines)


def predict(
    checkpoint: str | os.PathLike,
    input_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    device: str = "cpu",
    limit: int | None = None,
    images: bool = True,
) -> PredictResult:
    """Write ``<sample_id>.json`` (and ``.png`` when ``images``) per input frame; returns the JSON paths."""
    predictor = Predictor(checkpoint, device)  # a bad checkpoint is refused before any write
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    threshold = None if predictor.privileged else predictor.model.cfg.score_threshold
    written = PredictResult(out, threshold)
    scores: dict[str, Scores] = {}
    for i, sample in enumerate(iter_inputs(input_path)):
        if limit is not None and i >= limit:
            break
        pred = predictor.predict_sample(sample)
        if sample.objects:  # the truth is known: score it, per split
            split = scores.setdefault(
                sample.split, Scores(predictor.categories, predictor.privileged)
            )
            split.add(pred, sample)
        path = out / f"{sample.sample_id}.json"
        path.write_text(json.dumps(pred.to_json(), indent=1))
        if images:
            cv2.imwrite(
                str(out / f"{sample.sample_id}.png"),
                cv2.cvtColor(annotate(sample, pred), cv2.COLOR_RGB2BGR),
            )
        written.append(path)
        written.detections.append(len(pred.boxes))
    written.scores = {split: acc.result() for split, acc in sorted(scores.items())}
    if written.scores:
        data = {split: r.to_json() for split, r in written.scores.items()}
        (out / SCORES_JSON).write_text(json.dumps(data, indent=1) + "\n")
    return written
