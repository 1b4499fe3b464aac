"""The outcome of one pick attempt: its code and what the attempt measured.

Codes (``OUTCOMES``) are decided by ``attempt.attempt_pick``; those in
``PRECHECK_OUTCOMES`` are refusals before the robot moves (``approach.plan_approach``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SUCCESS = "success"
NOT_EXPOSED = "not_exposed"
SURFACE_TILT = "surface_tilt"
OUT_OF_WORKSPACE = "out_of_workspace"
COLLISION_AT_PREPICK = "collision_at_prepick"
CONTACT_OTHER = "contact_other"
NO_CONTACT = "no_contact"
DROPPED = "dropped"
NO_SEAL = "no_seal"
SEAL_LOST = "seal_lost"
MISSED = "missed"
OUTCOMES = (
    SUCCESS,
    NOT_EXPOSED,
    SURFACE_TILT,
    OUT_OF_WORKSPACE,
    COLLISION_AT_PREPICK,
    CONTACT_OTHER,
    NO_CONTACT,
    DROPPED,
    NO_SEAL,
    SEAL_LOST,
    MISSED,
)
PRECHECK_OUTCOMES = (NOT_EXPOSED, SURFACE_TILT, OUT_OF_WORKSPACE)
"""Failures decided before the robot moves: the scene is untouched, nothing to settle."""

TABLE_BODY = -1
"""Object id used in ``PickResult.touched`` for the table (and any non-object body)."""


@dataclass
class PickResult:
    """The outcome of one attempt on ``target`` (the object id the plan named; None for a
    detection). ``object``: the object the attempt concerned, decided from what the cup
    touched: the one it sealed on, or the only object it touched (None if none).
    ``reason``: why the seal failed (``seal.NO_SEAL_REASONS`` / ``SEAL_LOST_REASONS``).

    pick_point: (3,) float64 m world, the central ray's hit on the target (NaN if none).
    touched: object ids the cup touched at first contact (``TABLE_BODY`` for non-objects).
    rise: how far (m) the target's centre rose during the lift (0 if not lifted).
    seal_gap: contact point to cup tip (m) at the end of the lift (inf if not attached).
    steps: simulation steps the attempt ran.
    tilt_deg: angle (degrees) between the approach axis and vertical (normal approach)
    or of the pick face (vertical approach). covered: the cover rays found something
    between the cup and the face. ee_to_object: cup tip to the target's centre (m) at the
    end of the lift (inf if not lifted), the paper's success distance.
    cup: the catalogue cup mounted for the attempt (``tool.choose_cup``); cup_changed:
    it replaced another (a cup change, ``cup_change_s`` of robot time). binned: a wrong
    grip (``contact_other``) carried out of the scene (``on_wrong_contact = "bin"``).
    refine: the surface pick's aim against the believed one
    (``surface.Refinement.to_json``), None when the attempt aimed at the believed box alone.
    """

    target: int | None
    outcome: str
    pick_point: np.ndarray
    steps: int = 0
    touched: list[int] = field(default_factory=list)
    rise: float = 0.0
    seal_gap: float = float("inf")
    tilt_deg: float = 0.0
    covered: bool = False
    ee_to_object: float = float("inf")
    object: int | None = None
    reason: str = ""
    cup: str = ""
    cup_changed: bool = False
    binned: bool = False
    refine: dict | None = None

    @property
    def success(self) -> bool:
        return self.outcome == SUCCESS
