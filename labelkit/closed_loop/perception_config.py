"""``PerceptionConfig`` (the ``[eval.perception]`` table) and the box fitter's simulator defaults.

Kept apart from ``labelkit.closed_loop.perception`` so that ``EvalConfig`` loads without
the fitter's dependencies (open3d, scipy): this module needs only
``generators.real.fitconfig``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from generators.real.fitconfig import FitConfig
from labelkit.config import KEY_IF_SET


@dataclass
class SimFitConfig(FitConfig):
    """``FitConfig`` with defaults for the simulator's clean frames (352 x 256 measured).

    - ``inpaint_method = "none"``: rendered depth has no holes inside
      [min_depth_m, max_depth_m] (the floor is 1.75 m away), so nothing needs filling.
    - ``support_gap_m = 0.06``: seen from above, an object lying on another shows only
      its top, so its lowest points sit about its own thickness over what holds it; the
      real-data 3 cm misses the support under the 3.8-5.7 cm thick YCB boxes lying flat.
      On the closed loop's scene 0 (TinyRenderer, 352 x 256), well-visible boxes
      (visibility >= 0.8, not truncated) fitted within 1 cm and 5 degrees: easy 11 -> 13
      of 16, hard 4 -> 9 of 23.
    - ``table_max_points = 5000`` (of about 60 000 table pixels) and
      ``face_ransac_iters = 100``: noise-free planes need few points and hypotheses. The
      same two scenes fit the same boxes within those tolerances (13 / 16, 9 / 23) at
      0.57 instead of 1.05 CPU-s per 60-object frame; the table RANSAC and the face
      hypotheses were 0.46 and 0.28 of the 1.05 s.

    - ``table_ransac_iters = 100``: the table holds at least half of the pixels outside
      the masks (the rest is the floor beyond its edge), so a 3-point sample is all
      table with probability 1/8 or more and 100 samples all miss it with probability
      (7/8)^100 = 2e-6; the winner is refined on its inliers either way.

    Everything else, the face search included (``face_max_tilt_deg``, ``face_square_deg``,
    ``face_min_width_m``, ``confidence_floor``), is the real-data setting: those come from
    the box's and the suction cup's geometry, not from the sensor.
    """

    inpaint_method: str = "none"
    support_gap_m: float = 0.06
    table_max_points: int = 5000
    table_ransac_iters: int = 100
    face_ransac_iters: int = 100


MAX_FP_BLOBS = 100
"""Most false-positive masks per frame ``[eval.perception] fp_blobs`` accepts (a 60-object
hard scene with 100 spurious masks is already far past any segmenter worth studying)."""


@dataclass
class PerceptionConfig:
    """The ``[eval.perception]`` table: how the stand-in segmenter degrades the render's
    masks, and how ``fit:ORDER`` fits boxes to them.

    grow_px: dilate every mask by this many pixels into the background (a disk; a
    pixel claimed by several grown masks takes the highest id); negative: erode by
    -grow_px against the background and the other masks (a mask eroded to nothing is
    dropped). drop_p: each mask is missed with this probability. merge_q: each pair of
    touching masks (8-connected neighbours: adjacent after a 1-px dilation) is merged
    into one with this probability. fp_blobs: this many false-positive masks per frame,
    each an ellipse as large as a randomly chosen rendered mask (aspect 1-2.5, any
    orientation), placed on pixels that are background in the render and in the degraded
    map (``add_blobs``). depth_noise: what the fitter's depth goes through, the real
    sensor model ``generators.real.sensor.SensorModel`` scaled by this (0: the rendered
    depth; 1: the model as the real-frame checks use it; ``SensorModel.scaled``). seed:
    the degradation's seed (with the scene key and decision). fit: the box fitter's
    options (``[eval.perception.fit]``). Every degradation defaults to off; fp_blobs and
    depth_noise enter the hashes (``config_hash``, the studies' cell keys) only when set.
    """

    grow_px: int = 0
    drop_p: float = 0.0
    merge_q: float = 0.0
    fp_blobs: int = field(default=0, metadata=KEY_IF_SET)
    depth_noise: float = field(default=0.0, metadata=KEY_IF_SET)
    seed: int = 0
    fit: SimFitConfig = field(default_factory=SimFitConfig)

    def __post_init__(self) -> None:
        if isinstance(self.fit, dict):
            self.fit = SimFitConfig(**self.fit)
        if not isinstance(self.fit, FitConfig):
            raise ValueError(f"fit must be a FitConfig table, got {self.fit!r}")
        if not isinstance(self.grow_px, int) or isinstance(self.grow_px, bool):
            raise ValueError(f"grow_px must be an integer (pixels), got {self.grow_px!r}")
        for name in ("drop_p", "merge_q"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0.0 <= value <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
        if (
            not isinstance(self.fp_blobs, int)
            or isinstance(self.fp_blobs, bool)
            or not (0 <= self.fp_blobs <= MAX_FP_BLOBS)
        ):
            raise ValueError(
                f"fp_blobs must be an integer in [0, {MAX_FP_BLOBS}] (masks per frame), "
                f"got {self.fp_blobs!r}"
            )
        d = self.depth_noise
        if not (isinstance(d, int | float) and not isinstance(d, bool) and 0.0 <= d <= 10.0):
            raise ValueError(
                f"depth_noise must be a scale in [0, 10] of the sensor model, got {d!r}"
            )
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
