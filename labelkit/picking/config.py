"""The suction pick's settings, by what each describes, and the settle's.

- ``CupTool``: the tool, the floating cup and its suction seal (``suction``, ``seal``).
- ``PickMotion``: how the cup moves, the guarded approach and the lift.
- ``PickRules``: the checks before moving and the success test.
- ``PickConfig``: the three together, the flat ``[eval.pick]`` / ``[label.physics.pick]``
  / ``[generate.pick]`` table (its keys are the parts' fields). The cup is built from
  its ``CupTool`` part; the attempt (``attempt.attempt_pick``) is given the whole.
- ``SimSettings``: settling after a pick (the rest test).

Each is a plain dataclass that checks itself in ``__post_init__`` and raises
``ValueError`` naming the field. Every motion is capped in simulation steps, never in
wall-clock time. Lengths in metres, speeds in m/s, forces in newtons, angles in degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from labelkit.picking.catalogue import DEFAULT_CUP, Cup, catalogue
from priors.workspace import MAX_APPROACH_TILT_DEG

APPROACHES = ("normal", "vertical")
SUCCESS_RULES = ("physical", "paper")
WRONG_CONTACT = ("lift", "stop", "bin")
LIFT_MODES = ("clear", "full")
AIMS = ("plan", "live")
REFINES = ("none", "surface")
SEALS = ("model", "rigid")
POINTS = ("face_centre", "best_seal")


def check_positive(name: str, value: float) -> None:
    """Raise ``ValueError`` unless ``value`` is a finite number > 0."""
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number, got {value!r}")


def check_positive_int(name: str, value: int) -> None:
    """Raise ``ValueError`` unless ``value`` is an integer > 0 (not a bool)."""
    if not (isinstance(value, int) and not isinstance(value, bool) and value > 0):
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


def _check_at_least_zero(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a number >= 0, got {value!r}")


@dataclass
class CupTool:
    """The tool: the floating cup's body and drive, its cups and its seal model.

    The cups come from the catalogue (``labelkit.picking.catalogue``): ``tool`` names
    them, and each attempt mounts one (``labelkit.picking.tool.choose_cup``). A cup's
    figures (lip, sealing line, effective area, stroke, friction) are the catalogue's;
    the override fields below (None: the cup's) replace them for a single-cup tool, as
    earlier configs set them.
    """

    tool: list[str] = field(default_factory=lambda: [DEFAULT_CUP])
    """Catalogue names of the cups the robot carries (one or more). Each attempt chooses
    the largest whose sealing line fits inside the believed face and, where the policy
    knows the object's mass, whose force holds it (``tool.choose_cup``). The default,
    the single 30 mm SPB1 30, is the table set's protocol."""
    catalogue: str = ""
    """A user's cup file (a path from the working directory), added to the built-in
    catalogue; "" for none. One ``[[cups]]`` table per cup (``catalogue`` module docs)."""
    vacuum_kpa: float = 60.0
    """kPa below ambient: the vacuum the cups hold; a cup's force is its effective area
    times this. 60 kPa (60 % vacuum) is the vacuum at which Schmalz rates its cups."""
    safety_factor: float = 1.5
    """The cup choice's margin: a cup holds an object of known mass m when its force is
    at least this times m (g + ``lift_accel``). Schmalz's minimum for smooth, dense
    parts (2 for porous ones). The seal model itself applies no safety factor."""
    cup_change_s: float = 6.0
    """s: the time one cup change adds to the episode's robot time. Estimated: a move
    to a tool rack beside the workspace and back (about 2 x 1.5 s) and an unlock and a
    lock of a pneumatic tool changer (about 1.5 s each); no datasheet gives it."""
    cup_radius: float | None = None
    """m: override of the cup body's radius (None: the mounted cup's outer lip). The
    body meets neighbours, and is the rim about which a peeling cup tips."""
    cup_height: float = 0.04
    cup_mass: float = 0.1
    cup_friction: float = 1.0
    drive_force: float = 300.0
    """maxForce of the world constraint that drives the cup (holds cup + heaviest box)."""
    attach_force: float = 50.0
    """maxForce of the suction constraint, about 10x the heaviest object's weight."""
    contact_distance: float = 1e-3
    """Contacts with ``contactDistance`` at most this count as touching."""
    seal: str = "model"
    """``model``: the suction seal forms only where the cup's sealing line can conform
    to the surface, and breaks when the load exceeds what the vacuum holds
    (``labelkit.picking.seal``). ``rigid``: the cup seals on any first contact and
    holds any load up to ``attach_force`` (ideal suction, the earlier evaluator and the
    paper's protocol, for comparison)."""
    suction_force: float | None = None
    """N: override of the cup's holding force (None: its effective area x
    ``vacuum_kpa``; the SPB1 30's is 20.7 N at 60 kPa)."""
    seal_radius: float | None = None
    """m: override of the radius of the lip's sealing line, the ring that must lie on the
    surface for the seal to form (None: the catalogue's; 13.5 mm for the SPB1 30). The
    earlier default, 10.5 mm, was the effective area's radius, a lenient line."""
    seal_friction: float | None = None
    """Override of the lip's friction coefficient on the object (None: the cup's; 0.5,
    Schmalz's guide value for dry surfaces)."""
    rim_compliance: float | None = None
    """m: override of how far the bellows let a lip point travel past the first contact
    to close on the surface (None: the cup's stroke, estimated at a fifth of its
    diameter). A flat face seals up to atan(stroke / (lip radius + seal radius)) off the
    cup's axis (``Cup.tilt_tolerance_deg``): the lip's outer edge touches first."""
    seal_rays: int = 16
    """Rim points tested for the seal (rays along the cup axis)."""

    def __post_init__(self) -> None:
        self.check_tool()

    def check_tool(self) -> None:
        for name in ("cup_height", "cup_mass", "drive_force", "attach_force",
                     "contact_distance", "vacuum_kpa", "cup_change_s"):  # fmt: skip
            check_positive(name, getattr(self, name))
        for name in OVERRIDES:
            if name == "seal_friction" and self.seal_friction is not None:
                _check_at_least_zero(name, self.seal_friction)
            elif getattr(self, name) is not None:
                check_positive(name, getattr(self, name))
        if not (isinstance(self.safety_factor, int | float) and self.safety_factor >= 1.0):
            raise ValueError(f"safety_factor must be a number >= 1, got {self.safety_factor!r}")
        if self.cup_friction < 0:
            raise ValueError(f"cup_friction must be >= 0, got {self.cup_friction!r}")
        _check_choice("seal", self.seal, SEALS)
        check_positive_int("seal_rays", self.seal_rays)
        self._cups = self._resolve_cups()

    def _resolve_cups(self) -> list[Cup]:
        if not isinstance(self.tool, list | tuple) or not self.tool:
            raise ValueError(f"tool must be a non-empty list of cup names, got {self.tool!r}")
        known = catalogue(self.catalogue)
        cups = []
        for name in self.tool:
            if name not in known:
                raise ValueError(
                    f"tool: unknown cup {name!r}; expected catalogue names: {', '.join(known)}"
                )
            cups.append(known[name])
        given = [n for n in OVERRIDES if getattr(self, n) is not None]
        if given and len(cups) > 1:
            raise ValueError(
                f"{given[0]} overrides one cup's figure, but tool names {len(cups)} cups; "
                "give the figure in a catalogue file instead"
            )
        return [self._override(c) for c in cups]

    def _override(self, cup: Cup) -> Cup:
        lip = self.cup_radius or cup.lip_radius
        seal = self.seal_radius or min(cup.seal_radius, lip)
        if seal > lip:
            raise ValueError(
                f"seal_radius ({seal!r}) must not exceed cup_radius ({lip!r}): the sealing "
                "line lies on the cup's lip"
            )
        area = cup.effective_area
        if self.suction_force is not None:
            area = self.suction_force / (self.vacuum_kpa * 1e3)
        return replace(
            cup,
            lip_radius=lip,
            seal_radius=seal,
            effective_area=area,
            stroke=self.rim_compliance or cup.stroke,
            friction=cup.friction if self.seal_friction is None else self.seal_friction,
        )

    def cups(self) -> list[Cup]:
        """The tool's cups, in ``tool`` order, with the override fields applied."""
        return list(self._cups)

    @property
    def vacuum_pa(self) -> float:
        return self.vacuum_kpa * 1e3


OVERRIDES = ("cup_radius", "suction_force", "seal_radius", "seal_friction", "rim_compliance")
"""``CupTool`` fields that replace the mounted cup's catalogue figure when given."""


@dataclass
class PickMotion:
    """The motion: what the cup aims at, its guarded approach and its lift."""

    approach: str = "normal"
    """``normal``: the cup approaches the pick face along its normal, its axis (and the
    end effector's orientation) following the face, as the paper's 6D success test
    implies. ``vertical``: the cup always descends straight down (the earlier evaluator;
    kept for comparison)."""
    aim: str = "plan"
    """``plan``: the cup aims at the pick face of the box the plan believes in (the truth
    at planning time for a privileged policy, so a kept plan's later picks may aim at
    stale poses; the prediction for an image policy); what is physically there decides
    the outcome, and an attempt that touches no object is ``missed``. ``live``: every pick
    aims at the target's true pose at the moment of the attempt (the earlier evaluator,
    for comparison; detections, having no object, still aim at their box)."""
    refine: str = "none"
    """An image policy's aim (``fit:*``, an image ``model:*``): ``none`` (default) aims at
    the believed box's face, as the paper's two-stage baselines do; ``surface`` reads the
    surface the cup will touch from the plan's depth image: the sensed point at the
    believed face centre's pixel and a plane fitted within the sealing ring
    (``surface.refine_face``). Privileged policies ignore it. A policy spec's suffix
    (``fit:sph+surface``) overrides it for that policy."""
    prepick_clearance: float = 0.03
    """The cup is placed this far (m) from the pick point along the approach axis (or just
    beyond what covers the face) before its guarded approach. A suction arm makes its
    free-space move fast, to a pre-grasp pose a few centimetres off the surface, and only
    the last stretch slowly under force or vacuum sensing; the free-space move is not
    simulated (the cup is placed), so only this stretch costs steps. 0.03 m is the
    guarded stretch; the earlier 0.10 m cost about 240 steps per pick at 0.10 m/s (a
    quarter of a hard episode's physics) spent in free space above the face (BENCHMARKS.md,
    "Closed-loop speed", compares the two)."""
    prepick_fallback_clearance: float = 0.10
    """Where the cup placed at ``prepick_clearance`` would overlap a neighbour (the cover
    rays sample the rim at ``1 + rim_rays`` points and can miss a corner of a neighbour
    that reaches over the rim), it is placed this far (m) out instead and approaches from
    there: it meets that neighbour on the way (``contact_other``), as the earlier 0.10 m
    approach did, instead of a ``collision_at_prepick`` the longer approach never had.
    Values at or below the standoff turn the check off."""
    approach_speed: float = 0.10
    """m/s along the approach axis: the guarded approach of a suction arm, slow enough that
    the cup's impact does not push the target."""
    approach_travel: float = 0.06
    """Longest descent (m) from a ``prepick_clearance`` standoff before the attempt is
    ``no_contact``: the cup may go ``approach_travel - prepick_clearance`` (3 cm) past the
    expected face. Keep the difference when changing ``prepick_clearance`` (0.13 with the
    earlier 0.10)."""
    press_depth: float = 0.005
    """``stop``: after a wrong contact the cup keeps pushing this far (m) along the
    approach before it retreats (a real cup stops on a force threshold)."""
    lift_speed: float = 0.25
    """m/s, straight up: a loaded suction arm's careful lift (industrial arms move a held
    part at 0.25-1 m/s)."""
    lift_accel: float = 1.2
    """m/s^2: the lift ramps up to ``lift_speed`` at this acceleration (a UR arm's
    default tool acceleration in ``movel``), so the held load includes m a of a real
    arm, not the impulse of an instant start. 0: start at full speed (the earlier
    evaluator)."""
    lift_height: float = 0.45
    """Lift target: max(lift_height, pile top + lift_above_pile), world z."""
    lift_above_pile: float = 0.15
    lift_mode: str = "clear"
    """``clear``: the lift is simulated until the held object hangs free
    (``clear_hold_steps`` steps touching nothing but the cup, and nothing above it in its
    column up to the lift's target); from there the rest of the lift is free motion at
    constant speed with constant loads, which cannot change the outcome, so it is not
    stepped: a target is judged there, and a wrongly gripped object is moved to the
    lift's top at the lift's speed and let go, as in the full lift. ``full``: every step
    of the lift to its target height is simulated (the earlier evaluator, for
    comparison)."""
    clear_margin: float = 0.005
    """``clear`` lift: the overhead rays start this far (m) above the held object's top."""
    clear_hold_steps: int = 6
    """``clear`` lift: consecutive steps (25 ms) without any contact but the cup's."""
    point: str = "face_centre"
    """Where on the believed pick face the cup aims (``labelkit.picking.contact``):
    ``face_centre``, the face's centre; ``best_seal``, the best of a deterministic grid
    of contact points, each scored by the seal test the attempt will run, on the true
    shape by ray casts for a policy that names its object (then by its distance from the
    centre of mass), on the plan's depth image for an image policy's detection (then by
    its distance from the points that fail: ``labelkit.picking.sensed_contact``)."""
    contact_grid: int = 7
    """``best_seal``: candidate points per side of the face (``contact_grid``^2 in all)."""

    def __post_init__(self) -> None:
        self.check_motion()

    def check_motion(self) -> None:
        for name in ("prepick_clearance", "approach_speed", "approach_travel", "lift_speed",
                     "lift_height"):  # fmt: skip
            check_positive(name, getattr(self, name))
        _check_choice("approach", self.approach, APPROACHES)
        _check_choice("aim", self.aim, AIMS)
        _check_choice("refine", self.refine, REFINES)
        _check_choice("lift_mode", self.lift_mode, LIFT_MODES)
        if self.lift_above_pile < 0:
            raise ValueError(f"lift_above_pile must be >= 0, got {self.lift_above_pile!r}")
        if not self.prepick_fallback_clearance >= 0:
            raise ValueError(
                f"prepick_fallback_clearance must be >= 0, got {self.prepick_fallback_clearance!r}"
            )
        if self.clear_margin < 0:
            raise ValueError(f"clear_margin must be >= 0, got {self.clear_margin!r}")
        check_positive_int("clear_hold_steps", self.clear_hold_steps)
        _check_choice("point", self.point, POINTS)
        check_positive_int("contact_grid", self.contact_grid)
        if self.approach_travel <= self.prepick_clearance:
            raise ValueError(
                f"approach_travel ({self.approach_travel!r}) must exceed prepick_clearance "
                f"({self.prepick_clearance!r}): the cup must be able to reach the face"
            )
        if self.press_depth < 0:
            raise ValueError(f"press_depth must be >= 0, got {self.press_depth!r}")
        _check_at_least_zero("lift_accel", self.lift_accel)


@dataclass
class PickRules:
    """The rules: the checks before moving (reach, cover) and the success test."""

    max_approach_tilt_deg: float = MAX_APPROACH_TILT_DEG
    """``normal`` approach: the reach limit, the largest angle (degrees) between the
    approach axis and vertical. A 6-axis arm with a straight suction tool reaches a
    table-level face tilted up to about 60 degrees without its wrist or forearm hitting
    the table or the pile; the most upward face of a box is never tilted more than
    54.7 degrees (arccos(1/sqrt(3))), so with 60 no resting box is out of reach."""
    max_surface_tilt_deg: float = 25.0
    """``vertical`` approach: ``surface_tilt`` when the pick surface normal is further than
    this from vertical (sim-notes: 20-25 degrees; the upper end, since settled boxes often
    rest on edges)."""
    refuse_not_exposed: bool = False
    """Refuse (``not_exposed``, before any motion) a target whose pick face is covered
    along the approach axis. Off by default: the pick is attempted physically, the cup
    meets what lies on top (``contact_other``) or pulls the target out from under others,
    so ordering mistakes cost success and disturbance as on a robot."""
    rim_rays: int = 8
    """Rays on the cup's rim around the central ray (the exposure test uses 1 + rim_rays)."""
    occluder_tolerance: float = 1e-3
    """A rim ray's first hit on another body counts as covering the cup's footprint when
    it lies above the central hit minus this tolerance (metres)."""
    on_wrong_contact: str = "lift"
    """What the cup does when it first touches one other object instead of the target
    (``contact_other``): ``lift``: suction seals on what closed the cup, as a real cup
    does, lifts it like a pick and lets it go at the top (the wrong object falls back on
    the scene: the ordering mistake costs disturbance); ``bin``: lifts it the same way
    and carries it out of the scene, as a robot takes what it gripped to the place bin
    (removed, logged as a wrong pick: neither a success nor a residual in ``rc``);
    ``stop``: push ``press_depth`` further and retreat. Touching the table or several bodies at once always stops."""
    success_rule: str = "physical"
    """``physical``: the suction constraint holds, the target rose at least
    ``lift_fraction`` of the commanded lift and the stored contact point stays within
    ``seal_tolerance`` of the cup tip. ``paper``: the seal held through the lift and the
    end effector (cup tip) is within ``paper_tolerance`` of the object's pose (its
    centre) at the end of the lift, the paper's 6D test."""
    lift_fraction: float = 0.8
    """Success needs the target to rise at least this fraction of the commanded lift."""
    seal_tolerance: float = 0.01
    """The stored contact point must stay this close to the cup tip (seal; success test)."""
    paper_tolerance: float = 0.05
    """Metres; the paper's ``||p_e - p_obj|| < 0.05`` (``success_rule = "paper"``)."""

    def __post_init__(self) -> None:
        self.check_rules()

    def check_rules(self) -> None:
        for name in ("seal_tolerance", "paper_tolerance"):
            check_positive(name, getattr(self, name))
        if not 0.0 < self.lift_fraction <= 1.0:
            raise ValueError(f"lift_fraction must be in (0, 1], got {self.lift_fraction!r}")
        for name in ("max_surface_tilt_deg", "max_approach_tilt_deg"):
            if not 0.0 < getattr(self, name) < 90.0:
                raise ValueError(f"{name} must be in (0, 90), got {getattr(self, name)!r}")
        _check_choice("success_rule", self.success_rule, SUCCESS_RULES)
        _check_choice("on_wrong_contact", self.on_wrong_contact, WRONG_CONTACT)
        check_positive_int("rim_rays", self.rim_rays)
        if self.occluder_tolerance < 0:
            raise ValueError(f"occluder_tolerance must be >= 0, got {self.occluder_tolerance!r}")


@dataclass
class PickConfig(CupTool, PickMotion, PickRules):
    """One suction pick's settings: the tool, the motion and the rules together, as one
    flat table (each key is a field of one part). A ``PickConfig`` is each of its parts:
    the cup is built from it as a ``CupTool``."""

    def __post_init__(self) -> None:
        self.check_tool()
        self.check_motion()
        self.check_rules()


@dataclass
class SimSettings:
    """Settling during evaluation (the time step and solver come from the scene config).

    Settling: at least ``settle_min_steps``, then until every object's linear speed has
    stayed below ``settle_speed`` (m/s) for ``settle_hold_steps`` consecutive steps,
    capped at ``settle_max_steps`` (a capped settle is logged as ``settle_timeout``).

    ``settle_min_steps`` defaults to the hold: the rest test alone decides when the scene
    is still. The earlier fixed minimum of 240 steps (1 s) made every settle, and so every
    physics-label trial, at least a second long, although a pick that moved nothing leaves
    a scene at rest within the hold. BENCHMARKS.md ("Closed-loop speed") compares the
    earlier and current settings together: the same success rates within 2 points on
    easy and moderate, and about 20 % less disturbance on moderate, not yet traced to
    one setting.
    """

    settle_min_steps: int = 24
    settle_hold_steps: int = 24
    settle_max_steps: int = 1200
    settle_speed: float = 2e-3
    """m/s. A settled pile of this engine creeps at 0.3-2.8 mm/s (median about 1 mm/s,
    ``shared/docs/sim-notes.md``), so a rest test at 1 mm/s (the earlier value) waits for
    the numerical creep to dip, up to the cap, on hard piles: 159 steps per settle on
    average against 48 at 2 mm/s, on the same episode. At 2 mm/s held for 24 steps an
    object moves at most 0.2 mm during the hold, 25 times less than the disturbance
    threshold (5 mm)."""

    def __post_init__(self) -> None:
        check_positive("settle_speed", self.settle_speed)
        for name in (
            "settle_min_steps",
            "settle_hold_steps",
            "settle_max_steps",
        ):
            check_positive_int(name, getattr(self, name))
        if self.settle_max_steps < self.settle_min_steps + self.settle_hold_steps:
            raise ValueError(
                "settle_max_steps must be >= settle_min_steps + settle_hold_steps, got "
                f"{self.settle_max_steps} < {self.settle_min_steps + self.settle_hold_steps}"
            )


@dataclass
class RolloutPickConfig(PickConfig):
    """``[generate.pick]``: the pick of the generator's pick rollout (``SimConfig.rollout_mode
    = "pick"``). Its keys are ``[eval.pick]``'s (``PickConfig``) and ``settle``, the settle
    after each pick (``[generate.pick.settle]``, the keys of ``[eval.sim]``).

    It enters the generate config hash with every value, defaults included, whenever the
    rollout picks (``GenerateConfig.pick``), and not otherwise."""

    settle: SimSettings = field(default_factory=SimSettings)

    def __post_init__(self) -> None:
        if isinstance(self.settle, dict):
            self.settle = SimSettings(**self.settle)
        super().__post_init__()
