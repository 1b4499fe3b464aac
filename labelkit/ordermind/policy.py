"""The trained model as a closed-loop policy: ``OrderMindPolicy(checkpoint).plan(obs)``.

``observation_sample`` is the policy's one observation -> ``Sample`` conversion: the
closed loop hands it the ``Sample`` of its observation (``closed_loop.observation.to_sample``),
which passes as it is; a mapping or an object with the frame's fields is converted once.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from labelkit.ordermind.predict import Box, Prediction, Predictor
from labelkit.ordermind.scoring import matched_order
from schemas.records import Sample


def observation_sample(obs) -> Sample:
    """``obs`` as a ``Sample``: a ``Sample`` itself, or a dict (or any object with those
    attributes) of ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 metres,
    ``intrinsics`` (3, 3), ``cam_to_world`` (4, 4) OpenCV camera to world, ``ee_pose``
    (7,) xyz + quaternion xyzw, and optionally ``objects`` (list of ``ObjectRecord``) and
    ``instances`` (H, W) uint16."""
    if isinstance(obs, Sample):
        return obs
    get = obs.get if isinstance(obs, dict) else lambda k, d=None: getattr(obs, k, d)
    return Sample(
        sample_id="obs", scene_id="obs", step=0, source="sim", difficulty="", split="", seed=0,
        rgb=np.asarray(get("rgb")), depth=np.asarray(get("depth"), np.float32),
        instances=np.asarray(get("instances", np.zeros((0, 0), np.uint16))),
        intrinsics=np.asarray(get("intrinsics"), np.float64),
        cam_to_world=np.asarray(get("cam_to_world"), np.float64),
        ee_pose=np.asarray(get("ee_pose"), np.float64), objects=list(get("objects", []) or []),
    )  # fmt: skip


class OrderMindPolicy:
    """Closed-loop policy: ``plan(obs)`` -> object ids, first pick first.

    ``obs``: a ``Sample`` or the fields ``observation_sample`` converts (the privileged
    model needs its ``objects``). ``plan`` names vision detections by the instance id
    under their centre, else by the nearest ground-truth object, and leaves unnamed ones
    out (offline comparisons); ``detections`` returns the boxes as predicted, which the
    closed loop attempts.
    """

    def __init__(self, checkpoint: str | os.PathLike, device: str = "cpu") -> None:
        self.predictor = Predictor(checkpoint, device)

    def plan(self, obs) -> list[int]:
        sample = observation_sample(obs)
        pred = self.predictor.predict_sample(sample)
        if self.predictor.privileged:
            return pred.order
        named = [b.object_id for b in pred.boxes if b.object_id >= 0]
        if len(named) == len(pred.boxes) or not sample.objects:
            return list(dict.fromkeys(named))
        return matched_order(pred, sample)

    def detections(self, obs) -> list[Box]:
        """The predicted boxes, first pick first, as the model saw them: the instance
        masks are blanked first, so no box is named through them (the closed loop's
        targets for a vision model; ``object_id`` is -1 throughout)."""
        sample = observation_sample(obs)
        blind = dataclasses.replace(sample, instances=np.zeros_like(sample.instances))
        return self.predictor.predict_sample(blind).boxes

    def predict(self, obs) -> Prediction:
        """The model's prediction on the observation (boxes in priority order)."""
        return self.predictor.predict_sample(observation_sample(obs))
