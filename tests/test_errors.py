"""Every user error is one line and exit 2 with nothing written; an unexpected error is a
short line and the path of a log with the traceback."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from labelkit.cli import main
from tests.fixtures import copy_build, one_line_error, tiny_config


def labelkit(*args) -> int:
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def built(tiny_build, tmp_path_factory) -> Path:
    return copy_build(tiny_build, tmp_path_factory.mktemp("errors") / "out")


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--concurrency", "0"], "--concurrency 0: expected an integer >= 1"),
        (["--samples", "0"], "--samples 0: expected an integer >= 1"),
        (["--provider", "nope"], "--provider nope: unknown; expected one of offline"),
        (["--workers", "0"], "--workers 0: expected a number of processes >= 1"),
    ],
)
def test_bad_label_flags(built, tmp_path, capsys, flags, needle):
    out = tmp_path / "lab"
    assert labelkit("label", built / "annotate", tiny_config(tmp_path), "--out", out, *flags) == 2
    one_line_error(capsys, needle)
    assert not out.exists()


def test_build_workers_zero(tmp_path, capsys):
    out = tmp_path / "o"
    assert labelkit("build", tiny_config(tmp_path), "--out", out, "--workers", "0") == 2
    one_line_error(capsys, "--workers 0")
    assert not out.exists()


def test_out_that_is_a_file(tmp_path, capsys):
    out = tmp_path / "file"
    out.write_text("x")
    assert labelkit("build", tiny_config(tmp_path), "--out", out) == 2
    one_line_error(capsys, "is a file; expected a folder")
    assert labelkit("generate", tiny_config(tmp_path), "--out", out) == 2
    one_line_error(capsys, "is a file")
    assert out.read_text() == "x"


def test_out_that_is_read_only(tmp_path, capsys, monkeypatch):
    target = tmp_path / "ro"
    target.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == target else real(p, mode))
    assert labelkit("generate", tiny_config(tmp_path), "--out", target / "g") == 2
    one_line_error(capsys, "is not writable")
    assert not (target / "g").exists()


@pytest.mark.parametrize("content", ["[1, 2]", '{"stage": "annotate", "shards": [1]}', "{"])
def test_manifest_of_the_wrong_shape(built, tmp_path, capsys, content):
    ann = tmp_path / "annotate"
    shutil.copytree(built / "annotate", ann)
    (ann / "manifest.json").write_text(content)
    out = tmp_path / "lab"
    assert labelkit("label", ann, tiny_config(tmp_path), "--out", out) == 2
    one_line_error(capsys, "manifest.json")
    assert not out.exists()
    assert labelkit("info", ann) == 2
    one_line_error(capsys, "manifest.json")


@pytest.mark.parametrize(
    "stage, command",
    [("generate", "annotate"), ("annotate", "label"), ("label", "aggregate")],
)
def test_shard_of_another_schema_version(built, tmp_path, capsys, stage, command):
    folder = tmp_path / stage
    shutil.copytree(built / stage, folder)
    meta_keys = pq.read_schema(folder / "data" / "shard-00000.parquet").metadata
    key = next(k for k in meta_keys if b"version" in k)
    table = pq.read_table(folder / "data" / "shard-00000.parquet")
    meta = dict(table.schema.metadata)
    meta[key] = b"99.0"
    pq.write_table(table.replace_schema_metadata(meta), folder / "data" / "shard-00000.parquet")
    if stage != "generate":  # downstream stages find the folders above through manifests
        for up in ("generate", "annotate"):
            if not (tmp_path / up).exists():
                shutil.copytree(built / up, tmp_path / up)
    out = tmp_path / "out"
    rc = labelkit(command, folder, tiny_config(tmp_path), "--out", out)
    assert rc == 2
    one_line_error(capsys, "schema version 99.0")
    assert not out.exists()


def test_wrong_kind_of_folder_for_show_and_train(built, tmp_path, capsys):
    assert labelkit("show", built / "label", "--out", tmp_path / "x.png") == 2
    one_line_error(capsys, "needs a scenes or benchmark folder")
    assert labelkit("train", built / "annotate", "--out", tmp_path / "run") == 2
    one_line_error(capsys, "needs a scenes or benchmark folder")
    assert not (tmp_path / "run").exists()


def test_generate_shard_out_of_range_writes_nothing(tmp_path, capsys):
    out = tmp_path / "g"
    assert labelkit("generate", tiny_config(tmp_path), "--out", out, "--shard", "99") == 2
    one_line_error(capsys, "--shard 99 is out of range")
    assert not out.exists()


def test_unexpected_error_prints_a_line_and_a_log(tmp_path, capsys, monkeypatch):
    import labelkit.commands as commands

    def broken(args):
        raise TypeError("an internal bug")

    monkeypatch.setattr(commands, "cmd_info", broken)
    monkeypatch.setenv("LABELKIT_LOG_DIR", str(tmp_path / "logs"))
    assert labelkit("info", tmp_path) == 3
    err = capsys.readouterr().err
    assert "internal error: TypeError: an internal bug" in err and "Traceback" not in err
    (log,) = (tmp_path / "logs").iterdir()
    assert "Traceback" in log.read_text() and "an internal bug" in log.read_text()
    assert oct(log.stat().st_mode & 0o777) == "0o600"
    assert main(["--debug", "info", str(tmp_path)]) == 3  # the traceback on screen, exit 3
    assert "Traceback" in capsys.readouterr().err


def test_an_unwritable_log_dir_gives_two_lines_not_two_tracebacks(tmp_path, capsys, monkeypatch):
    import labelkit.commands as commands

    def broken(args):
        raise TypeError("an internal bug")

    monkeypatch.setattr(commands, "cmd_info", broken)
    (tmp_path / "a-file").write_text("")
    monkeypatch.setenv("LABELKIT_LOG_DIR", str(tmp_path / "a-file" / "logs"))  # cannot exist
    assert labelkit("info", tmp_path) == 3
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 2, err
    assert "internal error: TypeError: an internal bug" in err
    assert "the traceback could not be written" in err and "--debug" in err


def test_damaged_manifest_json_is_not_a_traceback_in_build(built, tmp_path, capsys):
    out = tmp_path / "copy"
    shutil.copytree(built, out)
    (out / "label" / "manifest.json").write_text(json.dumps({"stage": 3}))
    assert labelkit("build", tiny_config(tmp_path), "--out", out) == 2
    one_line_error(capsys, "not a labelkit manifest")


def test_garbage_checkpoint_and_unknown_policy(built, tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_text("garbage")
    assert labelkit("predict", bad, built / "benchmark", "--out", tmp_path / "p") == 2
    one_line_error(capsys, "not a checkpoint")
    assert (
        labelkit("predict", tmp_path / "none.pt", built / "benchmark", "--out", tmp_path / "p") == 2
    )
    one_line_error(capsys, "no such file")
    ckpt = tmp_path / "zip.pt"
    ckpt.write_bytes(b"PK\x03\x04 not really")
    assert labelkit("predict", ckpt, built / "label", "--out", tmp_path / "p") == 2
    one_line_error(capsys, "needs a scenes or benchmark folder")
    assert not (tmp_path / "p").exists()
    pytest.importorskip("pybullet")
    assert labelkit("eval", "--policy", "nope", "--episodes", "1", "--out", tmp_path / "e") == 2
    one_line_error(capsys, "--policy nope: unknown policy; expected one of")
    assert labelkit("eval", "--policy", f"model:{bad}", "--out", tmp_path / "e") == 2
    one_line_error(capsys, "not a checkpoint")
    assert not (tmp_path / "e").exists()


# ----------------------------------------------------------------------------- the probe's "poor" cases


def test_fit_policies_without_a_known_order_are_one_line(tmp_path, capsys):
    for spec in ("fit:bogus", "fit", "fit:"):
        assert labelkit("eval", "--policy", spec, "--out", tmp_path / "e") == 2
        one_line_error(capsys, f"--policy {spec}:", "fit:ORDER", "sph")
    cfg = tmp_path / "ev.toml"
    cfg.write_text('[eval]\npolicies = ["sph", "fit:nope"]\n')
    assert labelkit("eval", cfg, "--out", tmp_path / "e") == 2
    one_line_error(capsys, "ev.toml", "fit:nope", "fit:ORDER")
    assert not (tmp_path / "e").exists()


def test_an_unknown_model_override_names_the_key(built, tmp_path, capsys):
    pytest.importorskip("torch")
    cfg = tmp_path / "t.toml"
    cfg.write_text("[train]\nmodel_overrides = { bogus = 3 }\n")
    assert labelkit("train", built / "benchmark", cfg, "--out", tmp_path / "r") == 2
    err = one_line_error(capsys, "model_overrides: unknown key 'bogus'", "d_model")
    assert "__init__" not in err and not (tmp_path / "r").exists()


def test_an_out_under_a_file_is_one_line_for_every_command(built, tmp_path, capsys):
    a_file = tmp_path / "note.txt"
    a_file.write_text("x")
    bench = built / "benchmark"
    for args in (
        ["build", tiny_config(tmp_path), "--out", a_file / "x" / "y"],
        ["show", bench, "--out", a_file / "x.png"],
        ["view", bench, "--out", a_file / "x.rrd"],
    ):
        assert labelkit(*args) == 2, args
        err = one_line_error(capsys, "note.txt is a file, not a folder")
        assert "Errno" not in err
    assert a_file.read_text() == "x"


def test_view_refuses_a_recording_inside_its_input(built, tmp_path, capsys):
    bench = built / "benchmark"
    before = sorted(p.relative_to(bench) for p in bench.rglob("*"))
    assert labelkit("view", bench, "--out", bench / "data" / "x.rrd") == 2
    one_line_error(capsys, "lies inside the input")
    assert sorted(p.relative_to(bench) for p in bench.rglob("*")) == before


def test_a_config_that_asks_for_no_scene_is_refused_up_front(tmp_path, capsys):
    cfg = tiny_config(tmp_path, easy=0, moderate=0)
    for command in ("build", "generate"):
        assert labelkit(command, cfg, "--out", tmp_path / "o") == 2
        one_line_error(capsys, "samples:", "asks for no scene")
    assert not (tmp_path / "o").exists()
