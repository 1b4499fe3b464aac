"""``annotate``: 3D boxes, spatial priors and prompt attributes -> ``annotated/`` shards.

One output shard per ``generate`` shard (same index), narrow and keyed by
``sample_id``: images are not copied. Simulated samples take their boxes from the
ground truth; real samples get boxes fitted from masks + depth first
(``generators.real.boxfit``), then the same priors code runs on both. Real objects
keep their ``fit_flags`` and fit notes (``fit_quality.note``); the shard stats count
objects with any flag (``flagged_fits``) and each flag (``fit_<flag>``). Objects held
by the robot, and real objects that could not be fitted (counted, ``unfitted``), get no
attributes and no place in ``sph_order``.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from generators.real.config import RealConfig
from labelkit.config import HASH_CHANGES, from_dict
from labelkit.extras import require
from labelkit.manifest import read_manifest
from labelkit.stages.base import StagePlan, StageSpec, input_shards, require_input
from priors import PriorsConfig, compute_priors, object_attributes, sph_order
from schemas.arrow import ANNOTATION_SCHEMA
from schemas.codec import decode_row
from schemas.io import iter_rows, parquet_file, shard_files
from schemas.records import FIT_FLAGS, ObjectArrays, ObjectRecord, Sample

SCHEMA = ANNOTATION_SCHEMA


@dataclass
class AnnotateConfig:
    """The ``[annotate]`` section: ``priors`` thresholds, and ``real`` box-fitting options
    (``generators.real.config.RealConfig``, typed: an unknown key is refused when the
    config is loaded; used for real samples only; hashed as the keys set, ``HASH_CHANGES``)."""

    priors: PriorsConfig = field(default_factory=PriorsConfig)
    real: RealConfig = field(default_factory=RealConfig, metadata=HASH_CHANGES)

    def __post_init__(self) -> None:
        if isinstance(self.real, dict):
            self.real = from_dict(RealConfig, self.real, where="[annotate.real]", prefix="real.")


SET_EXAMPLE = "priors.isolation_threshold=0.05"
"""The ``--set`` example of ``labelkit annotate --help`` (a test runs it)."""

STAGE = StageSpec(
    "annotate",
    "annotate",
    AnnotateConfig,
    reads={"scenes": "generate"},
    help="boxes, spatial priors and attributes for every sample",
)

_NO_IMAGES = [
    "sample_id",
    "scene_id",
    "step",
    "source",
    "difficulty",
    "seed",
    "cam_to_world",
    "ee_pose",
    "objects",
]
"""Columns of a simulated scene row that annotate reads (no image bytes)."""


def prepare(cfg: AnnotateConfig, out_dir: Path, inputs: dict[str, Path]) -> StagePlan:
    scenes = Path(inputs["scenes"])
    num = input_shards(scenes, "generate")
    if ((read_manifest(scenes) or {}).get("config") or {}).get("source") == "real":
        require("real", "annotate")  # the box fit (open3d), before anything is written
    return StagePlan(num_shards=num, inputs={"scenes": str(scenes.absolute())})


def shard_rows(cfg: AnnotateConfig, plan: StagePlan, index: int, stats: dict):
    scenes = require_input(plan.inputs["scenes"], index)
    real_cfg = None
    n_objects = n_unfitted = 0
    flag_counts: Counter = Counter()
    for row in iter_rows(scenes, columns=None if _is_real(scenes) else _NO_IMAGES):
        filled = float("nan")
        cam_to_world, ee_pose = row["cam_to_world"], row["ee_pose"]
        if row["source"] == "real":
            real_cfg = cfg.real
            objects, filled, cam_to_world, ee_pose = _fit_real(decode_row(row), real_cfg)
        else:
            objects = [ObjectRecord.from_dict(o) for o in row["objects"]]
        objects = annotate_objects(objects, np.asarray(ee_pose), cfg.priors)
        order = scene_sph_order(objects, np.asarray(ee_pose), cfg.priors)
        n_objects += len(objects)
        n_unfitted += sum(1 for o in objects if o.fit_quality is not None and o.fit_quality.reason)
        flag_counts.update(f for o in objects for f in o.fit_flags)
        flag_counts["flagged_fits"] += sum(1 for o in objects if o.fit_flags)
        yield {
            "sample_id": row["sample_id"],
            "scene_id": row["scene_id"],
            "step": row["step"],
            "source": row["source"],
            "difficulty": row["difficulty"],
            "seed": row["seed"],
            "cam_to_world": [float(x) for x in np.asarray(cam_to_world).reshape(16)],
            "ee_pose": [float(x) for x in np.asarray(ee_pose).reshape(7)],
            "objects": [o.to_dict() for o in objects],
            "sph_order": [int(i) for i in order],
            "depth_filled_fraction": filled,
        }
    stats.update(objects=n_objects, unfitted=n_unfitted, **fit_flag_stats(flag_counts))


def fit_flag_stats(counts: Counter) -> dict[str, int]:
    """Shard stats: ``flagged_fits`` (objects with any fit flag) and ``fit_<flag>`` per flag."""
    out = {"flagged_fits": int(counts.get("flagged_fits", 0))}
    out.update({f"fit_{flag}": int(counts[flag]) for flag in FIT_FLAGS if counts.get(flag)})
    return out


def _is_real(path: Path) -> bool:
    pf = parquet_file(shard_files(path)[0] if Path(path).is_dir() else path)
    if pf.metadata.num_rows == 0:
        return False
    return pf.read_row_group(0, columns=["source"]).column(0)[0].as_py() == "real"


def _fitted(objects: list[ObjectRecord]) -> list[ObjectRecord]:
    """Objects that can be picked and whose box is known: real objects that could not be
    fitted have NaN poses; one held by the robot (``held`` fit flag) is not on the table."""
    return [o for o in objects if np.all(np.isfinite(o.center_world)) and not o.held]


def annotate_objects(
    objects: list[ObjectRecord], ee_pose: np.ndarray, cfg: PriorsConfig
) -> list[ObjectRecord]:
    """The same objects with ``attributes`` filled (objects without a box keep ``None``)."""
    boxed = _fitted(objects)
    if not boxed or not np.all(np.isfinite(ee_pose[:3])):
        return objects
    result = compute_priors(ObjectArrays.from_records(boxed), ee_pose, cfg)
    by_id = {obj.id: attrs for obj, attrs in zip(boxed, object_attributes(result), strict=True)}
    out = []
    for obj in objects:
        obj.attributes = by_id.get(obj.id)
        out.append(obj)
    return out


def scene_sph_order(
    objects: list[ObjectRecord], ee_pose: np.ndarray, cfg: PriorsConfig
) -> list[int]:
    """SPH order of the objects that carry a fit (``_fitted``). An object without a box
    (a real one that could not be fitted) or held by the robot has no place in it: it
    cannot be described to a labeller nor ranked (the summary counts it, ``unfitted``)."""
    boxed = _fitted(objects)
    if not boxed:
        return []
    return [int(i) for i in sph_order(ObjectArrays.from_records(boxed), ee_pose, cfg)]


def _fit_real(sample: Sample, real_cfg) -> tuple[list[ObjectRecord], float, np.ndarray, np.ndarray]:
    """Fitted objects, filled-depth fraction, and the camera pose and robot start (the table
    frame's when the frame had no recorded pose)."""
    from generators.real.boxfit import annotate_sample

    fitted, info = annotate_sample(sample, real_cfg)
    return fitted.objects, float(info.filled_fraction), fitted.cam_to_world, fitted.ee_pose
