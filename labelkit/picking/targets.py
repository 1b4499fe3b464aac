"""Plan entries that carry poses: what the robot will try to pick, and where it believes it is.

A policy's plan is an ordered list of ``Target``s. Each holds the box the policy believes
in at planning time (centre, rotation, extent, world frame) and, for a privileged policy,
the id of the object it names. The cup aims at the believed box's pick face
(``PickConfig.aim = "plan"``); what is physically there decides the outcome.

- **Privileged policies** (GT+...) return object ids; the loop turns them into targets
  holding the ground truth *at planning time* (``targets_from_ids``), so with a
  replanning interval above 1 the later picks of a plan aim at poses that may have gone
  stale.
- **Image policies** (the vision model, ``fit:ORDER``) return detections: targets without
  an object id. Which object an attempt concerned is decided after the attempt, from what
  the cup touched; a detection over nothing ends ``missed``.

Pose errors (``pose_error``) compare a believed box with a true one up to the box's
symmetry: a box looks the same under the 24 rotations that map its axes onto each other
(signed axis permutations), and a fitted box names its axes differently from the
simulator's, so the rotation error is the smallest angle over those.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from priors.rotations import quat_to_matrix
from schemas.records import ObjectArrays


@dataclass(frozen=True)
class Target:
    """One plan entry. center: (3,) m world; quat: (4,) xyzw; extent: (3,) m full edges
    along the box's own axes; object_id: the object a privileged policy names (None for a
    detection); label: free text for logs (a category, a detection index). instances:
    (H, W) uint16, the policy's detection map of the plan's observation when it segmented
    the scene (``fit:*``; one array shared by the plan's targets), else None; instance:
    this detection's id in it. The surface pick keeps to those pixels (``mask``); neither
    is logged."""

    center: np.ndarray
    quat: np.ndarray
    extent: np.ndarray
    object_id: int | None = None
    label: str = ""
    instances: np.ndarray | None = field(default=None, compare=False, repr=False)
    instance: int = 0

    @property
    def mask(self) -> np.ndarray | None:
        """(H, W) bool, this detection's pixels, or None when the policy has no masks."""
        return None if self.instances is None else self.instances == self.instance

    def to_json(self) -> dict:
        return {
            "center": [float(x) for x in self.center],
            "quat": [float(x) for x in self.quat],
            "extent": [float(x) for x in self.extent],
            "object": self.object_id,
            "label": self.label,
        }


def targets_from_ids(ids, objects: ObjectArrays) -> list[Target]:
    """The named objects (ids, in order; unknown ids and repeats dropped) as targets
    holding their boxes in ``objects`` (the truth at planning time)."""
    row = {int(i): k for k, i in enumerate(objects.ids)}
    seen: set[int] = set()
    out = []
    for oid in ids:
        oid = int(oid)
        if oid not in row or oid in seen:
            continue
        seen.add(oid)
        k = row[oid]
        category = objects.categories[k] if objects.categories else ""
        out.append(Target(np.array(objects.centers[k], dtype=np.float64),
                          np.array(objects.quats[k], dtype=np.float64),
                          np.array(objects.extents[k], dtype=np.float64), oid, category))  # fmt: skip
    return out


def _proper_axis_maps() -> np.ndarray:
    """(24, 3, 3): the rotations that map the coordinate axes onto each other."""
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            for row, (col, s) in enumerate(zip(perm, signs, strict=True)):
                m[row, col] = s
            if np.linalg.det(m) > 0:
                mats.append(m)
    return np.array(mats)


AXIS_MAPS = _proper_axis_maps()


def rotation_error_deg(quat_a: np.ndarray, quat_b: np.ndarray) -> float:
    """Smallest rotation angle (degrees) between two box orientations, up to the box's
    24 axis-mapping symmetries."""
    rel = quat_to_matrix(np.asarray(quat_a)).T @ quat_to_matrix(np.asarray(quat_b))
    traces = np.einsum("kij,ji->k", AXIS_MAPS, rel)
    cos = np.clip((traces.max() - 1.0) / 2.0, -1.0, 1.0)
    return math.degrees(math.acos(float(cos)))


def pose_error(
    center_a: np.ndarray, quat_a: np.ndarray, center_b: np.ndarray, quat_b: np.ndarray
) -> tuple[float, float]:
    """(centre distance in cm, rotation error in degrees up to symmetry) of two boxes."""
    cm = 100.0 * float(np.linalg.norm(np.asarray(center_a) - np.asarray(center_b)))
    return cm, rotation_error_deg(quat_a, quat_b)


def nearest_object(center: np.ndarray, objects: ObjectArrays, radius: float) -> int | None:
    """The id of the object whose centre is nearest ``center`` (3,) m, if within
    ``radius`` m; None otherwise. For metrics only: detections are never named this way
    before an attempt."""
    if len(objects.ids) == 0:
        return None
    d = np.linalg.norm(objects.centers - np.asarray(center), axis=1)
    k = int(np.argmin(d))
    return int(objects.ids[k]) if d[k] <= radius else None
