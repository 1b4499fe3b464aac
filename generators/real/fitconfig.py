"""Options of the annotate side of the real-data path: depth inpainting, table plane, box fit.

``FitConfig`` is read by ``generators.real.inpaint`` / ``plane`` / ``boxfit``; the
options that say how frames are found and read live in ``generators.real.layouts``
(``FrameConfig``). ``generators.real.config.RealConfig`` joins both: it is the
``[generate.real]`` / ``[annotate.real]`` table, so one TOML table serves both stages.

Lengths in metres, angles in degrees, image distances in pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

INPAINT_METHODS = ("colorization", "opencv", "nearest", "none")
"""The depth-inpainting methods of ``generators.real.inpaint`` (defined here, so the
config loads without scipy)."""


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
    """RANSAC hypotheses per face; the best ``faces.FACE_CANDIDATES`` are refitted to
    their own inliers, so a face is found from any hypothesis near it, not only from an
    exact one."""
    face_max_tilt_deg: float = 60.0
    """The top face may lean up to this from the table: the arm's reach limit (the closed
    loop's ``max_approach_tilt_deg``, 60 degrees: a face tilted further cannot be
    approached along its normal)."""
    face_max_planes: int = 3
    """Sequential plane fits per object: a box shows a camera at most three faces."""
    min_points: int = 30
    face_max_above_fraction: float = 0.03
    """Top-face test: a flat face is the top only when at most this fraction of the
    object's points lies more than 2 x ``face_distance_m`` above it (else: concave)."""
    concave_max_tilt_deg: float = 20.0
    """A face refused as the top because points lie above it is a concave inside (a
    bowl's, a cup's: flag ``concave``, height from the highest points) when it is within
    this of level, the old top-face gate; a steeper one with points above it is a side
    wall, and the next face is tried."""
    level_max_tilt_deg: float = 5.0
    """A top face tilted less than this from the table is level (box z = table normal);
    a more tilted one (up to ``face_max_tilt_deg``) gives the box its roll and pitch."""
    face_square_deg: float = 20.0
    """A later plane is another face of the same box when it is within this of
    perpendicular to every face kept before it (a box's faces meet at 90 degrees; a plane
    at another angle is a curved part or a neighbour's bleeding, and is set aside). 20
    degrees: above the normal error of a 2 cm face (``face_min_width_m``) within the
    ``face_distance_m`` band (atan(2 x 4 mm / 2 cm) = 22 degrees is its worst case, for
    two points), well below the 45 degrees that separate two 90-degree candidates."""
    face_min_width_m: float = 0.02
    """A face narrower than this (across its minor in-plane axis) is not supported: its
    normal cannot tilt a box. 2 cm is the diameter of the suction cup's sealing ring
    (10.5 mm effective radius): a narrower face cannot be sealed on, so its normal is
    never needed. A level top face takes the table's normal, so its width does not matter."""
    tilt_min_share: float = 0.2
    """A tilted face holding less than this share of the object's points is not
    supported: it is one of many flat parts of a curved object (a bowl's facet), not a
    box's top, which a camera above sees at least as large as a side. (0.2: the value
    that the gate study of the fourth wave measured as enough, with 2 cm and 50 degrees;
    the earlier 0.4 uprighted partly hidden leaning tops.)"""
    face_max_normal_error_deg: float = 7.0
    """A tilted face whose normal is less sure than this is not supported. Its
    uncertainty is the tilt that moves the face's points from edge to edge by the full
    width of a uniform band with the face's RMS residual: atan(2 sqrt(3) x residual /
    width). 7 degrees is half the seal's 14-degree tolerance: a less sure normal cannot
    aim the cup, and a level box is the safer guess (a 3 cm strip of a flat box seen
    through 12 mm depth steps reads 20-36 degrees tilted)."""
    confidence_floor: float = 0.75
    """A fit whose confidence (``fit_quality.confidence``: the share of the object's points
    that lie on the fitted box's surface, within 2 x ``face_distance_m``) is below this is
    flagged ``low_confidence``, and the closed loop's image policies do not aim at it.
    0.75 is ``fitcheck.CheckRule.bad_inside``, the real-frame check's line below which a
    box is bad: a box that explains less than three quarters of its own points is not the
    object's box."""
    face_ransac_points: int = 1500
    """RANSAC hypotheses of a face are scored on at most this many of the object's points
    (every k-th point; the settled face is refitted on all of them). At the 3 mm voxel
    a 12 x 12 cm face holds about 1600 points; counts on 1500 rank a plane holding 10 % of
    the points with a standard error under 1 % of them."""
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
            "face_square_deg", "face_min_width_m", "confidence_floor", "face_ransac_points",
            "face_max_normal_error_deg", "tilt_min_share",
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
        if self.confidence_floor > 1:
            raise ValueError(f"confidence_floor must be <= 1, got {self.confidence_floor}")
        for name in (
            "table_max_tilt_deg",
            "face_max_tilt_deg",
            "level_max_tilt_deg",
            "face_square_deg",
        ):
            if not 0 < getattr(self, name) < 90:
                raise ValueError(f"{name} must be in (0, 90) degrees, got {getattr(self, name)}")
