"""Settings of the Rerun recordings; plain dataclasses (no ``rerun`` import).

``RecordConfig`` is the ``[eval.record]`` table of an eval config (``labelkit eval
--record`` turns it on); ``ViewConfig`` holds the options of ``labelkit view``.
"""

from __future__ import annotations

from dataclasses import dataclass


def _non_negative_int(name: str, value: object) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")


def _positive_int(name: str, value: object) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and value > 0):
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


@dataclass
class RecordConfig:
    """Which closed-loop episodes get a ``.rrd`` recording, and how densely.

    enabled: write ``OUT/recordings/<policy>/<difficulty>/ep00000.rrd`` per episode.
    episodes: record only the first this many episodes of each (policy, difficulty)
        cell; 0 records every episode.
    every_steps: on the ``step`` timeline, every object's box pose and the cup's tip are
        logged once per this many physics steps (the subsampling: 20 steps = 12 rows per
        simulated second at the evaluator's 240 Hz; about 2-3 % of an episode's CPU
        time, BENCHMARKS.md). The ``attempt`` timeline is never subsampled.
    """

    enabled: bool = False
    episodes: int = 0
    every_steps: int = 20

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"record.enabled must be true or false, got {self.enabled!r}")
        _non_negative_int("record.episodes", self.episodes)
        _positive_int("record.every_steps", self.every_steps)

    def records(self, episode: int) -> bool:
        """Whether episode index ``episode`` of a cell is recorded."""
        return self.enabled and (self.episodes == 0 or episode < self.episodes)


@dataclass
class ViewConfig:
    """Options of ``labelkit view``.

    point_stride: the depth point cloud keeps every this many pixels along each image
        axis (1 = every pixel; 2, the default, a quarter of them: 90,000 points for a
        704 x 512 sample, which keeps a 12-sample recording near 30 MB).
    max_points_depth_m: depth beyond this (metres along the optical axis) is left out of
        the point cloud; 0 keeps every valid pixel (the floor past the table included).
    """

    point_stride: int = 2
    max_points_depth_m: float = 0.0

    def __post_init__(self) -> None:
        _positive_int("point_stride", self.point_stride)
        if not (isinstance(self.max_points_depth_m, int | float) and self.max_points_depth_m >= 0):
            raise ValueError(
                f"max_points_depth_m must be a number >= 0, got {self.max_points_depth_m!r}"
            )
