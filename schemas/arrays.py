"""A ``Sample`` as fixed-shape numpy arrays (``sample_arrays``), the default transform of
``schemas.torch_dataset``'s datasets and what the default collate stacks.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from schemas.records import SIM_CATEGORIES, ObjectRecord, Sample


def object_ranks(objects: Sequence[ObjectRecord], order: Sequence[int]) -> np.ndarray:
    """(N,) int64: each object's position in ``order`` (ids, first pick first); -1 if absent."""
    pos = {int(i): r for r, i in enumerate(order)}
    return np.array([pos.get(int(o.id), -1) for o in objects], dtype=np.int64)


def sample_arrays(
    sample: Sample,
    max_objects: int = 64,
    categories: Sequence[str] = SIM_CATEGORIES,
    compact: bool = False,
) -> dict:
    """A ``Sample`` as fixed-shape arrays that the default collate stacks.

    image (4, H, W) float32: RGB in [0, 1], depth in metres (0 = missing); with
    ``compact=True`` instead rgb (3, H, W) uint8 and depth (1, H, W) float32 metres, 2.3x
    fewer bytes through the DataLoader's shared memory (``image_from_compact`` makes the
    same ``image`` on the device: uint8 is how a GPU trainer should ship pixels);
    ee_pose (7,), intrinsics (3, 3), cam_to_world (4, 4) float32;
    obj_* padded to ``max_objects`` (M): obj_mask (M,) bool, obj_id (M,) int64,
    obj_class (M,) int64 index into ``categories`` (-1 = other), obj_rank (M,) int64
    (-1 = not in ``order``), obj_center_world / obj_center_cam / obj_extent (M, 3),
    obj_quat_world (M, 4) xyzw, obj_bbox_2d (M, 4) pixels; float32, metres.
    """
    objs = sample.objects
    n = len(objs)
    if n > max_objects:
        raise ValueError(f"{sample.sample_id}: {n} objects > max_objects={max_objects}; raise it")
    cat_index = {c: i for i, c in enumerate(categories)}

    def pad(values: list, width: int, dtype: type) -> np.ndarray:
        out = np.zeros((max_objects, width), dtype=dtype)
        if n:
            out[:n] = np.asarray(values, dtype=np.float64).reshape(n, width)
        return out

    mask = np.zeros(max_objects, bool)
    mask[:n] = True
    ids = np.zeros(max_objects, np.int64)
    ids[:n] = [o.id for o in objs]
    cls = np.full(max_objects, -1, np.int64)
    cls[:n] = [cat_index.get(o.category, -1) for o in objs]
    rank = np.full(max_objects, -1, np.int64)
    rank[:n] = object_ranks(objs, sample.order)
    h, w = sample.depth.shape
    if compact:
        pixels = {
            "rgb": np.ascontiguousarray(sample.rgb.transpose(2, 0, 1)),
            "depth": sample.depth.reshape(1, h, w).astype(np.float32),
        }
    else:  # one float32 buffer, written in two passes (memory bandwidth bounds the loader)
        image = np.empty((4, h, w), np.float32)
        np.divide(sample.rgb.transpose(2, 0, 1), np.float32(255.0), out=image[:3])
        image[3] = sample.depth
        pixels = {"image": image}
    return {
        "sample_id": sample.sample_id,
        **pixels,
        "ee_pose": np.asarray(sample.ee_pose, np.float32),
        "intrinsics": np.asarray(sample.intrinsics, np.float32),
        "cam_to_world": np.asarray(sample.cam_to_world, np.float32),
        "obj_mask": mask,
        "obj_id": ids,
        "obj_class": cls,
        "obj_rank": rank,
        "obj_center_world": pad([o.center_world for o in objs], 3, np.float32),
        "obj_center_cam": pad([o.center_cam for o in objs], 3, np.float32),
        "obj_extent": pad([o.extent for o in objs], 3, np.float32),
        "obj_quat_world": pad([o.quat_world for o in objs], 4, np.float32),
        "obj_bbox_2d": pad([o.bbox_2d for o in objs], 4, np.float32),
    }
