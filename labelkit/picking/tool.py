"""Which of the tool's cups an attempt mounts (``CupTool.tool``, a set of catalogue cups).

The rule (``choose_cup``), on the box the plan believes in:

1. the cups whose sealing line fits inside the believed pick face: its diameter at most
   the face's shorter side (a ring wider than the face overhangs it: ``narrow_face``);
2. among those, where the policy knows the object's mass m (a privileged policy names
   the object, so the simulator's mass is known; an image policy knows none), the cups
   whose force holds ``safety_factor`` x m (g + ``lift_accel``);
3. the largest cup (by sealing line) of what is left: it tolerates the same tilt (the
   stroke scales with the cup) and holds the most. When no fitting cup holds the mass,
   the largest fitting cup (the best the tool has); when no cup fits, the smallest.

Deterministic: no random draws. A cup different from the mounted one is a cup change,
which costs ``cup_change_s`` of robot time (the episode's ``tool_change_s``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labelkit.picking.catalogue import Cup
from labelkit.picking.config import CupTool
from labelkit.picking.targets import Target
from priors.rotations import quat_to_matrix

GRAVITY = 9.81
"""m/s^2."""


@dataclass(frozen=True)
class CupChoice:
    """The mounted cup of one attempt. fits: its sealing line fits the believed face.
    holds: its force holds the known mass with the margin (None: no mass known)."""

    cup: Cup
    fits: bool
    holds: bool | None


def face_sides(target: Target) -> tuple[float, float]:
    """(shorter, longer) side (m) of the believed box's most upward face."""
    rot = quat_to_matrix(np.asarray(target.quat))
    k = int(np.argmax(np.abs(rot[2])))
    sides = sorted(float(e) for j, e in enumerate(target.extent) if j != k)
    return sides[0], sides[1]


def required_force(mass: float, tool: CupTool, accel: float) -> float:
    """N: the force a cup needs to hold ``mass`` kg lifted at ``accel`` m/s^2, with the
    tool's safety factor."""
    return tool.safety_factor * mass * (GRAVITY + accel)


def choose_cup(tool: CupTool, face: tuple[float, float], mass: float | None,
               accel: float) -> CupChoice:  # fmt: skip
    """The cup to mount for a face of sides ``face`` (m) and an object of ``mass`` kg
    (None: unknown), lifted at ``accel`` m/s^2 (the module docs give the rule)."""
    cups = sorted(tool.cups(), key=lambda c: (c.seal_radius, c.effective_area))
    fitting = [c for c in cups if 2.0 * c.seal_radius <= face[0]]
    if not fitting:
        return CupChoice(cups[0], False, _holds(cups[0], mass, tool, accel))
    if mass is not None:
        holding = [c for c in fitting if _holds(c, mass, tool, accel)]
        if holding:
            return CupChoice(holding[-1], True, True)
    return CupChoice(fitting[-1], True, _holds(fitting[-1], mass, tool, accel))


def _holds(cup: Cup, mass: float | None, tool: CupTool, accel: float) -> bool | None:
    if mass is None:
        return None
    return cup.force(tool.vacuum_pa) >= required_force(mass, tool, accel)
