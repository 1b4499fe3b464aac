"""The suction pick: a floating cup, its seal and one step-capped attempt, in PyBullet.

The ground floor of ``labelkit`` (it imports ``schemas``, ``priors`` and the
generator's simulation, never the evaluator, the studies, the stages or the model),
shared by its three clients: the closed-loop evaluator (``labelkit.closed_loop``), the
generator's pick rollout (``rollout.picker_for``, ``SimConfig.rollout_mode = "pick"``)
and the physics labeller (``labelkit.physics``).

- ``config``: the settings, by what each describes: ``CupTool`` (the cup and its seal),
  ``PickMotion`` (approach and lift), ``PickRules`` (checks and success), ``PickConfig``
  (the three as one flat table) and ``SimSettings`` (the settle's rest test).
- ``catalogue``: the cup catalogue (``cups/*.toml``, each figure with its source).
- ``tool``: which of the tool's cups an attempt mounts (``choose_cup``).
- ``contact``: where on the believed face the cup aims (``point = "best_seal"``), scored
  on the true shape; ``sensed_contact``: the same for a detection, on the depth image.
- ``world``: a scene's objects by id, poses, settling, falls; hand-built box scenes.
- ``suction``: the cup (a driven cylinder and its suction constraint), its start pose.
- ``seal``: whether a seal forms and whether a load breaks it.
- ``attempt``: one pick attempt and its outcome code (``attempt_pick``).
- ``surface``: the surface pick, the aim read from the depth image (``refine_face``).
- ``targets``: plan entries with the box the robot believes in; pose errors.
- ``geometry``: the pick's small box and ray geometry.
- ``displacement``: what a pick did to the others (displacements, disturbance OD).
- ``rollout``: the pick as a step of the generator's rollout (``PickRollout``).

Importing the package loads nothing; pybullet comes with ``world``, ``suction``,
``attempt`` and ``rollout``.
"""
