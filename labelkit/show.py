"""``labelkit show``: one sample as a PNG with outlines, 2D boxes, ids and (if any) the order.

With ``boxes`` (the CLI's default wherever a sample has 3D boxes: simulated samples,
and real ones once annotated) every object's 3D box is projected into the image as a
wireframe (``box_wireframes``: world corners -> camera through ``cam_to_world``, then
``K``), labelled with its id and height in cm (``held`` for an object in the gripper).
``beside`` puts that box view next to the mask view instead of over it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from labelkit.draw import object_colour
from priors.rotations import box_corners
from schemas.codec import encode_png
from schemas.records import ObjectRecord, Sample

BOX_EDGES = tuple((i, i ^ bit) for i in range(8) for bit in (1, 2, 4) if i < i ^ bit)
"""The 12 edges of a box whose corner i has signs (bit 2, bit 1, bit 0) on (x, y, z)."""
MIN_DEPTH_M = 1e-3
"""A box with a corner closer to the camera plane than this is not drawn."""


def annotate_sample(sample: Sample) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the sample with mask outlines, 2D boxes and object ids."""
    img = sample.rgb.copy()
    scale = max(0.35, img.shape[1] / 1408 * 0.8)
    thick = max(1, round(img.shape[1] / 700))
    for obj in sample.objects:
        colour = object_colour(obj.id)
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


def box_corners_world(obj: ObjectRecord) -> np.ndarray:
    """(8, 3) float64 world corners of the object's box, metres, in the order of
    ``priors.rotations.CORNER_SIGNS``."""
    return box_corners(obj.center_world, obj.quat_world, obj.extent)[0]


def box_wireframes(sample: Sample) -> dict[int, np.ndarray]:
    """Object id -> (8, 2) float64 pixel (u, v) of its box corners, for every object with
    a finite box entirely in front of the camera (``sample.cam_to_world``, ``intrinsics``)."""
    t_wc = np.asarray(sample.cam_to_world, dtype=np.float64)
    k = np.asarray(sample.intrinsics, dtype=np.float64)
    if not (np.isfinite(t_wc).all() and np.isfinite(k).all()):
        return {}
    out = {}
    for obj in sample.objects:
        box = (obj.center_world, obj.quat_world, obj.extent)
        if not all(np.all(np.isfinite(v)) for v in box):
            continue
        cam = (box_corners_world(obj) - t_wc[:3, 3]) @ t_wc[:3, :3]  # (8, 3) camera frame
        if (cam[:, 2] < MIN_DEPTH_M).any():
            continue
        pix = cam @ k.T
        out[obj.id] = pix[:, :2] / pix[:, 2:3]
    return out


def has_boxes(sample: Sample) -> bool:
    """True when at least one object has a 3D box that can be drawn."""
    return bool(box_wireframes(sample))


def draw_boxes(img: np.ndarray, sample: Sample) -> np.ndarray:
    """A copy of ``img`` (H, W, 3) uint8 with each object's box wireframe, id and height."""
    out = img.copy()
    thick = max(1, round(img.shape[1] / 700))
    scale = max(0.45, img.shape[1] / 1408 * 0.6)
    by_id = {o.id: o for o in sample.objects}
    placed: list[tuple[int, int, int, int]] = []  # text boxes drawn so far (x0, y0, x1, y1)
    for obj_id, pix in box_wireframes(sample).items():
        colour = object_colour(obj_id)
        pts = np.rint(pix).astype(np.int64)
        for a, b in BOX_EDGES:
            cv2.line(
                out,
                tuple(int(x) for x in pts[a]),
                tuple(int(x) for x in pts[b]),
                colour,
                thick,
                cv2.LINE_AA,
            )
        obj = by_id[obj_id]
        text = f"id {obj_id} {obj.extent[2] * 100:.1f}cm" + (" held" if obj.held else "")
        top = pix[1::2]  # corners with +z: the top face
        org = _free_spot(
            placed, text, (int(top[:, 0].min()), int(top[:, 1].min()) - 3), scale, thick
        )
        cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2)
        cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick)
    return out


def _free_spot(
    placed: list[tuple[int, int, int, int]],
    text: str,
    org: tuple[int, int],
    scale: float,
    thick: int,
) -> tuple[int, int]:
    """``org`` (text baseline, pixels), moved down a line at a time until the text's box
    overlaps none of ``placed`` (at most 8 lines); the box is then added to ``placed``."""
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick + 2)
    x, y = org
    for _ in range(8):
        box = (x, y - h, x + w, y + base)
        if not any(
            a < box[2] and box[0] < c and b < box[3] and box[1] < d for a, b, c, d in placed
        ):
            break
        y += h + base + 2
    placed.append((x, y - h, x + w, y + base))
    return x, y


def render_view(sample: Sample, boxes: bool = False, beside: bool = False) -> np.ndarray:
    """(H, W, 3) uint8, or (H, 2 W, 3) with ``beside``: the mask view, with the 3D boxes
    drawn over it (``boxes``) or on the plain image to its right (``beside``)."""
    view = annotate_sample(sample)
    if not boxes:
        return view
    if beside:
        return np.concatenate([view, draw_boxes(sample.rgb, sample)], axis=1)
    return draw_boxes(view, sample)


def render_sample_png(sample: Sample, boxes: bool = False, beside: bool = False) -> bytes:
    return encode_png(render_view(sample, boxes, beside), level=3)


MIN_SHOW_WIDTH = 640
"""``labelkit show`` draws a narrower sample enlarged by a whole factor to at least this
width (pixels), so its numbers stay readable (a 352 px sample is drawn at 704)."""


def enlarged(sample: Sample, factor: int) -> Sample:
    """The sample with images, intrinsics and 2D boxes scaled by the whole ``factor``
    (RGB bilinear, depth and instances nearest; pixel centres kept: u' = f u + (f - 1) / 2)."""
    from dataclasses import replace

    if factor == 1:
        return sample
    h, w = sample.instances.shape
    size = (w * factor, h * factor)
    k = np.asarray(sample.intrinsics, dtype=np.float64).copy()
    k[:2] *= factor
    k[:2, 2] += (factor - 1) / 2.0
    objects = [
        replace(o, bbox_2d=tuple(float(v) * factor for v in o.bbox_2d)) for o in sample.objects
    ]
    return replace(
        sample,
        rgb=cv2.resize(sample.rgb, size, interpolation=cv2.INTER_LINEAR),
        depth=cv2.resize(sample.depth, size, interpolation=cv2.INTER_NEAREST),
        instances=cv2.resize(sample.instances, size, interpolation=cv2.INTER_NEAREST),
        intrinsics=k,
        objects=objects,
    )


def show_png(sample: Sample, boxes: bool, beside: bool) -> bytes:
    """``labelkit show``'s PNG: the view (``render_view``) of the sample, enlarged to at
    least ``MIN_SHOW_WIDTH``, under a header with the sample id and a legend per panel
    saying what its numbers are (pick ranks on the mask view, object ids on the boxes)."""
    factor = max(1, -(-MIN_SHOW_WIDTH // sample.instances.shape[1]))
    big = enlarged(sample, factor)
    view = render_view(big, boxes, beside)
    w = big.instances.shape[1]
    if sample.order:
        left = "numbers: pick rank (1 = first), arrows to the next pick"
    else:
        left = "numbers: object id"
    boxed = "boxes: 'id N' = object id, box height in cm"
    legends = [left, boxed] if boxes and beside else [left + ("; " + boxed if boxes else "")]
    return encode_png(_with_header(view, sample.sample_id, legends, w), level=3)


def _with_header(view: np.ndarray, title: str, legends: list[str], panel_w: int) -> np.ndarray:
    """``view`` (H, W, 3) under a white strip: ``title``, then one legend per panel of
    ``panel_w`` pixels (each cut to fit its panel)."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    scale = 0.5
    (_, line_h), base = cv2.getTextSize("Ag", font, scale, 1)
    step = line_h + base + 6
    strip = np.full((2 * step + 6, view.shape[1], 3), 255, np.uint8)
    cv2.putText(strip, title, (6, step - base), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    for i, text in enumerate(legends):
        while len(text) > 4 and cv2.getTextSize(text, font, scale, 1)[0][0] > panel_w - 12:
            text = text[:-2].rstrip()  # cut to fit its panel
        org = (i * panel_w + 6, 2 * step - base)
        cv2.putText(strip, text, org, font, scale, (60, 60, 60), 1, cv2.LINE_AA)
    return np.concatenate([strip, view], axis=0)


def with_annotations(folder: Path):
    """(sample folder, patch) for ``labelkit show``: an annotate folder is shown through
    the scenes it read, each sample given its annotated objects, camera pose and robot
    start (``patch(sample) -> sample``); any other folder as it is (patch None)."""
    from labelkit.manifest import manifest_input, read_manifest

    manifest = read_manifest(folder) if (folder / "manifest.json").is_file() else None
    if manifest is None or manifest.get("stage") != "annotate":
        return folder, None
    scenes = manifest_input(folder, "scenes")

    def patch(sample: Sample) -> Sample:
        from dataclasses import replace

        import pyarrow.dataset as pads

        table = pads.dataset(str(folder / "data"), format="parquet").to_table(
            filter=pads.field("sample_id") == sample.sample_id
        )
        if table.num_rows == 0:
            return sample
        row = table.to_pylist()[0]
        return replace(
            sample,
            objects=[ObjectRecord.from_dict(o) for o in row["objects"]],
            cam_to_world=np.asarray(row["cam_to_world"], dtype=np.float64).reshape(4, 4),
            ee_pose=np.asarray(row["ee_pose"], dtype=np.float64),
        )

    return scenes, patch
