"""Import real RGB-D frames (RGB, depth, intrinsics, optional pose, masks) as ``Sample``s.

Folder layout (``layout = "generic"``, the default)::

    DIR/
      intrinsics.json | .yaml     K for all frames (or one per frame folder, which wins)
      cam_to_world.json | pose.json | pose.tf     optional T_wc for all frames (or per frame)
      categories.json | .yaml     optional: {"<frame>": {"<id>": "box" | "bag"}, "*": {...}}
      <frame>/                    one folder per frame; frames are sorted by name
        rgb.png | rgb.jpg | color.png | color.jpg
        depth.png | depth.npy     16-bit PNG x depth_scale (default 1 mm), or float metres
        intrinsics.json, cam_to_world.json / pose.json / pose.tf   (optional overrides)
        masks.png | masks.npz | masks.json | masks/   (optional; else SAM or mask_format="none")

Intrinsics files hold ``fx, fy, cx, cy`` or a 3x3 ``K`` (also ``intrinsics``,
``camera_matrix``, ROS ``camera_info``, PhoXi ``.intr``), and optionally the
``width`` / ``height`` they were calibrated for. Pose files hold a 4x4 camera-to-world
matrix (bare, or under ``cam_to_world`` / ``camera_pose`` / ``T_wc`` / ``pose``), an
``ee_pose`` (4x4 or xyz + xyzw) if known, or are ``.tf`` files (autolab_core). A side
file may be a pickle (M2T2's ``meta_data.pkl``), read with a restricted unpickler.
Masks: see ``generators.real.masks`` for the formats.

Every file name above is a pattern in ``FrameConfig`` (``rgb_pattern`` ...): ``{frame}``
stands for the frame name, ``*`` is a glob, ``|`` separates alternatives tried in
order; a pattern without ``{frame}`` names one file shared by all frames. A ``layout``
is a named set of default patterns (``generators.real.layouts.LAYOUTS``): ``m2t2``,
``gqcnn_phoxi`` and ``uoc`` read the sample folders of those projects unchanged.

Frames and their names: every name that the rgb or depth pattern matches is a frame;
they are sorted by name (numbers compared as numbers) and frame i becomes scene
``real-<difficulty>-s<offset + i>`` with one sample at step 0, whose ``sample_id``
ends with the frame's name: ``real-easy-s0000003-t00-<frame>`` (characters other than
letters, digits, ``.``, ``_`` and ``-`` become ``_``). A frame that lacks its rgb,
depth, intrinsics or (when masks are expected) mask file is skipped with a warning
and counted (``ImportStats.skipped``); it keeps its index, so adding the missing file
later changes no other frame's id. Mask ids outside ``id_range`` are dropped with a
warning and counted (``ImportStats.ids_out_of_range``). A frame with fewer than
``min_objects`` instances, or a depth image smaller than ``min_image_px`` on a side,
is refused with a ``RealDataError``. Objects the frame's metadata (the pose file) names
as held by the robot (a ``held`` id list, or M2T2's ``object_label``) get the ``held``
fit flag (``readers.read_held``). The difficulty is the config's, or with
``difficulty = "auto"`` that of the frame's object count (``FrameConfig.difficulty_for``).

RGB of another resolution than the depth is resized to the depth image (the two must
be registered, with the same aspect ratio); K is scaled to the depth image when the
intrinsics file states another size. Masks may match either the depth or the original
RGB size (resized with nearest neighbour). Without a recorded pose, ``cam_to_world``
is all NaN (unknown) and ``ee_pose`` too: ``generators.real.boxfit`` builds the table
frame from the table plane and returns it.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from generators.real import masks as mask_io
from generators.real import readers
from generators.real.categories import Categories, load_categories, write_categories
from generators.real.config import RealConfig
from generators.real.errors import RealDataError
from generators.real.layouts import (
    LAYOUTS,
    FrameConfig,
    Layout,
    frame_names,
    natural_key,
    resolve_pattern,
)
from schemas.records import HELD, NO_BOX, ObjectRecord, Sample, sample_id_for, scene_id_for

__all__ = [
    "LAYOUTS", "Categories", "FrameConfig", "FrameFiles", "ImportStats", "Layout", "RealConfig",
    "discover_frames", "import_frames", "import_shard", "list_frames", "load_categories", "load_frame", "write_categories",
]  # fmt: skip

log = logging.getLogger("generators.real")

SOURCE = "real"
UNKNOWN_CATEGORY = "unknown"
ASPECT_TOLERANCE = 0.01
"""Largest relative difference of RGB and depth aspect ratios that is resized, not refused."""
MAX_LISTED_SKIPS = 20
"""``ImportStats.to_dict`` names at most this many skipped frames (all are counted)."""


@dataclass(frozen=True)
class FrameFiles:
    """The files of one frame (None where the pattern matched nothing)."""

    name: str
    rgb: Path | None
    depth: Path | None
    intrinsics: Path | None
    pose: Path | None
    ee_pose: Path | None
    masks: Path | None

    def missing(self, cfg: FrameConfig) -> tuple[str, ...]:
        """The required files that are absent: rgb, depth, intrinsics, masks (if expected)."""
        need = {"rgb": self.rgb, "depth": self.depth, "intrinsics": self.intrinsics}
        if cfg.needs_mask_file():
            need["masks"] = self.masks
        return tuple(name for name, path in need.items() if path is None)


@dataclass
class ImportStats:
    """What an import read, skipped and dropped; ``to_dict`` is what a manifest records."""

    frames: int = 0
    """Frames imported as samples."""
    skipped: list[str] = field(default_factory=list)
    """Frames skipped for a missing file, as ``"<frame>: no rgb, masks"``."""
    ids_out_of_range: int = 0
    """Mask ids dropped (summed over frames) because they lie outside ``id_range``."""
    frames_with_ids_out_of_range: int = 0

    def to_dict(self) -> dict:
        return {
            "frames": self.frames,
            "skipped_frames": len(self.skipped),
            "skipped": self.skipped[:MAX_LISTED_SKIPS],
            "ids_out_of_range": self.ids_out_of_range,
            "frames_with_ids_out_of_range": self.frames_with_ids_out_of_range,
        }


def list_frames(root: Path, cfg: FrameConfig) -> list[FrameFiles]:
    """Every frame under ``root``, complete or not, sorted by name (frame i -> scene offset + i)."""
    root = Path(root)
    if not root.is_dir():
        raise RealDataError("*", f"input folder {root} does not exist")
    names = frame_names(root, cfg.pattern("depth")) | frame_names(root, cfg.pattern("rgb"))
    if not names:
        raise RealDataError(
            "*",
            f"no frames in {root}: nothing matches the depth pattern {cfg.pattern('depth')!r} "
            f"(layout {cfg.layout!r}; see generators.real.frames for the folder layout)",
        )
    return [_frame_files(root, name, cfg) for name in sorted(names, key=natural_key)]


def discover_frames(root: Path, cfg: FrameConfig) -> list[FrameFiles]:
    """The complete frames under ``root`` (those with every required file), sorted by name."""
    frames = [f for f in list_frames(root, cfg) if not f.missing(cfg)]
    if not frames:
        raise RealDataError("*", f"no complete frames in {root}: {_skip_summary(root, cfg)}")
    return frames


def import_frames(
    root: Path, cfg: FrameConfig, stats: ImportStats | None = None
) -> Iterator[Sample]:
    """Yield one ``Sample`` per complete frame under ``root`` (one frame in memory at a time)."""
    frames = list_frames(root, cfg)
    yield from import_shard(root, cfg, 0, len(frames), stats, frames=frames)


def import_shard(
    root: Path,
    cfg: FrameConfig,
    start: int,
    count: int,
    stats: ImportStats | None = None,
    frames: list[FrameFiles] | None = None,
) -> Iterator[Sample]:
    """Samples of the frames ``start .. start + count - 1`` of ``list_frames`` (skips included).

    Only those frames are read. Frames with a missing file are skipped (warned about and
    added to ``stats.skipped``); ``stats`` also counts the imported frames and the mask
    ids dropped for lying outside ``id_range``.
    """
    root = Path(root)
    stats = ImportStats() if stats is None else stats
    frames = list_frames(root, cfg) if frames is None else frames
    if not any(not f.missing(cfg) for f in frames):
        raise RealDataError("*", f"no complete frames in {root}: {_skip_summary(root, cfg)}")
    categories = load_categories(root, cfg)
    for index in range(start, min(start + count, len(frames))):
        files = frames[index]
        missing = files.missing(cfg)
        if missing:
            log.warning("skipping frame %r: no %s file", files.name, ", ".join(missing))
            stats.skipped.append(f"{files.name}: no {', '.join(missing)}")
            continue
        scene_index = cfg.scene_index_offset + index
        yield load_frame(files, scene_index, cfg, categories.for_frame(files.name), stats)
        stats.frames += 1


def load_frame(
    files: FrameFiles,
    scene_index: int,
    cfg: FrameConfig,
    categories: dict[int, str],
    stats: ImportStats | None = None,
) -> Sample:
    """Read, check and assemble one frame; ``categories`` maps instance id -> category."""
    frame = files.name
    if files.depth is None or files.intrinsics is None:
        raise RealDataError(
            frame,
            f"no {'depth' if files.depth is None else 'intrinsics'}: nothing matches "
            f"{cfg.pattern('depth' if files.depth is None else 'intrinsics')!r}; provide a "
            "depth image and a JSON / YAML file with fx, fy, cx, cy (or a 3x3 K)",
        )
    depth = readers.read_depth(files.depth, frame, cfg.resolved_depth_scale(), cfg.npy_depth_scale)
    height, width = depth.shape
    _check_size(frame, width, height, cfg.min_image_px)
    k = scale_intrinsics(readers.read_intrinsics(files.intrinsics, frame), (width, height), frame)
    rgb_full = _read_rgb_or_fail(files, frame)
    rgb = resize_rgb(rgb_full, (width, height), frame)
    instances = _read_instances(files, cfg, rgb_full, (width, height))
    _count_dropped(frame, instances, cfg, stats)
    if len(instances.ids) < cfg.min_objects:
        raise RealDataError(
            frame,
            f"{len(instances.ids)} object(s), fewer than min_objects = {cfg.min_objects}: check "
            f"the masks (id range {cfg.resolved_id_range()}) or set min_objects = 0 to import "
            "frames without objects",
        )
    cam_to_world = np.full((4, 4), np.nan)
    if files.pose is not None:
        cam_to_world = readers.read_pose(files.pose, frame)
    difficulty = cfg.difficulty_for(len(instances.ids))
    objects = initial_objects(instances, depth, categories)
    held = readers.read_held(files.pose, frame) if files.pose is not None else ()
    if held:
        objects = [replace(o, fit_flags=(HELD,)) if o.id in held else o for o in objects]
    return Sample(
        sample_id=frame_sample_id(difficulty, scene_index, frame),
        scene_id=scene_id_for(SOURCE, difficulty, scene_index),
        step=0,
        source=SOURCE,
        difficulty=difficulty,
        split=cfg.split,
        seed=scene_index,
        rgb=rgb,
        depth=depth,
        instances=instances.labels,
        intrinsics=k,
        cam_to_world=cam_to_world,
        ee_pose=_ee_pose(files, frame),
        objects=objects,
    )


def frame_sample_id(difficulty: str, scene_index: int, frame: str) -> str:
    """``real-<difficulty>-s<index>-t00-<frame>``: the sample id that keeps the frame's name."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", frame)
    return f"{sample_id_for(SOURCE, difficulty, scene_index, 0)}-{safe}"


def _check_size(frame: str, width: int, height: int, min_px: int) -> None:
    if width < min_px or height < min_px:
        raise RealDataError(
            frame, f"depth is {width}x{height}, smaller than min_image_px = {min_px} on a side"
        )


def _count_dropped(
    frame: str, instances: mask_io.InstanceMasks, cfg: FrameConfig, stats: ImportStats | None
) -> None:
    if not instances.dropped_ids:
        return
    lo, hi = cfg.resolved_id_range()
    shown = ", ".join(str(i) for i in instances.dropped_ids[:10])
    log.warning(
        "frame %r: %d mask id(s) outside id_range [%d, %d] dropped (%s)",
        frame, len(instances.dropped_ids), lo, hi, shown,
    )  # fmt: skip
    if stats is not None:
        stats.ids_out_of_range += len(instances.dropped_ids)
        stats.frames_with_ids_out_of_range += 1


def _skip_summary(root: Path, cfg: FrameConfig) -> str:
    incomplete = [f for f in list_frames(root, cfg) if f.missing(cfg)]
    first = incomplete[0]
    return (
        f"{len(incomplete)} frame(s) lack a required file, e.g. {first.name!r} has no "
        f"{', '.join(first.missing(cfg))} (patterns: rgb {cfg.pattern('rgb')!r}, depth "
        f"{cfg.pattern('depth')!r}, intrinsics {cfg.pattern('intrinsics')!r}, masks "
        f"{cfg.pattern('masks')!r})" + (_MASK_HINT if "masks" in first.missing(cfg) else "")
    )


_MASK_HINT = (
    "; masks: give a label image, a folder of binary PNGs, SAM JSON (coco_rle) or an .npz "
    "stack, or set sam_checkpoint (needs segment_anything), or mask_format='none' with "
    "min_objects = 0 to import without objects"
)


def initial_objects(
    instances: mask_io.InstanceMasks, depth: np.ndarray, categories: dict[int, str]
) -> list[ObjectRecord]:
    """One record per listed instance: id, category, bbox_2d, visible_px, visibility; box fields NaN.

    visibility = mask pixels with depth / mask pixels (0 for an empty mask); truncated =
    the mask touches the image border (the object may continue outside the frame).
    """
    out = []
    for obj_id in instances.ids:
        mask = instances.labels == obj_id
        count = int(mask.sum())
        bbox = mask_bbox(mask)
        with_depth = int((mask & (depth > 0)).sum())
        out.append(
            ObjectRecord(
                id=int(obj_id),
                category=categories.get(int(obj_id), UNKNOWN_CATEGORY),
                **NO_BOX,
                bbox_2d=bbox,
                visible_px=count,
                visibility=with_depth / count if count else 0.0,
                truncated=_touches_border(bbox, instances.labels.shape) if count else False,
            )
        )
    return out


def _touches_border(bbox: tuple[float, float, float, float], shape: tuple[int, ...]) -> bool:
    x0, y0, x1, y1 = bbox
    return x0 <= 0 or y0 <= 0 or x1 >= shape[1] or y1 >= shape[0]


def mask_bbox(mask: np.ndarray) -> tuple[float, float, float, float]:
    """(H, W) bool -> x0, y0, x1, y1 in pixels, half-open; zeros for an empty mask."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return (0.0, 0.0, 0.0, 0.0)
    return (float(cols[0]), float(rows[0]), float(cols[-1] + 1), float(rows[-1] + 1))


def scale_intrinsics(intr: readers.Intrinsics, size: tuple[int, int], frame: str) -> np.ndarray:
    """K (3, 3) for an image of ``size`` (width, height), from intrinsics calibrated at ``intr.size``.

    Pixel centres are at integer coordinates, so a principal point scales as
    ``(c + 0.5) * s - 0.5``. Intrinsics without a stated size are taken as the depth's.
    """
    k = intr.k.copy()
    if intr.size is None or tuple(intr.size) == tuple(size):
        return k
    sx, sy = size[0] / intr.size[0], size[1] / intr.size[1]
    if abs(sx / sy - 1.0) > ASPECT_TOLERANCE:
        raise RealDataError(
            frame, f"intrinsics are for {intr.size[0]}x{intr.size[1]}, depth is {size[0]}x{size[1]}"
        )
    k[0, :] = [k[0, 0] * sx, k[0, 1] * sx, (k[0, 2] + 0.5) * sx - 0.5]
    k[1, :] = [0.0, k[1, 1] * sy, (k[1, 2] + 0.5) * sy - 0.5]
    return k


def resize_rgb(rgb: np.ndarray, size: tuple[int, int], frame: str) -> np.ndarray:
    """(H', W', 3) uint8 -> (H, W, 3) uint8 at ``size`` (width, height): area filter down, linear up."""
    h, w = rgb.shape[:2]
    if (w, h) == tuple(size):
        return rgb
    if abs((w / h) / (size[0] / size[1]) - 1.0) > ASPECT_TOLERANCE:
        raise RealDataError(
            frame,
            f"rgb is {w}x{h} and depth {size[0]}x{size[1]}: different aspect ratios cannot be registered",
        )
    interp = cv2.INTER_AREA if w > size[0] else cv2.INTER_LINEAR
    return cv2.resize(rgb, tuple(size), interpolation=interp)


def _read_rgb_or_fail(files: FrameFiles, frame: str) -> np.ndarray:
    if files.rgb is None:
        raise RealDataError(frame, "no rgb image found (see the layout's rgb pattern)")
    return readers.read_rgb(files.rgb, frame)


def _read_instances(
    files: FrameFiles, cfg: FrameConfig, rgb_full: np.ndarray, size: tuple[int, int]
) -> mask_io.InstanceMasks:
    fmt = cfg.resolved_mask_format()
    frame = files.name
    width, height = size
    if fmt == "none":
        return mask_io.InstanceMasks(labels=np.zeros((height, width), np.uint16), ids=())
    if fmt == "sam" or (files.masks is None and cfg.sam_checkpoint is not None):
        found = _run_sam(rgb_full, cfg, frame)
    elif files.masks is None:
        raise RealDataError(
            frame,
            f"no masks: nothing matches {cfg.pattern('masks')!r}. Provide a label image, a folder of "
            "binary PNGs, SAM JSON (coco_rle) or an .npz stack; or set sam_checkpoint (needs the "
            "segment_anything package); or mask_format='none' to import without objects",
        )
    else:
        found = mask_io.read_masks(
            files.masks,
            fmt,
            frame,
            cfg.resolved_id_range(),
            cfg.min_mask_px,
            cfg.layout_spec.background_ids,
        )
    return _fit_mask_size(found, size, rgb_full.shape[:2], frame)


def _run_sam(rgb: np.ndarray, cfg: FrameConfig, frame: str) -> mask_io.InstanceMasks:
    if cfg.sam_checkpoint is None:
        raise RealDataError(
            frame, "mask_format 'sam' needs sam_checkpoint (a local file; never downloaded)"
        )
    return mask_io.run_sam(
        rgb,
        Path(cfg.sam_checkpoint),
        cfg.sam_model_type,
        cfg.min_mask_px,
        cfg.sam_max_area_fraction,
        frame,
    )


def _fit_mask_size(
    found: mask_io.InstanceMasks, size: tuple[int, int], rgb_shape: tuple[int, int], frame: str
) -> mask_io.InstanceMasks:
    width, height = size
    shape = found.labels.shape
    if shape == (height, width):
        return found
    if shape == tuple(rgb_shape):
        labels = cv2.resize(found.labels, (width, height), interpolation=cv2.INTER_NEAREST)
        return replace(found, labels=labels)
    raise RealDataError(
        frame,
        f"masks are {shape[1]}x{shape[0]} but depth is {width}x{height} (and rgb {rgb_shape[1]}x{rgb_shape[0]})",
    )


def _ee_pose(files: FrameFiles, frame: str) -> np.ndarray:
    if files.ee_pose is not None and files.ee_pose.suffix.lower() in (
        ".json",
        ".yaml",
        ".yml",
        ".pkl",
    ):
        ee = readers.read_ee_pose(files.ee_pose, frame)
        if ee is not None:
            return ee
    return np.full(7, np.nan)


def _frame_files(root: Path, name: str, cfg: FrameConfig) -> FrameFiles:
    return FrameFiles(
        name=name,
        rgb=resolve_pattern(root, cfg.pattern("rgb"), name),
        depth=resolve_pattern(root, cfg.pattern("depth"), name),
        intrinsics=resolve_pattern(root, cfg.pattern("intrinsics"), name),
        pose=resolve_pattern(root, cfg.pattern("pose"), name),
        ee_pose=resolve_pattern(root, cfg.pattern("ee_pose"), name),
        masks=resolve_pattern(root, cfg.pattern("masks"), name),
    )
