"""The stages labelkit knows, one line each, and the build graph derived from them.

Adding a stage (say, a physics-verified labeller) is one new module under
``labelkit/stages/`` that follows ``labelkit.stages.base`` and one line below. The
build graph, ``build --stages``, ``--plan`` and the single-stage CLI commands read it
from here: each stage's ``STAGE.reads`` names the stages it reads.

Modules are imported on first use (by name, so names can cross process boundaries).
"""

from __future__ import annotations

import importlib
from types import ModuleType

from labelkit.errors import UsageError

REGISTRY: dict[str, str] = {
    "generate": "labelkit.stages.generate",
    "annotate": "labelkit.stages.annotate",
    "label": "labelkit.stages.label",
    "aggregate": "labelkit.stages.aggregate",
    "noise": "labelkit.stages.noise",
    "cache": "labelkit.stages.cache",
}
"""stage name -> module. Order: any stage comes after the stages it reads."""

OWN_COMMAND: dict[str, str] = {
    "eval": "labelkit.stages.evaluate",
}
"""Stages the runner runs like any other but whose command is written by hand
(``labelkit eval``, in ``labelkit.commands``) and which no build runs: one closed-loop
episode per shard."""


def stage_module(stage: ModuleType | str) -> ModuleType:
    """A stage module, or its name (``"generate"``)."""
    if not isinstance(stage, str):
        return stage
    if stage in OWN_COMMAND:
        return importlib.import_module(OWN_COMMAND[stage])
    if stage not in REGISTRY:
        raise UsageError(f"unknown stage {stage!r}; expected one of {', '.join(REGISTRY)}")
    return importlib.import_module(REGISTRY[stage])


def module_named(dotted: str) -> ModuleType:
    """The stage module whose dotted name a pool worker was handed
    (``stage_module(name).__name__``): a worker that starts clean does not share the
    parent's registry (a stage registered at run time, as tests do), so modules cross
    process boundaries by name and are imported here, beside the registry's names."""
    return importlib.import_module(dotted)


def spec(name: str):
    """The ``StageSpec`` of a registered stage."""
    return stage_module(name).STAGE


def build_stages() -> list[str]:
    """The stages ``labelkit build`` runs, each after the stages it reads."""
    names = [n for n in REGISTRY if spec(n).in_build]
    ordered: list[str] = []
    while len(ordered) < len(names):
        progressed = False
        for n in names:
            if n not in ordered and all(up in ordered for up in spec(n).reads.values()):
                ordered.append(n)
                progressed = True
        if not progressed:
            left = sorted(set(names) - set(ordered))
            raise RuntimeError(f"stage registry: {left} read stages that are not built")
    return ordered


def downstream(name: str, among: list[str]) -> list[str]:
    """``name`` and every stage of ``among`` that reads it, directly or not."""
    out = [name]
    for n in among:
        if n not in out and any(up in out for up in spec(n).reads.values()):
            out.append(n)
    return out
