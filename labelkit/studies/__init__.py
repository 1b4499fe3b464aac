"""The paper's studies as commands: ``labelkit study NAME CONFIG --out DIR``.

Each study is one module of this package with a ``main(args) -> int`` and, when it has
settings of its own, a dataclass ``SETTINGS`` read from the config's ``[study.NAME]``
(``[study]`` itself holds the settings every study shares, ``library.StudySettings``).
The name on the command line maps to the module here: a new study is one module and
one line of ``STUDIES``. A study writes its table in the paper's layout as Markdown,
CSV, JSON and a PNG plot (``labelkit.studies.report``), and keeps each finished cell
so that a rerun only does what is missing (``labelkit.studies.library``).
"""

from __future__ import annotations

import argparse
import importlib

from labelkit.errors import UsageError

STUDIES = {
    "main": "labelkit.studies.main",
    "noise": "labelkit.studies.noise",
    "replanning": "labelkit.studies.replanning",
    "loss-weight": "labelkit.studies.loss_weight",
    "ablation": "labelkit.studies.ablation",
    "labels": "labelkit.studies.labels",
    "generalisation": "labelkit.studies.generalisation",
    "perception": "labelkit.studies.perception",
}


def study_settings(name: str) -> type | None:
    """The settings dataclass of study ``name`` (its module's ``SETTINGS``: the
    ``[study.NAME]`` table), or None for a study without settings of its own."""
    return getattr(importlib.import_module(STUDIES[name]), "SETTINGS", None)


def settings_registry() -> dict[str, type | None]:
    """Every study's name -> its settings class (``study_settings``), what
    ``library.load_study`` checks the ``[study.NAME]`` tables of a config against."""
    return {name: study_settings(name) for name in STUDIES}


def run_study(args: argparse.Namespace) -> int:
    """Run study ``args.name``; its ``main`` gets ``args`` with ``study_settings`` set
    (``settings_registry``: the library takes the studies from here, not by import)."""
    module = STUDIES.get(args.name)
    if module is None:
        raise UsageError(
            f"study: unknown study {args.name!r}; expected one of {', '.join(STUDIES)}"
        )
    args.study_settings = settings_registry()
    return int(importlib.import_module(module).main(args) or 0)
