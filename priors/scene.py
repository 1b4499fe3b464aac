"""``compute_priors``: every prior and attribute of one scene, in one vectorised pass."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from priors.attributes import distance_to_robot, rotation_class, size_class, two_class
from priors.config import PriorsConfig
from priors.geometry import BoxGeometry, box_geometry, polygon_area, tilt_degrees, top_face_area
from priors.independence import footprint_distance_matrix, isolation
from priors.local_optimality import blocked_matrix, local_highest
from priors.workspace import in_workspace
from schemas.records import ObjectArrays, ObjectAttributes


@dataclass(frozen=True)
class ScenePriorResult:
    """Priors and attributes of N objects, aligned with ``ids`` (world frame, metres).

    ids: (N,) int32 object ids.
    is_isolated: (N,) bool, min footprint distance to every other object >= tau.
    is_local_highest: (N,) bool, no other box enters the open prism above the object.
    min_footprint_distance: (N,) float64 m, +inf for a lone object.
    z_max: (N,) float64 m, topmost point of the box.
    tilt_deg: (N,) float64 degrees, angle between world z and the closest box axis.
    footprint_area: (N,) float64 m^2, area of the footprint A_i on the table.
    volume: (N,) float64 m^3. top_face_area: (N,) float64 m^2.
    size_class, box_area_class, rotation_class: (N,) "small"/"large" strings.
    rotation_degree: (N,) float64 degrees, equal to ``tilt_deg`` (the prompt's name).
    relative_position_to_robot: (N,) float64 m, planar distance to the end-effector start.
    reachable: (N,) bool, centre inside the workspace W and pick face tilted at most
    ``PriorsConfig.reach_max_tilt_deg`` (the closed loop's approach limit).
    footprints: (N, 6, 2) float64 m, footprint polygons, counter-clockwise.
    footprint_distances: (N, N) float64 m, pairwise footprint distances, +inf diagonal.
    blocked: (N, N) bool, ``blocked[i, k]`` when box k enters the prism above box i.
    """

    ids: np.ndarray
    is_isolated: np.ndarray
    is_local_highest: np.ndarray
    min_footprint_distance: np.ndarray
    z_max: np.ndarray
    tilt_deg: np.ndarray
    footprint_area: np.ndarray
    volume: np.ndarray
    top_face_area: np.ndarray
    size_class: np.ndarray
    box_area_class: np.ndarray
    rotation_degree: np.ndarray
    rotation_class: np.ndarray
    relative_position_to_robot: np.ndarray
    reachable: np.ndarray
    footprints: np.ndarray
    footprint_distances: np.ndarray
    blocked: np.ndarray

    @property
    def count(self) -> int:
        return int(self.ids.shape[0])


def compute_priors(
    objects: ObjectArrays, ee_pose: np.ndarray, cfg: PriorsConfig
) -> ScenePriorResult:
    """All spatial priors and prompt attributes of one scene.

    objects: the scene's boxes (world frame, metres, quaternions xyzw).
    ee_pose: (7,) float64, end-effector start in world: xyz (m) + quaternion xyzw.
    """
    ids = np.asarray(objects.ids, dtype=np.int32)
    geometry = box_geometry(objects)
    if ids.shape != (geometry.count,):
        raise ValueError(f"ids: expected shape ({geometry.count},), got {ids.shape}")
    distances = footprint_distance_matrix(geometry)
    tilt = tilt_degrees(geometry.rotations)
    min_distance, isolated = isolation(distances, cfg.isolation_threshold)
    blocked = blocked_matrix(geometry, distances)
    return ScenePriorResult(
        ids=ids,
        is_isolated=isolated,
        is_local_highest=local_highest(blocked),
        min_footprint_distance=min_distance,
        z_max=geometry.z_max,
        footprint_distances=distances,
        blocked=blocked,
        relative_position_to_robot=distance_to_robot(geometry.centers, ee_pose),
        reachable=in_workspace(geometry.centers) & (tilt <= cfg.reach_max_tilt_deg),
        **_shape_attributes(geometry, cfg),
    )


def _shape_attributes(geometry: BoxGeometry, cfg: PriorsConfig) -> dict[str, np.ndarray]:
    """Per-object attributes that depend on one box only (see ``priors.attributes``)."""
    tilt = tilt_degrees(geometry.rotations)
    volume, size = size_class(geometry.extents, cfg.size_large_min_volume)
    top_area = top_face_area(geometry.rotations, geometry.extents)
    return {
        "tilt_deg": tilt,
        "rotation_degree": tilt,
        "rotation_class": rotation_class(tilt, cfg.rotation_small_max_deg),
        "volume": volume,
        "size_class": size,
        "top_face_area": top_area,
        "box_area_class": two_class(top_area >= cfg.box_area_large_min),
        "footprint_area": polygon_area(geometry.footprints),
        "footprints": geometry.footprints,
    }


def prompt_row(object_id: int, attrs: ObjectAttributes) -> dict[str, object]:
    """One object's fields of the prompt template, JSON-ready Python values (the one
    builder: ``prompt_attributes`` and the label stage both use it).

    Keys: id (int), is_isolated, is_local_highest (bool), size, box_area,
    rotation_degree ("small"/"large", the class, as in the template),
    relative_position_to_robot (float, metres, unrounded: rounding is the prompt's job),
    reachable (bool; None in annotations older than schema 2.1, which the prompt leaves
    out).
    """
    return {
        "id": int(object_id),
        "is_isolated": attrs.is_isolated,
        "is_local_highest": attrs.is_local_highest,
        "size": attrs.size,
        "box_area": attrs.box_area,
        "rotation_degree": attrs.rotation_class,
        "relative_position_to_robot": attrs.relative_position_to_robot,
        "reachable": attrs.reachable,
    }


def prompt_attributes(result: ScenePriorResult) -> list[dict[str, object]]:
    """One ``prompt_row`` per object, aligned with ``result.ids``."""
    return [prompt_row(i, a) for i, a in zip(result.ids, object_attributes(result), strict=True)]


def object_attributes(result: ScenePriorResult) -> list[ObjectAttributes]:
    """One ``schemas.records.ObjectAttributes`` per object, aligned with ``result.ids``."""
    return [
        ObjectAttributes(
            is_isolated=bool(result.is_isolated[i]),
            is_local_highest=bool(result.is_local_highest[i]),
            size=str(result.size_class[i]),
            box_area=str(result.box_area_class[i]),
            rotation_degree=float(result.rotation_degree[i]),
            rotation_class=str(result.rotation_class[i]),
            relative_position_to_robot=float(result.relative_position_to_robot[i]),
            min_footprint_distance=float(result.min_footprint_distance[i]),
            z_max=float(result.z_max[i]),
            reachable=bool(result.reachable[i]),
        )
        for i in range(result.count)
    ]
