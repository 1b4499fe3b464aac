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
    if getattr(args, "plan", False):
        print(plan_study(args))
        return 0
    return int(importlib.import_module(module).main(args) or 0)


def plan_study(args: argparse.Namespace) -> str:
    """``study --plan``: the eval cells' episodes, CPU-hours, wall time and disk
    (``labelkit.closed_loop.cost``), episodes already committed in a cell cut short left
    out; nothing is run or written.

    A study module that can list its eval cells up front defines ``plan_cells(args) ->
    [(EvalConfig, folder, kept)]`` (``replanning``). The others choose their cells as
    they go (one per trained model), so their plan is that of one eval cell of a GT
    policy under ``[eval]``, and their training is not estimated."""
    from labelkit.closed_loop.cost import estimate, executor_text, format_plan
    from labelkit.stages.evaluate import committed_episodes

    module = importlib.import_module(STUDIES[args.name])
    lister = getattr(module, "plan_cells", None)
    if lister is None:
        from labelkit.studies.library import load_study

        study = load_study(args)
        cfg = study.eval_config(["sph"])
        cells = estimate(cfg)
        return format_plan(
            f"study {args.name} plan ({args.out}): one eval cell of [eval] (GT+SPH); this "
            "study evaluates one such cell per baseline and per trained model, and its "
            "training cells are not estimated",
            cells, cfg.workers, executor_text(cfg),
        )  # fmt: skip
    planned = lister(args)
    cells = []
    for cfg, folder, kept in planned:
        done = (
            {(p, d): cfg.episodes for p in cfg.policies for d in cfg.difficulties} if kept else {}
        )
        cells += estimate(cfg, done or committed_episodes(cfg, folder))
    kept = sum(k for _, _, k in planned)
    first = planned[0][0] if planned else None
    title = f"study {args.name} plan ({args.out}): {len(planned)} eval cell(s), {kept} kept"
    return format_plan(title, cells, first.workers if first else 1, executor_text(first))
