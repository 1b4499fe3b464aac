"""The stage registry drives build, --stages and the CLI: a new stage is one module
(``tests/toy_stage.py``) and one registry line."""

from __future__ import annotations

import pytest

from labelkit.cli import main
from labelkit.stages import registry
from schemas.io import iter_rows
from tests.fixtures import tiny_config


def test_build_graph_comes_from_the_registry():
    assert registry.build_stages() == ["generate", "annotate", "label", "aggregate"]
    assert registry.downstream("annotate", registry.build_stages()) == [
        "annotate",
        "label",
        "aggregate",
    ]


def test_a_new_stage_is_one_module_and_one_line(tmp_path, monkeypatch):
    monkeypatch.setitem(registry.REGISTRY, "toy", "tests.toy_stage")
    assert registry.build_stages()[-1] == "toy"
    cfg = tmp_path / "toy.toml"
    cfg.write_text(tiny_config(tmp_path).read_text() + "\n[toy]\nscale = 2\n")
    out = tmp_path / "out"
    assert main(["build", str(cfg), "--out", str(out), "--workers", "1"]) == 0
    rows = list(iter_rows(out / "toy"))
    assert len(rows) == 6 and all(r["labels"] == 3 * 2 for r in rows)
    # a change of [toy] only adds a toy@HASH folder; nothing else is redone
    cfg.write_text(cfg.read_text().replace("scale = 2", "scale = 3"))
    assert main(["build", str(cfg), "--out", str(out), "--workers", "1", "--stages", "toy"]) == 0
    (again,) = out.glob("toy@*")
    assert all(r["labels"] == 9 for r in iter_rows(again))
    # ... and its own command, from the same module: `labelkit toy LABELS [CONFIG] --out`
    alone = tmp_path / "alone"
    assert main(["toy", str(out / "label"), str(cfg), "--out", str(alone), "--set", "scale=5"]) == 0
    assert sorted(r["labels"] for r in iter_rows(alone)) == [15] * 6
    assert main(["toy", str(out / "label"), "--out", str(alone), "--shard", "0"]) == 2  # scale 1


def test_a_stage_command_plans_once(tmp_path, monkeypatch, capsys):
    from labelkit.stages import generate

    calls = []
    real = generate.prepare

    def counting(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(generate, "prepare", counting)
    out = tmp_path / "g"
    assert main(["generate", str(tiny_config(tmp_path)), "--out", str(out), "--shard", "0"]) == 0
    assert len(calls) == 1
    assert "generate  1/" in capsys.readouterr().out


def test_stage_flags_return_a_new_config_never_toml_text(tmp_path):
    from labelkit.cli import build_parser
    from labelkit.stages import generate

    odd = tmp_path / 'frames \\ it\'s "quoted"'
    args = build_parser().parse_args(["generate", "--out", "o", "--from-real", str(odd)])
    cfg = generate.apply_arguments(generate.GenerateConfig(), args)
    assert cfg.source == "real" and cfg.real_dir == str(odd)


def test_unknown_stage_is_a_usage_error(tmp_path, capsys):
    assert main(["build", str(tiny_config(tmp_path)), "--out", str(tmp_path / "o"),
                 "--stages", "physics"]) == 2  # fmt: skip
    assert "--stages: unknown stage 'physics'" in capsys.readouterr().err
    with pytest.raises(Exception, match="unknown stage"):
        registry.stage_module("physics")
