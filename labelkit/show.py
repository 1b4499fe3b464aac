"""``labelkit show``: one sample as a PNG with outlines, 2D boxes, ids and (if any) the order."""

from __future__ import annotations

import cv2
import numpy as np

from schemas.codec import encode_png
from schemas.records import Sample


def _colour(k: int) -> tuple[int, int, int]:
    """A stable, well-separated RGB colour for object id ``k`` (golden-ratio hues)."""
    hue = int((k * 0.618033988749895 % 1.0) * 179)
    hsv = np.array([[[hue, 200, 255]]], dtype=np.uint8)
    return tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])


def annotate_sample(sample: Sample) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the sample with mask outlines, 2D boxes and object ids."""
    img = sample.rgb.copy()
    scale = max(0.35, img.shape[1] / 1408 * 0.8)
    thick = max(1, round(img.shape[1] / 700))
    for obj in sample.objects:
        colour = _colour(obj.id)
        mask = (sample.instances == obj.id).astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, colour, thick)
        if obj.visible_px > 0 and not sample.order:  # with an order, ranks say enough
            x0, y0, x1, y1 = (int(round(v)) for v in obj.bbox_2d)
            cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), colour, 1)
    if sample.order:
        from labelkit.draw import draw_order

        img = draw_order(img, sample.instances, [o.id for o in sample.objects], sample.order)
    else:
        for obj in sample.objects:
            if obj.visible_px == 0:
                continue
            ys, xs = np.nonzero(sample.instances == obj.id)
            org = (int(xs.mean()), int(ys.mean()))
            cv2.putText(
                img, str(obj.id), org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2
            )
            cv2.putText(
                img, str(obj.id), org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thick
            )
    return img


def render_sample_png(sample: Sample) -> bytes:
    return encode_png(annotate_sample(sample), level=3)
