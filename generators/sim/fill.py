"""Scenes that start with every object in reach: the builder shared by the benchmark's
generator and the closed-loop evaluation.

``build_scene`` drops objects over the drop area (``DROP_HALF_EXTENT``), and piles spill:
some objects settle on the table outside the reachable workspace W (``|x|, |y| <=
WORKSPACE_HALF_EXTENT``, ``z >= WORKSPACE_MIN_Z``). ``fill_workspace`` takes those out
and drops replacements over the middle of the table, round after round, until the
settled scene holds its full count with every centre inside W (or the rounds run out).
``build_workspace_scene`` is the two in sequence, numbered 1..N in creation order: the
generator calls it with ``SimConfig.workspace_fill_rounds`` and the evaluation's
``GeneratedScenes`` with its ``fill_rounds``, so the benchmark and the yardstick start
from the same kind of world.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from generators.bullet import BulletClient
from generators.sim import scene as sim_scene
from generators.sim.config import SimConfig
from generators.sim.object_sets import scale_factors
from generators.sim.objects import ObjectSpec
from priors.geometry import rim_offsets
from priors.workspace import in_workspace

FILL_HALF_EXTENT = 0.28
"""Replacement objects drop over |x|, |y| <= this (m), well inside W, onto the pile."""

FILL_MARGIN = 0.01
"""While filling, an object counts as outside W when its centre is within this (m) of
W's side: settled piles creep a few millimetres, and the start must hold every object."""

FILL_WAVE = 6
"""Replacements dropped together (at non-overlapping columns), then a short settle."""

FILL_CANDIDATES = 24
"""Candidate drop columns per replacement; the lowest clear of the wave's others wins."""

FILL_GAP = 0.01
"""Clearance (m) between replacement bounding spheres and above the pile top."""


def build_workspace_scene(
    client: BulletClient,
    cfg: SimConfig,
    count: int,
    rng: np.random.Generator,
    specs: Sequence[ObjectSpec],
    fill_rounds: int,
) -> sim_scene.SimScene:
    """``build_scene`` then, when ``fill_rounds`` > 0, ``fill_workspace``; the objects are
    numbered 1..N in creation order. All randomness comes from ``rng``, in that order, so
    the same seed gives the same scene. ``fill_rounds`` = 0 is the plain drop (objects
    outside W stay)."""
    scene = sim_scene.build_scene(client, cfg, count, rng, specs)
    if fill_rounds:
        fill_workspace(scene, cfg, specs, count, rng, fill_rounds)
    for number, obj in enumerate(scene.objects, start=1):
        obj.object_id = number
    return scene


def fill_workspace(
    scene: sim_scene.SimScene,
    cfg: SimConfig,
    specs: Sequence[ObjectSpec],
    count: int,
    rng: np.random.Generator,
    rounds: int,
) -> int:
    """Make a built ``SimScene`` hold ``count`` objects, all with their centre inside W.

    Each round settles the scene (``cfg.max_settle_steps`` cap, with the rollouts'
    looser rest test ``rollout_settle_speed`` / ``rollout_hold_steps``), takes out the
    objects that fell off or whose centre is outside W less ``FILL_MARGIN`` (they join
    ``scene.fallen``), and drops as many replacements (random categories of ``specs``,
    their scale factors, random orientations) over the middle of the table, in waves of ``FILL_WAVE``. Stops
    when the settled scene is complete or after ``rounds`` rounds; returns the rounds
    used. Objects keep creation order (numbered by the caller).
    """
    strict = (scene.settle_speed, scene.hold_steps)
    scene.settle_speed, scene.hold_steps = cfg.rollout_settle_speed, cfg.rollout_hold_steps
    try:
        return _fill_rounds(scene, cfg, specs, count, rng, rounds)
    finally:
        scene.settle_speed, scene.hold_steps = strict


def _fill_rounds(scene, cfg: SimConfig, specs, count: int, rng, rounds: int) -> int:
    shapes = None
    next_index = max((o.spawn_index for o in scene.objects), default=0) + len(scene.fallen)
    for used in range(rounds + 1):
        scene.settle(cfg.max_settle_steps)
        scene.remove_fallen()
        get_pose = scene.client.getBasePositionAndOrientation
        for obj in [
            o for o in scene.objects if not in_workspace(get_pose(o.body_id)[0], FILL_MARGIN)[0]
        ]:
            scene.client.removeBody(obj.body_id)
            scene.objects.remove(obj)
            scene.fallen.append(obj)
        missing = count - len(scene.objects)
        if missing <= 0 or used == rounds:
            return used
        shapes = shapes or sim_scene.ShapeLibrary(scene.client, specs)
        for start in range(0, missing, FILL_WAVE):
            wave = [
                specs[k] for k in rng.integers(0, len(specs), size=min(FILL_WAVE, missing - start))
            ]
            scales = scale_factors(wave, rng)
            wave = [s.scaled(f) if f != 1.0 else s for s, f in zip(wave, scales, strict=True)]
            for spec, scale, (centre, quat) in zip(
                wave, scales, _wave_poses(scene, wave, rng), strict=True
            ):
                body = sim_scene.add_object(scene.client, shapes, spec, centre.tolist(), quat)
                next_index += 1
                scene.objects.append(sim_scene.SimObject(body, 0, next_index, spec, scale=scale))
            scene.step_until_calm(cfg.wave_steps)
    return rounds


def _wave_poses(scene, wave: list[ObjectSpec], rng) -> list[tuple[np.ndarray, np.ndarray]]:
    """Centres (3,) m and quaternions (4,) xyzw of one wave of replacements.

    Each goes to the lowest of ``FILL_CANDIDATES`` random columns over the fill area
    (the pile's height under the object's bounding sphere, by ray casts), clear of the
    wave's others: replacements fill the gaps inside W instead of rolling off the top
    of the pile. In a tray (``scene.wall_height`` > 0) the columns keep each bounding
    sphere ``FILL_GAP`` inside the walls: the fill area can reach past a small tray's
    walls, and the table outside them is lower than the tray floor, so the lowest
    column would be off the tray.
    """
    placed: list[tuple[np.ndarray, float]] = []
    poses = []
    for spec in wave:
        r = 0.5 * float(np.linalg.norm(spec.extent))
        columns = rng.uniform(-FILL_HALF_EXTENT, FILL_HALF_EXTENT, size=(FILL_CANDIDATES, 2))
        if scene.wall_height > 0.0:
            reach = max(scene.support_half_extent - r - FILL_GAP, 0.0)
            columns = np.clip(columns, -reach, reach)
        quat = rng.standard_normal(4)
        quat /= np.linalg.norm(quat)
        ground = _ground_heights(scene, columns, rim_offsets(r, 8))  # (C,) m
        best = None
        for k in np.argsort(ground, kind="stable"):
            xy = columns[k]
            if all(np.linalg.norm(xy - p[:2]) >= r + pr + FILL_GAP for p, pr in placed):
                best = np.array([xy[0], xy[1], ground[k] + r + FILL_GAP])
                break
        if best is None:  # no clear column: above the wave's highest sphere
            p, pr = max(placed, key=lambda item: item[0][2] + item[1])
            k = int(np.argmin(ground))
            best = np.array([columns[k][0], columns[k][1], p[2] + pr + r + FILL_GAP])
        placed.append((best, r))
        poses.append((best, quat))
    return poses


def _ground_heights(scene, columns: np.ndarray, disc: np.ndarray) -> np.ndarray:
    """(C,) float64 m: highest first hit of vertical rays over a disc (offsets (D, 2) m)
    around each column (C, 2); the table top (0) where nothing is hit.
    rayTestBatch tuples: 0 = body id (-1 none), 3 = hit position (m)."""
    pts = (columns[:, None, :] + disc[None, :, :]).reshape(-1, 2)  # (C * D, 2)
    starts = [[x, y, 1.0] for x, y in pts]
    ends = [[x, y, -0.01] for x, y in pts]
    hits = scene.client.rayTestBatch(starts, ends)
    z = np.array([h[3][2] if h[0] >= 0 else 0.0 for h in hits]).reshape(len(columns), -1)
    return z.max(axis=1)
