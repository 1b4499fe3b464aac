"""The optional dependencies, checked in one place.

Each extra of ``pyproject.toml`` that a command needs is one ``Extra`` in ``EXTRAS``:
the modules it provides, the ``pip install`` line that gets it, and what needs it.
``require(name, command)`` imports its modules and raises ``UsageError`` (exit 2, one
line naming the install command) when one is missing, so a command checks before it
writes anything. ``DIST`` is the distribution name (the import name stays ``labelkit``).

=========  ======================  ============================================
extra      modules                 needed by
=========  ======================  ============================================
torch      torch                   ``train``, ``predict``, ``eval --policy model:``
viz        rerun                   ``view``, ``eval --record``
real       open3d, yaml            ``annotate`` of real frames, YAML intrinsics
ray        ray                     ``--executor ray``
hf         datasets                loading a benchmark with Hugging Face ``datasets``
=========  ======================  ============================================

matplotlib (the plots of ``eval`` and ``study``) is a base dependency; it is checked
here too, so a broken install says what to do instead of failing after the episodes.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import ModuleType

from labelkit.errors import UsageError

DIST = "ordermind-labelkit"
"""The distribution name in the package index (``labelkit`` there is another project)."""


@dataclass(frozen=True)
class Extra:
    """modules: import names it provides. pip: what to install (a requirement line).
    extra: the ``pyproject.toml`` extra that holds it ("" for a base dependency)."""

    modules: tuple[str, ...]
    pip: str
    extra: str = ""

    def install_hint(self) -> str:
        if not self.extra:
            return f"pip install {self.pip}  (a base dependency of {DIST}: reinstall it)"
        return f"pip install -e '.[{self.extra}]'  (or: pip install {self.pip})"


EXTRAS: dict[str, Extra] = {
    "torch": Extra(("torch",), "'torch==2.13.0'", "torch"),
    "viz": Extra(("rerun",), "'rerun-sdk>=0.46,<0.47'", "viz"),
    "real": Extra(("open3d", "yaml"), "'open3d-cpu>=0.18' 'pyyaml>=6'", "real"),
    "ray": Extra(("ray",), "'ray>=2.9'", "ray"),
    "hf": Extra(("datasets",), "'datasets>=2.16'", "hf"),
    "plots": Extra(("matplotlib",), "'matplotlib>=3.7'"),
}


def require(name: str, command: str) -> ModuleType:
    """The first module of extra ``name`` (imported), or ``UsageError`` naming the install
    command; ``command`` is what needs it, as the user typed it (``"eval --record"``)."""
    extra = EXTRAS[name]
    modules = []
    for module in extra.modules:
        try:
            modules.append(importlib.import_module(module))  # imports: third-party only
        except ImportError:
            what = f"the {name} extra" if extra.extra else module
            raise UsageError(
                f"`labelkit {command}` needs {what} ({module} is not installed): "
                f"{extra.install_hint()}"
            ) from None
    return modules[0]
