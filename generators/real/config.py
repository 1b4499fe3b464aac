"""``RealConfig``: the ``[generate.real]`` / ``[annotate.real]`` table (import + fit options).

It is ``FrameConfig`` (``generators.real.layouts``: how frames are read) joined with
``FitConfig`` (``generators.real.fitconfig``: how boxes are fitted), so one table
configures both stages; each side reads only its own fields.
"""

from __future__ import annotations

from dataclasses import dataclass

from generators.real.fitconfig import FitConfig
from generators.real.layouts import FrameConfig


@dataclass
class RealConfig(FrameConfig, FitConfig):
    """All options of the real-data path (see ``FrameConfig`` and ``FitConfig``)."""

    def __post_init__(self) -> None:
        self.check_import()
        self.check_fit()
