"""Model inputs and CenterNet targets from benchmark samples, and the data loaders.

``CenterNetTargets`` is the ``transform`` given to ``schemas.torch_dataset``: it runs
in the DataLoader workers and adds, to ``sample_arrays``' tensors, the stride-4
targets of the dense heads and the world-frame box rotations of the ordering head.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import DataLoader

from labelkit.ordermind.geometry import canonical_box_rotation, quat_to_matrix_np, rot6_np
from labelkit.ordermind.model import STRIDE
from schemas.records import SIM_CATEGORIES, Sample
from schemas.torch_dataset import Augment, BenchmarkDataset, StreamingBenchmark, sample_arrays

MIN_GAUSSIAN_RADIUS = 1
"""Heatmap cells; the smallest Gaussian splat radius (CenterNet clamps at 0; 1 is gentler on tiny images)."""


@dataclass
class DataConfig:
    """How benchmark rows become training batches.

    scale: image downscale factor in (0, 1] (1 = the benchmark's 1408 x 1024);
    batch_size: the global batch: with N data-parallel processes (``labelkit train
    --nproc N``) each trains batch_size / N rows of every step;
    num_workers: DataLoader worker processes per training process (the batches do not
    depend on it);
    max_objects: padded object slots per image (hard scenes have 60);
    min_visible_px: objects with fewer visible pixels get no detection target
    (they still keep their rank for the privileged model).
    """

    scale: float = 0.5
    batch_size: int = 4
    num_workers: int = 0
    max_objects: int = 64
    min_visible_px: int = 1
    augment: Augment | None = None
    categories: tuple[str, ...] = SIM_CATEGORIES

    def __post_init__(self) -> None:
        if not 0.0 < self.scale <= 1.0:
            raise ValueError(f"scale must be in (0, 1], got {self.scale}")
        for name in ("batch_size", "max_objects", "min_visible_px"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")
        self.categories = tuple(self.categories)


def gaussian_radius(h: float, w: float, min_overlap: float = 0.7) -> float:
    """CenterNet's radius (cells) so that a box shifted by it keeps IoU >= min_overlap."""
    b1, c1 = h + w, w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(b1**2 - 4 * c1)) / 2
    b2, c2 = 2 * (h + w), (1 - min_overlap) * w * h
    r2 = (b2 + math.sqrt(b2**2 - 16 * c2)) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (h + w), (min_overlap - 1) * w * h
    r3 = (b3 + math.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def draw_gaussian(heat: np.ndarray, cx: int, cy: int, radius: int) -> None:
    """Max-splat a Gaussian of ``radius`` cells at (cx, cy) into ``heat`` (h, w) in place."""
    sigma = (2 * radius + 1) / 6
    ys, xs = np.ogrid[-radius : radius + 1, -radius : radius + 1]
    g = np.exp(-(xs * xs + ys * ys) / (2 * sigma * sigma))
    h, w = heat.shape
    x0, x1, y0, y1 = (
        max(0, cx - radius),
        min(w, cx + radius + 1),
        max(0, cy - radius),
        min(h, cy + radius + 1),
    )
    patch = g[y0 - cy + radius : y1 - cy + radius, x0 - cx + radius : x1 - cx + radius]
    np.maximum(heat[y0:y1, x0:x1], patch, out=heat[y0:y1, x0:x1])


class CenterNetTargets:
    """``Sample`` -> ``sample_arrays`` plus targets; picklable for DataLoader workers.

    Adds obj_rot_world (M, 3, 3); heatmap (C, h, w) float32 with h, w = ceil(H / 4),
    ceil(W / 4); det_mask (M,) bool; det_ind (M,) int64 flat cell y * w + x; det_offset
    (M, 2) sub-cell offset of the projected centre; det_depth (M, 1) metres (camera z);
    det_log_size (M, 3) log metres; det_rot6 (M, 6) canonical camera-frame rotation.
    """

    def __init__(self, cfg: DataConfig) -> None:
        self.cfg = cfg

    def __call__(self, sample: Sample) -> dict:
        cfg = self.cfg
        out = sample_arrays(sample, cfg.max_objects, cfg.categories)
        m, n = cfg.max_objects, len(sample.objects)
        h, w = math.ceil(sample.height / STRIDE), math.ceil(sample.width / STRIDE)
        rot_world = np.tile(np.eye(3), (m, 1, 1))
        rot_world[:n] = quat_to_matrix_np(out["obj_quat_world"][:n])
        r_cw = sample.cam_to_world[:3, :3].T
        rot_cam = canonical_box_rotation(np.einsum("ij,njk->nik", r_cw, rot_world[:n]))
        heat = np.zeros((len(cfg.categories), h, w), np.float32)
        det = {
            "det_mask": np.zeros(m, bool), "det_ind": np.zeros(m, np.int64),
            "det_offset": np.zeros((m, 2), np.float32), "det_depth": np.zeros((m, 1), np.float32),
            "det_log_size": np.zeros((m, 3), np.float32), "det_rot6": np.zeros((m, 6), np.float32),
        }  # fmt: skip
        for i, o in enumerate(sample.objects):
            center = np.asarray(o.center_cam)
            if out["obj_class"][i] < 0 or o.visible_px < cfg.min_visible_px or center[2] <= 0:
                continue
            uv = (sample.intrinsics @ center)[:2] / center[2] / STRIDE  # cells
            cx, cy = int(np.floor(uv[0])), int(np.floor(uv[1]))
            if not (0 <= cx < w and 0 <= cy < h):
                continue
            x0, y0, x1, y1 = o.bbox_2d
            radius = max(
                MIN_GAUSSIAN_RADIUS, int(gaussian_radius((y1 - y0) / STRIDE, (x1 - x0) / STRIDE))
            )
            draw_gaussian(heat[out["obj_class"][i]], cx, cy, radius)
            det["det_mask"][i] = True
            det["det_ind"][i] = cy * w + cx
            det["det_offset"][i] = uv - (cx, cy)
            det["det_depth"][i] = center[2]
            det["det_log_size"][i] = np.log(np.maximum(o.extent, 1e-3))
            det["det_rot6"][i] = rot6_np(rot_cam[i])[0]
        out.update(det, heatmap=heat, obj_rot_world=rot_world.astype(np.float32))
        return out


def make_dataset(
    source: str | os.PathLike | list[Sample],
    cfg: DataConfig,
    seed: int,
    train: bool,
    streaming: bool = True,
) -> BenchmarkDataset | StreamingBenchmark:
    """Benchmark shards (streamed when ``streaming``) or in-memory samples, with targets."""
    transform = CenterNetTargets(cfg)
    augment = cfg.augment if train else None
    if streaming and isinstance(source, (str, os.PathLike)):
        return StreamingBenchmark(source, transform, augment, cfg.scale, seed, shuffle=train)
    return BenchmarkDataset(source, transform, augment, cfg.scale, seed)


def make_loader(dataset, cfg: DataConfig, seed: int, shuffle: bool) -> DataLoader:
    """A DataLoader over ``dataset``; a map-style dataset gets a ``ResumableSampler``
    (reachable as ``loader.sampler``) so that an epoch can restart mid-way."""
    g = torch.Generator().manual_seed(seed)  # worker seeds: never the global torch RNG
    kw = dict(batch_size=cfg.batch_size, num_workers=cfg.num_workers, generator=g)
    if isinstance(dataset, StreamingBenchmark):
        return DataLoader(dataset, **kw)
    return DataLoader(dataset, sampler=ResumableSampler(len(dataset), seed, shuffle), **kw)


def to_device(batch: dict, device: torch.device | str) -> dict:
    return {
        k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()
    }


class ResumableSampler(torch.utils.data.Sampler):
    """Indices of a map-style dataset: a permutation seeded by (seed, epoch), from ``start``."""

    def __init__(self, n: int, seed: int, shuffle: bool) -> None:
        self.n, self.seed, self.shuffle = n, seed, shuffle
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = int(epoch), int(start)

    def __iter__(self):
        order = np.arange(self.n)
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(self.n)
        return iter(order[self.start :].tolist())

    def __len__(self) -> int:
        return self.n - self.start
