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
``ee_pose`` (4x4 or xyz + xyzw) if known, or are ``.tf`` files (autolab_core).
Masks: see ``generators.real.masks`` for the formats.

Every file name above is a pattern in ``RealConfig`` (``rgb_pattern`` ...): ``{frame}``
stands for the frame name, ``*`` is a glob, ``|`` separates alternatives tried in
order; a pattern without ``{frame}`` names one file shared by all frames. A ``layout``
is a named set of default patterns (``LAYOUTS``): ``m2t2``, ``gqcnn_phoxi`` and ``uoc``
read the sample folders of those projects unchanged.

Frames are sorted by name (numbers compared as numbers); frame i becomes scene
``real-<difficulty>-s<offset + i>`` with one sample at step 0.

RGB of another resolution than the depth is resized to the depth image (the two must
be registered, with the same aspect ratio); K is scaled to the depth image when the
intrinsics file states another size. Masks may match either the depth or the original
RGB size (resized with nearest neighbour). Without a recorded pose, ``cam_to_world``
is all NaN (unknown) and ``ee_pose`` too: ``generators.real.boxfit`` builds the table
frame from the table plane and returns it.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from generators.real import masks as mask_io
from generators.real import readers
from generators.real.errors import RealDataError
from generators.real.inpaint import INPAINT_METHODS
from schemas.records import (
    DIFFICULTIES,
    REAL_CATEGORIES,
    SPLITS,
    ObjectRecord,
    Sample,
    sample_id_for,
    scene_id_for,
)

SOURCE = "real"
UNKNOWN_CATEGORY = "unknown"
ASPECT_TOLERANCE = 0.01
"""Largest relative difference of RGB and depth aspect ratios that is resized, not refused."""


@dataclass(frozen=True)
class Layout:
    """Default file patterns of one folder layout (see the module docstring for the syntax)."""

    rgb: str
    depth: str
    intrinsics: str
    pose: str = ""
    ee_pose: str = ""
    masks: str = ""
    categories: str = ""
    depth_scale: float = 1e-3
    mask_format: str = "auto"
    id_range: tuple[int, int] = (1, mask_io.MAX_INSTANCE_ID)


_GENERIC_POSE = "{frame}/cam_to_world.json|{frame}/pose.json|{frame}/pose.tf|cam_to_world.json|pose.json|pose.tf"

LAYOUTS: dict[str, Layout] = {
    "generic": Layout(
        rgb="{frame}/rgb.png|{frame}/rgb.jpg|{frame}/rgb.jpeg|{frame}/color.png|{frame}/color.jpg",
        depth="{frame}/depth.png|{frame}/depth.npy",
        intrinsics="{frame}/intrinsics.json|{frame}/intrinsics.yaml|intrinsics.json|intrinsics.yaml",
        pose=_GENERIC_POSE,
        ee_pose="{frame}/cam_to_world.json|{frame}/pose.json|cam_to_world.json|pose.json",
        masks="{frame}/masks.png|{frame}/masks.npz|{frame}/masks.json|{frame}/masks",
        categories="categories.json|categories.yaml",
    ),
    # NVlabs/M2T2 sample_data/real_world: <frame>/{rgb,depth,seg}.png + meta.json; seg.png
    # labels 0 ground, 2 table, 3 robot, 100 + k object k, 255 the target object.
    "m2t2": Layout(
        rgb="{frame}/rgb.png",
        depth="{frame}/depth.png",
        intrinsics="{frame}/meta.json",
        pose="{frame}/meta.json",
        ee_pose="{frame}/meta.json",
        masks="{frame}/seg.png",
        categories="categories.json",
        mask_format="label",
        id_range=(101, 255),
    ),
    # BerkeleyAutomation/gqcnn data/examples/clutter/phoxi: color_i.png (2x the depth's
    # size), depth_i.npy metres, segmask_i.png foreground only, shared phoxi.intr / .tf.
    "gqcnn_phoxi": Layout(
        rgb="color_{frame}.png",
        depth="depth_{frame}.npy",
        intrinsics="phoxi.intr",
        pose="phoxi_to_world.tf",
        masks="segmask_{frame}.png",
        mask_format="foreground",
    ),
    # NVlabs/UnseenObjectClustering data/demo: NNNNNN-color.png, NNNNNN-depth.png (mm),
    # camera_params.json; no pose, no masks.
    "uoc": Layout(
        rgb="{frame}-color.png",
        depth="{frame}-depth.png",
        intrinsics="camera_params.json",
        mask_format="none",
    ),
}


@dataclass
class RealConfig:
    """Configuration of the real-data path: import (this module) and annotate (inpaint, boxfit).

    Patterns and ``depth_scale`` / ``mask_format`` / ids left at None come from ``layout``.
    Lengths in metres, angles in degrees, image distances in pixels.
    """

    # --- import ---
    layout: str = "generic"
    rgb_pattern: str | None = None
    depth_pattern: str | None = None
    intrinsics_pattern: str | None = None
    pose_pattern: str | None = None
    ee_pose_pattern: str | None = None
    masks_pattern: str | None = None
    categories_path: str | None = None
    depth_scale: float | None = None
    """Metres per unit of a 16-bit depth PNG (1e-3 for millimetres)."""
    mask_format: str | None = None
    id_min: int | None = None
    id_max: int | None = None
    """Label-image values in [id_min, id_max] are instances."""
    sam_checkpoint: str | None = None
    sam_model_type: str = "vit_h"
    min_mask_px: int = 100
    """SAM masks and foreground components smaller than this (pixels) are dropped."""
    sam_max_area_fraction: float = 0.2
    difficulty: str = "easy"
    split: str = "test"
    scene_index_offset: int = 0
    # --- annotate: depth inpainting ---
    inpaint_method: str = "colorization"
    inpaint_band_px: int = 8
    """Colorization: holes within this distance of valid depth are solved at full resolution."""
    inpaint_max_unknowns: int = 40_000
    """Colorization: the coarse level is downsampled until it has at most this many holes."""
    # --- annotate: table plane ---
    min_depth_m: float = 0.1
    max_depth_m: float = 3.0
    table_distance_m: float = 0.008
    table_ransac_iters: int = 1000
    table_max_planes: int = 4
    table_max_tilt_deg: float = 15.0
    """With a recorded pose: the table normal must be within this angle of world up."""
    table_max_points: int = 60_000
    # --- annotate: per-object box fit ---
    erosion_px: int = 2
    depth_gate_m: float = 0.15
    min_height_m: float = 0.006
    """Points lower than this above the table are table pixels bleeding into the mask."""
    voxel_m: float = 0.003
    outlier_neighbors: int = 20
    outlier_std_ratio: float = 2.0
    face_distance_m: float = 0.004
    face_ransac_iters: int = 300
    face_max_tilt_deg: float = 20.0
    face_max_planes: int = 3
    min_points: int = 30
    world_frame: str = "auto"
    """``auto``: the recorded pose, else the table frame; ``table``: always the table frame."""
    seed: int = 0
    """Seed of the RANSAC generators (table plane, top faces): the same seed, the same fit."""

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {sorted(LAYOUTS)}, got {self.layout!r}")
        if self.mask_format is not None and self.mask_format not in mask_io.MASK_FORMATS:
            raise ValueError(
                f"mask_format must be one of {mask_io.MASK_FORMATS}, got {self.mask_format!r}"
            )
        if self.inpaint_method not in INPAINT_METHODS:
            raise ValueError(
                f"inpaint_method must be one of {INPAINT_METHODS}, got {self.inpaint_method!r}"
            )
        if self.difficulty not in DIFFICULTIES:
            raise ValueError(f"difficulty must be one of {DIFFICULTIES}, got {self.difficulty!r}")
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        if self.world_frame not in ("auto", "table"):
            raise ValueError(f"world_frame must be 'auto' or 'table', got {self.world_frame!r}")
        self._check_positive()
        self._check_ranges()

    def _check_positive(self) -> None:
        names = (
            "inpaint_band_px", "inpaint_max_unknowns", "table_distance_m", "table_ransac_iters",
            "table_max_planes", "table_max_points", "voxel_m", "outlier_neighbors",
            "outlier_std_ratio", "face_distance_m", "face_ransac_iters", "face_max_planes",
            "min_points", "min_mask_px", "depth_gate_m", "min_depth_m",
        )  # fmt: skip
        for name in names:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.depth_scale is not None and not self.depth_scale > 0:
            raise ValueError(f"depth_scale must be > 0, got {self.depth_scale!r}")
        if self.erosion_px < 0 or self.min_height_m < 0 or self.scene_index_offset < 0:
            raise ValueError("erosion_px, min_height_m and scene_index_offset must be >= 0")

    def _check_ranges(self) -> None:
        if not self.max_depth_m > self.min_depth_m:
            raise ValueError(f"max_depth_m must be > min_depth_m ({self.min_depth_m})")
        if not 0 < self.sam_max_area_fraction <= 1:
            raise ValueError(
                f"sam_max_area_fraction must be in (0, 1], got {self.sam_max_area_fraction}"
            )
        for name in ("table_max_tilt_deg", "face_max_tilt_deg"):
            if not 0 < getattr(self, name) < 90:
                raise ValueError(f"{name} must be in (0, 90) degrees, got {getattr(self, name)}")
        lo, hi = self.resolved_id_range()
        if not 0 < lo <= hi <= mask_io.MAX_INSTANCE_ID:
            raise ValueError(
                f"id_min / id_max must satisfy 0 < id_min <= id_max <= 65535, got {lo}, {hi}"
            )

    @property
    def layout_spec(self) -> Layout:
        return LAYOUTS[self.layout]

    def pattern(self, name: str) -> str:
        """The effective pattern for ``rgb``, ``depth``, ``intrinsics``, ``pose``, ``ee_pose``, ``masks``."""
        value = getattr(self, f"{name}_pattern")
        return getattr(self.layout_spec, name) if value is None else value

    def resolved_depth_scale(self) -> float:
        return self.layout_spec.depth_scale if self.depth_scale is None else self.depth_scale

    def resolved_mask_format(self) -> str:
        return self.layout_spec.mask_format if self.mask_format is None else self.mask_format

    def resolved_id_range(self) -> tuple[int, int]:
        lo, hi = self.layout_spec.id_range
        return (
            lo if self.id_min is None else self.id_min,
            hi if self.id_max is None else self.id_max,
        )


@dataclass(frozen=True)
class FrameFiles:
    """The files of one frame (None where the pattern matched nothing)."""

    name: str
    rgb: Path | None
    depth: Path
    intrinsics: Path | None
    pose: Path | None
    ee_pose: Path | None
    masks: Path | None


def discover_frames(root: Path, cfg: RealConfig) -> list[FrameFiles]:
    """All frames under ``root``: one per file matching the depth pattern, sorted by name."""
    root = Path(root)
    if not root.is_dir():
        raise RealDataError("*", f"input folder {root} does not exist")
    names = _frame_names(root, cfg.pattern("depth"))
    if not names:
        raise RealDataError(
            "*",
            f"no frames in {root}: nothing matches the depth pattern {cfg.pattern('depth')!r} "
            f"(layout {cfg.layout!r}; see generators.real.frames for the folder layout)",
        )
    return [_frame_files(root, name, cfg) for name in names]


def list_frames(root: Path, cfg: RealConfig) -> list[FrameFiles]:
    """The frames under ``root`` (same as ``discover_frames``; the name the CLI uses)."""
    return discover_frames(root, cfg)


def import_frames(root: Path, cfg: RealConfig) -> Iterator[Sample]:
    """Yield one ``Sample`` per frame under ``root`` (lazily: one frame in memory at a time)."""
    root = Path(root)
    frames = discover_frames(root, cfg)
    categories = load_categories(root, cfg)
    for index, files in enumerate(frames):
        yield load_frame(
            files, cfg.scene_index_offset + index, cfg, categories.for_frame(files.name)
        )


def load_frame(
    files: FrameFiles, scene_index: int, cfg: RealConfig, categories: dict[int, str]
) -> Sample:
    """Read, check and assemble one frame; ``categories`` maps instance id -> category."""
    frame = files.name
    depth = readers.read_depth(files.depth, frame, cfg.resolved_depth_scale())
    height, width = depth.shape
    if files.intrinsics is None:
        raise RealDataError(
            frame,
            f"no intrinsics: nothing matches {cfg.pattern('intrinsics')!r}; provide a JSON / YAML "
            "file with fx, fy, cx, cy (or a 3x3 K)",
        )
    k = scale_intrinsics(readers.read_intrinsics(files.intrinsics, frame), (width, height), frame)
    rgb_full = _read_rgb_or_fail(files, frame)
    rgb = resize_rgb(rgb_full, (width, height), frame)
    instances = _read_instances(files, cfg, rgb_full, (width, height))
    cam_to_world = np.full((4, 4), np.nan)
    if files.pose is not None:
        cam_to_world = readers.read_pose(files.pose, frame)
    ee_pose = _ee_pose(files, frame)
    objects = initial_objects(instances, depth, categories)
    return Sample(
        sample_id=sample_id_for(SOURCE, cfg.difficulty, scene_index, 0),
        scene_id=scene_id_for(SOURCE, cfg.difficulty, scene_index),
        step=0,
        source=SOURCE,
        difficulty=cfg.difficulty,
        split=cfg.split,
        seed=scene_index,
        rgb=rgb,
        depth=depth,
        instances=instances.labels,
        intrinsics=k,
        cam_to_world=cam_to_world,
        ee_pose=ee_pose,
        objects=objects,
    )


def initial_objects(
    instances: mask_io.InstanceMasks, depth: np.ndarray, categories: dict[int, str]
) -> list[ObjectRecord]:
    """One record per listed instance: id, category, bbox_2d, visible_px, visibility; box fields NaN.

    visibility = mask pixels with depth / mask pixels (0 for an empty mask).
    """
    nan3 = (math.nan,) * 3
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
                center_world=nan3,
                quat_world=(math.nan,) * 4,
                euler_world=nan3,
                extent=nan3,
                center_cam=nan3,
                bbox_2d=bbox,
                visible_px=count,
                visibility=with_depth / count if count else 0.0,
            )
        )
    return out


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


@dataclass(frozen=True)
class Categories:
    """Instance categories per frame; ``shared`` (the file's ``"*"`` entry) applies to every frame."""

    shared: dict[int, str] = field(default_factory=dict)
    frames: dict[str, dict[int, str]] = field(default_factory=dict)

    def for_frame(self, name: str) -> dict[int, str]:
        """{instance id: category} for frame ``name`` (its own entries override the shared ones)."""
        return {**self.shared, **self.frames.get(name, {})}


def load_categories(root: Path, cfg: RealConfig) -> Categories:
    """Read the optional categories file: ``{"<frame>" | "*": {"<id>": "box" | "bag" | "unknown"}}``.

    Unlisted instances are ``unknown``; any other category is an error.
    """
    path = _categories_file(root, cfg)
    if path is None:
        return Categories()
    data = readers.read_mapping(path, "*", "categories")
    shared = _category_table(data.get("*", {}), path)
    frames = {
        str(name): _category_table(table, path) for name, table in data.items() if name != "*"
    }
    return Categories(shared=shared, frames=frames)


def _category_table(table: object, path: Path) -> dict[int, str]:
    if not isinstance(table, dict):
        raise RealDataError(
            "*", f"categories file {path.name}: each entry must map ids to categories"
        )
    out = {}
    for key, value in table.items():
        if value not in REAL_CATEGORIES:
            raise RealDataError(
                "*", f"categories file {path.name}: {value!r} is not one of {REAL_CATEGORIES}"
            )
        out[int(key)] = str(value)
    return out


def _categories_file(root: Path, cfg: RealConfig) -> Path | None:
    if cfg.categories_path is not None:
        path = Path(cfg.categories_path)
        path = path if path.is_absolute() else root / path
        if not path.is_file():
            raise RealDataError("*", f"categories file {path} does not exist")
        return path
    return _resolve(root, cfg.layout_spec.categories, "")


def _read_rgb_or_fail(files: FrameFiles, frame: str) -> np.ndarray:
    if files.rgb is None:
        raise RealDataError(frame, "no rgb image found (see the layout's rgb pattern)")
    return readers.read_rgb(files.rgb, frame)


def _read_instances(
    files: FrameFiles, cfg: RealConfig, rgb_full: np.ndarray, size: tuple[int, int]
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
            files.masks, fmt, frame, cfg.resolved_id_range(), cfg.min_mask_px
        )
    return _fit_mask_size(found, size, rgb_full.shape[:2], frame)


def _run_sam(rgb: np.ndarray, cfg: RealConfig, frame: str) -> mask_io.InstanceMasks:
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
    if files.ee_pose is not None and files.ee_pose.suffix.lower() in (".json", ".yaml", ".yml"):
        ee = readers.read_ee_pose(files.ee_pose, frame)
        if ee is not None:
            return ee
    return np.full(7, np.nan)


def _frame_files(root: Path, name: str, cfg: RealConfig) -> FrameFiles:
    return FrameFiles(
        name=name,
        rgb=_resolve(root, cfg.pattern("rgb"), name),
        depth=_resolve(root, cfg.pattern("depth"), name),
        intrinsics=_resolve(root, cfg.pattern("intrinsics"), name),
        pose=_resolve(root, cfg.pattern("pose"), name),
        ee_pose=_resolve(root, cfg.pattern("ee_pose"), name),
        masks=_resolve(root, cfg.pattern("masks"), name),
    )


def _resolve(root: Path, pattern: str, name: str) -> Path | None:
    """The first existing path among the pattern's alternatives for frame ``name``."""
    for alternative in filter(None, pattern.split("|")):
        candidate = alternative.replace("{frame}", name)
        matches = (
            sorted(root.glob(candidate))
            if any(c in candidate for c in "*?[")
            else [root / candidate]
        )
        for match in matches:
            if match.exists():
                return match
    return None


def _frame_names(root: Path, pattern: str) -> list[str]:
    names: set[str] = set()
    for alternative in filter(None, pattern.split("|")):
        if "{frame}" not in alternative:
            continue
        regex = re.compile(
            "^"
            + re.escape(alternative)
            .replace(r"\{frame\}", "(?P<frame>[^/]+?)")
            .replace(r"\*", "[^/]*")
            + "$"
        )
        for path in root.glob(alternative.replace("{frame}", "*")):
            match = regex.match(path.relative_to(root).as_posix())
            if match:
                names.add(match.group("frame"))
    return sorted(names, key=_natural_key)


def _natural_key(name: str) -> list:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def write_categories(path: Path, table: dict[str, dict[int, str]]) -> None:
    """Write a categories file (``{"<frame>" | "*": {"<id>": category}}``) as JSON."""
    data = {frame: {str(k): v for k, v in entries.items()} for frame, entries in table.items()}
    Path(path).write_text(json.dumps(data, indent=1), encoding="utf-8")
