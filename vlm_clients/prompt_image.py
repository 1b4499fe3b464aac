"""The prompt image: the RGB frame with every instance tinted, outlined and numbered.

Each id is drawn where its text box fits entirely inside its own mask (the point of
the eroded mask farthest from the mask's edge), so ids never collide and never leave
their object. When an object is too thin for the smallest font, its id goes to the
mask's deepest point (the maximum of the distance transform) and avoids the ids
already drawn. cv2 and numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vlm_clients.config import RenderConfig

FONT = cv2.FONT_HERSHEY_SIMPLEX
REFERENCE_HEIGHT = 1024
"""Image height at which ``RenderConfig.font_scale`` applies; scales linearly otherwise."""
TEXT_PAD_PX = 2
"""Margin kept around the id's glyphs, pixels (the dark stroke lives in it)."""
FONT_SHRINK = 0.8
"""Factor between successive font scales tried for small objects."""
BBOX_STRIDE = 4
"""Sub-sampling stride of the coarse pass that finds each object's bounding box."""
FALLBACK_CANDIDATES = 64
"""Deepest mask points tried for an id that fits nowhere, before accepting an overlap."""


@dataclass(frozen=True)
class IdPlacement:
    """Where one id is drawn, in pixels of the rendered (possibly downscaled) image.

    center: (u, v) of the text box centre. box: x0, y0, x1, y1, half-open.
    inside: the whole box lies inside the object's own mask.
    """

    id: int
    center: tuple[int, int]
    box: tuple[int, int, int, int]
    font_scale: float
    thickness: int
    inside: bool


def render_prompt_image(
    rgb: np.ndarray, instances: np.ndarray, ids: list[int], cfg: RenderConfig
) -> bytes:
    """Encoded prompt image (PNG or JPEG bytes per ``cfg.image_format``).

    rgb: (H, W, 3) uint8. instances: (H, W) uint16, 0 = background, k = object id k.
    ids: the object ids to draw (ids absent from ``instances`` are skipped).
    """
    image, _ = draw_prompt_image(rgb, instances, ids, cfg)
    return encode_image(image, cfg)


def draw_prompt_image(
    rgb: np.ndarray, instances: np.ndarray, ids: list[int], cfg: RenderConfig
) -> tuple[np.ndarray, list[IdPlacement]]:
    """Draw tint, outlines and ids; returns ((H', W', 3) uint8 RGB, placements)."""
    _check_inputs(rgb, instances)
    rgb, instances = downscale(rgb, instances, cfg.max_side)
    lut = palette(ids, cfg.palette_seed, int(instances.max(initial=0)))
    out = tint_and_outline(rgb, instances, lut, cfg)
    placements = place_ids(instances, ids, cfg)
    draw_ids(out, placements)
    return out, placements


def encode_image(image: np.ndarray, cfg: RenderConfig) -> bytes:
    """Encode an (H, W, 3) uint8 RGB image as PNG or JPEG bytes."""
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if cfg.image_format == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, cfg.png_compression])
    else:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
    if not ok:
        raise RuntimeError(f"cv2 could not encode the prompt image as {cfg.image_format}")
    return buf.tobytes()


def _check_inputs(rgb: np.ndarray, instances: np.ndarray) -> None:
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if instances.shape != rgb.shape[:2] or instances.dtype != np.uint16:
        raise ValueError(
            f"instances must be (H, W) uint16 matching rgb, got {instances.shape} {instances.dtype}"
        )


def downscale(
    rgb: np.ndarray, instances: np.ndarray, max_side: int
) -> tuple[np.ndarray, np.ndarray]:
    """Shrink so the longer side is <= max_side (0 = unchanged); masks use nearest neighbour."""
    h, w = instances.shape
    if max_side <= 0 or max(h, w) <= max_side:
        return rgb, instances
    s = max_side / max(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    small_rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    small_inst = cv2.resize(instances, size, interpolation=cv2.INTER_NEAREST)
    return small_rgb, small_inst


def palette(ids: list[int], seed: int, max_id: int) -> np.ndarray:
    """(max(max_id, ids) + 1, 3) uint8 RGB colour per id; row 0 and unlisted ids are black.

    Hues step by the golden ratio from a seed-dependent start, so neighbouring ids get
    distinct colours and a colour depends only on (id, seed).
    """
    size = max([max_id, *ids]) + 1
    lut = np.zeros((size, 3), dtype=np.uint8)
    if not ids:
        return lut
    idx = np.asarray(ids, dtype=np.int64)
    golden = (np.sqrt(5.0) - 1.0) / 2.0
    hue = np.mod(seed * 0.1 + idx * golden, 1.0)
    hsv = np.stack([hue * 180.0, np.full_like(hue, 220.0), np.full_like(hue, 255.0)], axis=1)
    rgb = cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0]
    lut[idx] = rgb
    return lut


def tint_and_outline(
    rgb: np.ndarray, instances: np.ndarray, lut: np.ndarray, cfg: RenderConfig
) -> np.ndarray:
    """(H, W, 3) uint8: listed instances blended with their colour, edges in full colour."""
    labels = compact_labels(instances, lut.shape[0])
    listed = np.where(lut.any(axis=1), 255, 0).astype(np.uint8)  # (n,)
    colour = lookup_colour(lut, labels)
    blended = cv2.addWeighted(rgb, 1.0 - cfg.tint_alpha, colour, cfg.tint_alpha, 0.0)
    out = rgb.copy()
    cv2.copyTo(blended, lookup_mask(listed, labels), out)
    if cfg.outline_px > 0:
        k = np.ones((cfg.outline_px + 1, cfg.outline_px + 1), np.uint8)
        hi = cv2.dilate(labels, k)
        edge = cv2.compare(hi, cv2.erode(labels, k), cv2.CMP_NE)
        edge = cv2.bitwise_and(edge, lookup_mask(listed, hi))
        cv2.copyTo(lookup_colour(lut, hi), edge, out)
    return out


def compact_labels(instances: np.ndarray, n: int) -> np.ndarray:
    """(H, W) uint8 copy of the labels when all n fit in a byte (cv2.LUT needs 8 bits)."""
    return instances.astype(np.uint8) if n <= 256 else instances


def lookup_colour(lut: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 = lut[labels] for (n, 3) uint8 ``lut`` and (H, W) integer ``labels``.

    uint8 labels go through cv2.LUT (~20x faster than numpy fancy indexing); wider
    labels take one packed 32-bit gather.
    """
    n = lut.shape[0]
    if labels.dtype == np.uint8:  # one single-channel LUT per colour channel, then merge
        table = np.zeros((256, 3), np.uint8)
        table[:n] = lut
        return cv2.merge([cv2.LUT(labels, np.ascontiguousarray(table[:, c])) for c in range(3)])
    packed = np.zeros((n, 4), np.uint8)
    packed[:, :3] = lut
    gathered = packed.view(np.uint32).reshape(n)[labels]  # (H, W) uint32
    return np.ascontiguousarray(gathered.view(np.uint8).reshape(*labels.shape, 4)[..., :3])


def lookup_mask(table: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(H, W) uint8 = table[labels] for an (n,) uint8 table (0 or 255)."""
    if labels.dtype == np.uint8:
        full = np.zeros(256, np.uint8)
        full[: table.shape[0]] = table
        return cv2.LUT(labels, full)
    return table[labels]


def _text_box(text: str, scale: float, thickness: int) -> tuple[int, int]:
    (tw, th), base = cv2.getTextSize(text, FONT, scale, thickness)
    return tw + 2 * TEXT_PAD_PX + thickness, th + base + 2 * TEXT_PAD_PX + thickness


def _bboxes(instances: np.ndarray, ids: list[int]) -> dict[int, tuple[int, int, int, int]]:
    """Bounding box (y0, y1, x0, x1, half-open) per id, from a strided pass + full fallback."""
    h, w = instances.shape
    coarse = instances[::BBOX_STRIDE, ::BBOX_STRIDE]
    ys, xs = np.nonzero(coarse)
    vals = coarse[ys, xs]
    order = np.argsort(vals, kind="stable")
    vals, ys, xs = vals[order], ys[order], xs[order]
    uniq, starts = np.unique(vals, return_index=True)
    out: dict[int, tuple[int, int, int, int]] = {}
    if len(uniq):
        y0 = np.minimum.reduceat(ys, starts) * BBOX_STRIDE - BBOX_STRIDE
        y1 = np.maximum.reduceat(ys, starts) * BBOX_STRIDE + 2 * BBOX_STRIDE
        x0 = np.minimum.reduceat(xs, starts) * BBOX_STRIDE - BBOX_STRIDE
        x1 = np.maximum.reduceat(xs, starts) * BBOX_STRIDE + 2 * BBOX_STRIDE
        for i, v in enumerate(uniq.tolist()):
            out[v] = (max(0, y0[i]), min(h, y1[i]), max(0, x0[i]), min(w, x1[i]))
    for obj_id in ids:
        if obj_id not in out:  # thinner than the stride: exact search
            yy, xx = np.nonzero(instances == obj_id)
            if len(yy):
                out[obj_id] = (int(yy.min()), int(yy.max()) + 1, int(xx.min()), int(xx.max()) + 1)
    return out


def place_ids(instances: np.ndarray, ids: list[int], cfg: RenderConfig) -> list[IdPlacement]:
    """Text placement for every id present in ``instances`` ((H, W) uint16).

    Ids that fit inside their mask come first (they cannot overlap: masks are
    disjoint); the others take the deepest free point of their mask.
    """
    h = instances.shape[0]
    rel = h / REFERENCE_HEIGHT
    thickness = max(1, round(2 * rel))
    boxes = _bboxes(instances, ids)
    fitted: list[IdPlacement] = []
    leftovers: list[tuple[int, np.ndarray, tuple[int, int]]] = []
    for obj_id in ids:
        if obj_id not in boxes:
            continue
        y0, y1, x0, x1 = boxes[obj_id]
        mask = (instances[y0:y1, x0:x1] == obj_id).astype(np.uint8)
        mask = cv2.copyMakeBorder(mask, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
        dist = cv2.distanceTransform(mask, cv2.DIST_L2, 3)
        placed = _fit_inside(obj_id, mask, dist, (x0 - 1, y0 - 1), cfg, rel, thickness)
        if placed is not None:
            fitted.append(placed)
        else:
            leftovers.append((obj_id, dist, (x0 - 1, y0 - 1)))
    placements = list(fitted)
    for obj_id, dist, origin in leftovers:
        placements.append(_fallback(obj_id, dist, origin, cfg, rel, thickness, placements))
    return placements


def _fit_inside(
    obj_id: int,
    mask: np.ndarray,
    dist: np.ndarray,
    origin: tuple[int, int],
    cfg: RenderConfig,
    rel: float,
    thickness: int,
) -> IdPlacement | None:
    """Largest font scale whose text box fits inside the mask, at the deepest such point."""
    text = str(obj_id)
    scale = cfg.font_scale * rel
    min_scale = cfg.min_font_scale * rel
    deepest = np.unravel_index(int(np.argmax(dist)), dist.shape)  # (row, col)
    while scale >= min_scale - 1e-9:
        bw, bh = _text_box(text, scale, thickness)
        if bw <= mask.shape[1] and bh <= mask.shape[0]:
            if _fits_at(mask, deepest, bw, bh):  # the usual case: no erosion needed
                center = (deepest[1] + origin[0], deepest[0] + origin[1])
                return _placement(obj_id, center, bw, bh, scale, thickness)
            kernel = np.ones((bh, bw), np.uint8)
            ok = cv2.erode(mask, kernel, anchor=(bw // 2, bh // 2), borderValue=0)
            if ok.any():
                score = np.where(ok > 0, dist, -1.0)
                r, c = np.unravel_index(int(np.argmax(score)), score.shape)
                return _placement(obj_id, (c + origin[0], r + origin[1]), bw, bh, scale, thickness)
        scale *= FONT_SHRINK
    return None


def _fits_at(mask: np.ndarray, rc: tuple[int, int], bw: int, bh: int) -> bool:
    """Whether a bw x bh box centred (as ``_placement`` centres it) at rc lies inside mask."""
    r0, c0 = rc[0] - bh // 2, rc[1] - bw // 2
    if r0 < 0 or c0 < 0 or r0 + bh > mask.shape[0] or c0 + bw > mask.shape[1]:
        return False
    return bool(mask[r0 : r0 + bh, c0 : c0 + bw].all())


def _fallback(
    obj_id: int,
    dist: np.ndarray,
    origin: tuple[int, int],
    cfg: RenderConfig,
    rel: float,
    thickness: int,
    placed: list[IdPlacement],
) -> IdPlacement:
    """Smallest font at the deepest mask point whose box overlaps no placed id, if any."""
    scale = cfg.min_font_scale * rel
    bw, bh = _text_box(str(obj_id), scale, thickness)
    flat = dist.ravel()
    k = min(FALLBACK_CANDIDATES, int(np.count_nonzero(flat)))
    best = np.argpartition(-flat, k - 1)[:k] if k > 0 else np.array([int(np.argmax(flat))])
    best = best[np.argsort(-flat[best], kind="stable")]
    first = None
    for idx in best.tolist():
        r, c = divmod(idx, dist.shape[1])
        cand = _placement(obj_id, (c + origin[0], r + origin[1]), bw, bh, scale, thickness, False)
        first = first or cand
        if not any(_overlap(cand.box, p.box) for p in placed):
            return cand
    return first


def _placement(
    obj_id: int,
    center: tuple[int, int],
    bw: int,
    bh: int,
    scale: float,
    thickness: int,
    inside: bool = True,
) -> IdPlacement:
    u, v = int(center[0]), int(center[1])
    x0, y0 = u - bw // 2, v - bh // 2
    return IdPlacement(obj_id, (u, v), (x0, y0, x0 + bw, y0 + bh), scale, thickness, inside)


def _overlap(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def draw_ids(image: np.ndarray, placements: list[IdPlacement]) -> None:
    """Draw each id in white with a dark stroke, in place on (H, W, 3) uint8 ``image``."""
    for p in placements:
        text = str(p.id)
        (tw, th), _ = cv2.getTextSize(text, FONT, p.font_scale, p.thickness)
        org = (p.center[0] - tw // 2, p.center[1] + th // 2)
        cv2.putText(image, text, org, FONT, p.font_scale, (0, 0, 0), p.thickness + 2, cv2.LINE_AA)
        cv2.putText(image, text, org, FONT, p.font_scale, (255, 255, 255), p.thickness, cv2.LINE_AA)
