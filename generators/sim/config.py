"""``SimConfig``: everything that decides what a simulated scene looks like.

Defaults follow the paper (1408 x 1024 top-down RGB-D; easy / moderate / hard = 24 / 36 /
60 objects) and ``shared/docs/sim-notes.md`` (waves of 12, a 1e-3 m/s speed threshold held
for 24 steps, a step cap). The camera geometry itself lives in ``priors.workspace``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from generators.sim.object_sets import check_object_set, object_set_hash_key
from priors.workspace import (
    CAMERA_FOV_Y_DEG,
    CAMERA_HEIGHT,
    DROP_HALF_EXTENT,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    PILE_HEIGHT_M,
    TABLE_HALF_EXTENT,
    WORKSPACE_HALF_EXTENT,
)
from schemas.records import DIFFICULTIES

DIFFICULTY_OBJECTS: dict[str, int] = {"easy": 24, "moderate": 36, "hard": 60}
"""Objects per scene for each difficulty (the paper's Experimental Settings)."""

MAX_OBJECTS_PER_SCENE = 240
"""Most objects one scene may hold (4x the paper's hardest, 60): dropping, settling and
rendering cost grows with the count, and a pile of more does not stay in the workspace."""

RENDERERS = ("auto", "egl", "tiny")
SUPPORTS = ("table", "tray")

TRAY_INNER_SIZE = 2 * WORKSPACE_HALF_EXTENT
"""Default inner side (m) of the tray's floor: the reachable workspace W, so an object
whose centre is in the tray is in reach."""
TRAY_WALL_HEIGHT = 0.15
"""Default wall height (m) above the tray's floor: deep sides, taller than most objects
lying down, lower than a standing laundry bottle."""
TRAY_WALL_THICKNESS = 0.01
TRAY_DROP_FRACTION = 0.75
"""In a tray, drop columns keep to this fraction of its inner half side, so an object
falls clear of the walls."""
TRAY_COLOR = (168, 172, 178)
"""Default tray colour: a light steel grey (RGB 0..255), metal-like."""
ROLLOUT_POLICY_NAMES = ("topmost", "random", "sph")
"""Names of the policies in ``generators.sim.rollout.ROLLOUT_POLICIES`` (tested equal)."""
ROLLOUT_MODES = ("teleport", "pick")
"""How a rollout step takes its object out: ``teleport`` deletes the body, ``pick`` runs the
suction pick on it (``labelkit.picking.rollout.PickRollout``, set by ``[generate.pick]``)."""

HASH_IF_SET_METADATA = {"labelkit_hash_if_set": True}
"""``labelkit.config.HASH_IF_SET`` spelled here (``generators`` imports nothing from
``labelkit``; a test checks the two are equal)."""

OBJECT_SET_HASH_METADATA = {"labelkit_hash_as": object_set_hash_key}
"""``labelkit.config.HASH_AS`` spelled here: ``object_set`` enters config hashes as
``object_set_hash_key`` (a set file with its categories' sha256; names as they are)."""

MAX_IMAGE_SIDE = 8192
"""Largest image side accepted (pybullet's renderers allocate W x H buffers)."""

FOV_Y_DEG = CAMERA_FOV_Y_DEG
"""Default vertical field of view (degrees); its home and reasoning: ``priors.workspace``."""


def view_half_extents(
    width: int, height: int, fov_y_deg: float, z: float, cam_height: float = CAMERA_HEIGHT
) -> tuple[float, float]:
    """Half-widths (x, y) in metres, world frame, of the top-down camera's view of the
    horizontal plane at height ``z`` (metres); the principal point is the image centre."""
    half_y = math.tan(math.radians(fov_y_deg) / 2.0) * (cam_height - z)
    return half_y * width / height, half_y


MAX_FOV_Y_DEG = 170.0
"""Widest vertical field of view accepted (degrees)."""


def max_wall_height(
    width: int, height: int, half_extent: float, cam_height: float = CAMERA_HEIGHT
) -> float:
    """Highest plane (m) whose square ``|x|, |y| <= half_extent`` the top-down camera at
    ``cam_height`` still sees whole at ``MAX_FOV_Y_DEG``: the inverse of ``min_fov_y_deg``."""
    limiting = half_extent * max(1.0, height / width)
    return cam_height - limiting / math.tan(math.radians(MAX_FOV_Y_DEG) / 2.0)


def min_fov_y_deg(
    width: int,
    height: int,
    z: float = PILE_HEIGHT_M,
    half_extent: float = WORKSPACE_HALF_EXTENT,
    cam_height: float = CAMERA_HEIGHT,
) -> float:
    """Smallest vertical field of view (degrees) whose view of the plane at ``z`` covers
    the square ``|x|, |y| <= half_extent`` (metres): every point of the workspace at or
    below that height then projects inside the image."""
    limiting = half_extent * max(1.0, height / width)  # y, or x for a portrait image
    return math.degrees(2.0 * math.atan(limiting / (cam_height - z)))


def _aspect_note(width: int, height: int, fov_y_deg: float) -> str:
    """For a portrait image, the fields that change together: the field of view is
    vertical, so an image taller than wide sees less across (``min_fov_y_deg``)."""
    if height <= width or fov_y_deg < min_fov_y_deg(1, 1):
        return ""
    reach = math.tan(math.radians(fov_y_deg) / 2.0) * (CAMERA_HEIGHT - PILE_HEIGHT_M)
    tallest = math.floor(width * reach / WORKSPACE_HALF_EXTENT)
    return (
        f", or keep the image at most as tall as that view is wide: width {width} x height "
        f"{height} pixels is portrait, and at {fov_y_deg} degrees height must be <= {tallest}"
        " (width, height and fov_y_deg change together; scale width and height by the same"
        " factor to keep a valid view)"
    )


@dataclass
class SimConfig:
    """Simulated scene generation.

    object_set: a name in ``generators.sim.object_sets.OBJECT_SETS``, a path to an object
    set's TOML file, or ``"inline"`` for the categories of ``objects`` (the module docs of
    ``generators.sim.object_sets``); mesh_dir: where the set's mesh paths start (the
    ``ycb`` set's folder of models).
    support: what the objects are dropped onto: ``table`` (the 1 m slab, top at z = 0) or
    ``tray`` (a static tray whose floor's top is z = 0: ``tray_inner_size`` (m, inner
    side of its square floor), walls ``tray_wall_height`` (m above the floor) and
    ``tray_wall_thickness`` (m), colour ``tray_color`` (RGB 0..255), standing on the
    table). The camera must see the whole tray (checked with ``fov_y_deg``). width / height: image size (pixels); fov_y_deg: vertical field of
    view (degrees), at least ``min_fov_y_deg(width, height)`` so that every box inside the
    workspace stays fully in view up to ``PILE_HEIGHT_M``. renderer: ``auto`` (EGL when it loads, else TinyRenderer), ``egl`` or
    ``tiny``. difficulty_objects: objects per scene per difficulty.
    Settling: waves of ``wave_size`` objects, ``wave_steps`` simulation steps between
    waves, then settled when every linear speed stays below ``settle_speed`` (m/s) for
    ``hold_steps`` consecutive steps, at most ``max_settle_steps`` steps per settle;
    objects that fell off the table are replaced by up to ``refill_rounds`` new drops.
    Rollouts: ``states_per_scene`` samples per scene (step 0 = the full scene, then one
    object removed by ``rollout_policy`` before each further render). 16 states amortise
    a scene's build over many samples (``benchmarks/bench_generate.py``); the paper's
    images are likewise states of full clearance runs.
    The 1200-step cap (5 s simulated) bounds the rare pile that keeps creeping above the
    threshold (sim-notes: one such run in 30); capped settles count as timeouts.
    """

    object_set: str = field(default="primitives", metadata=OBJECT_SET_HASH_METADATA)
    mesh_dir: str = ""
    objects: list[dict] = field(default_factory=list, metadata=HASH_IF_SET_METADATA)
    support: str = field(default="table", metadata=HASH_IF_SET_METADATA)
    tray_inner_size: float = field(default=TRAY_INNER_SIZE, metadata=HASH_IF_SET_METADATA)
    tray_wall_height: float = field(default=TRAY_WALL_HEIGHT, metadata=HASH_IF_SET_METADATA)
    tray_wall_thickness: float = field(default=TRAY_WALL_THICKNESS, metadata=HASH_IF_SET_METADATA)
    tray_color: list[int] = field(
        default_factory=lambda: list(TRAY_COLOR), metadata=HASH_IF_SET_METADATA
    )
    width: int = IMAGE_WIDTH
    height: int = IMAGE_HEIGHT
    fov_y_deg: float = FOV_Y_DEG
    renderer: str = "auto"
    difficulty_objects: dict[str, int] = field(default_factory=lambda: dict(DIFFICULTY_OBJECTS))
    wave_size: int = 12
    wave_steps: int = 120
    settle_speed: float = 1e-3
    hold_steps: int = 24
    rollout_settle_speed: float = 5e-3
    """After each rollout pick, a state is rendered once every object moves slower than
    this (m/s) for ``rollout_hold_steps`` steps: the static test of ravens' environment.
    The scene build keeps the stricter ``settle_speed``. Measured on 60-object scenes
    (2 scenes x 16 states): 1e-3 / 24 steps cost 0.27 core-s of rollout physics per
    sample, 5e-3 / 12 steps 0.03."""
    rollout_hold_steps: int = 12
    max_settle_steps: int = 1200
    refill_rounds: int = 2
    workspace_fill_rounds: int = 12
    """Rounds of ``generators.sim.fill.fill_workspace`` after the drop: objects that settle
    with their centre outside the workspace W are taken out and replaced by drops over
    the middle of the table until the settled scene holds its full count inside W (the
    paper's scenes start with every object in reach; the evaluation fills its scenes the
    same way, with 12 rounds). 0 gives the plain drop, where objects outside W stay in
    the scene (the generator's behaviour before 2026-12-17)."""
    solver_iterations: int = 50
    states_per_scene: int = 16
    rollout_policy: str = "topmost"
    rollout_mode: str = field(default="teleport", metadata=HASH_IF_SET_METADATA)
    """``teleport``: each rollout step deletes the chosen object's body and settles (the
    states carry no trace of how it left). ``pick``: each step is a closed-loop suction
    pick of the chosen object (the evaluation's approach, seal, lift and settle), so
    later states carry the disturbance a real pick causes; a failed pick leaves the
    object in place and is a state too, and the next step picks the next object in the
    policy's order (``sph``: the first reachable object not failed since the last
    success; the rollout ends when none is left). ``pick`` needs labelkit's suction pick
    (``labelkit.picking``, with the ``[generate.pick]`` settings): the labelkit stages
    pass it in (``generators.sim.generate.rollout_states``'s ``picker``)."""

    def __post_init__(self) -> None:
        check_object_set(self.object_set, self.objects, self.mesh_dir)
        for name in ("width", "height"):
            value = getattr(self, name)
            if not 8 <= value <= MAX_IMAGE_SIDE:
                raise ValueError(f"{name}: must be in 8..{MAX_IMAGE_SIDE} pixels, got {value}")
        self._check_support()
        if not 1.0 <= self.fov_y_deg <= MAX_FOV_Y_DEG:
            raise ValueError(
                f"fov_y_deg: must be in 1..{MAX_FOV_Y_DEG:g} degrees, got {self.fov_y_deg}"
            )
        need = min_fov_y_deg(self.width, self.height)
        if self.fov_y_deg < need:
            raise ValueError(
                f"fov_y_deg: {self.fov_y_deg} degrees cuts the workspace (+-{WORKSPACE_HALF_EXTENT}"
                f" m) at the pile height {PILE_HEIGHT_M} m; use at least {need:.1f}"
                + _aspect_note(self.width, self.height, self.fov_y_deg)
            )
        if self.renderer not in RENDERERS:
            raise ValueError(f"renderer: must be one of {RENDERERS}, got {self.renderer!r}")
        if self.rollout_mode not in ROLLOUT_MODES:
            raise ValueError(
                f"rollout_mode: must be one of {ROLLOUT_MODES}, got {self.rollout_mode!r}"
            )
        if self.rollout_policy not in ROLLOUT_POLICY_NAMES:
            raise ValueError(
                f"rollout_policy: must be one of {ROLLOUT_POLICY_NAMES}, got {self.rollout_policy!r}"
            )
        self._check_counts()

    def _check_counts(self) -> None:
        for name, value in self.difficulty_objects.items():
            if name not in DIFFICULTIES:
                raise ValueError(
                    f"difficulty_objects.{name}: unknown difficulty; use {DIFFICULTIES}"
                )
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(
                    f"difficulty_objects.{name}: must be a positive integer, got {value!r}"
                )
            if value > MAX_OBJECTS_PER_SCENE:
                raise ValueError(
                    f"difficulty_objects.{name}: {value} objects per scene is more than "
                    f"{MAX_OBJECTS_PER_SCENE} (generators.sim.config.MAX_OBJECTS_PER_SCENE)"
                )
        for name in ("wave_size", "wave_steps", "hold_steps", "rollout_hold_steps", "max_settle_steps",
                     "solver_iterations", "states_per_scene"):  # fmt: skip
            value = getattr(self, name)
            if value < 1:
                raise ValueError(f"{name}: must be >= 1, got {value}")
        for name in ("refill_rounds", "workspace_fill_rounds"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name}: must be an integer >= 0, got {value!r}")
        if self.hold_steps > self.max_settle_steps:
            raise ValueError(
                f"hold_steps: {self.hold_steps} exceeds max_settle_steps {self.max_settle_steps}"
            )
        if not self.settle_speed > 0:
            raise ValueError(f"settle_speed: must be > 0 m/s, got {self.settle_speed}")
        if not self.rollout_settle_speed > 0:
            raise ValueError(
                f"rollout_settle_speed: must be > 0 m/s, got {self.rollout_settle_speed}"
            )

    def _check_support(self) -> None:
        if self.support not in SUPPORTS:
            raise ValueError(f"support: must be one of {SUPPORTS}, got {self.support!r}")
        for name in ("tray_inner_size", "tray_wall_height", "tray_wall_thickness"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0 m, got {getattr(self, name)}")
        if self.tray_outer_half_extent > TABLE_HALF_EXTENT:
            raise ValueError(
                f"tray_inner_size: the tray ({2 * self.tray_outer_half_extent:.3f} m outside) "
                f"must fit on the {2 * TABLE_HALF_EXTENT} m table"
            )
        rgb = self.tray_color
        if len(rgb) != 3 or not all(isinstance(c, int) and 0 <= c <= 255 for c in rgb):
            raise ValueError(f"tray_color: must be 3 integers in 0..255, got {rgb}")
        if self.support == "tray":
            highest = max_wall_height(self.width, self.height, self.tray_outer_half_extent)
            if self.tray_wall_height > highest:
                raise ValueError(
                    f"tray_wall_height: {self.tray_wall_height} m walls come too close to the "
                    f"camera ({CAMERA_HEIGHT} m above the floor) to be seen whole at any field of "
                    f"view up to {MAX_FOV_Y_DEG:g} degrees; use at most {highest:.3f} m"
                )
            need = min_fov_y_deg(
                self.width, self.height, self.tray_wall_height, self.tray_outer_half_extent
            )
            if self.fov_y_deg < need:
                raise ValueError(
                    f"fov_y_deg: {self.fov_y_deg} degrees cuts the tray's walls; use at least {need:.1f}"
                )

    @property
    def tray_outer_half_extent(self) -> float:
        """Half side (m) of the tray's outer square: inner half side plus the wall."""
        return 0.5 * self.tray_inner_size + self.tray_wall_thickness

    @property
    def drop_half_extent(self) -> float:
        """Half side (m) of the square objects drop over: ``DROP_HALF_EXTENT`` on the table,
        within ``TRAY_DROP_FRACTION`` of the tray's inner half side in a tray."""
        if self.support == "table":
            return DROP_HALF_EXTENT
        return min(DROP_HALF_EXTENT, TRAY_DROP_FRACTION * 0.5 * self.tray_inner_size)

    @property
    def support_half_extent(self) -> float:
        """Half side (m) of the square that holds the scene: an object whose centre leaves
        it has fallen off (the table's, or the tray's inner square)."""
        return TABLE_HALF_EXTENT if self.support == "table" else 0.5 * self.tray_inner_size

    def num_objects(self, difficulty: str) -> int:
        """Objects dropped in a scene of ``difficulty``."""
        if difficulty not in self.difficulty_objects:
            raise ValueError(
                f"difficulty: {difficulty!r} is not one of {sorted(self.difficulty_objects)}"
            )
        return self.difficulty_objects[difficulty]
