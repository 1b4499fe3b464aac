"""Record dataclasses: the in-memory form of one benchmark sample.

Conventions (one home for each, imported everywhere else):

- World frame: z up, table top at z = 0, metres.
- Camera frame: OpenCV (x right, y down, z forward), metres.
- Quaternions: xyzw in every record; pybullet's own order is converted at the
  pybullet boundary only (``generators.bullet``).
- Pixels: (u, v) = (column, row); ``bbox_2d`` is ``x0, y0, x1, y1`` in pixels,
  half-open (x1, y1 exclusive).
- Depth on disk: 16-bit PNG, metres = value * ``DEPTH_SCALE``; 0 means missing.
- Instance masks on disk: 16-bit PNG, 0 = background, k = object with ``id`` k.

A ``Sample`` holds decoded arrays; the Arrow form (``schemas.arrow``) holds the
encoded PNG bytes. ``schemas.codec`` converts between the two.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from types import MappingProxyType

import numpy as np

DEPTH_SCALE = 1e-4
"""Metres per unit of the 16-bit depth PNG (0.1 mm; 6.5535 m range)."""

SIM_CATEGORIES = (
    "cracker_box",
    "sugar_box",
    "pudding_box",
    "gelatin_box",
    "potted_meat_can",
)
REAL_CATEGORIES = ("box", "bag", "unknown")
DIFFICULTIES = ("easy", "moderate", "hard")
SPLITS = ("train", "val", "test")

HELD = "held"
LOW_CONFIDENCE = "low_confidence"
FIT_FLAGS = (
    HELD,
    "off_table",
    "concave",
    "few_points",
    "mostly_inpainted",
    "points_above_box",
    "implausible_height",
    LOW_CONFIDENCE,
)
"""``ObjectRecord.fit_flags`` values (real data; ``generators.real.boxfit`` says when each is set):
held: named held by the frame's metadata; off_table: the box's bottom is not the table
(it rests on another object, or hangs); concave: a flat face was refused as the top
because points lie above it (a bowl's inside, a cup's wall); few_points: few depth
points after gating; mostly_inpainted: most mask pixels had no sensor depth;
points_above_box: many of the mask's depth points lie above the box (bleeding or an
occluder's depth); implausible_height: the height lies outside the plausible range;
low_confidence: the box explains too few of the object's points (``fit_quality.confidence``
under ``FitConfig.confidence_floor``; schema 2.4): the closed loop's image policies do not
aim at it."""


@dataclass
class FitQuality:
    """How well a real object's box was fitted (``None`` for simulated objects).

    ``inlier_ratio``: fraction of the instance's points within the top-face RANSAC
    threshold; ``residual``: RMS distance of those inliers to the plane (metres);
    ``visible_fraction``: valid-depth pixels / mask pixels; ``reason``: empty when the
    fit succeeded, else why it did not (the object is kept, never dropped); ``note``:
    how a fit that succeeded was degraded or where its bottom came from (schema 2.1;
    empty in older files); ``confidence``: the share of the object's points that lie on
    the fitted box's surface (``generators.real.boxfit``; schema 2.4; 0 for a failed fit
    and in older files).
    """

    inlier_ratio: float = 0.0
    residual: float = 0.0
    visible_fraction: float = 0.0
    num_points: int = 0
    reason: str = ""
    note: str = ""
    confidence: float = 0.0


@dataclass
class ObjectAttributes:
    """The spatial priors and prompt attributes of one object (filled by ``annotate``).

    Definitions and thresholds live in ``priors`` (``PriorsConfig``); the names follow the
    paper's prompt template. ``rotation_degree``: degrees; ``relative_position_to_robot``,
    ``min_footprint_distance`` and ``z_max``: metres. ``reachable``: the centre lies in the
    workspace W and the pick face within the closed loop's approach limit; None in files
    written before schema 2.1 (which did not compute it).
    """

    is_isolated: bool
    is_local_highest: bool
    size: str
    box_area: str
    rotation_degree: float
    rotation_class: str
    relative_position_to_robot: float
    min_footprint_distance: float
    z_max: float
    reachable: bool | None = None


NO_BOX = MappingProxyType(
    {
        "center_world": (math.nan,) * 3,
        "quat_world": (math.nan,) * 4,
        "euler_world": (math.nan,) * 3,
        "extent": (math.nan,) * 3,
        "center_cam": (math.nan,) * 3,
    }
)
"""The box fields of an ``ObjectRecord`` whose box is not known (a real object before,
or without, a fit): all NaN. Use ``ObjectRecord(..., **NO_BOX)`` or ``replace(obj, **NO_BOX)``."""


@dataclass
class ObjectRecord:
    """One object of a sample.

    center_world: (3,) metres, world frame, the box centre.
    quat_world: (4,) xyzw, world frame, box axes = the columns of its rotation.
    euler_world: (3,) radians, roll-pitch-yaw (extrinsic xyz, pybullet's convention).
    extent: (3,) metres, full edge lengths along the box's own x, y, z axes.
    center_cam: (3,) metres, camera frame (OpenCV).
    bbox_2d: (4,) pixels, x0 y0 x1 y1 of the visible mask (half-open); zeros if unseen.
    visible_px: visible pixels of the instance in this image.
    visibility: visible_px / pixels of the object's silhouette when rendered alone
        (1.0 fully visible, 0.0 fully hidden). Real data: mask pixels with depth / mask pixels.
        Silhouette pixels that fall outside the image count as hidden.
    truncated: the image border cuts the object's silhouette (sim: part of it projects
        outside the image; real: the mask touches the image border).
    fit_flags: real data, what a user should know about the fitted box (``FIT_FLAGS``;
        schema 2.1, empty for simulated objects and older files). An object flagged
        ``held`` is in the robot's gripper: it gets no attributes and no place in the
        pick order.
    scale: sim, the factor the object's category was scaled by (its set's ``scale_range``;
        schema 2.3): ``extent`` is already the scaled box. 1.0 for real objects, for sets
        without a scale range and for older files.
    """

    id: int
    category: str
    center_world: tuple[float, float, float]
    quat_world: tuple[float, float, float, float]
    euler_world: tuple[float, float, float]
    extent: tuple[float, float, float]
    center_cam: tuple[float, float, float]
    bbox_2d: tuple[float, float, float, float]
    visible_px: int
    visibility: float
    truncated: bool = False
    fit_quality: FitQuality | None = None
    attributes: ObjectAttributes | None = None
    fit_flags: tuple[str, ...] = ()
    scale: float = 1.0

    @property
    def held(self) -> bool:
        """True when the frame's metadata names this object as held by the robot."""
        return HELD in self.fit_flags

    @property
    def fitted(self) -> bool:
        """True when the object carries a box: a finite centre (a real object that could
        not be fitted has NaN poses)."""
        return bool(np.all(np.isfinite(self.center_world)))

    @property
    def in_order(self) -> bool:
        """True when the object takes part in a pick order: it carries a fit and is not
        held by the robot."""
        return self.fitted and not self.held

    def to_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["fit_quality"] = None if self.fit_quality is None else vars(self.fit_quality).copy()
        out["attributes"] = None if self.attributes is None else vars(self.attributes).copy()
        for key in ("center_world", "quat_world", "euler_world", "extent", "center_cam", "bbox_2d"):
            out[key] = [float(x) for x in out[key]]
        out["id"] = int(self.id)
        out["visible_px"] = int(self.visible_px)
        out["visibility"] = float(self.visibility)
        out["truncated"] = bool(self.truncated)
        out["fit_flags"] = [str(f) for f in self.fit_flags]
        out["scale"] = float(self.scale)
        return out

    @classmethod
    def from_dict(cls, d: dict) -> ObjectRecord:
        fq = d.get("fit_quality")
        attrs = d.get("attributes")
        return cls(
            id=int(d["id"]),
            category=str(d["category"]),
            center_world=tuple(float(x) for x in d["center_world"]),
            quat_world=tuple(float(x) for x in d["quat_world"]),
            euler_world=tuple(float(x) for x in d["euler_world"]),
            extent=tuple(float(x) for x in d["extent"]),
            center_cam=tuple(float(x) for x in d["center_cam"]),
            bbox_2d=tuple(float(x) for x in d["bbox_2d"]),
            visible_px=int(d["visible_px"]),
            visibility=float(d["visibility"]),
            truncated=bool(d.get("truncated", False)),
            fit_quality=None if fq is None else FitQuality(**_known(FitQuality, fq)),
            attributes=None if attrs is None else ObjectAttributes(**attrs),
            fit_flags=tuple(str(f) for f in d.get("fit_flags") or ()),
            scale=float(d["scale"]) if d.get("scale") is not None else 1.0,
        )


def _known(cls, d: dict) -> dict:
    """The keys of ``d`` that are fields of ``cls``, nulls dropped (older files lack fields)."""
    names = {f.name for f in fields(cls)}
    return {k: v for k, v in d.items() if k in names and v is not None}


@dataclass
class ObjectArrays:
    """The objects of one scene as arrays, for vectorised geometry (``priors``).

    ids: (N,) int32 mask ids. centers: (N, 3) float64 metres, world.
    quats: (N, 4) float64 xyzw, world. extents: (N, 3) float64 metres, full edges.
    """

    ids: np.ndarray
    centers: np.ndarray
    quats: np.ndarray
    extents: np.ndarray
    categories: tuple[str, ...] = ()

    @classmethod
    def from_records(cls, objects: list[ObjectRecord]) -> ObjectArrays:
        n = len(objects)
        return cls(
            ids=np.array([o.id for o in objects], dtype=np.int32).reshape(n),
            centers=np.array([o.center_world for o in objects], dtype=np.float64).reshape(n, 3),
            quats=np.array([o.quat_world for o in objects], dtype=np.float64).reshape(n, 4),
            extents=np.array([o.extent for o in objects], dtype=np.float64).reshape(n, 3),
            categories=tuple(o.category for o in objects),
        )


@dataclass
class Label:
    """One ranking of a sample's objects by one labeller.

    ranking: object ids, first pick first; may be partial when ``valid`` is False and
    the labeller's policy kept it. ``simulated`` marks the offline labeller.
    """

    labeler: str
    model: str
    prompt_version: str
    ranking: list[int]
    valid: bool
    error: str = ""
    sample_index: int = 0
    simulated: bool = False
    raw_text: str = ""
    latency_s: float = 0.0
    input_tokens: int = 0
    output_tokens: int = 0
    cost_usd: float = 0.0


@dataclass
class Sample:
    """One RGB-D image of a scene, decoded.

    rgb: (H, W, 3) uint8. depth: (H, W) float32 metres along the optical axis, 0 = missing.
    instances: (H, W) uint16, 0 background, k = ``objects[i].id``.
    intrinsics: (3, 3) float64, pixels. cam_to_world: (4, 4) float64, T_wc.
    ee_pose: (7,) float64, end-effector start in world: xyz (m), quaternion xyzw.
    """

    sample_id: str
    scene_id: str
    step: int
    source: str
    difficulty: str
    split: str
    seed: int
    rgb: np.ndarray
    depth: np.ndarray
    instances: np.ndarray
    intrinsics: np.ndarray
    cam_to_world: np.ndarray
    ee_pose: np.ndarray
    objects: list[ObjectRecord]
    labels: list[Label] = field(default_factory=list)
    order: list[int] = field(default_factory=list)
    order_scores: list[float] = field(default_factory=list)
    label_agreement: float = float("nan")

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])


def sample_id_for(source: str, difficulty: str, scene_index: int, step: int) -> str:
    """Deterministic sample id, e.g. ``sim-hard-s0000123-t02`` (scene, rollout step)."""
    return f"{scene_id_for(source, difficulty, scene_index)}-t{step:02d}"


def scene_id_for(source: str, difficulty: str, scene_index: int) -> str:
    return f"{source}-{difficulty}-s{scene_index:07d}"
