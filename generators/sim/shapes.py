"""Primitive parts of an object's true shape: boxes, cylinders and capsules in its box frame.

A category's collision and visual geometry is one part (a cylindrical bottle) or a compound
of several (a bottle body with a handle). The recorded 3D box of the object is the
axis-aligned box of its parts in the object's own frame (``parts_box``): the oriented
bounding box the priors, the prompt and the model see, while the simulation and the
renderer keep the parts themselves.

Part frame conventions: a cylinder's or capsule's axis is its local z; ``size`` is (x, y, z)
full edges for a box and (diameter, length) for a cylinder or a capsule, where a capsule's
length runs tip to tip (its hemispherical caps included). Metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

PART_SHAPES = ("box", "cylinder", "capsule")

RIM_POINTS = 32
"""Points per circle when a round part's outline is sampled (silhouettes): the inscribed
32-gon of a 21 mm circle lies within 0.1 mm of it."""


def _finite(x: object) -> bool:
    """A real, finite number (not a bool, NaN or an infinity)."""
    return (
        isinstance(x, (int, float, np.integer, np.floating))
        and not isinstance(x, (bool, np.bool_))
        and math.isfinite(x)
    )


@dataclass(frozen=True)
class Part:
    """One primitive of an object's shape.

    shape: one of ``PART_SHAPES``. size: (3,) full edges (box) or (2,) diameter, length
    (cylinder, capsule), metres. position: (3,) metres, quat: (4,) xyzw: the part's frame in
    the object's box frame.
    """

    shape: str
    size: tuple[float, ...]
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        if self.shape not in PART_SHAPES:
            raise ValueError(f"shape: must be one of {PART_SHAPES}, got {self.shape!r}")
        want = 3 if self.shape == "box" else 2
        if len(self.size) != want or not all(_finite(s) and s > 0 for s in self.size):
            raise ValueError(f"size: a {self.shape} needs {want} positive lengths, got {self.size}")
        for name, n in (("position", 3), ("quat", 4)):
            value = getattr(self, name)
            if len(value) != n or not all(_finite(x) for x in value):
                raise ValueError(f"{name}: must be {n} finite numbers, got {value}")
        if self.shape == "capsule" and self.size[1] < self.size[0]:
            raise ValueError(
                f"size: a capsule's length {self.size[1]} m is shorter than its diameter"
            )

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) float64: the part's axes (columns) in the object's box frame."""
        return Rotation.from_quat(self.quat).as_matrix()

    def half_extents(self) -> np.ndarray:
        """(3,) float64 m: half edges of the part's axis-aligned box in the object frame.

        Exact for each shape: a box's rotated corners; for a cylinder of radius r and
        half-length h along the unit axis a, h |a_i| + r sqrt(1 - a_i^2); for a capsule,
        h' |a_i| + r with h' the half distance between its cap centres.
        """
        rot = self.rotation
        if self.shape == "box":
            return np.abs(rot) @ (0.5 * np.asarray(self.size))
        r, length = 0.5 * self.size[0], self.size[1]
        axis = rot[:, 2]
        if self.shape == "cylinder":
            return 0.5 * length * np.abs(axis) + r * np.sqrt(np.maximum(1.0 - axis**2, 0.0))
        return 0.5 * (length - 2.0 * r) * np.abs(axis) + r

    def outline_points(self) -> np.ndarray:
        """(M, 3) float64 m, object frame: points whose convex hull is the part (round
        parts sampled with ``RIM_POINTS`` per circle; a capsule's caps by three rings)."""
        rot, pos = self.rotation, np.asarray(self.position)
        if self.shape == "box":
            signs = np.array(np.meshgrid(*[[-1, 1]] * 3, indexing="ij")).reshape(3, -1).T
            local = 0.5 * signs * np.asarray(self.size)
        else:
            r, length = 0.5 * self.size[0], self.size[1]
            angles = np.linspace(0.0, 2.0 * math.pi, RIM_POINTS, endpoint=False)
            ring = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], 1)
            if self.shape == "cylinder":
                rings = [(r, 0.5 * length), (r, -0.5 * length)]
            else:
                h = 0.5 * length - r
                caps = [(s, t) for s in (1.0, -1.0) for t in (0.0, math.pi / 6, math.pi / 3)]
                rings = [(r * math.cos(t), s * (h + r * math.sin(t))) for s, t in caps]
            local = np.concatenate([ring * rad + (0.0, 0.0, z) for rad, z in rings])
            if self.shape == "capsule":
                local = np.vstack([local, [[0.0, 0.0, 0.5 * length], [0.0, 0.0, -0.5 * length]]])
        return local @ rot.T + pos

    def volume(self) -> float:
        """m^3 of the solid part."""
        if self.shape == "box":
            return float(np.prod(self.size))
        r, length = 0.5 * self.size[0], self.size[1]
        if self.shape == "cylinder":
            return math.pi * r * r * length
        return math.pi * r * r * (length - 2.0 * r) + 4.0 / 3.0 * math.pi * r**3

    def inertia(self, mass: float) -> np.ndarray:
        """(3, 3) float64 kg m^2: the solid part's inertia tensor about its own centre, in
        the object frame. A capsule uses the solid cylinder of its full length (its caps'
        inertia is within a few percent of that for the elongated capsules we model)."""
        if self.shape == "box":
            sq = np.asarray(self.size, dtype=np.float64) ** 2
            local = mass / 12.0 * np.array([sq[1] + sq[2], sq[0] + sq[2], sq[0] + sq[1]])
        else:
            r, length = 0.5 * self.size[0], self.size[1]
            side = mass * (3.0 * r * r + length * length) / 12.0
            local = np.array([side, side, 0.5 * mass * r * r])
        rot = self.rotation
        return rot @ np.diag(local) @ rot.T

    def scaled(self, factor: float) -> Part:
        """The part scaled about the object frame's origin by ``factor``."""
        return Part(
            self.shape,
            tuple(factor * s for s in self.size),
            tuple(factor * p for p in self.position),
            self.quat,
        )


def parts_box(parts: tuple[Part, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The axis-aligned box of ``parts`` in their common frame: centre (3,) and extent (3,)
    full edges, metres (exact, from ``Part.half_extents``)."""
    lo = np.min([np.asarray(p.position) - p.half_extents() for p in parts], axis=0)
    hi = np.max([np.asarray(p.position) + p.half_extents() for p in parts], axis=0)
    return 0.5 * (lo + hi), hi - lo


def centred(parts: tuple[Part, ...]) -> tuple[Part, ...]:
    """``parts`` moved so that their box (``parts_box``) is centred at the origin."""
    centre, _ = parts_box(parts)
    return tuple(
        Part(p.shape, p.size, tuple(float(x) for x in np.asarray(p.position) - centre), p.quat)
        for p in parts
    )


def round_axis(parts: tuple[Part, ...]) -> int | None:
    """The box axis about which a lone, centred cylinder or capsule is round (its own
    axis, when that lies along a box axis); None for boxes and compounds.

    Turning such an object's box about this axis gives the same object and an equally
    tight box, so the recorded box's roll about it is a free choice (``level_roll``)."""
    if len(parts) != 1 or parts[0].shape == "box" or np.any(np.abs(parts[0].position) > 1e-9):
        return None
    axis = np.abs(parts[0].rotation[:, 2])
    k = int(np.argmax(axis))
    return k if axis[k] > 1.0 - 1e-9 else None


LEVEL_TOLERANCE = 1e-6
"""|sin| of the angle between a round axis and the vertical below which the object counts
as standing: its roll then moves no face, and ``level_roll`` leaves the box as it is."""


def level_roll(quat: np.ndarray, axis: int) -> np.ndarray:
    """(4,) xyzw: the box of quaternion ``quat`` turned about its own ``axis`` (a
    ``round_axis``) by the smallest angle that puts one of its other two axes in the
    vertical plane through the round axis, so that a face looks as straight up as the
    axis allows.

    A lying cylinder's box then has a level top face, whatever the body's roll: the pick
    face and the surface tilt the priors, the prompt and the closed loop read from the
    box are the cylinder's highest line, as a fitted box of its points would have it.
    The turn is at most 45 degrees (the box has a quarter turn's symmetry about the axis),
    and a standing object's box is returned unchanged."""
    rot = Rotation.from_quat(quat)
    m = rot.as_matrix()
    a = m[:, axis]
    up = np.array([0.0, 0.0, 1.0]) - a[2] * a
    if np.linalg.norm(up) < LEVEL_TOLERANCE:
        return np.asarray(quat, dtype=np.float64)
    local = m.T @ up  # in the box frame, perpendicular to the round axis
    j, k = (axis + 1) % 3, (axis + 2) % 3  # e_axis x e_j = e_k
    angle = math.atan2(local[k], local[j])  # turning e_j by this about e_axis gives `up`
    angle -= (math.pi / 2.0) * round(angle / (math.pi / 2.0))  # nearest axis: |turn| <= 45 deg
    turn = np.zeros(3)
    turn[axis] = angle
    return (rot * Rotation.from_rotvec(turn)).as_quat()


def parts_inertia(parts: tuple[Part, ...], mass: float) -> np.ndarray:
    """(3,) float64 kg m^2: the diagonal of the compound's inertia tensor about the
    object frame's origin (the box centre, where pybullet puts the centre of mass).

    The mass is shared by the parts in proportion to their volumes (one uniform density);
    each part's tensor is moved to the origin by the parallel-axis theorem. The
    off-diagonal terms of an asymmetric compound are dropped: pybullet takes a diagonal
    in the body frame.
    """
    volumes = np.array([p.volume() for p in parts])
    total = np.zeros((3, 3))
    for part, share in zip(parts, volumes / volumes.sum(), strict=True):
        m = mass * share
        d = np.asarray(part.position)
        total += part.inertia(m) + m * (float(d @ d) * np.eye(3) - np.outer(d, d))
    return np.diag(total).copy()
