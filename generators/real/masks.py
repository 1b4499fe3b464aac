"""Instance masks in the formats SAM users have, and SAM itself when it is installed.

Every reader returns ``InstanceMasks``: one (H, W) uint16 label image (0 = background,
k = instance k) and the ids of all instances the source listed, including those
whose mask is empty (they are kept so that the annotator can report them).

Formats (``mask_format``):

- ``label``: a label image (8- or 16-bit PNG, or ``.npy``); values inside
  ``[id_min, id_max]`` are instances, everything else background. Values outside the
  range that are not the layout's known background labels (M2T2: 0 ground, 2 table,
  3 robot) are listed in ``InstanceMasks.dropped_ids`` so the importer can warn and
  count them. Ids of the other formats outside the range are dropped the same way.
- ``folder``: a directory of binary PNGs, one instance each (nonzero = inside). The id
  is the last integer in the file name (``mask_012.png`` -> 12), else the 1-based
  position in sorted order.
- ``sam_json``: the JSON written by SAM's automatic mask generator
  (``output_mode="coco_rle"``): a list of annotations, or a dict with an
  ``annotations`` list (SA-1B), each with ``segmentation = {size: [h, w], counts}``;
  counts are COCO run-length encoded (compressed string or list of ints). Ids are
  1-based positions in the file.
- ``npz``: an ``.npz`` with a (K, H, W) stack under ``masks`` (else the first array),
  and optionally ``ids`` (K,).
- ``foreground``: a binary mask (nonzero = objects); connected components become
  instances. A crude fallback for sources without instance masks.

Overlapping masks (stacks, folders, SAM) are painted largest first, so a small mask
lying on a larger one keeps its pixels, as SAM's part / whole masks expect.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from generators.real.errors import RealDataError

MASK_FORMATS = ("auto", "label", "folder", "sam_json", "npz", "foreground", "sam", "none")
MAX_INSTANCE_ID = 65535
"""Instance ids must fit the uint16 instance PNG."""


@dataclass
class InstanceMasks:
    """labels: (H, W) uint16, 0 = background, k = instance k. ids: every listed instance id."""

    labels: np.ndarray
    ids: tuple[int, ...]
    dropped_ids: tuple[int, ...] = ()
    """Ids found in the source but outside ``id_range`` (not instances; reported and counted)."""


def rle_decode(rle: dict) -> np.ndarray:
    """COCO RLE ``{"size": [h, w], "counts": str | list[int]}`` -> (h, w) bool mask.

    Counts alternate runs of 0 and 1, starting with 0, over the pixels in column-major
    (Fortran) order, as pycocotools writes them.
    """
    h, w = (int(x) for x in rle["size"])
    counts = rle["counts"]
    runs = _counts_from_string(counts) if isinstance(counts, (str, bytes)) else list(counts)
    runs_arr = np.asarray(runs, dtype=np.int64)
    if (runs_arr < 0).any() or runs_arr.sum() != h * w:
        raise ValueError(f"RLE counts sum to {int(runs_arr.sum())}, expected {h}x{w} = {h * w}")
    values = np.arange(runs_arr.size) % 2 == 1
    flat = np.repeat(values, runs_arr)
    return flat.reshape((h, w), order="F")


def rle_encode(mask: np.ndarray) -> dict:
    """(h, w) bool mask -> COCO RLE with a compressed-string ``counts`` (the inverse of ``rle_decode``)."""
    mask = np.asarray(mask, dtype=bool)
    flat = mask.reshape(-1, order="F").astype(np.int8)
    change = np.flatnonzero(np.diff(flat)) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    if flat.size and flat[0] == 1:
        runs = [0, *runs]
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "counts": _counts_to_string(runs)}


def _counts_from_string(text: str | bytes) -> list[int]:
    """Decode pycocotools' compressed counts: 5-bit groups + 48, sign bit 0x10, delta to counts[i-2]."""
    data = text.encode("ascii") if isinstance(text, str) else text
    counts: list[int] = []
    pos = 0
    while pos < len(data):
        value, shift, more = 0, 0, True
        while more:
            if pos >= len(data):
                raise ValueError("truncated RLE string")
            c = data[pos] - 48
            value |= (c & 0x1F) << (5 * shift)
            more = bool(c & 0x20)
            pos += 1
            shift += 1
            if not more and c & 0x10:
                value |= -1 << (5 * shift)
        if len(counts) > 2:
            value += counts[-2]
        counts.append(value)
    return counts


def _counts_to_string(counts: list[int]) -> str:
    out = []
    for i, count in enumerate(counts):
        value = count - counts[i - 2] if i > 2 else count
        more = True
        while more:
            c = value & 0x1F
            value >>= 5
            more = value != -1 if c & 0x10 else value != 0
            if more:
                c |= 0x20
            out.append(chr(c + 48))
    return "".join(out)


def masks_from_stack(stack: np.ndarray, ids: list[int] | None = None) -> InstanceMasks:
    """(K, H, W) bool stack -> InstanceMasks, largest painted first; ids default to 1..K."""
    stack = np.asarray(stack).astype(bool)
    if stack.ndim != 3:
        raise ValueError(f"mask stack must be (K, H, W), got shape {stack.shape}")
    ids = list(range(1, stack.shape[0] + 1)) if ids is None else [int(i) for i in ids]
    if len(ids) != stack.shape[0] or len(set(ids)) != len(ids):
        raise ValueError("mask ids must be unique, one per mask")
    if any(not 0 < i <= MAX_INSTANCE_ID for i in ids):
        raise ValueError(f"mask ids must be in 1..{MAX_INSTANCE_ID}")
    labels = np.zeros(stack.shape[1:], dtype=np.uint16)
    for k in np.argsort(-stack.reshape(stack.shape[0], -1).sum(axis=1), kind="stable"):
        labels[stack[k]] = ids[k]
    return InstanceMasks(labels=labels, ids=tuple(ids))


def read_masks(
    path: Path,
    fmt: str,
    frame: str,
    id_range: tuple[int, int],
    min_area_px: int = 1,
    background_ids: tuple[int, ...] = (0,),
) -> InstanceMasks:
    """Read one frame's masks from ``path`` in format ``fmt`` (``auto`` picks by suffix / folder).

    ``min_area_px`` drops smaller connected components of a ``foreground`` mask. Ids
    outside ``id_range`` become background; those not in ``background_ids`` are listed
    in ``dropped_ids``.
    """
    if fmt == "auto":
        fmt = _guess_format(path)
    readers = {
        "label": _read_label,
        "folder": _read_folder,
        "sam_json": _read_sam_json,
        "npz": _read_npz,
        "foreground": lambda p, f: _read_foreground(p, f, min_area_px),
    }
    if fmt not in readers:
        raise RealDataError(frame, f"mask format {fmt!r} cannot be read from a file")
    try:
        found = readers[fmt](path, frame)
    except (ValueError, KeyError, TypeError) as exc:
        if isinstance(exc, RealDataError):
            raise
        raise RealDataError(frame, f"cannot read masks {path.name} as {fmt}: {exc}") from exc
    return restrict_ids(found, id_range, background_ids)


def restrict_ids(
    found: InstanceMasks, id_range: tuple[int, int], background_ids: tuple[int, ...] = (0,)
) -> InstanceMasks:
    """Keep the ids inside ``id_range`` (inclusive); the others become background pixels."""
    lo, hi = id_range
    outside = [i for i in found.ids if not lo <= i <= hi]
    if not outside:
        return found
    labels = np.where(np.isin(found.labels, outside), 0, found.labels).astype(np.uint16)
    dropped = tuple(i for i in outside if i not in background_ids)
    return InstanceMasks(
        labels=labels,
        ids=tuple(i for i in found.ids if lo <= i <= hi),
        dropped_ids=tuple(sorted({*found.dropped_ids, *dropped})),
    )


def _guess_format(path: Path) -> str:
    if path.is_dir():
        return "folder"
    suffix = path.suffix.lower()
    guesses = {".json": "sam_json", ".npz": "npz", ".png": "label", ".npy": "label"}
    if suffix not in guesses:
        raise RealDataError("?", f"cannot tell the mask format of {path}; set mask_format")
    return guesses[suffix]


def _read_label(path: Path, frame: str) -> InstanceMasks:
    if path.suffix.lower() == ".npy":
        raw = np.load(path, allow_pickle=False)
    else:
        raw = _read_gray(path, frame, "label image")
    if raw.ndim != 2 or not np.issubdtype(raw.dtype, np.integer):
        raise RealDataError(
            frame, f"label image {path.name} must be (H, W) integers, got {raw.dtype} {raw.shape}"
        )
    if raw.min() < 0 or raw.max() > MAX_INSTANCE_ID:
        raise RealDataError(
            frame, f"label image {path.name} has values outside 0..{MAX_INSTANCE_ID}"
        )
    labels = raw.astype(np.uint16)
    ids = tuple(int(i) for i in np.unique(labels) if i != 0)
    return InstanceMasks(labels=labels, ids=ids)


def _read_folder(path: Path, frame: str) -> InstanceMasks:
    files = sorted(p for p in path.iterdir() if p.suffix.lower() == ".png")
    if not files:
        raise RealDataError(frame, f"mask folder {path} has no PNG files")
    ids = []
    for position, file in enumerate(files, start=1):
        numbers = re.findall(r"\d+", file.stem)
        ids.append(int(numbers[-1]) if numbers else position)
    if len(set(ids)) != len(ids):
        ids = list(range(1, len(files) + 1))
    masks = [_read_gray(f, frame, "mask") > 0 for f in files]
    if len({m.shape for m in masks}) != 1:
        raise RealDataError(frame, f"masks in {path} have different sizes")
    return masks_from_stack(np.stack(masks), ids)


def _read_sam_json(path: Path, frame: str) -> InstanceMasks:
    data = json.loads(path.read_text(encoding="utf-8"))
    anns = data.get("annotations") if isinstance(data, dict) else data
    if not isinstance(anns, list) or not anns:
        raise RealDataError(frame, f"SAM JSON {path.name} has no annotations")
    masks = [rle_decode(ann["segmentation"]) for ann in anns]
    if len({m.shape for m in masks}) != 1:
        raise RealDataError(frame, f"SAM JSON {path.name} has masks of different sizes")
    return masks_from_stack(np.stack(masks))


def _read_npz(path: Path, frame: str) -> InstanceMasks:
    with np.load(path, allow_pickle=False) as data:
        key = "masks" if "masks" in data.files else data.files[0]
        stack = data[key]
        ids = data["ids"].tolist() if "ids" in data.files else None
    if stack.ndim == 2:
        stack = stack[None]
    return masks_from_stack(stack, ids)


def _read_foreground(path: Path, frame: str, min_area_px: int) -> InstanceMasks:
    fg = _read_gray(path, frame, "foreground mask") > 0
    count, comps, stats, _ = cv2.connectedComponentsWithStats(fg.astype(np.uint8), connectivity=8)
    big = [i for i in range(1, count) if stats[i, cv2.CC_STAT_AREA] >= min_area_px]
    if len(big) > MAX_INSTANCE_ID:
        raise RealDataError(frame, "foreground mask has too many components")
    lut = np.zeros(count, np.uint16)
    lut[big] = np.arange(1, len(big) + 1)
    return InstanceMasks(labels=lut[comps], ids=tuple(range(1, len(big) + 1)))


def _read_gray(path: Path, frame: str, what: str) -> np.ndarray:
    if not path.is_file():
        raise RealDataError(frame, f"{what} file {path} does not exist")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise RealDataError(
            frame, f"cannot decode {what} file {path.name} (corrupt or not an image)"
        )
    if img.ndim == 3:
        img = img[:, :, 0] if img.shape[2] in (1,) else img.max(axis=2)
    return img


def run_sam(
    rgb: np.ndarray,
    checkpoint: Path,
    model_type: str,
    min_area_px: int,
    max_area_fraction: float,
    frame: str,
) -> InstanceMasks:
    """Run SAM's automatic mask generator on (H, W, 3) uint8 RGB; never downloads weights.

    Masks smaller than ``min_area_px`` or larger than ``max_area_fraction`` of the
    image (the table, the background) are dropped.
    """
    generator = _sam_generator(checkpoint, model_type, frame)
    records = generator.generate(rgb)
    limit = max_area_fraction * rgb.shape[0] * rgb.shape[1]
    keep = [
        np.asarray(r["segmentation"], dtype=bool)
        for r in records
        if min_area_px <= int(np.asarray(r["segmentation"]).sum()) <= limit
    ]
    if not keep:
        return InstanceMasks(labels=np.zeros(rgb.shape[:2], np.uint16), ids=())
    return masks_from_stack(np.stack(keep))


def _sam_generator(checkpoint: Path, model_type: str, frame: str):
    if not checkpoint.is_file():
        raise RealDataError(
            frame,
            f"SAM checkpoint {checkpoint} does not exist; download it yourself (labelkit never "
            "downloads weights) or give masks instead (mask_format label / folder / sam_json / npz)",
        )
    try:
        from segment_anything import SamAutomaticMaskGenerator, sam_model_registry
    except ImportError as exc:
        raise RealDataError(
            frame,
            "mask_format 'sam' needs the segment_anything package (pip install segment-anything); "
            "or give precomputed masks (label image, folder of PNGs, SAM JSON or .npz)",
        ) from exc
    if model_type not in sam_model_registry:
        raise RealDataError(frame, f"unknown SAM model type {model_type!r}")
    model = sam_model_registry[model_type](checkpoint=str(checkpoint))
    return SamAutomaticMaskGenerator(model)
