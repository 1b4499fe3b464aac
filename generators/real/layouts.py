"""Folder layouts and the import options of real RGB-D frames (``FrameConfig``).

A ``Layout`` is a named set of default file patterns (syntax in ``generators.real.frames``);
``FrameConfig`` holds the options that say how frames are found and read, how their
masks become instances, and which difficulty a frame gets. The annotate-side options
(inpainting, plane and box fit) are ``generators.real.fitconfig.FitConfig``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from generators.real import masks as mask_io
from schemas.records import DIFFICULTIES, SPLITS

AUTO_DIFFICULTY = "auto"
"""``difficulty = "auto"``: a frame's difficulty comes from its object count (see below)."""

EASY_MAX_OBJECTS = 30
MODERATE_MAX_OBJECTS = 48
"""Default band edges: the paper's 24 / 36 / 60 objects, cut halfway between (<= 30 easy,
<= 48 moderate, more hard), so a frame goes to the nearest of the three."""

MIN_IMAGE_PX = 16
"""Default smallest width and height (pixels) of a frame's depth image; smaller is refused."""


@dataclass(frozen=True)
class Layout:
    """Default file patterns of one folder layout (see ``generators.real.frames`` for the syntax).

    ``background_ids``: label-image values that are known non-objects (table, robot) and
    are dropped silently; any other value outside ``id_range`` is dropped and counted.
    """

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
    background_ids: tuple[int, ...] = (0,)


_GENERIC_POSE = "{frame}/cam_to_world.json|{frame}/pose.json|{frame}/pose.tf|cam_to_world.json|pose.json|pose.tf"
_M2T2_META = "{frame}/meta.json|{frame}/meta_data.pkl"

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
    # NVlabs/M2T2 sample_data/real_world: <frame>/{rgb,seg}.png with depth.npy (float32
    # metres) and meta_data.pkl (a pickled dict: intrinsics, camera_pose, ee_pose as numpy
    # arrays; read with a restricted unpickler), exactly as published; or the converted
    # form depth.png (mm) + meta.json. seg.png labels 0 ground, 2 table, 3 robot,
    # 100 + k object k, 255 the target object.
    "m2t2": Layout(
        rgb="{frame}/rgb.png",
        depth="{frame}/depth.png|{frame}/depth.npy",
        intrinsics=_M2T2_META,
        pose=_M2T2_META,
        ee_pose=_M2T2_META,
        masks="{frame}/seg.png",
        categories="categories.json",
        mask_format="label",
        id_range=(101, 255),
        background_ids=(0, 2, 3),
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
class FrameConfig:
    """How real frames are found, read and turned into samples.

    Patterns and ``depth_scale`` / ``mask_format`` / ids left at None come from ``layout``.
    ``difficulty = "auto"`` (the default) gives each frame the difficulty of its object
    count: easy up to ``easy_max_objects``, moderate up to ``moderate_max_objects``,
    hard above; any of ``easy`` / ``moderate`` / ``hard`` gives every frame that one.
    A frame with fewer than ``min_objects`` instances, or a depth image narrower or
    lower than ``min_image_px``, is refused (``RealDataError``); ``min_objects = 0``
    imports frames without objects on purpose (they cannot be labelled).
    """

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
    npy_depth_scale: float = 1.0
    """Metres per unit of a float ``.npy`` depth (1.0: metres; 1e-3 for millimetres)."""
    mask_format: str | None = None
    id_min: int | None = None
    id_max: int | None = None
    """Label-image values in [id_min, id_max] are instances."""
    sam_checkpoint: str | None = None
    sam_model_type: str = "vit_h"
    min_mask_px: int = 100
    """SAM masks and foreground components smaller than this (pixels) are dropped."""
    sam_max_area_fraction: float = 0.2
    difficulty: str = AUTO_DIFFICULTY
    easy_max_objects: int = EASY_MAX_OBJECTS
    moderate_max_objects: int = MODERATE_MAX_OBJECTS
    min_objects: int = 1
    min_image_px: int = MIN_IMAGE_PX
    split: str = "test"
    scene_index_offset: int = 0

    def __post_init__(self) -> None:
        self.check_import()

    def check_import(self) -> None:
        """Raise ``ValueError`` naming the first bad field."""
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {sorted(LAYOUTS)}, got {self.layout!r}")
        if self.mask_format is not None and self.mask_format not in mask_io.MASK_FORMATS:
            raise ValueError(
                f"mask_format must be one of {mask_io.MASK_FORMATS}, got {self.mask_format!r}"
            )
        if self.difficulty not in (AUTO_DIFFICULTY, *DIFFICULTIES):
            raise ValueError(
                f"difficulty must be 'auto' or one of {DIFFICULTIES}, got {self.difficulty!r}"
            )
        if not 0 < self.easy_max_objects < self.moderate_max_objects:
            raise ValueError(
                "easy_max_objects / moderate_max_objects must satisfy 0 < easy < moderate, "
                f"got {self.easy_max_objects}, {self.moderate_max_objects}"
            )
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        if self.depth_scale is not None and not self.depth_scale > 0:
            raise ValueError(f"depth_scale must be > 0, got {self.depth_scale!r}")
        if not self.npy_depth_scale > 0:
            raise ValueError(f"npy_depth_scale must be > 0, got {self.npy_depth_scale!r}")
        if not self.min_mask_px > 0:
            raise ValueError(f"min_mask_px must be > 0, got {self.min_mask_px!r}")
        if self.min_objects < 0 or self.scene_index_offset < 0 or self.min_image_px < 1:
            raise ValueError("min_objects and scene_index_offset must be >= 0, min_image_px >= 1")
        if not 0 < self.sam_max_area_fraction <= 1:
            raise ValueError(
                f"sam_max_area_fraction must be in (0, 1], got {self.sam_max_area_fraction}"
            )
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

    def needs_mask_file(self) -> bool:
        """Whether a frame without a mask file is incomplete (no SAM, masks expected)."""
        return self.resolved_mask_format() not in ("none", "sam") and self.sam_checkpoint is None

    def difficulty_for(self, num_objects: int) -> str:
        """The difficulty of a frame with ``num_objects`` instances (fixed unless ``auto``)."""
        if self.difficulty != AUTO_DIFFICULTY:
            return self.difficulty
        if num_objects <= self.easy_max_objects:
            return "easy"
        return "moderate" if num_objects <= self.moderate_max_objects else "hard"


def resolve_pattern(root: Path, pattern: str, name: str) -> Path | None:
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


def frame_names(root: Path, pattern: str) -> set[str]:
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
    return names


def natural_key(name: str) -> list:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]
