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

With ``point = "best_seal"`` on a privileged target the attempt goes down the same
preference (``cup_preference``) to the first cup for which a contact point seals on the
true shape (a large ring cannot close on a narrow cylinder that a small one can).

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
    return cup_preference(tool, face, mass, accel)[0]


def cup_preference(tool: CupTool, face: tuple[float, float], mass: float | None,
                   accel: float) -> list[CupChoice]:  # fmt: skip
    """Every cup of the tool, best first: ``choose_cup``'s rule, then the next best.
    Fitting cups that hold the mass, largest first; then fitting cups that do not
    (largest first); then the cups that do not fit, smallest first. ``best_seal``
    (``contact``) goes down this list to the first cup that seals on the true shape."""
    cups = sorted(tool.cups(), key=lambda c: (c.seal_radius, c.effective_area))
    choices = [CupChoice(c, 2.0 * c.seal_radius <= face[0], _holds(c, mass, tool, accel))
               for c in cups]  # fmt: skip
    fitting = [c for c in reversed(choices) if c.fits]
    return ([c for c in fitting if c.holds is not False]
            + [c for c in fitting if c.holds is False]
            + [c for c in choices if not c.fits])  # fmt: skip


def _holds(cup: Cup, mass: float | None, tool: CupTool, accel: float) -> bool | None:
    if mass is None:
        return None
    return cup.force(tool.vacuum_pa) >= required_force(mass, tool, accel)
