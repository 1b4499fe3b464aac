"""Options of the annotate side of the real-data path: depth inpainting, table plane, box fit.

``FitConfig`` is read by ``generators.real.inpaint`` / ``plane`` / ``boxfit``; the
options that say how frames are found and read live in ``generators.real.layouts``
(``FrameConfig``). ``generators.real.config.RealConfig`` joins both: it is the
``[generate.real]`` / ``[annotate.real]`` table, so one TOML table serves both stages.

Lengths in metres, angles in degrees, image distances in pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

from generators.real.inpaint import INPAINT_METHODS


@dataclass
class FitConfig:
    """How annotate fills depth holes, finds the table and fits one box per instance."""

    # --- depth inpainting ---
    inpaint_method: str = "colorization"
    inpaint_band_px: int = 8
    """Colorization: holes within this distance of valid depth are solved at full resolution."""
    inpaint_max_unknowns: int = 40_000
    """Colorization: the coarse level is downsampled until it has at most this many holes."""
    # --- table plane ---
    min_depth_m: float = 0.1
    max_depth_m: float = 3.0
    table_distance_m: float = 0.008
    table_ransac_iters: int = 1000
    table_max_planes: int = 4
    table_max_tilt_deg: float = 15.0
    """With a recorded pose: the table normal must be within this angle of world up."""
    table_max_points: int = 60_000
    # --- per-object box fit ---
    erosion_px: int = 2
    depth_gate_m: float = 0.15
    min_height_m: float = 0.006
    """Points lower than this above the table are table pixels bleeding into the mask."""
    voxel_m: float = 0.003
    outlier_neighbors: int = 20
    outlier_std_ratio: float = 2.0
    face_distance_m: float = 0.004
    face_ransac_iters: int = 500
    """RANSAC hypotheses per face; the best ``boxfit.FACE_CANDIDATES`` are refitted to
    their own inliers, so a face is found from any hypothesis near it, not only from an
    exact one."""
    face_max_tilt_deg: float = 20.0
    face_max_planes: int = 3
    min_points: int = 30
    face_max_above_fraction: float = 0.03
    """Top-face test: a flat face is the top only when at most this fraction of the
    object's points lies more than 2 x ``face_distance_m`` above it (else: concave)."""
    level_max_tilt_deg: float = 5.0
    """A top face tilted less than this from the table is level (box z = table normal);
    a more tilted one (up to ``face_max_tilt_deg``) gives the box its roll and pitch."""
    tilt_min_face_m: float = 0.05
    tilt_min_inlier_ratio: float = 0.4
    """A tilted face narrower than ``tilt_min_face_m`` or holding less than this fraction
    of the object's points does not tilt the box: the fit falls back to the highest
    points (the normal of a small face, or of one of many flat parts, is too unsure)."""
    edge_jump_m: float = 0.015
    """Footprint without a top face: pixels whose 3 x 3 neighbourhood spans more depth
    than this (mixed depth at silhouette edges) are left out of it."""
    # --- what holds the object up ---
    table_contact_m: float = 0.02
    """An object whose lowest points (``support.LOW_PERCENTILE``) are this close to the table rests on it."""
    support_margin_m: float = 0.01
    """The footprint is shrunk by this before looking for what lies under the object."""
    support_gap_m: float = 0.03
    """Around the footprint, points at most this far below the object's lowest point are
    what it rests on (in the footprint itself, anything below it)."""
    support_min_points: int = 20
    """Points under the footprint that make a support (another object's top)."""
    hang_table_fraction: float = 0.3
    """With nothing under it: the object hangs (bottom = its lowest point) when the table
    is seen in at least this fraction of its footprint's 1 cm cells; else it rests on
    the table (a view from above cannot see under an object)."""
    # --- fit flags ---
    few_points: int = 100
    """Flag ``few_points`` when fewer cloud points remain after gating and cleaning."""
    min_sensor_fraction: float = 0.5
    """Flag ``mostly_inpainted`` when fewer mask pixels than this had sensor depth."""
    points_above_fraction: float = 0.05
    """Flag ``points_above_box`` when more of the eroded mask's depth points than this lie
    over 1 cm above the box."""
    min_plausible_height_m: float = 0.005
    max_plausible_height_m: float = 0.45
    """Flag ``implausible_height`` outside [min, max] (tabletop objects)."""
    world_frame: str = "auto"
    """``auto``: the recorded pose, else the table frame; ``table``: always the table frame."""
    seed: int = 0
    """Seed of the RANSAC generators (table plane, top faces): the same seed, the same fit."""

    def __post_init__(self) -> None:
        self.check_fit()

    def check_fit(self) -> None:
        """Raise ``ValueError`` naming the first bad field."""
        if self.inpaint_method not in INPAINT_METHODS:
            raise ValueError(
                f"inpaint_method must be one of {INPAINT_METHODS}, got {self.inpaint_method!r}"
            )
        if self.world_frame not in ("auto", "table"):
            raise ValueError(f"world_frame must be 'auto' or 'table', got {self.world_frame!r}")
        names = (
            "inpaint_band_px", "inpaint_max_unknowns", "table_distance_m", "table_ransac_iters",
            "table_max_planes", "table_max_points", "voxel_m", "outlier_neighbors",
            "outlier_std_ratio", "face_distance_m", "face_ransac_iters", "face_max_planes",
            "min_points", "depth_gate_m", "min_depth_m", "face_max_above_fraction", "edge_jump_m",
            "tilt_min_face_m", "tilt_min_inlier_ratio",
            "table_contact_m", "support_gap_m", "support_min_points", "hang_table_fraction", "few_points",
            "min_sensor_fraction", "points_above_fraction", "max_plausible_height_m",
        )  # fmt: skip
        for name in names:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.erosion_px < 0 or self.min_height_m < 0:
            raise ValueError("erosion_px and min_height_m must be >= 0")
        if not self.max_depth_m > self.min_depth_m:
            raise ValueError(f"max_depth_m must be > min_depth_m ({self.min_depth_m})")
        if self.support_margin_m < 0 or self.min_plausible_height_m < 0:
            raise ValueError("support_margin_m and min_plausible_height_m must be >= 0")
        if not self.level_max_tilt_deg < self.face_max_tilt_deg:
            raise ValueError(
                f"level_max_tilt_deg must be < face_max_tilt_deg ({self.face_max_tilt_deg})"
            )
        for name in ("table_max_tilt_deg", "face_max_tilt_deg", "level_max_tilt_deg"):
            if not 0 < getattr(self, name) < 90:
                raise ValueError(f"{name} must be in (0, 90) degrees, got {getattr(self, name)}")
