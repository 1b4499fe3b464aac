"""The physics labeller: order labels from picks tried in simulation.

For a simulated sample, the scene is rebuilt exactly (``labeller.replay``, checked
against the stored poses), candidate picks are simulated with the closed loop's suction
model (``trial.try_pick``) and the objects are ranked by a utility over what each pick
did (``rank``). Configured as a labeller with ``provider = "physics"`` in ``[label]``
and tuned in ``[label.physics]`` (``config.PhysicsConfig``).
"""

from labelkit.physics.config import PhysicsConfig

__all__ = ["PhysicsConfig"]
