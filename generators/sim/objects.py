"""Object categories as pybullet-ready specs: one ``ObjectSpec`` per category of a set.

The sets themselves are data (TOML, ``generators.sim.object_sets``); this module holds
what a category becomes: its oriented box (``extent``), mass, frictions, scale range, its
true shape for the simulation (a box, primitive parts, or a mesh's collision hull) and its
look (a colour, a generated printed pattern, a texture or a textured mesh).

Mesh models get a fitted minimum-volume oriented box; the body is built in that box's
frame, so the pose pybullet reports *is* the recorded box pose. Box frame convention for
meshes: the box's z axis is the fitted axis closest to the mesh's z (YCB models stand
upright in their own frame), x is the longer of the other two, y = z x x. Primitive
shapes are built in their category's own frame, centred on their box. ``extent`` is (3,)
full edge lengths in metres along x, y, z.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import ConvexHull, QhullError

from generators.sim.shapes import Part, parts_inertia, round_axis
from priors.rotations import box_corners
from schemas.errors import InputError

MAX_HULL_VERTICES = 32
"""Collision hulls of mesh objects keep at most this many vertices (farthest-point
subset of the full hull): a 400-900 vertex hull makes contact generation ~10x slower
and jittery in piles, while 32 points keep a box-like object's shape within ~1-2 mm."""

TEXTURE_SIZE = 128
"""Edge of the generated category textures, pixels (one texture covers each box face)."""


@dataclass(frozen=True, eq=False)
class VisualSpec:
    """How an object looks.

    mesh: a textured OBJ, or None for the object's parts (``CollisionSpec.parts``), or the
    box of its extent when it has none.
    mesh_to_box: (4, 4) float64, T_box_mesh: maps mesh coordinates into the box frame.
    mesh_scale: factor applied to the mesh's coordinates before ``mesh_to_box``.
    rgba: colour multiplied with the texture, 0..1.
    texture: (S, S, 3) uint8 RGB image printed on every box face, or None.
    """

    mesh: Path | None = None
    mesh_to_box: np.ndarray = field(default_factory=lambda: np.eye(4))
    mesh_scale: float = 1.0
    rgba: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    texture: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class CollisionSpec:
    """How an object collides.

    vertices: (M, 3) float64, metres, box frame: pybullet builds their convex hull (meshes).
    parts: the primitives of the true shape in the box frame (cylinders, capsules,
    compounds; ``generators.sim.shapes``). Neither: the box of the object's extent.
    """

    vertices: np.ndarray | None = None
    parts: tuple[Part, ...] = ()


CATEGORY_RE = re.compile(r"^[a-z][a-z0-9_]*$")
"""Category names: lower-case words joined by underscores (they appear in prompts, cards
and file names)."""


@dataclass(frozen=True, eq=False)
class ObjectSpec:
    """One object category of a set.

    extent: (3,) metres, full edges of the object's box along its x, y, z axes: the
    oriented bounding box of its true shape (``collision``), centred at the body origin.
    mass: kg. The inertia is the solid box's (``box_inertia``), or the parts' (``parts_inertia``).
    friction: pybullet lateral friction coefficient, None for pybullet's default (0.5).
    rolling_friction: pybullet rolling friction (m: the lever arm of the resisting torque,
    times the other body's lateral friction), None for pybullet's default (0: none).
    scale_range: (low, high): each object of the category is scaled by a factor drawn from
    U(low, high) (``scaled``); (1, 1) draws nothing.
    """

    category: str
    extent: tuple[float, float, float]
    mass: float
    visual: VisualSpec
    collision: CollisionSpec
    friction: float | None = None
    rolling_friction: float | None = None
    scale_range: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        if not CATEGORY_RE.match(self.category):
            raise ValueError(
                f"category: {self.category!r} must be lower-case letters, digits and underscores"
            )
        if len(self.extent) != 3 or min(self.extent) <= 0:
            raise ValueError(
                f"{self.category}: extent must be 3 positive lengths, got {self.extent}"
            )
        if self.mass <= 0:
            raise ValueError(f"{self.category}: mass must be positive, got {self.mass}")
        if self.friction is not None and self.friction < 0:
            raise ValueError(f"{self.category}: friction must be >= 0, got {self.friction}")
        if self.rolling_friction is not None and self.rolling_friction < 0:
            raise ValueError(
                f"{self.category}: rolling_friction must be >= 0, got {self.rolling_friction}"
            )
        low, high = self.scale_range
        if not 0 < low <= high:
            raise ValueError(
                f"{self.category}: scale_range must be 0 < low <= high, got {self.scale_range}"
            )

    @property
    def inertia(self) -> np.ndarray:
        """(3,) float64, kg m^2: principal moments about the box axes."""
        if self.collision.parts:
            return parts_inertia(self.collision.parts, self.mass)
        return box_inertia(np.asarray(self.extent), self.mass)

    @property
    def round_axis(self) -> int | None:
        """The box axis a lone cylinder or capsule is round about (``shapes.round_axis``):
        the recorded box is levelled about it (``shapes.level_roll``); None otherwise."""
        return round_axis(self.collision.parts)

    @property
    def scales(self) -> bool:
        """Whether objects of this category draw a scale factor (``scale_range`` not (1, 1))."""
        return self.scale_range != (1.0, 1.0)

    def scaled(self, factor: float) -> ObjectSpec:
        """The category at ``factor`` times its size: every length times ``factor``, the
        mass times ``factor``^3 (the same density); the texture is not rescaled."""
        v, c = self.visual, self.collision
        to_box = v.mesh_to_box.copy()
        to_box[:3, 3] *= factor
        return replace(
            self,
            extent=tuple(factor * e for e in self.extent),
            mass=self.mass * factor**3,
            visual=replace(v, mesh_to_box=to_box, mesh_scale=v.mesh_scale * factor),
            collision=CollisionSpec(
                vertices=None if c.vertices is None else factor * c.vertices,
                parts=tuple(p.scaled(factor) for p in c.parts),
            ),
        )

    def silhouette_points(self) -> np.ndarray:
        """(M, 3) float64, metres, box frame: points whose convex hull is the object.

        The collision hull's vertices for meshes, the parts' outlines for primitive shapes
        (for a compound, the hull of its parts: a handle's opening counts as covered), the
        8 box corners otherwise; projecting them gives the object's unoccluded image
        silhouette (``render``).
        """
        if self.collision.vertices is not None:
            return self.collision.vertices
        if self.collision.parts:
            return np.concatenate([p.outline_points() for p in self.collision.parts])
        return box_corners(np.zeros(3), np.eye(3), self.extent)[0]


def box_inertia(extent: np.ndarray, mass: float) -> np.ndarray:
    """(3,) float64 kg m^2 principal moments of a solid box; extent (3,) full edges, metres."""
    sq = np.asarray(extent, dtype=np.float64) ** 2
    return mass / 12.0 * np.array([sq[1] + sq[2], sq[0] + sq[2], sq[0] + sq[1]])


# --- textures ------------------------------------------------------------------------------

PATTERNS = ("stripes", "dots", "checker", "diagonal", "grid")
"""Printed patterns a category's generated texture can carry."""


def pattern_texture(
    base: tuple[int, int, int],
    ink: tuple[int, int, int],
    pattern: str,
    size: int = TEXTURE_SIZE,
) -> np.ndarray:
    """(size, size, 3) uint8 RGB: the ``base`` colour with ``pattern`` printed in ``ink``.

    pybullet maps only part of the texture onto each face of a box (about a quarter of
    it in u and v, less under EGL), so every pattern repeats with a period of ``size / 16``: any face
    shows at least two periods.
    """
    if pattern not in PATTERNS:
        raise ValueError(f"pattern: must be one of {PATTERNS}, got {pattern!r}")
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


# --- meshes --------------------------------------------------------------------------------


def find_model_files(model: Path) -> tuple[Path, Path]:
    """(visual OBJ, collision OBJ) of a mesh model: an OBJ file (its own hull collides), or a
    model folder in the layout of ``shared/assets/ycb`` (``textured.obj`` +
    ``collision_hull.obj``) or of the YCB download (``google_16k/textured.obj``).

    Raises FileNotFoundError naming the path when no visual mesh is found.
    """
    if model.is_file():
        return model, model
    if not model.is_dir():
        raise FileNotFoundError(f"mesh {model} does not exist")
    visual = _first_existing(model / "textured.obj", model / "google_16k" / "textured.obj")
    if visual is None:
        raise FileNotFoundError(f"{model}: neither textured.obj nor google_16k/textured.obj exists")
    hull = model / "collision_hull.obj"
    return visual, hull if hull.is_file() else visual


def mesh_spec(
    category: str,
    model: Path,
    mass: float,
    collision_file: Path | None = None,
    **options,
) -> ObjectSpec:
    """An ``ObjectSpec`` of a mesh model (``find_model_files``), built in the box frame of
    its fitted minimum-volume oriented box, colliding as a ``MAX_HULL_VERTICES`` subset of
    its collision hull. ``mass``: kg, replaced by the folder's ``model.urdf`` mass when it
    has one (YCB's). ``options``: further ``ObjectSpec`` fields (friction, rolling_friction,
    scale_range)."""
    visual, hull_file = find_model_files(model)
    hull_path = collision_file or hull_file
    hull = solid_hull(read_obj_vertices(hull_path), hull_path)
    extent, box_to_mesh = fit_oriented_box(hull)
    mesh_to_box = np.linalg.inv(box_to_mesh)
    collision = farthest_points(hull, MAX_HULL_VERTICES)
    hull_box = collision @ mesh_to_box[:3, :3].T + mesh_to_box[:3, 3]
    return ObjectSpec(
        category=category,
        extent=tuple(float(x) for x in extent),
        mass=_urdf_mass(model / "model.urdf", mass) if model.is_dir() else mass,
        visual=VisualSpec(mesh=visual, mesh_to_box=mesh_to_box),
        collision=CollisionSpec(vertices=hull_box),
        **options,
    )


def _first_existing(*paths: Path) -> Path | None:
    return next((p for p in paths if p.is_file()), None)


def _urdf_mass(path: Path, default: float) -> float:
    """The base link's mass in a URDF (kg), else ``default``."""
    if not path.is_file():
        return default
    node = ET.parse(path).getroot().find("./link/inertial/mass")
    return default if node is None else float(node.get("value", default))


class MeshError(InputError, ValueError):
    """A mesh file of an object set cannot make a solid (one line naming the file)."""


def read_obj_vertices(path: Path) -> np.ndarray:
    """(M, 3) float64 vertex positions of a Wavefront OBJ file, in its own units (metres)."""
    rows = [line.split()[1:4] for line in path.read_text().splitlines() if line.startswith("v ")]
    if not rows:
        raise MeshError(f"{path}: no vertices")
    try:
        points = np.asarray(rows, dtype=np.float64)
    except ValueError:  # a short or non-numeric "v" line
        raise MeshError(f"{path}: a vertex line is not three numbers") from None
    if points.ndim != 2 or points.shape[1] != 3 or not np.isfinite(points).all():
        raise MeshError(f"{path}: every vertex needs three finite numbers")
    return points


def solid_hull(points: np.ndarray, path: Path) -> np.ndarray:
    """(K, 3) the convex-hull vertices of ``points`` (M, 3); ``MeshError`` when they span
    no volume (qhull's own message is many lines of its options)."""
    try:
        return points[ConvexHull(points).vertices]
    except (QhullError, ValueError):
        raise MeshError(
            f"{path}: its {len(points)} vertices span no volume (flat, a line or one point); "
            "an object needs a solid mesh"
        ) from None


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
