"""A floating suction cup: a dynamic cylinder driven by a world ``JOINT_FIXED`` constraint.

No arm: inverse-kinematics failures and link sweeps would add noise that has nothing to
do with the picking order. The cup is a cylinder (radius: the mounted catalogue cup's
outer lip, ``SuctionCup.spec``; 15 mm for the default SPB1 30, the workspace's
``SUCTION_CUP_RADIUS``; height ``cup_height``) whose tip (the centre of its
bottom face) is the commanded point. Each step the world constraint's pivot moves to the
next waypoint (``maxForce = drive_force``), so the cup pushes on what it meets, as a
compliant real cup would, instead of teleporting through it.

Suction is a second ``JOINT_FIXED`` constraint, cup -> target, created at the current
relative pose once the seal forms (``maxForce = attach_force``). Whether it forms, and
whether the load breaks it, is the seal model's (``labelkit.picking.seal``); the
contact point is stored in the target's frame, and if it drifts more than
``seal_tolerance`` from the tip the constraint has given way and the object is dropped.

Frames: world, z up, metres. The cup's own z axis points from its tip up through its
body; its orientation is an xyzw quaternion (identity: pointing straight down). For a 6D
approach the caller orients it so its axis follows the pick face's normal
(``geometry.quat_z_to``); the drive constraint then holds position and orientation.
"""

from __future__ import annotations

import numpy as np

from generators.bullet import BulletClient
from labelkit.picking.catalogue import Cup
from labelkit.picking.config import CupTool
from priors.rotations import quat_to_matrix
from priors.workspace import IMAGE_HEIGHT, IMAGE_WIDTH, ee_start_pose

IDENTITY_QUAT = (0.0, 0.0, 0.0, 1.0)


def start_pose() -> np.ndarray:
    """(7,) the end effector's start (and park) pose: the full-size image's bottom-right
    corner, lifted; it depends only on the camera's aspect ratio, not the render size."""
    return ee_start_pose(IMAGE_WIDTH, IMAGE_HEIGHT)


class SuctionCup:
    """The cup body, its drive constraint and (while holding) the suction constraint."""

    def __init__(self, client: BulletClient, tool: CupTool, tip: np.ndarray) -> None:
        """Create the cup (``tool``: its body, drive and seal settings; the tool's first
        cup mounted) with its tip at ``tip`` (3,) metres, world."""
        self.client = client
        self.tool = tool
        self.quat = IDENTITY_QUAT
        self.spec: Cup = tool.cups()[0]
        """The mounted catalogue cup (``mount``): its lip sizes the body, its sealing
        line, stroke, area and friction are the seal model's."""
        self._grip: int | None = None
        self.held: int | None = None
        self._contact_local: np.ndarray | None = None
        self._build(np.asarray(tip, dtype=np.float64))

    def _build(self, tip: np.ndarray) -> None:
        """Create the body (radius: the mounted cup's lip) and its drive at ``tip``."""
        client, tool = self.client, self.tool
        radius = self.spec.lip_radius
        shape = client.createCollisionShape(
            client.GEOM_CYLINDER, radius=radius, height=tool.cup_height
        )
        visual = client.createVisualShape(
            client.GEOM_CYLINDER,
            radius=radius,
            length=tool.cup_height,
            rgbaColor=[0.2, 0.2, 0.25, 1],
        )
        self.body_id = client.createMultiBody(
            baseMass=tool.cup_mass,
            baseCollisionShapeIndex=shape,
            baseVisualShapeIndex=visual,
            basePosition=list(self._centre(tip)),
            baseOrientation=list(self.quat),
        )
        client.changeDynamics(self.body_id, -1, lateralFriction=tool.cup_friction)
        self._drive = client.createConstraint(
            self.body_id,
            -1,
            -1,
            -1,
            client.JOINT_FIXED,
            [0.0, 0.0, 0.0],
            [0.0, 0.0, -tool.cup_height / 2.0],
            list(tip),
        )
        client.changeConstraint(self._drive, maxForce=tool.drive_force)

    def mount(self, spec: Cup) -> bool:
        """Mount catalogue cup ``spec`` (not while holding); True when it is a change. A
        body of another radius replaces the cup's body at the same tip pose."""
        if spec == self.spec:
            return False
        if self.held is not None:
            raise RuntimeError("cannot change cups while holding an object")
        tip = self.tip()
        old = self.spec
        self.spec = spec
        if spec.lip_radius != old.lip_radius:
            self.client.removeConstraint(self._drive)
            self.client.removeBody(self.body_id)
            self._build(tip)
        return True

    def _centre(self, tip: np.ndarray) -> np.ndarray:
        """(3,) m, world: the body centre when the tip is at ``tip`` with ``self.quat``."""
        axis = quat_to_matrix(np.asarray(self.quat))[:, 2]
        return np.asarray(tip, dtype=np.float64) + axis * self.tool.cup_height / 2.0

    def tip(self) -> np.ndarray:
        """(3,) float64, metres, world: the centre of the cup's bottom face now."""
        pos, quat = self.client.getBasePositionAndOrientation(self.body_id)
        offset, _ = self.client.multiplyTransforms(
            pos, quat, [0.0, 0.0, -self.tool.cup_height / 2.0], IDENTITY_QUAT
        )
        return np.array(offset)

    def command(self, tip: np.ndarray) -> None:
        """Move the drive constraint's target to ``tip`` (3,) m, world, keeping the cup's
        orientation ``self.quat``; takes effect on the next step."""
        self.client.changeConstraint(
            self._drive,
            jointChildPivot=[float(x) for x in tip],
            jointChildFrameOrientation=list(self.quat),
            maxForce=self.tool.drive_force,
        )

    def teleport(self, tip: np.ndarray, quat=IDENTITY_QUAT) -> None:
        """Place the cup (no sweep) with its tip at ``tip`` (3,) m, world, oriented by
        ``quat`` (4,) xyzw, at rest."""
        self.quat = tuple(float(q) for q in quat)
        self.client.resetBasePositionAndOrientation(
            self.body_id, list(self._centre(tip)), list(self.quat)
        )
        self.client.resetBaseVelocity(self.body_id, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        self.command(tip)

    def touching(self) -> set[int]:
        """Body ids in contact with the cup (``contactDistance <= tool.contact_distance``)."""
        points = self.client.getContactPoints(bodyA=self.body_id)
        # getContactPoints tuples: index 2 = bodyUniqueIdB, index 8 = contactDistance (m).
        return {p[2] for p in points if p[8] <= self.tool.contact_distance}

    def attach(self, body_id: int) -> None:
        """Seal onto ``body_id`` at the current relative pose (the tip is the pivot)."""
        c = self.client
        tip = self.tip()
        obj_pos, obj_quat = c.getBasePositionAndOrientation(body_id)
        inv_pos, inv_quat = c.invertTransform(obj_pos, obj_quat)
        tip_local, _ = c.multiplyTransforms(inv_pos, inv_quat, list(tip), IDENTITY_QUAT)
        cup_quat = c.getBasePositionAndOrientation(self.body_id)[1]
        _, rel_quat = c.multiplyTransforms([0, 0, 0], inv_quat, [0, 0, 0], cup_quat)
        self._grip = c.createConstraint(
            self.body_id,
            -1,
            body_id,
            -1,
            c.JOINT_FIXED,
            [0.0, 0.0, 0.0],
            [0.0, 0.0, -self.tool.cup_height / 2.0],
            list(tip_local),
            IDENTITY_QUAT,
            list(rel_quat),
        )
        c.changeConstraint(self._grip, maxForce=self.tool.attach_force)
        self.held = body_id
        self._contact_local = np.array(tip_local)

    @property
    def grip_constraint(self) -> int | None:
        """The suction constraint's id while holding (its reaction is the seal's load)."""
        return self._grip

    def contact_point(self) -> np.ndarray | None:
        """(3,) m, world: the stored contact point on the held object, or None."""
        if self.held is None or self._contact_local is None:
            return None
        pos, quat = self.client.getBasePositionAndOrientation(self.held)
        point, _ = self.client.multiplyTransforms(
            pos, quat, list(self._contact_local), IDENTITY_QUAT
        )
        return np.array(point)

    def seal_gap(self) -> float:
        """Distance (m) between the stored contact point and the tip; inf when not holding."""
        point = self.contact_point()
        return float("inf") if point is None else float(np.linalg.norm(point - self.tip()))

    def remove(self) -> None:
        """Take the cup out of the simulation: its suction and drive constraints, its body."""
        self.release()
        self.client.removeConstraint(self._drive)
        self.client.removeBody(self.body_id)

    def release(self) -> None:
        """Remove the suction constraint (if any)."""
        if self._grip is not None:
            self.client.removeConstraint(self._grip)
        self._grip = None
        self.held = None
        self._contact_local = None
