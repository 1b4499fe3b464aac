"""Rerun recordings (``.rrd``) of samples and closed-loop episodes (the ``viz`` extra).

- ``labelkit.viz.samples``: ``labelkit view`` -- the samples of a stage folder on a
  ``sample`` timeline (camera, images, point cloud, boxes, order, priors, labels,
  physics outcomes, fit flags).
- ``labelkit.viz.episode``: ``labelkit eval --record`` -- an ``EpisodeRecorder`` that the
  closed loop calls at replans, attempt ends and every k physics steps.
- ``labelkit.viz.read``: what a recording holds, read back with Rerun's own RRD reader.
- ``labelkit.viz.config``: ``RecordConfig`` (``[eval.record]``) and ``ViewConfig``; pure
  dataclasses, importable without ``rerun-sdk``.

``rerun`` is imported only through ``require_rerun`` (``labelkit.extras``), so every
other labelkit command works without the extra, and a command that needs it exits 2
with the install command.
"""

from __future__ import annotations

from labelkit.extras import require

APPLICATION_ID = "labelkit"
"""The Rerun application id of every recording labelkit writes."""


def require_rerun(command: str):
    """The ``rerun`` module, or ``UsageError`` naming the install command (exit 2;
    ``labelkit.extras``)."""
    return require("viz", command)
