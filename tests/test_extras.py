"""Optional dependencies (``labelkit.extras``): a command that needs a missing one exits 2
with the install command and writes nothing; the package metadata matches the code."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import pytest

from labelkit.extras import DIST, EXTRAS, require
from schemas.errors import InputError
from tests.fixtures import labelkit

REPO = Path(__file__).resolve().parents[1]


def _error(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert "Traceback" not in err and len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize(
    ("module", "argv", "hint"),
    [
        ("torch", ["train", "{tmp}/bench", "--out", "{tmp}/out"], "pip install -e '.[torch]'"),
        ("torch", ["predict", "{tmp}/c.pt", "{tmp}/bench", "--out", "{tmp}/out"], "[torch]"),
        ("matplotlib", ["eval", "--episodes", "1", "--out", "{tmp}/out"], "'matplotlib>=3.7'"),
        ("matplotlib", ["study", "main", "--out", "{tmp}/out"], "'matplotlib>=3.7'"),
        ("rerun", ["view", "{tmp}/bench", "--out", "{tmp}/out/v.rrd"], "pip install -e '.[viz]'"),
    ],
)
def test_a_missing_dependency_exits_2_with_the_install_command(
    tmp_path, monkeypatch, capsys, module, argv, hint
):
    monkeypatch.setitem(sys.modules, module, None)  # `import module` raises ImportError
    argv = [a.format(tmp=tmp_path) for a in argv]
    assert labelkit(*argv) == 2
    line = _error(capsys)
    assert f"{module} is not installed" in line and hint in line, line
    assert not (tmp_path / "out").exists()


def test_eval_of_a_model_policy_needs_torch(tmp_path, monkeypatch, capsys):
    ckpt = tmp_path / "c.pt"
    ckpt.write_bytes(b"PK\x03\x04")
    monkeypatch.setitem(sys.modules, "torch", None)
    argv = ["eval", "--policy", f"model:{ckpt}", "--episodes", "1", "--out", tmp_path / "out"]
    assert labelkit(*argv) == 2
    assert "`labelkit eval --policy model:` needs the torch extra" in _error(capsys)


def test_every_extra_names_a_pyproject_extra_holding_its_requirement():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    for name, extra in EXTRAS.items():
        listed = extras.get(extra.extra) if extra.extra else project["dependencies"]
        assert listed is not None, name
        for requirement in extra.pip.split():
            assert requirement.strip("'") in listed, (name, requirement)
    assert project["name"] == DIST


def test_require_returns_the_module_or_refuses(monkeypatch):
    assert require("plots", "eval").__name__ == "matplotlib"
    monkeypatch.setitem(sys.modules, "yaml", None)
    with pytest.raises(InputError, match="needs the real extra .yaml is not installed"):
        require("real", "annotate")


def test_requires_python_admits_no_version_without_tomllib():
    """The code reads TOML with the standard library's ``tomllib`` (3.11+)."""
    uses = [p for p in (REPO / "labelkit").rglob("*.py") if "import tomllib" in p.read_text()]
    assert uses
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert project["requires-python"] == ">=3.11"


def test_annotate_of_real_frames_needs_the_real_extra(tmp_path, monkeypatch, capsys):
    from tests.test_pipeline import _real_frame_with_a_speck

    frames = _real_frame_with_a_speck(tmp_path)
    assert labelkit("generate", "--out", tmp_path / "gen", "--from-real", frames) == 0
    capsys.readouterr()
    monkeypatch.setitem(sys.modules, "open3d", None)
    assert labelkit("annotate", tmp_path / "gen", "--out", tmp_path / "out") == 2
    assert "pip install -e '.[real]'" in _error(capsys)
    assert not (tmp_path / "out").exists()
