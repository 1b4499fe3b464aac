"""The paper's two-stage, non-privileged baselines: masks -> depth points -> boxes -> an order.

``fit:ORDER`` (``FitPolicy``) sees only the rendered RGB-D and the camera. Per decision:

1. **Masks.** A YOLO-seg-quality segmenter stands in for the detector (its weights are
   not part of labelkit): the render's instance map, degraded by ``degrade_masks``
   (``PerceptionConfig``: missed masks, merged neighbours, grown or shrunk outlines,
   false-positive blobs on the background), then relabelled 1..K in raster order of each
   mask's first pixel, so no simulator id reaches the policy. The depth the fitter reads
   is the render's, or with ``depth_noise`` the real sensor model's
   (``generators.real.sensor``: axial noise, disparity steps, holes).
2. **Boxes.** The real-data annotation pipeline, unchanged
   (``generators.real.boxfit.fit_boxes``: table plane by RANSAC, per-mask depth points,
   top face by RANSAC, footprint rectangle, support), configured for clean simulated
   frames by ``perception_config.SimFitConfig``. The observation's recorded ``cam_to_world`` makes the
   boxes come out in the simulator's world frame (z up, table top at z = 0). A mask
   whose fit fails (NaN box) or is flagged ``low_confidence`` (the box explains too few
   of its points) is left out of the plan, its reason kept.
3. **Order.** The named policy (``sph``, ``distance``, ``random``, ``vlm``) runs on a
   copy of the observation whose objects are the fitted boxes (ids 1..K, category
   ``unknown``) and whose instance map is the detections' (``fit:vlm`` draws those ids).
   The plan is that order as ``Target``s without object ids: the robot aims at each
   believed box and what the cup touches decides which object the attempt concerned.

Degradation is seeded: its generator derives from (``PerceptionConfig.seed``, the
observation's ``scene_key``, ``decision``), so a rerun sees the same masks and every
policy in the same scene state sees the same masks.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from generators.real.boxfit import FrameFitInfo, fit_boxes
from generators.real.frames import initial_objects
from generators.real.masks import InstanceMasks
from generators.real.sensor import SensorModel, degrade_depth
from generators.sim.render import Frame
from labelkit.closed_loop.observation import Observation, to_sample
from labelkit.closed_loop.perception_config import PerceptionConfig
from labelkit.picking.targets import Target
from schemas.records import LOW_CONFIDENCE, ObjectArrays, ObjectRecord, Sample

OrderPlan = Callable[[Observation, np.random.Generator], list[int]]
"""An ordering policy's ``plan``: the observation (fitted boxes as its objects) -> ids."""

FIT_ORDERS = ("sph", "distance", "random", "vlm")
"""Policies ``fit:ORDER`` may order the fitted boxes with (``vlm`` also as ``vlm:LABELER``)."""


@dataclass
class Detections:
    """What the two-stage perception found in one observation.

    instances: (H, W) uint16, 0 background, k = detection k (1..K, raster order of each
    degraded mask's first pixel). depth: (H, W) float32 metres (0 = missing), what the
    fitter read (the render's, or degraded by ``depth_noise``). boxes: the detections whose fit succeeded, ids their
    detection ids, world frame (the observation's), categories ``unknown``. failed:
    detection id -> why its box could not be fitted or is not aimed at. info: the
    fitter's frame summary.
    """

    instances: np.ndarray
    depth: np.ndarray
    boxes: ObjectArrays
    failed: dict[int, str]
    info: FrameFitInfo


def perception_rng(cfg: PerceptionConfig, scene_key: str, decision: int) -> np.random.Generator:
    """The degradation's generator for one decision: from (seed, scene_key, decision)."""
    key = int.from_bytes(hashlib.sha256(scene_key.encode()).digest()[:8], "little")
    return np.random.default_rng([cfg.seed, key, decision])


def degrade_masks(
    instances: np.ndarray, cfg: PerceptionConfig, rng: np.random.Generator
) -> np.ndarray:
    """(H, W) uint16 instance map -> the degraded map (same ids; merged masks take the
    smallest id of their group; 0 = background).

    In order: (1) drop: one draw per mask, in id order, missed with ``drop_p``; (2) merge:
    one draw per touching pair of the kept masks, in (smaller id, larger id) order,
    merged with ``merge_q`` (merges chain: a-b and b-c make one mask); (3) grow or
    erode every mask by ``grow_px``; (4) ``fp_blobs`` false-positive masks on the
    background (``add_blobs``; ids after the largest rendered id).
    """
    labels = np.asarray(instances).astype(np.uint16, copy=True)
    ids = np.unique(labels[labels > 0])
    missed = ids[rng.random(ids.size) < cfg.drop_p]
    labels[np.isin(labels, missed)] = 0
    labels = _merge(labels, cfg.merge_q, rng)
    if cfg.grow_px > 0:
        grown = cv2.dilate(labels, _disk(cfg.grow_px))
        labels = np.where(labels > 0, labels, grown)
    elif cfg.grow_px < 0:
        kernel = _disk(-cfg.grow_px)
        inner = (cv2.erode(labels, kernel) == labels) & (cv2.dilate(labels, kernel) == labels)
        labels = np.where(inner, labels, 0).astype(np.uint16)
    if cfg.fp_blobs:
        labels = add_blobs(labels, instances, cfg.fp_blobs, rng)
    return labels


BLOB_TRIES = 20
"""Placements ``add_blobs`` tries per blob before giving up on it (a frame with little
background left)."""

BLOB_MIN_FRACTION = 0.5
"""A placed blob keeps at least this share of its ellipse: one that the masks or the
image border cut down further is placed again."""


def add_blobs(
    labels: np.ndarray, rendered: np.ndarray, count: int, rng: np.random.Generator
) -> np.ndarray:
    """``labels`` with ``count`` false-positive masks (fewer only when ``BLOB_TRIES``
    placements all fail). labels: (H, W) uint16 degraded map; rendered: (H, W) uint16 the
    render's instance map (0 = table, floor). Each blob is a filled ellipse whose area is
    that of a randomly chosen rendered mask (a plausible object size), aspect ratio
    U(1, 2.5), orientation U(0, 180) degrees, centred on a random background pixel; it
    takes only pixels that are background in both maps and not already a blob, and keeps
    at least ``BLOB_MIN_FRACTION`` of its ellipse. Blob k gets id max(rendered) + k."""
    out = np.asarray(labels).astype(np.uint16, copy=True)
    rendered = np.asarray(rendered)
    ids, areas = np.unique(rendered[rendered > 0], return_counts=True)
    if ids.size == 0:
        return out
    next_id = int(max(int(ids.max()), int(out.max()))) + 1
    h, w = out.shape
    for _ in range(count):
        for _ in range(BLOB_TRIES):
            free = (out == 0) & (rendered == 0)
            rows, cols = np.nonzero(free)
            if rows.size == 0:
                return out
            pick = int(rng.integers(rows.size))
            area = float(areas[int(rng.integers(areas.size))])
            aspect = float(rng.uniform(1.0, 2.5))
            angle = float(rng.uniform(0.0, 180.0))
            minor = max(1.0, math.sqrt(area / (math.pi * aspect)))
            axes = (max(1, round(minor * aspect)), max(1, round(minor)))
            ellipse = np.zeros((h, w), np.uint8)
            cv2.ellipse(ellipse, (int(cols[pick]), int(rows[pick])), axes, angle, 0, 360, 1, -1)
            blob = (ellipse > 0) & free
            if blob.sum() >= BLOB_MIN_FRACTION * max(int((ellipse > 0).sum()), 1) and blob.any():
                out[blob] = next_id
                next_id += 1
                break
    return out


def touching_pairs(labels: np.ndarray) -> list[tuple[int, int]]:
    """Sorted (a, b), a < b, of the masks of an (H, W) label map that touch: some pixel
    of b is one of the 8 neighbours of a pixel of a."""
    padded = np.pad(labels, 1)  # (H + 2, W + 2), a zero border
    h, w = labels.shape
    centre = padded[1 : h + 1, 1 : w + 1]
    codes = []  # a * 2**16 + b, int64
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):  # the other four are their mirrors
        other = padded[1 + dr : h + 1 + dr, 1 + dc : w + 1 + dc]
        hit = (centre > 0) & (other > 0) & (centre != other)
        a, b = centre[hit].astype(np.int64), other[hit].astype(np.int64)
        codes.append(np.minimum(a, b) * 65536 + np.maximum(a, b))
    return [(int(c) >> 16, int(c) & 0xFFFF) for c in np.unique(np.concatenate(codes))]


def _merge(labels: np.ndarray, q: float, rng: np.random.Generator) -> np.ndarray:
    pairs = touching_pairs(labels)
    draws = rng.random(len(pairs))
    parent: dict[int, int] = {}

    def root(x: int) -> int:
        while parent.get(x, x) != x:
            x = parent[x]
        return x

    for (a, b), u in zip(pairs, draws, strict=True):
        if u < q:
            ra, rb = root(a), root(b)
            parent[max(ra, rb)] = min(ra, rb)
    if not parent:
        return labels
    lut = np.arange(int(labels.max()) + 1, dtype=np.uint16)
    for x in parent:
        lut[x] = root(x)
    return lut[labels]


def relabel(labels: np.ndarray) -> np.ndarray:
    """(H, W) label map -> uint16 map with ids 1..K in raster order of each mask's first
    pixel (the order a segmenter might list them in, independent of the input ids)."""
    flat = labels.ravel()
    ids, first = np.unique(flat, return_index=True)
    keep = ids > 0
    ids, first = ids[keep], first[keep]
    lut = np.zeros(int(flat.max()) + 1 if flat.size else 1, dtype=np.uint16)
    lut[ids[np.argsort(first)]] = np.arange(1, ids.size + 1, dtype=np.uint16)
    return lut[labels]


def detect(obs: Observation, cfg: PerceptionConfig) -> Detections:
    """Degraded, relabelled masks of ``obs``'s frame and the boxes ``fit_boxes`` fits to
    them (world frame = the observation's ``cam_to_world``). Reads only the frame and the
    camera, never ``obs.objects``."""
    if obs.frame is None:
        raise ValueError("fit policies need an observation with a rendered frame")
    rng = perception_rng(cfg, obs.scene_key, obs.decision)
    detections = relabel(degrade_masks(obs.frame.instances, cfg, rng))
    depth = sensed_depth(obs, cfg, rng)
    sample = _detection_sample(obs, detections, depth)
    records, info = fit_boxes(sample, cfg.fit)
    fitted = [r for r in records if _finite(r) and LOW_CONFIDENCE not in r.fit_flags]
    failed = {
        r.id: (r.fit_quality.reason if r.fit_quality else "no fit") or "no fit"
        for r in records
        if not _finite(r)
    }
    failed.update(
        {r.id: f"{LOW_CONFIDENCE} ({r.fit_quality.confidence:.2f})" for r in records
         if _finite(r) and LOW_CONFIDENCE in r.fit_flags}
    )  # fmt: skip
    return Detections(detections, depth, ObjectArrays.from_records(fitted), failed, info)


def sensed_depth(obs: Observation, cfg: PerceptionConfig, rng: np.random.Generator) -> np.ndarray:
    """(H, W) float32 metres, 0 = missing: the frame's depth as the fitter reads it; with
    ``depth_noise`` > 0 through ``SensorModel().scaled(depth_noise)`` (drawn from ``rng``
    after the masks' draws, so the masks of a level do not change with its depth noise)."""
    if cfg.depth_noise <= 0:
        return obs.frame.depth
    sensor = SensorModel().scaled(float(cfg.depth_noise))
    return degrade_depth(obs.frame.depth, obs.frame.rgb, obs.intrinsics, rng, sensor)


def _detection_sample(obs: Observation, detections: np.ndarray, depth: np.ndarray) -> Sample:
    """The frame as a ``Sample`` whose objects are the detections (boxfit's input records:
    id, mask box and pixel counts; category ``unknown``; box fields NaN) and whose depth
    is ``depth``."""
    ids = tuple(int(i) for i in range(1, int(detections.max()) + 1))
    records = initial_objects(InstanceMasks(detections, ids), depth, {})
    sample = to_sample(obs, None, f"fit-{obs.scene_key}-d{obs.decision:03d}")
    return dataclasses.replace(sample, scene_id=obs.scene_key, instances=detections,
                               depth=depth, objects=records)  # fmt: skip


@dataclass
class MaskQuality:
    """How a degraded instance map compares with the rendered one (``mask_quality``).

    iou: mean over the rendered masks of each one's best IoU with any degraded mask (a
    missed mask counts 0; 1.0 for identical maps; NaN with no rendered mask). spurious:
    degraded masks whose best IoU with every rendered mask is below ``SPURIOUS_IOU``.
    masks, detections: the rendered and the degraded masks counted.
    """

    iou: float
    spurious: int
    masks: int
    detections: int


SPURIOUS_IOU = 0.5
"""A degraded mask overlapping no rendered mask at IoU >= this is spurious (the usual
detection threshold)."""


def mask_quality(rendered: np.ndarray, degraded: np.ndarray) -> MaskQuality:
    """IoU of each rendered mask with its best-matching degraded mask, and the spurious
    detections. rendered, degraded: (H, W) integer label maps (0 background; ids need not
    correspond). IoU(a, b) = |a and b| / |a or b| in pixels."""
    r = np.asarray(rendered).astype(np.int64).ravel()
    d = np.asarray(degraded).astype(np.int64).ravel()
    r_ids, r_inv = np.unique(r, return_inverse=True)
    d_ids, d_inv = np.unique(d, return_inverse=True)
    inter = np.zeros((r_ids.size, d_ids.size), np.int64)  # pixels of (rendered i, degraded j)
    np.add.at(inter, (r_inv, d_inv), 1)
    r_area, d_area = inter.sum(axis=1), inter.sum(axis=0)
    rk, dk = r_ids > 0, d_ids > 0
    inter = inter[np.ix_(rk, dk)]
    union = r_area[rk][:, None] + d_area[dk][None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)  # (R, D)
    best_r = iou.max(axis=1) if iou.shape[1] else np.zeros(iou.shape[0])
    best_d = iou.max(axis=0) if iou.shape[0] else np.zeros(iou.shape[1])
    mean = float(best_r.mean()) if best_r.size else math.nan
    return MaskQuality(mean, int((best_d < SPURIOUS_IOU).sum()), int(rk.sum()), int(dk.sum()))


def _finite(record: ObjectRecord) -> bool:
    """A usable box: finite numbers and positive edges (a one-pixel-thick mask can fit a
    zero extent)."""
    values = (*record.center_world, *record.quat_world, *record.extent)
    return all(math.isfinite(v) for v in values) and min(record.extent) > 0.0


class FitPolicy:
    """``fit:ORDER``: boxes fitted to (degraded) masks, ordered by the named policy.

    See the module docstring for the three stages.
    """

    privileged = False
    uses_image = True

    def __init__(self, order: str, order_plan: OrderPlan, cfg: PerceptionConfig) -> None:
        """``order``: the ORDER of ``fit:ORDER``; ``order_plan``: that policy's ``plan``
        (the registry's ``fit`` factory builds it); ``cfg``: ``EvalConfig.perception``."""
        self._order_plan = order_plan
        self._cfg = cfg
        self.name = f"fit:{order}"
        self.last: Detections | None = None
        """The detections of the latest ``plan`` (for logs and tests)."""

    def plan(self, obs: Observation, rng: np.random.Generator) -> list[Target]:
        found = detect(obs, self._cfg)
        self.last = found
        if len(found.boxes.ids) == 0:
            return []
        frame = Frame(obs.frame.rgb, found.depth, found.instances)
        seen = dataclasses.replace(obs, frame=frame, objects=found.boxes)
        row = {int(i): k for k, i in enumerate(found.boxes.ids)}
        targets: list[Target] = []
        for det in self._order_plan(seen, rng):
            k = row.pop(int(det), None)
            if k is None:
                continue
            targets.append(
                Target(
                    np.array(found.boxes.centers[k]),
                    np.array(found.boxes.quats[k]),
                    np.array(found.boxes.extents[k]),
                    None,
                    f"det{int(det)}",
                    found.instances,
                    int(det),
                )  # fmt: skip
            )
        return targets


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
