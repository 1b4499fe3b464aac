"""Object sets: what can be dropped into a scene, one ``ObjectSpec`` per category.

Two sets are registered in ``OBJECT_SETS``:

- ``primitives`` (the embedded default): boxes with the real YCB dimensions and masses
  of the five benchmark categories, each with its own base colour and printed pattern
  (a small generated texture) so a person or a VLM can tell the categories apart.
- ``ycb``: the YCB meshes from a folder the user points to, either the layout of
  ``shared/assets/ycb`` (``<NNN_name>/textured.obj`` + ``collision_hull.obj`` +
  ``model.urdf``) or the standard YCB download layout (``<NNN_name>/google_16k/textured.obj``).
  Each mesh gets a fitted minimum-volume oriented box; the body is built in that box's
  frame, so the pose pybullet reports *is* the recorded box pose.

Box frame convention (both sets): the box's z axis is the fitted axis closest to the
mesh's z (YCB models stand upright in their own frame), x is the longer of the other
two, y = z x x. ``extent`` is (3,) full edge lengths in metres along x, y, z.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import ConvexHull

from priors.rotations import CORNER_SIGNS
from schemas.records import SIM_CATEGORIES

YCB_BOXES: dict[str, tuple[tuple[float, float, float], float]] = {
    "cracker_box": ((0.1636, 0.0717, 0.2138), 0.453),
    "sugar_box": ((0.0921, 0.0452, 0.1762), 0.514),
    "pudding_box": ((0.1130, 0.0897, 0.0383), 0.187),
    "gelatin_box": ((0.0894, 0.0727, 0.0298), 0.097),
    "potted_meat_can": ((0.1015, 0.0573, 0.0834), 0.370),
}
"""Real YCB box of each category: (extent x, y, z in metres, mass in kg).

Extents are the minimum-volume oriented boxes of the YCB meshes (``fit_oriented_box``
on ``shared/assets/ycb``) in the box frame convention above; masses are YCB's."""

MAX_HULL_VERTICES = 32
"""Collision hulls of mesh objects keep at most this many vertices (farthest-point
subset of the full hull): a 400-900 vertex hull makes contact generation ~10x slower
and jittery in piles, while 32 points keep a box-like object's shape within ~1-2 mm."""

TEXTURE_SIZE = 128
"""Edge of the generated category textures, pixels (one texture covers each box face)."""

_PATTERNS: dict[str, tuple[tuple[int, int, int], tuple[int, int, int], str]] = {
    # category: (base RGB, print RGB, pattern)
    "cracker_box": ((200, 30, 30), (250, 220, 60), "stripes"),
    "sugar_box": ((240, 210, 40), (250, 250, 250), "dots"),
    "pudding_box": ((110, 65, 30), (230, 200, 150), "checker"),
    "gelatin_box": ((190, 50, 180), (250, 250, 250), "diagonal"),
    "potted_meat_can": ((30, 70, 190), (250, 200, 30), "grid"),
}


@dataclass(frozen=True, eq=False)
class VisualSpec:
    """How an object looks.

    mesh: a textured OBJ, or None for a box of the object's extent.
    mesh_to_box: (4, 4) float64, T_box_mesh: maps mesh coordinates into the box frame.
    rgba: colour multiplied with the texture, 0..1.
    texture: (S, S, 3) uint8 RGB image printed on every box face, or None.
    """

    mesh: Path | None = None
    mesh_to_box: np.ndarray = field(default_factory=lambda: np.eye(4))
    rgba: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    texture: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class CollisionSpec:
    """How an object collides.

    vertices: (M, 3) float64, metres, box frame: pybullet builds their convex hull;
    None collides as the box of the object's extent.
    """

    vertices: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class ObjectSpec:
    """One object category of a set.

    extent: (3,) metres, full edges of the object's box along its x, y, z axes.
    mass: kg. The inertia is the solid box's (``box_inertia``).
    """

    category: str
    extent: tuple[float, float, float]
    mass: float
    visual: VisualSpec
    collision: CollisionSpec

    def __post_init__(self) -> None:
        if self.category not in SIM_CATEGORIES:
            raise ValueError(f"category {self.category!r} is not one of {SIM_CATEGORIES}")
        if len(self.extent) != 3 or min(self.extent) <= 0:
            raise ValueError(
                f"{self.category}: extent must be 3 positive lengths, got {self.extent}"
            )
        if self.mass <= 0:
            raise ValueError(f"{self.category}: mass must be positive, got {self.mass}")

    @property
    def inertia(self) -> np.ndarray:
        """(3,) float64, kg m^2: principal moments about the box axes."""
        return box_inertia(np.asarray(self.extent), self.mass)

    def silhouette_points(self) -> np.ndarray:
        """(M, 3) float64, metres, box frame: points whose convex hull is the object.

        The collision hull's vertices for meshes, the 8 box corners otherwise; projecting
        them gives the object's unoccluded image silhouette (``render``).
        """
        if self.collision.vertices is not None:
            return self.collision.vertices
        return box_corners(np.asarray(self.extent))


def box_inertia(extent: np.ndarray, mass: float) -> np.ndarray:
    """(3,) float64 kg m^2 principal moments of a solid box; extent (3,) full edges, metres."""
    sq = np.asarray(extent, dtype=np.float64) ** 2
    return mass / 12.0 * np.array([sq[1] + sq[2], sq[0] + sq[2], sq[0] + sq[1]])


def box_corners(extent: np.ndarray) -> np.ndarray:
    """(8, 3) float64 corners of a box centred at the origin; extent (3,) full edges, metres."""
    return 0.5 * CORNER_SIGNS * np.asarray(extent, dtype=np.float64)


# --- primitives ----------------------------------------------------------------------------


def category_texture(category: str, size: int = TEXTURE_SIZE) -> np.ndarray:
    """(size, size, 3) uint8 RGB: the category's base colour with its printed pattern.

    pybullet maps only part of the texture onto each face of a box (about a quarter of
    it in u and v, less under EGL), so every pattern repeats with a period of ``size / 16``: any face
    shows at least two periods.
    """
    base, ink, pattern = _PATTERNS[category]
    img = np.empty((size, size, 3), dtype=np.uint8)
    img[:] = base
    rows, cols = np.mgrid[0:size, 0:size]
    period = max(size // 16, 4)
    r, c = rows % period, cols % period
    half = period // 2
    if pattern == "stripes":
        mask = r < period // 3
    elif pattern == "dots":
        mask = (r - half) ** 2 + (c - half) ** 2 < (period // 4) ** 2
    elif pattern == "checker":
        mask = (r < half) ^ (c < half)
    elif pattern == "diagonal":
        mask = (rows + cols) % period < half
    else:  # grid
        mask = (r < period // 6 + 1) | (c < period // 6 + 1)
    img[mask] = ink
    return img


def primitive_set(mesh_dir: Path | None = None) -> tuple[ObjectSpec, ...]:
    """The embedded default set: textured boxes with YCB extents and masses.

    ``mesh_dir`` is ignored (the set needs no files); ordered as ``SIM_CATEGORIES``.
    """
    return tuple(
        ObjectSpec(
            category=cat,
            extent=YCB_BOXES[cat][0],
            mass=YCB_BOXES[cat][1],
            visual=VisualSpec(texture=category_texture(cat)),
            collision=CollisionSpec(),
        )
        for cat in SIM_CATEGORIES
    )


# --- YCB meshes ----------------------------------------------------------------------------

_FOLDER_RE = re.compile(r"^\d{3}_(?P<category>[a-z_]+)$")


def ycb_set(mesh_dir: Path | None) -> tuple[ObjectSpec, ...]:
    """The five YCB categories from ``mesh_dir`` (ordered as ``SIM_CATEGORIES``).

    Raises FileNotFoundError naming the path when the folder, a category's folder or
    its ``textured.obj`` is missing.
    """
    meshes = find_ycb_meshes(mesh_dir)
    return tuple(_ycb_spec(cat, *meshes[cat]) for cat in SIM_CATEGORIES)


def find_ycb_meshes(mesh_dir: Path | str | None) -> dict[str, tuple[Path, Path]]:
    """category -> (its folder, its textured.obj) in a YCB folder; file checks only.

    Raises FileNotFoundError naming the path when the folder, a category's ``NNN_name``
    folder or its ``textured.obj`` (either layout) is missing.
    """
    if mesh_dir is None or str(mesh_dir) == "":
        raise FileNotFoundError("the 'ycb' object set needs mesh_dir: a folder of YCB models")
    root = Path(mesh_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"YCB mesh folder {root} does not exist")
    folders = _category_folders(root)
    found = {}
    for cat in SIM_CATEGORIES:
        folder = folders.get(cat)
        if folder is None:
            raise FileNotFoundError(f"{root}: no folder NNN_{cat} for category {cat!r}")
        visual = _first_existing(folder / "textured.obj", folder / "google_16k" / "textured.obj")
        if visual is None:
            raise FileNotFoundError(
                f"{folder}: neither textured.obj nor google_16k/textured.obj exists"
            )
        found[cat] = (folder, visual)
    return found


def _category_folders(root: Path) -> dict[str, Path]:
    found: dict[str, Path] = {}
    for sub in sorted(root.iterdir()):
        m = _FOLDER_RE.match(sub.name)
        if sub.is_dir() and m and m.group("category") in SIM_CATEGORIES:
            found.setdefault(m.group("category"), sub)
    return found


def _ycb_spec(category: str, folder: Path, visual: Path) -> ObjectSpec:
    hull_file = folder / "collision_hull.obj"
    points = read_obj_vertices(hull_file if hull_file.is_file() else visual)
    hull = points[ConvexHull(points).vertices]
    extent, box_to_mesh = fit_oriented_box(hull)
    mesh_to_box = np.linalg.inv(box_to_mesh)
    collision = farthest_points(hull, MAX_HULL_VERTICES)
    hull_box = collision @ mesh_to_box[:3, :3].T + mesh_to_box[:3, 3]
    return ObjectSpec(
        category=category,
        extent=tuple(float(x) for x in extent),
        mass=_urdf_mass(folder / "model.urdf", YCB_BOXES[category][1]),
        visual=VisualSpec(mesh=visual, mesh_to_box=mesh_to_box),
        collision=CollisionSpec(vertices=hull_box),
    )


def _first_existing(*paths: Path) -> Path | None:
    return next((p for p in paths if p.is_file()), None)


def _urdf_mass(path: Path, default: float) -> float:
    """The base link's mass in a URDF (kg), else ``default``."""
    if not path.is_file():
        return default
    node = ET.parse(path).getroot().find("./link/inertial/mass")
    return default if node is None else float(node.get("value", default))


def read_obj_vertices(path: Path) -> np.ndarray:
    """(M, 3) float64 vertex positions of a Wavefront OBJ file, in its own units (metres)."""
    rows = [line.split()[1:4] for line in path.read_text().splitlines() if line.startswith("v ")]
    if not rows:
        raise ValueError(f"{path}: no vertices")
    return np.asarray(rows, dtype=np.float64)


def farthest_points(points: np.ndarray, count: int) -> np.ndarray:
    """(min(M, count), 3) subset of ``points`` (M, 3) by farthest-point sampling.

    Starts from the point farthest from the centroid, then repeatedly adds the point
    farthest from those chosen: extreme points (a box's corners) come first.
    """
    if len(points) <= count:
        return points
    chosen = [int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(count - 1):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return points[chosen]


def fit_oriented_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-volume oriented box of a point set, searched over its hull's face normals.

    points: (M, 3) float64, metres, any frame (the mesh frame).
    Returns extent (3,) full edges along the box's x, y, z and T_mesh_box (4, 4): the box
    frame in the points' frame (box centre, axes as columns). For every hull face normal
    the points are projected onto the face's plane and the minimum-area rectangle found
    (rotating calipers, ``cv2.minAreaRect``); the smallest volume wins. A box with a face
    flush with a hull face is optimal for box-like objects, which is what we fit.
    """
    hull = ConvexHull(points)
    pts = points[hull.vertices]
    best_volume, best_normal = np.inf, np.array([0.0, 0.0, 1.0])
    for normal in _unique_normals(hull.equations[:, :3]):
        u, v = _plane_basis(normal)
        _, (w, h), _ = cv2.minAreaRect((pts @ np.stack([u, v], 1)).astype(np.float32))
        volume = float(w) * float(h) * float(np.ptp(pts @ normal))
        if volume < best_volume:
            best_volume, best_normal = volume, normal
    axes = _min_area_axes(pts, best_normal)
    # Extents and centre from the points themselves, for the chosen axes.
    local = pts @ axes
    lo, hi = local.min(axis=0), local.max(axis=0)
    return _canonical_box(axes, hi - lo, axes @ (0.5 * (lo + hi)))


def _min_area_axes(pts: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(3, 3) box axes (columns x, y, normal) whose x, y bound ``pts`` (M, 3) with the least
    area in the plane of ``normal``; float64 rotating calipers over the 2-D hull's edges."""
    u, v = _plane_basis(normal)
    flat = pts @ np.stack([u, v], 1)
    ring = flat[ConvexHull(flat).vertices]
    edges = np.roll(ring, -1, axis=0) - ring
    angles = np.arctan2(edges[:, 1], edges[:, 0])
    dirs = np.stack([np.cos(angles), np.sin(angles)], 1)  # (E, 2)
    along = ring @ dirs.T  # (V, E)
    across = ring @ np.stack([-dirs[:, 1], dirs[:, 0]], 1).T
    areas = np.ptp(along, axis=0) * np.ptp(across, axis=0)
    d = dirs[int(np.argmin(areas))]
    ax = d[0] * u + d[1] * v
    return np.stack([ax, np.cross(normal, ax), normal], 1)


def _unique_normals(normals: np.ndarray) -> np.ndarray:
    """Unit face normals (K, 3) with near-duplicates (coplanar triangles) dropped."""
    unit = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    _, first = np.unique(np.round(unit, 4), axis=0, return_index=True)
    return unit[np.sort(first)]


def _plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


def _canonical_box(
    axes: np.ndarray, ext: np.ndarray, centre: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Reorder box axes: z closest to the frame's z (pointing up), x the longer remaining one."""
    iz = int(np.argmax(np.abs(axes[2, :])))
    rest = [i for i in range(3) if i != iz]
    ix, iy = sorted(rest, key=lambda i: -ext[i])
    z = axes[:, iz] * np.sign(axes[2, iz])
    x = axes[:, ix]
    t = np.eye(4)
    t[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    t[:3, 3] = centre
    return np.array([ext[ix], ext[iy], ext[iz]]), t


ObjectSetLoader = Callable[[Path | None], tuple[ObjectSpec, ...]]

OBJECT_SETS: dict[str, ObjectSetLoader] = {
    "primitives": primitive_set,
    "ycb": ycb_set,
}
"""Registered object sets: name -> loader(mesh_dir). Adding a set is one entry here."""


def load_object_set(name: str, mesh_dir: Path | str | None = None) -> tuple[ObjectSpec, ...]:
    """The specs of a registered set, one per category in ``SIM_CATEGORIES`` order.

    Raises ValueError for an unknown set name, FileNotFoundError for missing mesh files.
    """
    if name not in OBJECT_SETS:
        raise ValueError(
            f"unknown object set {name!r}; known sets: {', '.join(sorted(OBJECT_SETS))}"
        )
    return OBJECT_SETS[name](None if mesh_dir in (None, "") else Path(mesh_dir))
