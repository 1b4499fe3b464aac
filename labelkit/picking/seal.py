"""A suction seal that can fail, for physical reasons (``PickConfig.seal = "model"``).

The model follows the two tests of Dex-Net 3.0's compliant suction contact (Mahler et
al., ICRA 2018): a seal forms only where the cup's rim can conform to the surface, and a
formed seal holds only the wrenches that the vacuum can resist. The numbers come from a
real cup, the mounted catalogue cup (``SuctionCup.spec``: its sealing line, stroke,
effective area and lip friction; ``labelkit.picking.catalogue``); nothing here draws
random numbers.

**Seal formation** (``seal_failure``), when the cup first touches one object alone:
``seal_rays`` points on the lip's sealing line (radius ``Cup.seal_radius``, 13.5 mm for
the SPB1 30, in the plane of the cup's tip) are cast along the cup's axis. The bellows
let each rim point travel at most the cup's ``stroke`` past the first contact, so each must meet the *same* object's surface
within that distance. Reasons (``NO_SEAL_REASONS``), in this order:

- ``narrow_face``: a rim point meets nothing of the object and the face it touches is
  narrower than the sealing line (a box's side thinner than 27 mm for the SPB1 30);
- ``off_face``: a rim point meets nothing of the object on a face wide enough: the cup
  overhangs an edge or a corner (an aim off the face, a stale or misfitted pose);
- ``tilted``: every rim point is on the object but some are further than the bellows
  reach, on a planar surface (every hit normal within ``PLANAR_DEG`` of the others): the
  face is tilted more than atan(stroke / (lip radius + seal radius)) from the cup's axis
  (``Cup.tilt_tolerance_deg``: the lip's outer edge touches first; 11.9 degrees for the
  SPB1 30, 11 seals and 12 fails on a slab, ``tests/test_seal.py``);
- ``curved``: the same on a surface whose normals differ: a cylinder's side, a rim, or
  the sealing line laid across the edge between two faces of the same object (every
  point on the object, some of them on the next face, beyond the bellows' reach).

**Load** (``load_failure``), every step of the lift: the suction constraint's reaction is
the wrench the seal transmits: the object's weight, what rests on or drags at it, and the
lift's acceleration, about the contact point. With F_s the cup's force (effective area x
``CupTool.vacuum_kpa``) and the pull
P (the force component along the cup's axis pulling the object off), the lip presses on
the surface with N = F_s - P, and the seal breaks (``SEAL_LOST_REASONS``):

- ``pull``: P > F_s (the vacuum cannot hold the load);
- ``shear``: the tangential force exceeds the lip's friction x N (the lip slides);
- ``moment``: the bending moment exceeds N x the lip's radius (the cup peels off about
  its rim: the lip's pressure can shift at most to the rim, so that is the largest
  moment it balances; an object picked far from its centre of mass peels).

Torsion about the axis is not tested: a straight lift applies none. PyBullet reports a
``JOINT_FIXED`` constraint's forces along the world axes and its torques along the
parent's (the cup's) axes, about the pivot at the cup tip.
"""

from __future__ import annotations

import math

import numpy as np

from labelkit.picking.geometry import disc_offsets
from labelkit.picking.suction import SuctionCup
from labelkit.picking.world import EvalWorld
from priors.rotations import quat_to_matrix

NO_SEAL_REASONS = ("narrow_face", "off_face", "tilted", "curved")
SEAL_LOST_REASONS = ("pull", "shear", "moment")

RAY_START = -5e-4
"""Seal rays start this far (m) behind the rim plane, so 0.5 mm beyond it: a ray that
started inside the cup's own body would not see what the rim has pressed into (the first
contact is detected within 0.42 mm of approach, so no surface usually lies deeper in the
rim plane)..."""
RAY_RETRY_START = 2e-3
"""...but contacts count from ``contact_distance``, so the tip may stop a few tenths of
a millimetre above a surface that is not quite level under the whole line (a compound
bottle's shoulder): a ray that started inside that surface reports nothing. Such a ray
is cast again from this far (m) inside the cup, above the rim plane (a ray that starts
inside a body does not report it, so the cup is not met)..."""
RAY_BEYOND = 0.02
"""...and end this far (m) beyond the bellows' reach: a miss means nothing of the object
is under that rim point."""
PLANAR_DEG = 2.0
"""Hit normals within this angle (degrees) of each other make the surface planar."""


def cup_axis(cup: SuctionCup) -> np.ndarray:
    """(3,) unit vector, world: the cup's own +z, from its tip up through its body."""
    quat = cup.client.getBasePositionAndOrientation(cup.body_id)[1]
    return quat_to_matrix(np.asarray(quat))[:, 2]


def seal_failure(world: EvalWorld, cup: SuctionCup, body_id: int) -> str | None:
    """Why the seal cannot form on ``body_id`` at the cup's pose now, or None if it does."""
    spec = cup.spec
    axis = cup_axis(cup)
    rim = disc_offsets(axis, spec.seal_radius, cup.tool.seal_rays)[1:] + cup.tip()
    starts = rim + axis * RAY_START
    ends = rim - axis * (spec.stroke + RAY_BEYOND)
    # rayTestBatch tuples: 0 = body id (-1 none), 3 = hit position (m), 4 = hit normal
    hits = list(world.client.rayTestBatch(starts.tolist(), ends.tolist()))
    again = [k for k, hit in enumerate(hits) if hit[0] == -1]
    if again:
        retry = (rim[again] + axis * RAY_RETRY_START).tolist()
        for k, hit in zip(
            again, world.client.rayTestBatch(retry, ends[again].tolist()), strict=True
        ):
            hits[k] = hit
    off, far, normals = False, False, []
    for point, hit in zip(rim, hits, strict=True):
        if hit[0] != body_id:
            off = True
            continue
        normals.append(np.asarray(hit[4], dtype=np.float64))
        if float(np.dot(point - np.asarray(hit[3]), axis)) > spec.stroke:
            far = True
    if off:
        narrow = _face_narrower_than_cup(world, body_id, axis, spec.seal_radius)
        return "narrow_face" if narrow else "off_face"
    if far:
        return "tilted" if _planar(normals) else "curved"
    return None


def _face_narrower_than_cup(
    world: EvalWorld, body_id: int, axis: np.ndarray, seal_radius: float
) -> bool:
    """Whether the object's face turned most towards the cup is narrower than the cup's
    sealing line (radius ``seal_radius``, m)."""
    oid = world.object_of_body(body_id)
    if oid is None:
        return False
    rot = quat_to_matrix(world.pose(oid)[1])
    k = int(np.argmax(np.abs(rot.T @ axis)))
    sides = [float(e) for j, e in enumerate(world.objects[oid].extent) if j != k]
    return min(sides) < 2.0 * seal_radius


def _planar(normals: list[np.ndarray]) -> bool:
    if len(normals) < 2:
        return True
    mean = np.mean(normals, axis=0)
    mean /= np.linalg.norm(mean)
    cos = math.cos(math.radians(PLANAR_DEG))
    return all(float(np.dot(n, mean)) >= cos for n in normals)


def seal_load(cup: SuctionCup) -> tuple[float, float, float]:
    """(pull N, shear N, bending moment N m) the held object puts on the seal now."""
    c = cup.client
    state = np.asarray(c.getConstraintState(cup.grip_constraint), dtype=np.float64)
    force, torque = state[:3], state[3:6]  # world axes; cup axes (see the module docs)
    axis = cup_axis(cup)
    pull = -float(np.dot(force, axis))
    shear = float(np.linalg.norm(force + pull * axis))
    bending = float(math.hypot(torque[0], torque[1]))
    return pull, shear, bending


def load_failure(cup: SuctionCup) -> str | None:
    """Why the held seal breaks under the load now (``SEAL_LOST_REASONS``), or None."""
    spec = cup.spec
    pull, shear, bending = seal_load(cup)
    press = spec.force(cup.tool.vacuum_pa) - pull
    if press < 0.0:
        return "pull"
    if shear > spec.friction * press:
        return "shear"
    if bending > spec.lip_radius * press:
        return "moment"
    return None
