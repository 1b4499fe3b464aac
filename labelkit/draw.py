"""Draw a pick order on an image (the dataset card's example figure, ``labelkit show``).

Each object in the order gets its mask tinted by rank (green = first pick, through
yellow, to red = last), its rank number written at its most interior visible pixel,
and an arrow from each pick to the next. Objects with no visible pixel are anchored at
the centre of their ``bbox`` when one is given, else left unnumbered.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from scipy import ndimage

from schemas.records import Sample

TINT_OPACITY = 0.35
"""Weight of the rank colour over the image inside each ranked mask."""

REFERENCE_HEIGHT = 1024
"""Image height (pixels) at which ``FONT_SCALE`` and ``LINE_WIDTH`` apply; they scale."""

FONT_SCALE = 0.7
MIN_FONT_SCALE = 0.55
"""Smallest cv2 font scale used, so rank numbers stay legible on small images."""
LINE_WIDTH = 2
TEXT_COLOUR = (255, 255, 255)


def object_colour(k: int) -> tuple[int, int, int]:
    """A stable, well-separated RGB colour for object id ``k`` (golden-ratio hues)."""
    hue = int((k * 0.618033988749895 % 1.0) * 179)
    hsv = np.array([[[hue, 200, 255]]], dtype=np.uint8)
    return tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])


def rank_colours(count: int) -> np.ndarray:
    """(count, 3) uint8 RGB colours from green (rank 1) via yellow to red (last)."""
    t = np.linspace(0.0, 1.0, max(count, 1))[:count]  # (count,) 0 = first pick
    red = np.clip(2.0 * t, 0.0, 1.0)
    green = np.clip(2.0 * (1.0 - t), 0.0, 1.0)
    return (np.stack([red, green, np.zeros_like(t)], axis=1) * 220 + 20).astype(np.uint8)


def interior_points(instances: np.ndarray, ids: Sequence[int]) -> np.ndarray:
    """(len(ids), 2) float64 pixel (u, v) of each id's pixel farthest from its mask edge.

    instances: (H, W) uint16 mask ids, 0 = background. Rows are nan for ids not visible.
    """
    labels = instances.astype(np.int64)
    interior = np.ones(labels.shape, dtype=bool)  # pixel whose 4-neighbours share its id
    interior[1:, :] &= labels[1:, :] == labels[:-1, :]
    interior[:-1, :] &= labels[:-1, :] == labels[1:, :]
    interior[:, 1:] &= labels[:, 1:] == labels[:, :-1]
    interior[:, :-1] &= labels[:, :-1] == labels[:, 1:]
    dist = cv2.distanceTransform(interior.astype(np.uint8), cv2.DIST_L2, 3)  # (H, W) px
    out = np.full((len(ids), 2), np.nan)
    present = np.isin(np.asarray(ids, dtype=np.int64), np.unique(labels))
    if present.any():
        wanted = [int(x) for x, ok in zip(ids, present, strict=True) if ok]
        rows_cols = ndimage.maximum_position(dist, labels=labels, index=wanted)
        out[present] = np.array([(c, r) for r, c in rows_cols], dtype=np.float64)
    return out


def _anchors(
    instances: np.ndarray,
    object_ids: Sequence[int],
    order: Sequence[int],
    bbox: np.ndarray | None,
) -> np.ndarray:
    """(len(order), 2) float64 (u, v) anchor per ranked object; nan where unknown."""
    points = interior_points(instances, order)
    if bbox is None:
        return points
    boxes = np.asarray(bbox, dtype=np.float64).reshape(len(object_ids), 4)
    row_of = {int(x): i for i, x in enumerate(object_ids)}
    for k, oid in enumerate(order):
        box = boxes[row_of[int(oid)]] if int(oid) in row_of else None
        if np.isnan(points[k, 0]) and box is not None and box[2] > box[0] and box[3] > box[1]:
            points[k] = ((box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0)
    return points


def _tint(
    image: np.ndarray, instances: np.ndarray, order: Sequence[int], colours: np.ndarray
) -> None:
    """Blend each ranked object's mask with its rank colour, in place."""
    lut = np.zeros((int(max(instances.max(), max(order, default=0))) + 1, 3), dtype=np.float64)
    ranked = np.zeros(lut.shape[0], dtype=bool)
    lut[np.asarray(order, dtype=np.int64)] = colours
    ranked[np.asarray(order, dtype=np.int64)] = True
    mask = ranked[instances]  # (H, W) bool
    blended = (1.0 - TINT_OPACITY) * image[mask] + TINT_OPACITY * lut[instances[mask]]
    image[mask] = np.clip(np.rint(blended), 0, 255).astype(np.uint8)


def draw_order(
    rgb: np.ndarray,
    instances: np.ndarray,
    object_ids: Sequence[int],
    order: Sequence[int],
    bbox: np.ndarray | None = None,
) -> np.ndarray:
    """A copy of ``rgb`` with the pick order drawn on it.

    rgb: (H, W, 3) uint8. instances: (H, W) uint16, 0 background, k = object id k.
    object_ids: the N ids of the sample's objects. order: ids, first pick first (a
    subset of object_ids). bbox: optional (N, 4) float pixels x0 y0 x1 y1 aligned with
    object_ids, the anchor of an object with no visible pixel. Returns (H, W, 3) uint8.
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[:2] != instances.shape:
        raise ValueError(
            f"rgb (H, W, 3) and instances (H, W) disagree: {rgb.shape}, {instances.shape}"
        )
    image = np.ascontiguousarray(rgb, dtype=np.uint8).copy()
    order = [int(x) for x in order]
    if not order:
        return image
    colours = rank_colours(len(order))
    _tint(image, instances, order, colours)
    points = _anchors(instances, object_ids, order, bbox)
    scale = image.shape[0] / REFERENCE_HEIGHT
    width = max(1, round(LINE_WIDTH * scale))
    _draw_arrows(image, points, colours, width)
    _draw_ranks(image, points, max(FONT_SCALE * scale, MIN_FONT_SCALE), width)
    return image


def _draw_arrows(image: np.ndarray, points: np.ndarray, colours: np.ndarray, width: int) -> None:
    """Arrow from each anchored pick to the next anchored one, coloured by the start."""
    known = [k for k in range(len(points)) if not np.isnan(points[k, 0])]
    for a, b in zip(known[:-1], known[1:], strict=True):
        start = tuple(int(round(x)) for x in points[a])
        end = tuple(int(round(x)) for x in points[b])
        colour = tuple(int(c) for c in colours[a])
        cv2.arrowedLine(image, start, end, colour, width, cv2.LINE_AA, tipLength=0.08)


def _draw_ranks(image: np.ndarray, points: np.ndarray, font_scale: float, width: int) -> None:
    """Rank number (1 = first pick) centred on each anchor, white on a dark outline."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    for k, point in enumerate(points):
        if np.isnan(point[0]):
            continue
        text = str(k + 1)
        (tw, th), _ = cv2.getTextSize(text, font, font_scale, width)
        org = (int(round(point[0] - tw / 2)), int(round(point[1] + th / 2)))
        cv2.putText(image, text, org, font, font_scale, (0, 0, 0), width + 2, cv2.LINE_AA)
        cv2.putText(image, text, org, font, font_scale, TEXT_COLOUR, width, cv2.LINE_AA)


def encode_png(rgb: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3) uint8 RGB image."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def render_order_png(sample: Sample) -> bytes:
    """PNG of ``sample.rgb`` with ``sample.order`` drawn (the card's example figure)."""
    ids = [o.id for o in sample.objects]
    boxes = np.array([o.bbox_2d for o in sample.objects], dtype=np.float64).reshape(len(ids), 4)
    return encode_png(draw_order(sample.rgb, sample.instances, ids, sample.order, boxes))


PREVIEW_WIDTH = 512
"""Width (pixels) of the card's depth / instances preview: both views side by side."""


def colourise_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB of ``depth`` (H, W) float metres: near bright, far dark (the
    1st to 99th percentile of the valid depths, turbo colour map); invalid pixels black."""
    valid = np.isfinite(depth) & (depth > 0)
    out = np.zeros((*depth.shape, 3), np.uint8)
    if not valid.any():
        return out
    near, far = np.percentile(depth[valid], [1, 99])
    t = np.clip((far - depth) / max(far - near, 1e-6), 0.0, 1.0)  # 1 = near
    grey = np.where(valid, np.rint(t * 255), 0).astype(np.uint8)
    out[:] = cv2.cvtColor(cv2.applyColorMap(grey, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    out[~valid] = 0
    return out


def colourise_instances(instances: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB of ``instances`` (H, W) uint16 ids: one colour per id (the
    colour ``labelkit show`` gives it), background black."""
    ids = np.unique(instances)
    lut = np.zeros((int(ids.max()) + 1, 3), np.uint8)
    for k in ids[ids > 0]:
        lut[int(k)] = object_colour(int(k))
    return lut[instances]


def render_preview_png(sample: Sample) -> bytes:
    """PNG of the sample's depth and instances colourised side by side, ``PREVIEW_WIDTH``
    wide (the card's preview of its 16-bit images, which viewers show almost black)."""
    both = np.concatenate(
        [colourise_depth(sample.depth), colourise_instances(sample.instances)], axis=1
    )
    h, w = both.shape[:2]
    size = (PREVIEW_WIDTH, max(1, round(h * PREVIEW_WIDTH / w)))
    return encode_png(cv2.resize(both, size, interpolation=cv2.INTER_NEAREST))
