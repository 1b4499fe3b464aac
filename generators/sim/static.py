"""The static part of a generated scene: the physics settings, the table, the floor and
the tray (``SimConfig.support``).

The table collides over ``TABLE_HALF_EXTENT`` and is drawn over the camera's whole view
of the table plane (``table_view_half_extent``), so no image shows the floor. World
frame, z up, table top at z = 0 (a tray's floor top, when there is one), metres.
"""

from __future__ import annotations

from generators.bullet import BulletClient
from generators.sim.config import SimConfig, view_half_extents
from generators.sim.shapes import Part
from priors.workspace import FLOOR_Z, TABLE_HALF_EXTENT, TABLE_THICKNESS

TIME_STEP = 1.0 / 240.0
"""Physics time step (s): pybullet's default, fixed for determinism."""

GRAVITY = 9.81
"""m/s^2, along world -z."""

TABLE_RGBA = (0.78, 0.72, 0.62, 1.0)
FLOOR_RGBA = (0.25, 0.25, 0.27, 1.0)
FLOOR_HALF_EXTENT = 3.0
"""Half side (m) of the floor slab; larger than anything the camera sees."""

TABLE_VIEW_MARGIN = 0.05
"""The drawn table reaches this fraction beyond the camera's view of the table plane."""


def add_static_scene(client: BulletClient, cfg: SimConfig) -> tuple[int, ...]:
    """The generator's physics settings, support and floor in a fresh ``client``; their
    body ids (table or tray first). For worlds rebuilt from a pose snapshot (the eval's
    scene cache)."""
    _configure_physics(client, cfg)
    return _add_table_and_floor(client, cfg)


def _configure_physics(client: BulletClient, cfg: SimConfig) -> None:
    client.setPhysicsEngineParameter(
        fixedTimeStep=TIME_STEP,
        numSolverIterations=cfg.solver_iterations,
        deterministicOverlappingPairs=1,
        numSubSteps=0,
    )
    client.setGravity(0.0, 0.0, -GRAVITY)


def _add_table_and_floor(client: BulletClient, cfg: SimConfig) -> tuple[int, ...]:
    """Static table (top face at z = 0) and floor (top at ``FLOOR_Z``); their body ids,
    the tray's first (``add_tray``) when ``cfg.support`` is ``tray``.

    The table collides over ``TABLE_HALF_EXTENT`` but is drawn over ``table_view_half_extent``
    of the camera, so every pixel that sees past the pile sees the table top (depth =
    camera height), never the floor below it. The floor stays for objects that fall off.
    Under a tray the table's top is the tray floor's bottom (z = -wall thickness).
    """
    col_half = (TABLE_HALF_EXTENT, TABLE_HALF_EXTENT, TABLE_THICKNESS / 2)
    view = table_view_half_extent(cfg.width, cfg.height, cfg.fov_y_deg)
    top = -cfg.tray_wall_thickness if cfg.support == "tray" else 0.0
    table = _static_box(
        client, col_half, top - TABLE_THICKNESS / 2, TABLE_RGBA, (view, view, TABLE_THICKNESS / 2)
    )
    floor = _static_box(
        client,
        (FLOOR_HALF_EXTENT, FLOOR_HALF_EXTENT, TABLE_THICKNESS / 2),
        FLOOR_Z - TABLE_THICKNESS / 2,
        FLOOR_RGBA,
    )
    if cfg.support == "tray":
        return add_tray(client, cfg), table, floor
    return table, floor


def tray_parts(cfg: SimConfig) -> tuple[Part, ...]:
    """The tray's floor and four walls as boxes, world frame (m): the floor's top face at
    z = 0 spans the inner square and the walls' feet; each wall stands on the floor's rim."""
    t, h = cfg.tray_wall_thickness, cfg.tray_wall_height
    outer = 2.0 * cfg.tray_outer_half_extent
    mid = 0.5 * cfg.tray_inner_size + 0.5 * t  # wall centre line
    floor = Part("box", (outer, outer, t), (0.0, 0.0, -0.5 * t))
    walls = [Part("box", (outer, t, h), (0.0, sign * mid, 0.5 * h)) for sign in (-1.0, 1.0)] + [
        Part("box", (t, outer - 2.0 * t, h), (sign * mid, 0.0, 0.5 * h)) for sign in (-1.0, 1.0)
    ]
    return (floor, *walls)


def add_tray(client: BulletClient, cfg: SimConfig) -> int:
    """A static tray (``tray_parts``) in ``cfg.tray_color``; its body id."""
    parts = tray_parts(cfg)
    halves = [[0.5 * x for x in p.size] for p in parts]
    frames = [list(p.position) for p in parts]
    rgba = [*(c / 255.0 for c in cfg.tray_color), 1.0]
    col = client.createCollisionShapeArray(
        shapeTypes=[client.GEOM_BOX] * len(parts),
        halfExtents=halves,
        collisionFramePositions=frames,
    )
    vis = client.createVisualShapeArray(
        shapeTypes=[client.GEOM_BOX] * len(parts),
        halfExtents=halves,
        visualFramePositions=frames,
        rgbaColors=[rgba] * len(parts),
    )
    return client.createMultiBody(0.0, col, vis, basePosition=(0.0, 0.0, 0.0))


def table_view_half_extent(width: int, height: int, fov_y_deg: float) -> float:
    """Half side (m) of the drawn table: the collision table's, or the top-down camera's
    view of the plane z = 0 (``view_half_extents``), whichever is larger, plus
    ``TABLE_VIEW_MARGIN``. At 1408 x 1024 and 57 degrees the camera sees +-0.75 m x
    +-0.54 m of the table plane, past the 1 m table's sides."""
    half_x, half_y = view_half_extents(width, height, fov_y_deg, 0.0)
    return max(TABLE_HALF_EXTENT, max(half_x, half_y) * (1.0 + TABLE_VIEW_MARGIN))


def _static_box(
    client: BulletClient,
    half: tuple[float, float, float],
    z: float,
    rgba,
    visual_half: tuple[float, float, float] | None = None,
) -> int:
    """A static box centred at (0, 0, z): collision ``half`` (m), drawn ``visual_half``."""
    col = client.createCollisionShape(client.GEOM_BOX, halfExtents=half)
    vis = client.createVisualShape(client.GEOM_BOX, halfExtents=visual_half or half, rgbaColor=rgba)
    return client.createMultiBody(0.0, col, vis, basePosition=(0.0, 0.0, z))
