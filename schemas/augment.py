"""Training augmentation of a ``Sample``: a horizontal flip with every pose mirrored with
it, and colour jitter (numpy and scipy only; used by ``schemas.torch_dataset``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.records import Sample


@dataclass
class Augment:
    """Training augmentation; all image and pose changes are applied consistently.

    hflip_prob: probability of a horizontal image flip (= a mirrored scene: poses,
    boxes, intrinsics and the end effector mirrored with it). brightness / contrast /
    saturation: maximum relative change, drawn uniformly in [1 - x, 1 + x].
    """

    hflip_prob: float = 0.5
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2

    def __post_init__(self) -> None:
        if not 0.0 <= self.hflip_prob <= 1.0:
            raise ValueError(f"hflip_prob must be in [0, 1], got {self.hflip_prob}")
        for name in ("brightness", "contrast", "saturation"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        if rng.random() < self.hflip_prob:
            sample = hflip_sample(sample)
        factors = rng.uniform(-1.0, 1.0, size=3) * (self.brightness, self.contrast, self.saturation)
        return dataclasses.replace(sample, rgb=color_jitter(sample.rgb, 1.0 + factors))


def color_jitter(rgb: np.ndarray, factors: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> uint8 with brightness, contrast, saturation scaled by ``factors`` (3,)."""
    x = rgb.astype(np.float32) * factors[0]
    x = (x - x.mean()) * factors[1] + x.mean()
    gray = x @ np.array([0.299, 0.587, 0.114], np.float32)
    x = (x - gray[..., None]) * factors[2] + gray[..., None]
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def hflip_sample(sample: Sample) -> Sample:
    """Mirror image columns and every pose with them (camera x -> -x), keeping T_wc.

    The mirror in world is A = R_wc diag(-1, 1, 1) R_wc^T about the camera's y-z plane;
    a box rotation R becomes A R diag(-1, 1, 1) (proper again; a box is symmetric under
    flipping its x axis). Pixel x -> W - x (continuous), so cx -> W - cx and
    bbox x0, x1 -> W - x1, W - x0.
    """
    w = sample.width
    t_wc = sample.cam_to_world
    mirror_c = np.diag([-1.0, 1.0, 1.0])
    a = t_wc[:3, :3] @ mirror_c @ t_wc[:3, :3].T

    def point(p: np.ndarray) -> np.ndarray:
        return a @ (np.asarray(p) - t_wc[:3, 3]) + t_wc[:3, 3]

    def rot(quat: np.ndarray) -> Rotation:
        return Rotation.from_matrix(a @ Rotation.from_quat(quat).as_matrix() @ mirror_c)

    objects = []
    for o in sample.objects:
        r = rot(o.quat_world)
        x0, y0, x1, y1 = o.bbox_2d
        box = (0.0, 0.0, 0.0, 0.0) if x1 <= x0 else (w - x1, y0, w - x0, y1)
        cc = o.center_cam
        objects.append(
            dataclasses.replace(
                o,
                center_world=tuple(point(o.center_world)),
                quat_world=tuple(r.as_quat()),
                euler_world=tuple(r.as_euler("xyz")),
                center_cam=(-cc[0], cc[1], cc[2]),
                bbox_2d=box,
            )
        )
    k = sample.intrinsics.copy()
    k[0, 2] = w - k[0, 2]
    ee = sample.ee_pose
    ee_new = np.concatenate([point(ee[:3]), rot(ee[3:7]).as_quat()])
    return dataclasses.replace(
        sample,
        rgb=np.ascontiguousarray(sample.rgb[:, ::-1]),
        depth=np.ascontiguousarray(sample.depth[:, ::-1]),
        instances=np.ascontiguousarray(sample.instances[:, ::-1]),
        intrinsics=k,
        ee_pose=ee_new,
        objects=objects,
    )
