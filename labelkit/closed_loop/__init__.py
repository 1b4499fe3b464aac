"""Closed-loop evaluation: suction picking with replanning in PyBullet (``labelkit eval``).

The protocol of the OrderMind paper's simulation experiments, so any ordering policy can
be compared on the same scenes:

- **Scenes**: generated from held-out seeds per difficulty (``scenes.GeneratedScenes``),
  identical for every policy, starting with every object in reach: objects that settle
  outside W are replaced by drops inside it (``EvalConfig.fill_rounds``), so an episode
  starts with exactly 24 / 36 / 60 objects and ``spill`` 0.

The suction pick itself (world, cup, seal, attempt, targets, settings) is
``labelkit.picking``, shared with the generator's pick rollout and the physics labeller.

- **Robot**: a floating suction cup (``labelkit.picking.suction.SuctionCup``) starting
  and parking at ``priors.workspace.ee_start_pose`` (above the image's bottom-right
  corner).
- **Episode** (``episode.run_episode``): the policy sees an ``Observation`` (rendered RGB-D
  when it reads images, camera intrinsics and pose, the end-effector pose, and the
  ground-truth boxes for privileged policies) and returns a plan of targets, each with
  the box it believes in (``labelkit.picking.targets``; object ids for GT policies,
  detections for image policies); the robot attempts the first; the scene settles; the
  policy replans every ``interval`` attempts.
- **Pick** (``labelkit.picking.attempt.attempt_pick``): step-capped checks, a 6D approach
  along the believed box's face normal (``PickConfig.aim``, ``PickConfig.approach``;
  ``vertical`` for the top-down cup), a seal that forms and holds only for physical
  reasons (``labelkit.picking.seal``), lift, success test, removal; each attempt has an
  outcome code and, for the seal's failures, a reason. A covered target is attempted
  physically: the cup meets the cover (and by default seals on it, lifts it and lets it
  fall) or pulls the target out from under others.
- **Two-stage baselines** (``perception``, ``fit:ORDER``): boxes fitted to the rendered
  depth and (optionally degraded) instance masks by the real-frame fitter, ordered by a
  heuristic or a VLM.

Metrics (``metrics``; per episode, then mean ± std over episodes):

- **SR** (%) = successful picks / attempts. An attempt is an executed pick or a
  refusal before moving (``surface_tilt``: beyond the reach limit, ``out_of_workspace``,
  and ``not_exposed`` when ``refuse_not_exposed`` is on). A refused target is not
  offered again until its pose changes (5 mm / 5 degrees), so each refusal counts as
  one failed attempt once per pose. ``executed`` and ``refusals`` are reported apart.
- **Succ. Num. / Fail Num.**: successful / failed attempts.
- **RC**: objects whose centre left the reachable workspace W (``|x|, |y| <=
  WORKSPACE_HALF_EXTENT``, ``z >= WORKSPACE_MIN_Z``) or fell off the table, after the
  settle that follows an attempt (action-caused). The **initial spill**, objects out of
  W before the first action, is reported apart (``spill``) and never counted in RC.
  ``left`` = starting objects not picked (the paper's Succ. Num. + RC always equals the
  object count, so its RC is closest to our ``left``).
- **OD** (cm): per executed attempt, the summed displacement of the *other* objects
  between the settled scene before and after it, counting only displacements of at
  least ``EvalConfig.disturbance_threshold`` (5 mm; settled piles drift 0.3-2.8 mm);
  averaged over the episode's executed attempts. Objects removed as residuals count with
  their last position.
- **LD**: mean Levenshtein distance between consecutive plans (the policy's id
  sequences; objects removed in between count as deletions, so at interval K the floor
  is about K).
- **FPS**: 1 / median wall time of the policy's ``plan`` call (decisions per second).

**Success test** (``PickConfig.success_rule``). The paper accepts a pick when the end
effector is within 0.05 m of the object pose (``"paper"``, available). That pose is the
box *centre*, which for a tall box (a cracker box standing on end is 0.21 m tall) lies
about 0.1 m below the top face the cup holds: a perfect pick fails the test (measured:
23% of real successful lifts would). By default (``"physical"``) we instead require that
the suction constraint still holds after the lift, the object rose at least 80% of the
commanded lift, and the **pick point on the object's surface** (the contact point stored
at attach time, in the object's frame) is within 1 cm of the cup tip. Results name the
rule (``results.json`` rows, the ``start`` record of each log).

**Determinism.** Physics uses a fixed step, ``deterministicOverlappingPairs=1``, a fixed
body creation order and step-capped loops (never wall-clock), and the planner draws from
its own generator seeded by (base seed, difficulty, episode). The same scene, policy and
seed give a byte-identical JSONL log; wall-clock timings are kept out of it, in a
separate ``.timing.json`` file. Bit-exactness holds within one pybullet build and CPU.
"""

import importlib

_EXPORTS = {
    "EvalConfig": "labelkit.closed_loop.config",
    "POLICIES": "labelkit.closed_loop.policies",
    "Policy": "labelkit.closed_loop.policies",
    "make_policy": "labelkit.closed_loop.policies",
    "EvalReport": "labelkit.closed_loop.run",
}
"""The package's names, each imported from its module on first use (PEP 562), so that
importing one sub-module (``labelkit.picking.geometry`` for the physics labeller)
does not load the whole evaluator and pybullet. ``run_eval``, which runs an evaluation
through the runner, is in ``labelkit.evaluation``."""

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'labelkit.closed_loop' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
