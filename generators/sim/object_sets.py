"""Object sets as data: a TOML list of categories, each with its shape, size, mass and look.

A set is the ``categories`` array of a TOML file (the registered sets live in
``generators/sim/sets/``; a config may name any other file) or the ``objects`` array of a
``[generate.sim]`` / ``[eval.scene]`` table (``object_set = "inline"``). One category::

    [[categories]]
    name = "tea_box"            # any lower-case name: categories are open strings
    shape = "box"               # box | cylinder | capsule | compound | mesh
    size = [0.07, 0.07, 0.07]   # box: x, y, z full edges; cylinder, capsule: diameter, length (m)
    mass = 0.1                  # kg, at scale 1
    friction = 0.5              # optional: pybullet lateral friction (default: pybullet's 0.5)
    rolling_friction = 0.001    # optional: pybullet rolling friction, m (default: none, but
                                # ``ROUND_ROLLING_FRICTION`` for a cylinder or a capsule)
    color = [40, 120, 60]       # RGB 0..255
    pattern = "stripes"         # optional printed pattern (``objects.PATTERNS``) in ``ink``
    ink = [250, 250, 250]
    texture = "tea.png"         # optional image printed on the faces instead
    scale_range = [0.8, 1.2]    # optional: each object scaled by U(low, high); mass by the cube

A ``compound`` gives ``parts = [{ shape, size, position = [x, y, z], rpy_deg = [r, p, y] }]``
(each a box, cylinder or capsule, metres and degrees, in the category's frame; the
compound is re-centred on its box). A ``mesh`` gives ``mesh`` (an OBJ file, or a model
folder: ``objects.find_model_files``; glob patterns take the first match in sorted order)
and optionally ``collision`` (its collision hull, an OBJ); paths are relative to the
``mesh_dir`` of the config, else to the set file's folder.

Registered sets (``OBJECT_SETS``): ``primitives`` (the embedded default, textured boxes with
the real YCB extents and masses), ``ycb`` (the YCB meshes of those five categories from
``mesh_dir``) and ``generalisation`` (the paper's five unseen objects of its Table 10).
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from generators.sim.objects import (
    CATEGORY_RE,
    PATTERNS,
    CollisionSpec,
    ObjectSpec,
    VisualSpec,
    find_model_files,
    mesh_spec,
    pattern_texture,
)
from generators.sim.shapes import Part, centred, parts_box

SHAPES = ("box", "cylinder", "capsule", "compound", "mesh")

SETS_DIR = Path(__file__).parent / "sets"

OBJECT_SETS: dict[str, Path] = {
    "primitives": SETS_DIR / "primitives.toml",
    "ycb": SETS_DIR / "ycb.toml",
    "generalisation": SETS_DIR / "generalisation.toml",
}
"""Registered object sets: name -> its TOML file. Adding a set is one file and one entry."""

ROUND_ROLLING_FRICTION = 1e-3
"""pybullet rolling friction (m) of ``cylinder`` and ``capsule`` categories that set none.

Without it a cylinder or capsule lying on its side is never at rest: the contact solver
alone sets it rolling (a 11 mm pen put down at rest on the tray floor reached 0.3 m/s,
sinking 2.5 mm into it, and a 6 cm bottle nudged at 5 cm/s sped up), so settles time
out and a pick aims where the object was. pybullet resists rolling with a torque of up to
this lever arm times the other body's lateral friction times the normal force (0.5 mm
on the default 0.5). Chosen for the engine, not measured: at 2e-4 a pen nudged at 0.2 m/s
still sank 2.4 mm and rolled for 1.7 s; at 5e-4 and 1e-3 every pen and bottle of the
generalisation set stops (1e-3: a pen nudged at 0.2 m/s within 0.25 s, a bottle within
2.2 s). Compounds (flat faces) and meshes keep pybullet's default, no resistance."""

INLINE = "inline"
"""``object_set`` value that takes the categories from the config table's ``objects``."""


@dataclass
class PartConfig:
    """One part of a compound: ``shape`` box / cylinder / capsule, ``size`` as the category's,
    ``position`` (3,) m and ``rpy_deg`` (3,) degrees (extrinsic xyz) in the category frame."""

    shape: str
    size: list[float]
    position: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    rpy_deg: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])

    def __post_init__(self) -> None:
        for name in ("position", "rpy_deg"):
            value = getattr(self, name)
            if not isinstance(value, list) or len(value) != 3 or not all(map(_number, value)):
                raise ValueError(f"{name}: must be 3 finite numbers, got {value}")
        if not isinstance(self.size, list) or not all(map(_number, self.size)):
            raise ValueError(f"size: must be finite positive numbers, got {self.size}")
        self.part()  # validates shape and size

    def part(self) -> Part:
        quat = Rotation.from_euler("xyz", self.rpy_deg, degrees=True).as_quat()
        return Part(
            self.shape,
            tuple(float(s) for s in self.size),
            tuple(float(p) for p in self.position),
            tuple(float(q) for q in quat),
        )


@dataclass
class CategoryConfig:
    """One category of an object set (the fields of the module docstring's example)."""

    name: str
    shape: str
    mass: float
    size: list[float] = field(default_factory=list)
    parts: list[PartConfig] = field(default_factory=list)
    mesh: str = ""
    collision: str = ""
    friction: float | None = None
    rolling_friction: float | None = None
    color: list[int] = field(default_factory=lambda: [255, 255, 255])
    pattern: str = ""
    ink: list[int] = field(default_factory=lambda: [255, 255, 255])
    texture: str = ""
    scale_range: list[float] = field(default_factory=lambda: [1.0, 1.0])

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not CATEGORY_RE.match(self.name):
            raise ValueError(
                f"name: {self.name!r} must be lower-case letters, digits and underscores"
            )
        if self.shape not in SHAPES:
            raise ValueError(f"shape: must be one of {SHAPES}, got {self.shape!r}")
        if not _number(self.mass) or self.mass <= 0:
            raise ValueError(f"mass: must be a positive number of kg, got {self.mass!r}")
        self.parts = [p if isinstance(p, PartConfig) else _part(p) for p in self.parts]
        if self.shape in ("box", "cylinder", "capsule"):
            if not isinstance(self.size, list) or not all(map(_number, self.size)):
                raise ValueError(f"size: must be finite positive numbers, got {self.size}")
            Part(self.shape, tuple(self.size))  # validates the size
        elif self.size:
            raise ValueError(f"size: a {self.shape} takes no size (its parts or mesh give it)")
        if (self.shape == "compound") != bool(self.parts):
            raise ValueError("parts: a compound needs parts; only a compound has them")
        if (self.shape == "mesh") != bool(self.mesh):
            raise ValueError("mesh: a mesh category needs a mesh; only a mesh has one")
        if self.collision and self.shape != "mesh":
            raise ValueError("collision: only a mesh category takes a collision hull file")
        if self.friction is not None and (not _number(self.friction) or self.friction < 0):
            raise ValueError(f"friction: must be a number >= 0, got {self.friction!r}")
        rolling = self.rolling_friction
        if rolling is not None and (not _number(rolling) or rolling < 0):
            raise ValueError(f"rolling_friction: must be a number >= 0 (m), got {rolling!r}")
        for name in ("color", "ink"):
            rgb = getattr(self, name)
            if len(rgb) != 3 or not all(isinstance(c, int) and 0 <= c <= 255 for c in rgb):
                raise ValueError(f"{name}: must be 3 integers in 0..255, got {rgb}")
        if self.pattern and self.pattern not in PATTERNS:
            raise ValueError(f"pattern: must be one of {PATTERNS}, got {self.pattern!r}")
        if self.pattern and self.texture:
            raise ValueError("texture: give a texture file or a pattern, not both")
        lo_hi = self.scale_range
        if len(lo_hi) != 2 or not all(_number(x) for x in lo_hi) or not 0 < lo_hi[0] <= lo_hi[1]:
            raise ValueError(f"scale_range: must be [low, high] with 0 < low <= high, got {lo_hi}")


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _part(table: dict) -> PartConfig:
    return PartConfig(**_known_keys(PartConfig, table, "parts"))


def _known_keys(cls, table: dict, where: str) -> dict:
    if not isinstance(table, dict):
        raise ValueError(f"{where}: must be a table, got {table!r}")
    unknown = sorted(set(table) - {f.name for f in fields(cls)})
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown}")
    return table


def parse_categories(tables: list[dict], where: str) -> list[CategoryConfig]:
    """Validated ``CategoryConfig`` of each table; ValueError naming ``where``, the
    category and the field (one line) on the first problem."""
    if not isinstance(tables, list) or not tables:
        raise ValueError(f"{where}: an object set needs at least one category")
    out = []
    for k, table in enumerate(tables):
        label = f"{where}[{k}]"
        if isinstance(table, dict) and isinstance(table.get("name"), str):
            label = f"{where}.{table['name']}"
        try:
            out.append(CategoryConfig(**_known_keys(CategoryConfig, table, "category")))
        except TypeError as e:  # a required key is missing
            raise ValueError(f"{label}: {e}") from None
        except ValueError as e:
            raise ValueError(f"{label}.{e}") from None
    names = [c.name for c in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"{where}: categories named twice: {dup}")
    return out


def read_set_file(path: Path) -> list[CategoryConfig]:
    """The categories of an object-set TOML file (its ``categories`` array)."""
    if not path.is_file():
        raise ValueError(f"object set file {path} does not exist")
    with path.open("rb") as f:
        try:
            data = tomllib.load(f)
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{path}: {e}") from None
    unknown = sorted(set(data) - {"categories", "description"})
    if unknown:
        raise ValueError(f"{path}: unknown keys {unknown}")
    return parse_categories(data.get("categories", []), path.name)


def set_source(object_set: str, objects: list[dict]) -> tuple[list[CategoryConfig], Path | None]:
    """(categories, the folder relative paths start from when no mesh_dir is given) of a
    config's ``object_set`` (a registered name, a ``.toml`` file or ``"inline"``) and its
    inline ``objects``. ValueError (one line, naming the field) when either is wrong."""
    if object_set == INLINE:
        return parse_categories(objects, "objects"), None
    if objects:
        raise ValueError(f"objects: inline categories need object_set = {INLINE!r}")
    if object_set in OBJECT_SETS:
        return read_set_file(OBJECT_SETS[object_set]), None
    if object_set.endswith(".toml"):
        path = Path(object_set)
        return read_set_file(path), path.parent
    known = ", ".join(sorted(OBJECT_SETS))
    raise ValueError(
        f"unknown object set {object_set!r}; known sets: {known} (or a .toml file, or {INLINE!r})"
    )


def object_set_hash_key(object_set: str) -> str | dict:
    """What a config hash takes for ``object_set``: a registered name or ``"inline"`` as
    it is (the inline tables are hashed as the ``objects`` field), a set file as its path
    and the sha256 of its parsed categories (``CategoryConfig`` with every default filled
    in), so editing the file's categories changes the hash and comments or layout do not.
    Mesh and texture files the set names are not read. A file that does not parse keys as
    its path alone (the config check reports it)."""
    if object_set == INLINE or object_set in OBJECT_SETS or not object_set.endswith(".toml"):
        return object_set
    try:
        categories = read_set_file(Path(object_set))
    except ValueError:
        return object_set
    blob = json.dumps([asdict(c) for c in categories], sort_keys=True, separators=(",", ":"))
    return {"file": object_set, "sha256": hashlib.sha256(blob.encode()).hexdigest()}


def load_object_set(
    object_set: str, mesh_dir: Path | str | None = None, objects: list[dict] | None = None
) -> tuple[ObjectSpec, ...]:
    """The specs of an object set, one per category in the set's order.

    object_set: a name in ``OBJECT_SETS``, a path to a set's TOML file, or ``"inline"``
    with ``objects`` (the category tables). mesh_dir: where mesh paths start.
    Raises ValueError for an unknown set or a bad category, FileNotFoundError for
    missing mesh or texture files.
    """
    categories, base = set_source(object_set, list(objects or []))
    root = Path(mesh_dir) if mesh_dir not in (None, "") else base
    return tuple(category_spec(c, root) for c in categories)


def category_spec(cat: CategoryConfig, root: Path | None) -> ObjectSpec:
    """The ``ObjectSpec`` of one category; mesh and texture paths relative to ``root``."""
    rolling = cat.rolling_friction
    if rolling is None and cat.shape in ("cylinder", "capsule"):
        rolling = ROUND_ROLLING_FRICTION
    options = {
        "friction": None if cat.friction is None else float(cat.friction),
        "rolling_friction": None if rolling is None else float(rolling),
        "scale_range": (float(cat.scale_range[0]), float(cat.scale_range[1])),
    }
    if cat.shape == "mesh":
        return mesh_spec(
            cat.name,
            resolve_path(cat.mesh, root, cat.name),
            float(cat.mass),
            resolve_path(cat.collision, root, cat.name) if cat.collision else None,
            **options,
        )
    if cat.shape == "box":
        parts: tuple[Part, ...] = ()
        extent = tuple(float(s) for s in cat.size)
    else:
        raw = (
            (Part(cat.shape, tuple(float(s) for s in cat.size)),)
            if cat.shape != "compound"
            else tuple(p.part() for p in cat.parts)
        )
        parts = centred(raw)
        extent = tuple(float(e) for e in parts_box(parts)[1])
    return ObjectSpec(
        category=cat.name,
        extent=extent,
        mass=float(cat.mass),
        visual=_visual(cat, root),
        collision=CollisionSpec(parts=parts),
        **options,
    )


def _visual(cat: CategoryConfig, root: Path | None) -> VisualSpec:
    """A printed pattern or texture on a white body, else the plain colour."""
    if cat.pattern:
        return VisualSpec(texture=pattern_texture(tuple(cat.color), tuple(cat.ink), cat.pattern))
    if cat.texture:
        path = resolve_path(cat.texture, root, cat.name)
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise FileNotFoundError(f"{cat.name}: texture {path} is not a readable image")
        return VisualSpec(texture=cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    rgba = (*(c / 255.0 for c in cat.color), 1.0)
    return VisualSpec(rgba=rgba)


def resolve_path(pattern: str, root: Path | None, category: str) -> Path:
    """``pattern`` (a path, or a glob: the first match in sorted order) relative to ``root``
    (absolute paths as they are); FileNotFoundError naming both when nothing matches."""
    path = Path(pattern)
    if not path.is_absolute():
        if root is None:
            raise FileNotFoundError(
                f"{category}: mesh_dir is needed to find {pattern!r} (a folder of models)"
            )
        if not root.is_dir():
            raise FileNotFoundError(f"{category}: mesh folder {root} does not exist")
        path = root / pattern
    if any(ch in pattern for ch in "*?["):
        matches = sorted(path.parent.glob(path.name))
        if not matches:
            raise FileNotFoundError(f"{path.parent}: nothing matches {path.name} for {category!r}")
        return matches[0]
    return path


def check_object_set(object_set: str, objects: list[dict], mesh_dir: str) -> None:
    """Config-time check of a set (no meshes read): ValueError prefixed ``object_set:``,
    ``objects:`` or ``mesh_dir:`` with the problem, one line."""
    try:
        categories, base = set_source(object_set, list(objects))
    except ValueError as e:
        msg = str(e)
        prefix = "" if msg.startswith(("objects", "object_set")) else "object_set: "
        raise ValueError(prefix + msg) from None
    root = Path(mesh_dir) if mesh_dir else base
    if mesh_dir and not Path(mesh_dir).is_dir():
        raise ValueError(f"mesh_dir: folder {mesh_dir} does not exist")
    for cat in categories:
        for name in ("mesh", "collision", "texture"):
            value = getattr(cat, name)
            if not value:
                continue
            try:
                path = resolve_path(value, root, cat.name)
                if name == "mesh":
                    find_model_files(path)
                elif not path.is_file():
                    raise FileNotFoundError(f"{cat.name}: {name} file {path} does not exist")
            except FileNotFoundError as e:
                raise ValueError(f"mesh_dir: {e}") from None


def category_names(object_set: str, objects: list[dict] | None = None) -> tuple[str, ...]:
    """The category names of a set, in order (no files read beyond the set's TOML)."""
    return tuple(c.name for c in set_source(object_set, list(objects or []))[0])


def scale_factors(specs: list[ObjectSpec], rng: np.random.Generator) -> list[float]:
    """One scale factor per spec: U(low, high) from ``rng`` for the categories that scale,
    1.0 (drawing nothing) for the others, so sets without scale ranges keep their streams."""
    return [float(rng.uniform(*s.scale_range)) if s.scales else 1.0 for s in specs]


def scene_object_set(scene) -> tuple[ObjectSpec, ...]:
    """The object set of a ``SimConfig`` (its ``object_set``, ``mesh_dir`` and ``objects``)."""
    return load_object_set(scene.object_set, scene.mesh_dir or None, scene.objects)
