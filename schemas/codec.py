"""Encode ``Sample`` objects to Arrow rows and back.

Images are PNG: RGB uint8 (H, W, 3); depth uint16 with metres = value * depth_scale
(0 = missing; depths beyond 65535 * depth_scale are clipped and stored as missing);
instances uint16 (0 = background). PNG is lossless, so decode(encode(x)) == x for the
RGB and instance images, and depth is quantised to ``depth_scale``.

In a row an image is ``{"bytes": png, "path": None}`` (``schemas.arrow.IMAGE_STRUCT``, the
Hugging Face ``Image()`` storage); ``decode_png`` also takes the bare bytes of a 1.x row.
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np

from schemas.errors import DataError, InvalidOrder
from schemas.records import DEPTH_SCALE, Label, ObjectRecord, Sample

PNG_LEVEL = 1
"""zlib level for PNG encoding, with zlib's run-length strategy. On a rendered 1408 x 1024
scene (process CPU, medians of 5): level 1 + RLE 41 ms / 0.70 MB, level 1 default
strategy 46 ms / 0.77 MB, level 3 57 ms / 0.73 MB, level 0 42 ms / 4.33 MB. PNG stays
lossless whatever the level, so decoders never care."""


class DecodeError(DataError):
    """A stored image could not be decoded; the message names the sample and the column."""


def encode_png(image: np.ndarray, level: int = PNG_LEVEL) -> bytes:
    """(H, W) uint8/uint16 or (H, W, 3) uint8 RGB -> PNG bytes (RGB order preserved)."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    params = [
        cv2.IMWRITE_PNG_COMPRESSION,
        int(level),
        cv2.IMWRITE_PNG_STRATEGY,
        cv2.IMWRITE_PNG_STRATEGY_RLE,
    ]
    ok, buf = cv2.imencode(".png", image, params)
    if not ok:
        raise ValueError(f"PNG encoding failed for an image of shape {image.shape}")
    return buf.tobytes()


def image_value(png: bytes) -> dict:
    """PNG bytes -> the value of an image column (``IMAGE_STRUCT``)."""
    return {"bytes": png, "path": None}


def image_bytes(value: bytes | dict | None, what: str = "image") -> bytes:
    """The PNG bytes of an image column value (a struct dict, or bare bytes of schema 1.x)."""
    if isinstance(value, dict):
        value = value.get("bytes")
    if not isinstance(value, (bytes, bytearray, memoryview)):
        raise DecodeError(f"cannot decode {what}: no PNG bytes stored")
    return bytes(value)


def decode_png(data: bytes | dict, what: str = "image") -> np.ndarray:
    """PNG bytes (or an image column value) -> array as written by ``encode_png``.

    Colour images come back RGB (H, W, 3) uint8; 16-bit PNGs come back (H, W) uint16.
    """
    data = image_bytes(data, what)
    arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise DecodeError(f"cannot decode {what}: not a valid PNG ({len(data)} bytes)")
    if arr.ndim == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
    return arr


def quantise_depth(depth: np.ndarray, depth_scale: float = DEPTH_SCALE) -> np.ndarray:
    """(H, W) float metres -> (H, W) uint16 units of ``depth_scale``; NaN, <= 0 and overflow -> 0."""
    d = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    q = np.rint(d / depth_scale)
    q[(q <= 0) | (q > np.iinfo(np.uint16).max)] = 0
    return q.astype(np.uint16)


def encode_sample(
    sample: Sample, depth_scale: float = DEPTH_SCALE, png_level: int = PNG_LEVEL
) -> dict:
    """A ``Sample`` -> a dict row of ``schemas.arrow.SAMPLE_SCHEMA``."""
    row = encode_sample_fields(sample, depth_scale)
    row["rgb"] = image_value(encode_png(np.ascontiguousarray(sample.rgb, np.uint8), png_level))
    row["depth"] = image_value(encode_png(quantise_depth(sample.depth, depth_scale), png_level))
    row["instances"] = image_value(
        encode_png(np.ascontiguousarray(sample.instances, dtype=np.uint16), png_level)
    )
    return row


def encode_sample_fields(sample: Sample, depth_scale: float = DEPTH_SCALE) -> dict:
    """Every column of ``encode_sample`` but the images (shapes checked)."""
    h, w = sample.rgb.shape[:2]
    if sample.depth.shape != (h, w) or sample.instances.shape != (h, w):
        raise ValueError(
            f"{sample.sample_id}: rgb {sample.rgb.shape}, depth {sample.depth.shape} and "
            f"instances {sample.instances.shape} must share height and width"
        )
    return {
        "sample_id": sample.sample_id,
        "scene_id": sample.scene_id,
        "step": int(sample.step),
        "source": sample.source,
        "difficulty": sample.difficulty,
        "split": sample.split,
        "seed": int(sample.seed),
        "width": int(w),
        "height": int(h),
        "depth_scale": float(depth_scale),
        "intrinsics": [float(x) for x in np.asarray(sample.intrinsics).reshape(9)],
        "cam_to_world": [float(x) for x in np.asarray(sample.cam_to_world).reshape(16)],
        "ee_pose": [float(x) for x in np.asarray(sample.ee_pose).reshape(7)],
        "objects": [o.to_dict() for o in sample.objects],
        "labels": [label_to_dict(lb) for lb in sample.labels],
        "order": [int(x) for x in sample.order],
        "order_scores": [float(x) for x in sample.order_scores],
        "label_agreement": float(sample.label_agreement),
        "label_flagged": False,
    }


def label_to_dict(label: Label) -> dict:
    d = dict(vars(label))
    d["ranking"] = [int(x) for x in label.ranking]
    return d


def label_from_dict(d: dict) -> Label:
    keys = Label.__dataclass_fields__.keys()
    kw = {k: d[k] for k in keys if k in d and d[k] is not None}
    kw["ranking"] = [int(x) for x in d.get("ranking") or []]
    return Label(**kw)


def decode_row(row: dict, images: bool = True) -> Sample:
    """A dict row of ``SAMPLE_SCHEMA`` (e.g. from ``Table.to_pylist()``) -> ``Sample``.

    With ``images=False`` the image arrays are left empty (shape (0, 0)), for code that
    only needs objects and labels.
    """
    sid = row["sample_id"]
    h, w = int(row["height"]), int(row["width"])
    if images:
        rgb = decode_png(row["rgb"], f"{sid} rgb")
        depth_q = decode_png(row["depth"], f"{sid} depth")
        instances = decode_png(row["instances"], f"{sid} instances")
        for name, arr in (("rgb", rgb), ("depth", depth_q), ("instances", instances)):
            if arr.shape[:2] != (h, w):
                raise DecodeError(f"{sid} {name}: shape {arr.shape[:2]} != stored {(h, w)}")
        depth = depth_q.astype(np.float32) * np.float32(row["depth_scale"])
    else:
        rgb = np.zeros((0, 0, 3), np.uint8)
        depth = np.zeros((0, 0), np.float32)
        instances = np.zeros((0, 0), np.uint16)
    objects = [ObjectRecord.from_dict(o) for o in row.get("objects") or []]
    return Sample(
        sample_id=sid,
        scene_id=row["scene_id"],
        step=int(row["step"]),
        source=row["source"],
        difficulty=row["difficulty"],
        split=row.get("split") or "",
        seed=int(row["seed"]),
        rgb=rgb,
        depth=depth,
        instances=instances.astype(np.uint16, copy=False),
        intrinsics=np.asarray(row["intrinsics"], dtype=np.float64).reshape(3, 3),
        cam_to_world=np.asarray(row["cam_to_world"], dtype=np.float64).reshape(4, 4),
        ee_pose=np.asarray(row["ee_pose"], dtype=np.float64).reshape(7),
        objects=objects,
        labels=[label_from_dict(lb) for lb in row.get("labels") or []],
        order=check_order(
            row.get("order") or [],
            [o.id for o in objects],
            sid,
            [o.id for o in objects if not o.in_order],
        ),
        order_scores=[float(x) for x in row.get("order_scores") or []],
        label_agreement=float(row["label_agreement"])
        if row.get("label_agreement") is not None
        else float("nan"),
    )


def check_order(order: list, ids: list, where: str, left_out: Iterable[int] = ()) -> list[int]:
    """``order`` as ints after checking it is a permutation of the object ``ids``.

    An empty order (a sample not aggregated yet) passes. Anything else must name every
    object id exactly once, except the ``left_out`` ones (objects in the robot's gripper
    or without a fit, ``ObjectRecord.in_order``): a damaged file (one bit flipped in the ``order`` column)
    decodes to an order with one id twice and another missing, or with an unknown id, and
    is refused with ``InvalidOrder`` naming ``where`` (the sample id, or the file and
    sample).
    """
    out = [int(x) for x in order]
    known = {int(i) for i in ids}
    expected = known - {int(i) for i in left_out}
    if out and (len(out) != len(set(out)) or not expected <= set(out) <= known):
        seen, dup = set(), None
        for x in out:
            if x in seen:
                dup = x
                break
            seen.add(x)
        missing = sorted({int(i) for i in ids} - set(out))[:3]
        extra = sorted(set(out) - {int(i) for i in ids})[:3]
        detail = ", ".join(
            part
            for part in (
                f"id {dup} twice" if dup is not None else "",
                f"missing {missing}" if missing else "",
                f"unknown ids {extra}" if extra else "",
            )
            if part
        )
        raise InvalidOrder(
            f"{where}: stored order is not a permutation of the sample's {len(ids)} object ids "
            f"({detail or f'{len(out)} entries'}); the file is damaged: rebuild or restore it"
        )
    return out
