"""The import graph: no cycle among the project's modules or among labelkit's
sub-packages, and no floor that imports upward.

Floors between the packages, lowest first: ``schemas``, then ``priors``, then
``vlm_clients`` and ``generators``, then ``labelkit``. Inside ``labelkit``, the suction
pick (``picking``) is the ground floor: it imports no other part of ``labelkit``. The
model, the evaluator and the physics labeller (``ordermind``, ``closed_loop``,
``physics``) sit above it and below the stages and the command layer (``stages``,
``runner``, ``build``, ``executors``, ``commands``, ``cli``); the physics labeller picks
with ``picking``, never through the evaluator.

Packages on one floor are siblings and do not import each other (``vlm_clients`` and
``generators``: only ``labelkit`` joins them), and no product module imports ``tests``.

Every ``import`` statement counts, the ones inside functions too (a lazy import still
ties two modules together), and so do ``__import__("name")`` calls and the modules a
registry names as strings for ``importlib.import_module`` (``REGISTRY``,
``LOCAL_LABELERS``, the studies). A computed name (``import_module(f"labelkit.{x}")``)
counts as an edge to every module under its constant prefix; one with no such prefix,
or a variable in a module that holds no registry string, is an error: the graph could
not see it. The checks are functions of a source tree, so the tests below also run
them on an empty tree and on trees with injected edges: they must fail there.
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


DYNAMIC_IMPORTS = ("import_module", "__import__")
TEST_PACKAGE = "tests"
EXTERNAL_PRAGMA = "# imports: third-party only"


def _dynamic_call(node: ast.AST) -> ast.expr | None:
    """The name argument of an ``import_module(...)`` / ``__import__(...)`` call, else None."""
    if not isinstance(node, ast.Call) or not node.args:
        return None
    func = node.func
    name = func.id if isinstance(func, ast.Name) else getattr(func, "attr", None)
    return node.args[0] if name in DYNAMIC_IMPORTS else None


def _constant_prefix(arg: ast.expr) -> str:
    """The constant text an f-string or ``"..." + x`` name starts with ("" if none)."""
    if isinstance(arg, ast.JoinedStr) and arg.values:
        first = arg.values[0]
        return first.value if isinstance(first, ast.Constant) else ""
    if isinstance(arg, ast.BinOp) and isinstance(arg.op, ast.Add):
        left = arg.left
        return left.value if isinstance(left, ast.Constant) and isinstance(left.value, str) else ""
    return ""


def _names_a_module(node: ast.AST, modules: dict[str, Path]) -> bool:
    return (
        isinstance(node, ast.Constant)
        and isinstance(node.value, str)
        and node.value.partition(":")[0] in modules
    )


def dynamic_imports(
    tree: ast.AST, modules: dict[str, Path], source: str
) -> tuple[list[str], list[tuple[int, str]]]:
    """The names a module's ``import_module`` / ``__import__`` calls reach, and the calls
    the graph cannot see, as (line, why). A constant name is itself; a computed name
    with a constant prefix reaches every module under that prefix; a variable is read
    through the module's registry strings (which ``imports_of`` counts), so a module
    without one cannot be followed, unless its line says ``EXTERNAL_PRAGMA`` (a helper
    that loads optional third-party packages by name)."""
    has_registry = any(_names_a_module(n, modules) for n in ast.walk(tree))
    lines = source.splitlines()
    names: list[str] = []
    unseen: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        arg = _dynamic_call(node)
        if arg is None:
            continue
        if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
            names.append(arg.value)
            continue
        prefix = _constant_prefix(arg).rstrip(".")
        if isinstance(arg, (ast.JoinedStr, ast.BinOp)):
            under = [m for m in modules if m == prefix or m.startswith(prefix + ".")]
            if prefix.split(".")[0] == TEST_PACKAGE:
                names.append(prefix)
            elif prefix and under:
                names.extend(under)
            else:
                unseen.append((node.lineno, "a computed name with no module prefix"))
        elif not has_registry and EXTERNAL_PRAGMA not in lines[node.lineno - 1]:
            unseen.append((node.lineno, "a name from no registry string in this module"))
    return names, unseen


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The modules ``module`` imports: statements anywhere in it, ``__import__`` and
    ``import_module`` calls (see ``dynamic_imports``), and (when it calls either) every
    string constant that names a project module. Project modules by their names; an
    import of the test package by its full dotted name (``tests.fixtures``)."""
    source = path.read_text()
    tree = ast.parse(source, filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    dynamic = any(word in source for word in DYNAMIC_IMPORTS)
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
        elif dynamic and _names_a_module(node, modules):
            names = [node.value.partition(":")[0]]
        else:
            continue
        found.update(_targets(names, module, modules))
    if dynamic:
        found.update(_targets(dynamic_imports(tree, modules, source)[0], module, modules))
    return found


def _targets(names: list[str], module: str, modules: dict[str, Path]) -> set[str]:
    out = set()
    for n in names:
        if n.split(".")[0] == TEST_PACKAGE:
            out.add(n)
            continue
        target = _resolve(n, modules)
        if target is not None and target != module:
            out.add(target)
    return out


def unseen_imports(root: Path) -> list[str]:
    """``module:line: why`` for every dynamic import whose target the graph cannot see."""
    modules = find_modules(root)
    out = []
    for m, path in modules.items():
        source = path.read_text()
        if not any(word in source for word in DYNAMIC_IMPORTS):
            continue
        tree = ast.parse(source, filename=str(path))
        for line, why in dynamic_imports(tree, modules, source)[1]:
            out.append(f"{m}:{line}: computed import name ({why})")
    return sorted(out)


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
        src = m.split(".")[0]
        if src not in FLOORS:
            continue  # a node that only stands as a target (``tests.fixtures``)
        for t in targets:
            dst = t.split(".")[0]
            if dst == TEST_PACKAGE:
                bad.append(f"{m} imports {t} (the tests)")
            elif FLOORS[dst] > FLOORS[src]:
                bad.append(f"{m} imports {t} (a higher package)")
            elif FLOORS[dst] == FLOORS[src] and dst != src:
                bad.append(f"{m} imports {t} (a sibling package on its floor)")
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
    bad = floor_violations(graph) + unseen_imports(root)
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


# The four edges an earlier checker missed, each injected into a copy of the tree.
MISSED_EDGES = [
    ("schemas/errors.py", ['__import__("labelkit.cli")'], "higher package"),
    (
        "priors/config.py",
        ["import importlib", 'importlib.import_module(f"labelkit.stages.{name}")'],
        "schemas|priors.config imports labelkit.stages",
    ),
    ("vlm_clients/answers.py", ["from generators.sim.config import SimConfig"], "sibling"),
    ("generators/real/errors.py", ["import vlm_clients.cache"], "sibling"),
    ("labelkit/images.py", ["from tests.fixtures import tiny_config"], "the tests"),
    ("labelkit/images.py", ['__import__("tests.fixtures.loopback")'], "the tests"),
]


def _inject(root: Path, module: str, lines: list[str]) -> None:
    path = root / module
    body = "".join(f"    {line}\n" for line in lines)
    path.write_text(path.read_text() + "\n\ndef _injected(name, pkg):\n" + body)


@pytest.mark.parametrize(("module", "lines", "message"), MISSED_EDGES)
def test_the_checks_fail_on_an_edge_they_once_missed(tmp_path, module, lines, message):
    _copy_tree(tmp_path)
    _inject(tmp_path, module, lines)
    with pytest.raises(AssertionError, match=message):
        check_tree(tmp_path)


def _small_tree(root: Path, files: dict[str, str]) -> list[str]:
    """Write ``files`` (path -> source) under ``root``; return the floor violations and
    unseen imports of that tree."""
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return floor_violations(import_graph(root)) + unseen_imports(root)


SMALL = {
    "schemas/__init__.py": "",
    "priors/__init__.py": "import schemas\n",
    "vlm_clients/__init__.py": "",
    "generators/__init__.py": "",
    "generators/sim.py": "",
    "labelkit/__init__.py": "",
    "labelkit/cli.py": "import generators.sim, vlm_clients\n",
}


@pytest.mark.parametrize(
    ("source", "message"),
    [
        ("__import__('labelkit.cli')\n", "priors imports labelkit.cli (a higher package)"),
        ("__import__('tests.fixtures')\n", "priors imports tests.fixtures (the tests)"),
        ("import tests\n", "priors imports tests (the tests)"),
        (
            "import importlib\nimportlib.import_module(f'tests.fixtures.{x}')\n",
            "priors imports tests.fixtures (the tests)",
        ),
        (
            "from importlib import import_module\nimport_module('labelkit.' + x)\n",
            "priors imports labelkit.cli (a higher package)",
        ),
        ("import importlib\nimportlib.import_module(f'{x}.cli')\n", "no module prefix"),
        ("import importlib\nimportlib.import_module(x)\n", "no registry string"),
        ("import importlib\nimportlib.import_module(X[x])\nX = {'a': 'labelkit.cli'}\n", "higher"),
    ],
)
def test_each_dynamic_form_is_seen(tmp_path, source, message):
    bad = _small_tree(tmp_path, {**SMALL, "priors/__init__.py": source})
    assert any(message in b for b in bad), bad


def test_a_clean_small_tree_and_a_third_party_helper_pass(tmp_path):
    helper = "import importlib\n\ndef need(name):\n    return importlib.import_module(name)  "
    files = {**SMALL, "labelkit/optional.py": helper + EXTERNAL_PRAGMA + "\n"}
    assert _small_tree(tmp_path, files) == []
    graph = import_graph(tmp_path)
    assert graph["labelkit.cli"] == {"generators.sim", "vlm_clients"}
    assert graph["priors"] == {"schemas"}


def test_vlm_clients_and_generators_are_siblings(tmp_path):
    files = {**SMALL, "vlm_clients/__init__.py": "def f():\n    from generators import sim\n"}
    bad = _small_tree(tmp_path, files)
    assert "vlm_clients imports generators.sim (a sibling package on its floor)" in bad
    assert all("sibling" in b for b in bad), bad
