"""A real RGB-D sensor's depth errors, applied to a clean (rendered) depth map.

``degrade_depth`` does what structured-light and stereo cameras do to depth:

- axial noise growing with distance, sigma(z) = a + b (z - z0)^2 (Nguyen et al.'s
  Kinect model), applied in disparity, which is then quantised to ``disparity_step_px``
  of a stereo / structured-light pair with ``baseline_m`` (steps grow with z^2);
- missing depth next to depth discontinuities (edge shadows, mixed pixels), on dark
  surfaces and on surfaces seen at grazing angles, and in random speckle holes.

The real-frame checks (``tests.fixtures.sensor_scenes``, ``benchmarks/bench_real.py``)
degrade their rendered box scenes with it, and the closed loop's stand-in segmenter with
``SensorModel.scaled`` (``labelkit.closed_loop.perception``, ``[eval.perception]
depth_noise``). All randomness comes from the ``np.random.Generator`` passed in.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class SensorModel:
    """Degradation parameters of ``degrade_depth``.

    noise_a, noise_b (m), noise_z0 (m): axial sigma(z) = a + b (z - z0)^2. baseline_m and
    disparity_step_px: the pair's baseline and its disparity resolution (pixels of the
    image degraded). edge_jump_m, edge_width_px, edge_drop: pixels within edge_width_px of
    a depth jump over edge_jump_m go missing with probability edge_drop. dark_gray,
    dark_drop: pixels darker than dark_gray (0-1) go missing with probability dark_drop.
    grazing_deg, grazing_drop: likewise for surfaces seen more than grazing_deg from
    their normal. speckle_density (holes per pixel), speckle_max_radius_px: random holes.
    """

    noise_a: float = 0.0012
    noise_b: float = 0.0019
    noise_z0: float = 0.4
    baseline_m: float = 0.05
    disparity_step_px: float = 0.125
    edge_jump_m: float = 0.01
    edge_width_px: int = 1
    edge_drop: float = 0.6
    dark_gray: float = 0.12
    dark_drop: float = 0.7
    grazing_deg: float = 75.0
    grazing_drop: float = 0.8
    speckle_density: float = 0.0015
    speckle_max_radius_px: int = 2

    def scaled(self, s: float) -> SensorModel:
        """The model with every error magnitude times ``s`` >= 0: the axial noise (a, b),
        the disparity step, the drop probabilities (capped at 1) and the speckle density;
        the thresholds that decide where holes may fall stay as they are."""
        if s < 0:
            raise ValueError(f"scale must be >= 0, got {s}")
        return dataclasses.replace(
            self,
            noise_a=self.noise_a * s,
            noise_b=self.noise_b * s,
            disparity_step_px=self.disparity_step_px * s,
            edge_drop=min(1.0, self.edge_drop * s),
            dark_drop=min(1.0, self.dark_drop * s),
            grazing_drop=min(1.0, self.grazing_drop * s),
            speckle_density=self.speckle_density * s,
        )


def degrade_depth(
    depth: np.ndarray, rgb: np.ndarray, k: np.ndarray, rng: np.random.Generator, sensor: SensorModel
) -> np.ndarray:
    """(H, W) float32 metres (0 = missing) -> the same with noise, quantisation and holes.

    rgb: (H, W, 3) uint8 (dark surfaces lose depth); k: (3, 3) float64 intrinsics, pixels
    (the focal length turns the baseline into disparity)."""
    valid = depth > 0
    drop = _edge_pixels(depth, sensor) & (rng.random(depth.shape) < sensor.edge_drop)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) / 255.0
    drop |= (gray < sensor.dark_gray) & (rng.random(depth.shape) < sensor.dark_drop)
    drop |= (_view_angle_deg(depth, k) > sensor.grazing_deg) & (
        rng.random(depth.shape) < sensor.grazing_drop
    )
    drop |= _speckles(depth.shape, rng, sensor)
    z = depth.astype(np.float64)
    sigma = sensor.noise_a + sensor.noise_b * (z - sensor.noise_z0) ** 2
    fb = k[0, 0] * sensor.baseline_m
    disparity = fb / np.where(valid, z, 1.0)
    disparity += rng.standard_normal(depth.shape) * sigma * disparity**2 / fb  # dz = z^2/fb dd
    if sensor.disparity_step_px > 0:
        disparity = np.round(disparity / sensor.disparity_step_px) * sensor.disparity_step_px
    noisy = np.where(valid & ~drop & (disparity > 0), fb / np.maximum(disparity, 1e-9), 0.0)
    return noisy.astype(np.float32)


def _edge_pixels(depth: np.ndarray, sensor: SensorModel) -> np.ndarray:
    """(H, W) bool: within ``edge_width_px`` of a jump larger than ``edge_jump_m``."""
    grown = cv2.dilate(depth, np.ones((3, 3), np.uint8))
    shrunk = cv2.erode(depth, np.ones((3, 3), np.uint8))
    jump = (grown - shrunk) > sensor.edge_jump_m
    if sensor.edge_width_px > 1:
        jump = (
            cv2.dilate(
                jump.astype(np.uint8),
                np.ones((3, 3), np.uint8),
                iterations=sensor.edge_width_px - 1,
            )
            > 0
        )
    return jump


def _view_angle_deg(depth: np.ndarray, k: np.ndarray) -> np.ndarray:
    """(H, W) angle in degrees between the surface normal (from depth gradients) and the view ray."""
    h, w = depth.shape
    rows, cols = np.mgrid[0:h, 0:w]
    z = depth.astype(np.float64)
    pts = np.stack([(cols - k[0, 2]) * z / k[0, 0], (rows - k[1, 2]) * z / k[1, 1], z], axis=-1)
    du = np.gradient(pts, axis=1)
    dv = np.gradient(pts, axis=0)
    normal = np.cross(du, dv)
    norm = np.linalg.norm(normal, axis=-1) * np.linalg.norm(pts, axis=-1)
    cos = np.abs((normal * pts).sum(axis=-1)) / np.where(norm > 0, norm, 1.0)
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def _speckles(shape: tuple[int, int], rng: np.random.Generator, sensor: SensorModel) -> np.ndarray:
    holes = np.zeros(shape, np.uint8)
    count = int(sensor.speckle_density * shape[0] * shape[1])
    rows = rng.integers(0, shape[0], size=count)
    cols = rng.integers(0, shape[1], size=count)
    radii = rng.integers(1, sensor.speckle_max_radius_px + 1, size=count)
    for r, c, rad in zip(rows, cols, radii, strict=True):
        cv2.circle(holes, (int(c), int(r)), int(rad), 1, thickness=-1)
    return holes > 0
