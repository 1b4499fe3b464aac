"""The import graph: no cycle among the project's modules or among labelkit's
sub-packages, and no floor that imports upward.

Floors between the packages, lowest first: ``schemas``, then ``priors``, then
``vlm_clients`` and ``generators``, then ``labelkit``. Inside ``labelkit``, the suction
pick (``picking``) is the ground floor: it imports no other part of ``labelkit``. The
model, the evaluator and the physics labeller (``ordermind``, ``closed_loop``,
``physics``) sit above it and below the stages and the command layer (``stages``,
``runner``, ``build``, ``executors``, ``commands``, ``cli``); the physics labeller picks
with ``picking``, never through the evaluator.

Every ``import`` statement counts, the ones inside functions too (a lazy import still
ties two modules together), and so do the modules a registry names as strings for
``importlib.import_module`` (``REGISTRY``, ``LOCAL_LABELERS``, the studies). The checks
are functions of a source tree, so the tests below also run them on an empty tree and
on a tree with an injected cycle: they must fail there.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("schemas", "priors", "vlm_clients", "generators", "labelkit")
FLOORS = {"schemas": 0, "priors": 1, "vlm_clients": 2, "generators": 2, "labelkit": 3}
LABELKIT_GROUND = ("labelkit.picking",)
LABELKIT_LOW = ("labelkit.closed_loop", "labelkit.ordermind", "labelkit.physics")
LABELKIT_HIGH = (
    "labelkit.stages",
    "labelkit.runner",
    "labelkit.build",
    "labelkit.executors",
    "labelkit.commands",
    "labelkit.cli",
)
APART = (("labelkit.physics", "labelkit.closed_loop"),)
"""(importer, imported) pairs of one floor that must stay apart."""
MIN_MODULES = 100


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def find_modules(root: Path) -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            out[module_name(root, path)] = path
    return out


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The project module an imported name refers to (``a.b.c`` -> ``a.b`` if c is a name)."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules ``module`` imports: statements anywhere in it, and (when it
    calls ``import_module``) every string constant that names a project module."""
    source = path.read_text()
    tree = ast.parse(source, filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    dynamic = "import_module" in source
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                root = package.split(".")
                root = root[: len(root) - node.level + 1]
                base = ".".join([*root, base] if base else root)
            names = [f"{base}.{a.name}" for a in node.names] + [base]
        elif dynamic and isinstance(node, ast.Constant) and isinstance(node.value, str):
            name = node.value.partition(":")[0]
            names = [name] if name in modules else []
        else:
            continue
        for n in names:
            target = _resolve(n, modules)
            if target is not None and target != module:
                found.add(target)
    return found


def import_graph(root: Path) -> dict[str, set[str]]:
    modules = find_modules(root)
    return {m: imports_of(m, p, modules) for m, p in modules.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    colour: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        colour[m] = 1
        stack.append(m)
        for t in sorted(graph.get(m, ())):
            if colour.get(t) == 1:
                return stack[stack.index(t) :] + [t]
            if colour.get(t) is None:
                found = visit(t)
                if found:
                    return found
        stack.pop()
        colour[m] = 2
        return None

    for m in sorted(graph):
        if colour.get(m) is None:
            found = visit(m)
            if found:
                return found
    return None


def subpackage(module: str) -> str:
    """``labelkit.stages.label`` -> ``labelkit.stages``; top-level modules stay themselves."""
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "labelkit" else parts[0]


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """The graph between labelkit's sub-packages (and its top-level modules)."""
    out: dict[str, set[str]] = {}
    for m, targets in graph.items():
        if m.split(".")[0] != "labelkit" or m == "labelkit":
            continue
        src = subpackage(m)
        out.setdefault(src, set()).update(
            subpackage(t) for t in targets if t.startswith("labelkit.") and subpackage(t) != src
        )
    return out


def _within(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def floor_violations(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for m, targets in graph.items():
        for t in targets:
            if FLOORS[t.split(".")[0]] > FLOORS[m.split(".")[0]]:
                bad.append(f"{m} imports {t} (a higher package)")
            elif _within(m, LABELKIT_LOW) and _within(t, LABELKIT_HIGH):
                bad.append(f"{m} imports {t} (above it inside labelkit)")
            elif _within(m, LABELKIT_GROUND) and _within(t, ("labelkit",)):
                if not _within(t, LABELKIT_GROUND):
                    bad.append(f"{m} imports {t} (above the ground floor of labelkit)")
            elif any(_within(m, (a,)) and _within(t, (b,)) for a, b in APART):
                bad.append(f"{m} imports {t} (kept apart)")
    return sorted(bad)


def check_tree(root: Path) -> None:
    """Every check on the tree at ``root``; raises ``AssertionError`` on the first failure."""
    graph = import_graph(root)
    assert len(graph) > MIN_MODULES, f"{root}: read only {len(graph)} modules"
    assert "labelkit.commands" in graph.get("labelkit.cli", set()), "known edge missing"
    assert "labelkit.stages.generate" in graph.get("labelkit.stages.registry", set()), (
        "import_module edge of the stage registry missing"
    )
    bad = floor_violations(graph)
    assert not bad, bad
    cycle = find_cycle(graph)
    assert cycle is None, " -> ".join(cycle)
    cycle = find_cycle(package_graph(graph))
    assert cycle is None, "sub-package loop: " + " -> ".join(cycle)


GRAPH = import_graph(REPO)


def test_the_tree_reads_whole_and_passes():
    assert len(GRAPH) > MIN_MODULES
    assert "labelkit.closed_loop.config" in GRAPH["labelkit.closed_loop"]  # a registry string
    check_tree(REPO)


def test_no_import_cycle():
    cycle = find_cycle(GRAPH)
    assert cycle is None, " -> ".join(cycle)


def test_no_loop_between_labelkit_subpackages():
    cycle = find_cycle(package_graph(GRAPH))
    assert cycle is None, " -> ".join(cycle)


def test_no_floor_imports_upward():
    assert floor_violations(GRAPH) == []


def test_closed_loop_init_stays_light():
    """Importing the label stage (and so the physics labeller) loads no pybullet."""
    import subprocess
    import sys

    code = "import sys, labelkit.stages.label; print('pybullet' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert out.stdout.strip() == "False", out.stderr


# --------------------------------------------------------------- tests of the test


def test_the_checks_fail_on_an_empty_tree(tmp_path):
    with pytest.raises(AssertionError, match="read only 0 modules"):
        check_tree(tmp_path)


def _copy_tree(dst: Path) -> None:
    for pkg in PACKAGES:
        for path in (REPO / pkg).rglob("*.py"):
            target = dst / path.relative_to(REPO)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(path.read_text())


@pytest.mark.parametrize(
    ("module", "line", "message"),
    [
        ("labelkit/errors.py", "    from labelkit.cli import main\n", "labelkit.errors"),
        ("labelkit/physics/rank.py", "    from labelkit.runner import run_one\n", "inside"),
        ("labelkit/picking/seal.py", "    from labelkit.config import from_dict\n", "ground"),
        ("labelkit/physics/rank.py", "    from labelkit.closed_loop import run\n", "apart"),
        ("schemas/errors.py", "    import priors.config\n", "higher package"),
        ("labelkit/images.py", "    from labelkit.stages import label\n", "labelkit.images"),
    ],
)
def test_the_checks_fail_on_an_injected_edge(tmp_path, module, line, message):
    _copy_tree(tmp_path)
    check_tree(tmp_path)  # the copy passes as it is
    path = tmp_path / module
    path.write_text(path.read_text() + "\n\ndef _injected():\n" + line)
    with pytest.raises(AssertionError, match=message):
        check_tree(tmp_path)


def test_a_loop_between_subpackages_is_found_without_a_module_cycle():
    graph = {
        "labelkit.a.x": {"labelkit.b.y"},
        "labelkit.b.y": set(),
        "labelkit.b.z": {"labelkit.a.w"},
        "labelkit.a.w": set(),
    }
    assert find_cycle(graph) is None
    assert find_cycle(package_graph(graph)) == ["labelkit.a", "labelkit.b", "labelkit.a"]


def test_a_registry_string_is_an_edge(tmp_path):
    _copy_tree(tmp_path)
    path = tmp_path / "labelkit" / "stages" / "registry.py"
    text = path.read_text().replace('"noise": "labelkit.stages.noise",', '"noise": "labelkit.cli",')
    path.write_text(text)
    with pytest.raises(AssertionError, match="labelkit.cli"):
        check_tree(tmp_path)
