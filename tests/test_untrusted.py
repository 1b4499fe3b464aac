"""Untrusted inputs stay harmless: checkpoints and side-file pickles never run code or
allocate what they name, the upgrade never follows a symlink, readers verify what they
read, no output lands inside an input, and counts are bounded."""

from __future__ import annotations

import os
import pickle
import shutil
import tracemalloc
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from labelkit.cli import main
from schemas.arrow import SAMPLE_SCHEMA
from schemas.codec import encode_sample
from schemas.errors import DamagedFile, InvalidOrder
from schemas.io import ShardWriter, iter_samples, shard_path
from tests.fixtures import copy_build, one_line_error, tiny_config


def labelkit(*args) -> int:
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def built(tiny_build, tmp_path_factory) -> Path:
    return copy_build(tiny_build, tmp_path_factory.mktemp("untrusted") / "out")


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# ----------------------------------------------------------------------------- checkpoints


class _RunsCode:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _evil_checkpoint(tmp_path: Path) -> tuple[Path, Path]:
    torch = pytest.importorskip("torch")
    marker = tmp_path / "owned"
    path = tmp_path / "evil.pt"
    torch.save({"format": 1, "train_config": {}, "payload": _RunsCode(marker)}, path)
    return path, marker


def test_a_code_running_checkpoint_never_runs(built, tmp_path, capsys):
    from labelkit.errors import UsageError
    from labelkit.ordermind.checkpoint import load_checkpoint

    ckpt, marker = _evil_checkpoint(tmp_path)
    with pytest.raises(UsageError, match="refused"):
        load_checkpoint(ckpt)
    assert labelkit("predict", ckpt, built / "benchmark", "--out", tmp_path / "p") == 2
    err = one_line_error(capsys, "evil.pt", "refused", "posix.system")
    assert "weights_only" not in err and "PyTorch" not in err  # not torch's advice to disable it
    assert not (tmp_path / "p").exists()
    pytest.importorskip("pybullet")
    assert labelkit("eval", "--policy", f"model:{ckpt}", "--out", tmp_path / "e") == 2
    one_line_error(capsys, "evil.pt", "refused")
    assert not marker.exists() and not (tmp_path / "e").exists()


def test_a_checkpoint_of_the_wrong_kind_is_one_line(built, tmp_path, capsys):
    torch = pytest.importorskip("torch")
    for name, value in [
        ("list.pt", [1, 2, 3]),
        ("weights.pt", {"layer.weight": torch.zeros(2)}),
        ("shapes.pt", {"format": 1, "train_config": {}, "model_config": {}, "model": {"x": 1}}),
    ]:
        torch.save(value, tmp_path / name)
        assert (
            labelkit("predict", tmp_path / name, built / "benchmark", "--out", tmp_path / "p") == 2
        )
        one_line_error(capsys, name)
    assert not (tmp_path / "p").exists()


# ----------------------------------------------------------------------------- side-file pickles


class _Bomb:
    """Pickles as numpy's own ``_reconstruct`` naming 200 million elements."""

    def __reduce__(self):
        from numpy._core.multiarray import _reconstruct

        return (_reconstruct, (np.ndarray, (200_000_000,), b"b"), None)


def test_the_pickle_bomb_is_refused_within_50_mb(tmp_path):
    from generators.real.errors import RealDataError
    from generators.real.readers import read_intrinsics
    from generators.real.safe_pickle import UnsafePickleError, load_restricted

    data = pickle.dumps({"intrinsics": _Bomb()}, protocol=2)
    assert len(data) < 1000
    state = (1, (200_000_000,), np.dtype("f8"), False, b"")
    staged = pickle.dumps({"intrinsics": _Staged(state)}, protocol=4)  # the shape in the state
    tracemalloc.start()
    try:
        for blob in (data, staged):
            with pytest.raises(UnsafePickleError, match="elements"):
                load_restricted(blob)
        (tmp_path / "meta_data.pkl").write_bytes(data)
        with pytest.raises(RealDataError, match="elements"):
            read_intrinsics(tmp_path / "meta_data.pkl", "00")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 50e6, peak


class _Staged:
    def __init__(self, state) -> None:
        self.state = state

    def __reduce__(self):
        from numpy._core.multiarray import _reconstruct

        return (_reconstruct, (np.ndarray, (0,), b"b"), self.state)


def _nested_list_bomb(levels: int) -> list:
    x: list = []
    for _ in range(levels):
        x = [x, x]  # one list named twice: 2^levels entries once expanded
    return x


def test_the_nested_list_bomb_is_refused_by_the_entry_budget(tmp_path, monkeypatch):
    from generators.real.errors import RealDataError
    from generators.real.readers import read_intrinsics
    from generators.real.safe_pickle import MAX_CONTAINER_ELEMENTS, _Walk

    data = pickle.dumps({"intrinsics": _nested_list_bomb(30)}, protocol=4)
    assert len(data) < 2000
    (tmp_path / "meta_data.pkl").write_bytes(data)
    charges = []
    charge = _Walk.charge
    monkeypatch.setattr(_Walk, "charge", lambda self, n: (charges.append(n), charge(self, n)))
    with pytest.raises(RealDataError, match="meta_data.pkl.*more entries") as info:
        read_intrinsics(tmp_path / "meta_data.pkl", "00")
    assert "\n" not in str(info.value)
    assert sum(charges) > MAX_CONTAINER_ELEMENTS and len(charges) < 200  # stopped, not walked


def test_shared_lists_stay_shared_and_a_self_holding_list_is_refused():
    from generators.real.safe_pickle import UnsafePickleError, load_restricted

    inner = [1, 2]
    back = load_restricted(pickle.dumps({"a": inner, "b": inner, "c": _nested_list_bomb(8)}))
    assert back["a"] is back["b"] and back["a"] == [1, 2]
    assert back["c"][0] is back["c"][1]
    loop: list = [1]
    loop.append(loop)
    with pytest.raises(UnsafePickleError, match="holds itself"):
        load_restricted(pickle.dumps(loop))
    deep: list = []
    for _ in range(40):
        deep = [deep]
    with pytest.raises(UnsafePickleError, match="deeper than 32"):
        load_restricted(pickle.dumps(deep))


def test_genuine_side_files_still_read(assets):
    from generators.real.readers import read_ee_pose, read_intrinsics, read_pose

    meta = assets / "real" / "m2t2-published" / "00" / "meta_data.pkl"
    assert read_intrinsics(meta, "00").k.shape == (3, 3)
    assert read_pose(meta, "00").shape == (4, 4)
    assert read_ee_pose(meta, "00").shape == (7,)


# ----------------------------------------------------------------------------- upgrade


def test_the_upgrade_never_follows_a_symlink(built, tmp_path, capsys):
    from schemas.upgrade import main as upgrade

    old = _copy(built / "benchmark", tmp_path / "old")
    secret = tmp_path / "secret.txt"
    secret.write_text("root only")
    secret.chmod(0o600)
    (old / "figures" / "leak.png").symlink_to(secret)
    assert upgrade([str(old), str(tmp_path / "new")]) == 2
    err = capsys.readouterr().err.strip()
    assert "symlink" in err and "leak.png" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "new").exists()


def test_the_upgrade_refuses_a_folder_that_is_not_a_stage_folder(tmp_path, capsys):
    from schemas.upgrade import main as upgrade

    etc = tmp_path / "etc"
    etc.mkdir()
    (etc / "passwd").write_text("x")
    assert upgrade([str(etc), str(tmp_path / "new")]) == 2
    assert "not a labelkit stage folder" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()


def test_the_upgrade_copies_only_the_files_it_knows(built, tmp_path):
    from schemas.upgrade import upgrade_folder

    old = _copy(built / "benchmark", tmp_path / "old")
    (old / "notes.txt").write_text("stray")
    (old / "data" / "planted.parquet").write_bytes((old / "manifest.json").read_bytes())
    assert upgrade_folder(old, tmp_path / "new").files == 3
    new_files = {str(p.relative_to(tmp_path / "new")) for p in (tmp_path / "new").rglob("*")}
    assert "notes.txt" not in new_files and "data/planted.parquet" not in new_files
    assert {"README.md", "manifest.json", "splits.json"} <= new_files
    assert len(list(iter_samples(tmp_path / "new"))) == 6


def test_the_upgrade_refuses_an_output_inside_its_input(built, tmp_path, capsys):
    from schemas.upgrade import main as upgrade

    old = _copy(built / "benchmark", tmp_path / "old")
    assert upgrade([str(old), str(old / "data" / "up")]) == 2
    assert "inside" in capsys.readouterr().err
    assert not (old / "data" / "up").exists()


# ----------------------------------------------------------------------------- readers verify


def _flip_order_bit(path: Path) -> None:
    """Flip one bit inside the first data page of the ``order`` column (same size)."""
    meta = pq.ParquetFile(path).metadata
    col = next(
        meta.row_group(0).column(i)
        for i in range(meta.num_columns)
        if meta.row_group(0).column(i).path_in_schema.startswith("order")
    )
    offset = col.data_page_offset + col.total_compressed_size - 3
    raw = bytearray(path.read_bytes())
    raw[offset] ^= 0x10
    path.write_bytes(bytes(raw))


def test_a_bit_flip_in_order_is_caught_by_cache_and_train(built, tmp_path, capsys):
    bench = _copy(built / "benchmark", tmp_path / "bench")
    shard = bench / "data" / "train" / "easy" / "shard-00001.parquet"
    size = shard.stat().st_size
    _flip_order_bit(shard)
    assert shard.stat().st_size == size
    assert labelkit("cache", bench, "--out", tmp_path / "cache") == 2
    one_line_error(capsys, "shard-00001.parquet", "sha256")
    assert not (tmp_path / "cache").exists()
    pytest.importorskip("torch")
    assert labelkit("train", bench, "--out", tmp_path / "run", "--max-steps", "1") == 2
    one_line_error(capsys, "shard-00001.parquet", "sha256")
    assert not (tmp_path / "run").exists()
    assert labelkit("show", bench, "--out", tmp_path / "x.png") == 2
    one_line_error(capsys, "shard-00001.parquet")


def test_a_bit_flip_without_a_manifest_fails_the_page_checksum(built, tmp_path):
    loose = tmp_path / "loose"
    loose.mkdir()
    shard = loose / "shard.parquet"
    shutil.copy(built / "benchmark" / "data" / "train" / "easy" / "shard-00001.parquet", shard)
    _flip_order_bit(shard)
    with pytest.raises(DamagedFile, match="shard.parquet"):
        list(iter_samples(loose))


def test_an_order_that_is_not_a_permutation_is_refused(tmp_path, capsys):
    from tests.fixtures.synthetic_samples import synthetic_sample

    pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    sample = synthetic_sample(rng, 32, 24, 4, 0)
    ids = [o.id for o in sample.objects]
    sample.order = [ids[0], ids[0], *ids[2:]]  # one id twice, one missing
    with ShardWriter(shard_path(tmp_path / "b", 0), SAMPLE_SCHEMA) as w:
        w.write_rows([encode_sample(sample)])
    with pytest.raises(InvalidOrder, match="permutation"):
        list(iter_samples(tmp_path / "b"))
    from labelkit.ordermind.privileged import ObjectTable

    with pytest.raises(InvalidOrder, match=sample.sample_id):
        ObjectTable.from_benchmark(tmp_path / "b", None)
    assert labelkit("cache", tmp_path / "b", "--out", tmp_path / "c") == 1
    assert "shard 0 failed" in capsys.readouterr().out


def test_readers_read_only_listed_files_and_info_names_the_rest(built, tmp_path, capsys):
    bench = _copy(built / "benchmark", tmp_path / "bench")
    extra = bench / "data" / "train" / "easy" / "shard-00099.parquet"
    shutil.copy(bench / "data" / "train" / "easy" / "shard-00001.parquet", extra)
    assert len(list(iter_samples(bench))) == 6
    assert labelkit("info", bench, "--verify") == 1
    out = capsys.readouterr().out
    assert "unlisted:" in out and "shard-00099.parquet" in out


# ----------------------------------------------------------------------------- outputs, counts


@pytest.mark.parametrize("sub", ["data", ".", "data/train"])
def test_noise_out_inside_its_input_is_refused(built, tmp_path, capsys, sub):
    bench = _copy(built / "benchmark", tmp_path / "bench")
    before = sorted(str(p) for p in bench.rglob("*"))
    out = bench / sub
    assert labelkit("noise", bench, "--ratio", "0.1", "--out", out) == 2
    one_line_error(capsys, "inside the input")
    assert sorted(str(p) for p in bench.rglob("*")) == before


def test_an_output_that_is_the_build_folder_is_refused(built, tmp_path, capsys):
    root = _copy(built, tmp_path / "out")
    assert labelkit("annotate", root / "generate", tiny_config(tmp_path), "--out", root) == 2
    one_line_error(capsys, "build folder")
    assert labelkit("cache", root / "benchmark", "--out", root / "benchmark" / "c") == 2
    one_line_error(capsys, "inside the input")


def test_eval_episodes_beyond_the_bound_is_refused_at_once(tmp_path):
    """In a child process capped at 4 GB of address space and 120 s, so that a labelkit
    without the bound fails this test instead of filling the machine's memory."""
    import resource
    import subprocess
    import sys

    pytest.importorskip("pybullet")

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))

    repo = Path(__file__).resolve().parents[1]
    proc = subprocess.run(
        [sys.executable, "-m", "labelkit.cli", "eval", "--episodes", "100000000000",
         "--out", str(tmp_path / "e")],
        cwd=repo, env={**os.environ, "PYTHONPATH": str(repo)}, preexec_fn=cap,
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr[-500:]
    err = proc.stderr.strip()
    assert len(err.splitlines()) == 1 and "--episodes 100000000000" in err and "100,000" in err
    assert not (tmp_path / "e").exists()


def test_eval_tasks_are_made_lazily():
    pytest.importorskip("pybullet")
    from labelkit.closed_loop.config import EvalConfig
    from labelkit.closed_loop.run import tasks_of

    tasks = tasks_of(EvalConfig(episodes=100_000))
    assert next(tasks).episode == 0 and not isinstance(tasks, list)


def test_manifest_with_binary_garbage_is_one_line(built, tmp_path, capsys):
    bench = _copy(built / "benchmark", tmp_path / "bench")
    (bench / "manifest.json").write_bytes(bytes(range(256)) * 4)
    assert labelkit("info", bench) == 2
    one_line_error(capsys, "manifest.json")
    assert labelkit("show", bench, "--out", tmp_path / "x.png") == 2
    one_line_error(capsys, "manifest.json")
    assert labelkit("cache", bench, "--out", tmp_path / "c") == 2
    one_line_error(capsys, "manifest.json")
    assert not (tmp_path / "c").exists()


# ----------------------------------------------------------------------------- bad input: exit 2


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_a_truncated_shard_is_one_line_naming_the_file(built, tmp_path, capsys):
    bench = _copy(built / "benchmark", tmp_path / "bench")
    shard = bench / "data" / "val" / "easy" / "shard-00000.parquet"
    _truncate(shard)
    for args in (
        ["show", bench, "--out", tmp_path / "x.png"],
        ["cache", bench, "--out", tmp_path / "c"],
        ["info", bench, "--verify"],
    ):
        rc = labelkit(*args)
        if args[0] == "info":
            assert rc == 1 and "shard-00000.parquet" in capsys.readouterr().out
            continue
        assert rc == 2, args
        one_line_error(capsys, "shard-00000.parquet")
    loose = tmp_path / "loose"
    loose.mkdir()
    shutil.copy(shard, loose / "s.parquet")  # no manifest: the reader names the file too
    assert labelkit("show", loose, "--out", tmp_path / "y.png") == 2
    one_line_error(capsys, "s.parquet")
    assert not (tmp_path / "c").exists()


def test_build_repairs_a_truncated_generate_shard(built, tmp_path, capsys):
    out = _copy(built, tmp_path / "out")
    shard = out / "generate" / "data" / "shard-00000.parquet"
    good = shard.read_bytes()
    _truncate(shard)
    assert labelkit("build", tiny_config(tmp_path), "--out", out, "--workers", "1") == 0
    assert shard.read_bytes() == good
    assert labelkit("info", out, "--verify") == 0


def test_a_cache_of_a_cache_and_file_outs_are_one_line(built, tmp_path, capsys):
    cache = tmp_path / "cache"
    assert labelkit("cache", built / "benchmark", "--out", cache) == 0
    capsys.readouterr()
    assert labelkit("cache", cache, "--out", tmp_path / "c2") == 2
    one_line_error(capsys, "is a training cache already")
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert labelkit("cache", built / "benchmark", "--out", a_file) == 2
    one_line_error(capsys, "is a file")
    assert labelkit("show", built / "benchmark", "--out", tmp_path) == 2
    one_line_error(capsys, "is a folder")
    pytest.importorskip("torch")
    assert labelkit("train", built / "benchmark", "--out", a_file) == 2
    one_line_error(capsys, "is a file")
    assert a_file.read_text() == "x" and not (tmp_path / "c2").exists()


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--set", "lr=nan"], "lr = nan"),
        (["--set", "data.max_objects=2"], "max_objects = 2"),
        (["--device", "bogus"], "--device bogus"),
        (["--max-steps", "-3"], "--max-steps -3"),
        (["--max-steps", "0"], "--max-steps 0"),
    ],
)
def test_bad_train_settings_are_refused_before_writing(built, tmp_path, capsys, flags, needle):
    pytest.importorskip("torch")
    run = tmp_path / "run"
    assert labelkit("train", built / "benchmark", "--out", run, *flags) == 2
    one_line_error(capsys, needle)
    assert not run.exists()


def test_infinity_anywhere_in_a_config_is_refused(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text(tiny_config(tmp_path).read_text() + "\n[aggregate.fusion]\nalpha = inf\n")
    assert labelkit("build", cfg, "--out", tmp_path / "o") == 2
    one_line_error(capsys, "inf", "finite")
    assert not (tmp_path / "o").exists()


def test_study_settings_are_checked_before_the_build(tmp_path, capsys):
    repo = Path(__file__).resolve().parents[1]
    cfg = repo / "configs" / "study-tiny.toml"
    out = tmp_path / "s"
    assert (
        labelkit("study", "noise", cfg, "--out", out, "--set", "study.noise.ratios=[0, 1.7]") == 2
    )
    one_line_error(capsys, "[study.noise]", "ratios[1] = 1.7")
    no_study = tmp_path / "no-study.toml"
    no_study.write_text(cfg.read_text().split("[study]")[0])
    assert labelkit("study", "main", no_study, "--out", out) == 2
    one_line_error(capsys, "no [study] section")
    assert not out.exists()


def test_an_unknown_labeller_in_aggregate_is_named(built, tmp_path, capsys):
    out = tmp_path / "b"
    cfg = tmp_path / "a.toml"
    cfg.write_text('[aggregate]\nlabelers = ["typo"]\n')
    assert labelkit("aggregate", built / "label", cfg, "--out", out) == 2
    one_line_error(capsys, "'typo' matches no labeller", "offline")
    assert not out.exists()


def test_workers_zero_is_refused_by_every_command(built, tmp_path, capsys):
    for args in (
        ["cache", built / "benchmark", "--out", tmp_path / "c", "--workers", "0"],
        ["annotate", built / "generate", "--out", tmp_path / "a", "--workers", "0"],
        ["study", "main", tmp_path / "x.toml", "--out", tmp_path / "s", "--workers", "0"],
    ):
        assert labelkit(*args) == 2, args
        one_line_error(capsys, "--workers")
    pytest.importorskip("pybullet")
    assert labelkit("eval", "--workers", "0", "--out", tmp_path / "e") == 2
    one_line_error(capsys, "--workers 0")
    assert not any((tmp_path / n).exists() for n in ("c", "a", "s", "e"))


def test_an_out_path_that_is_not_utf8_is_one_line(tmp_path, capsys):
    out = str(tmp_path) + "/bad-\udcff"
    assert labelkit("generate", tiny_config(tmp_path), "--out", out) == 2
    one_line_error(capsys, "not valid UTF-8")
    study = Path(__file__).resolve().parents[1] / "configs" / "study-tiny.toml"
    assert labelkit("study", "main", study, "--out", out) == 2
    one_line_error(capsys, "not valid UTF-8")
    assert [p.name for p in tmp_path.iterdir()] == ["tiny.toml"]


def test_a_millimetre_depth_npy_is_warned_about(tmp_path, caplog):
    from generators.real.readers import read_depth

    np.save(tmp_path / "depth.npy", np.full((4, 4), 812.0, np.float32))
    with caplog.at_level("WARNING", logger="generators.real"):
        depth = read_depth(tmp_path / "depth.npy", "00", 1e-3)
    assert "npy_depth_scale = 0.001" in caplog.text and depth.max() == 812.0
    np.testing.assert_allclose(read_depth(tmp_path / "depth.npy", "00", 1e-3, 1e-3), 0.812)


# ----------------------------------------------------------------------------- secrets and logs

KEY = "sk-test-0123456789abcdef"


def _files_holding(root: Path, needle: str) -> list[Path]:
    return [p for p in root.rglob("*") if p.is_file() and needle.encode() in p.read_bytes()]


@pytest.mark.parametrize(
    "url",
    [
        f"http://user:{KEY}@127.0.0.1:9/v1",
        f"http://127.0.0.1:9/v1?key={KEY}",
        f"http://127.0.0.1:9/v1#key={KEY}",
        f"http://127.0.0.1:9/v1;key={KEY}",
        f"http://127.0.0.1:9/v1;api_key={KEY}/chat",
    ],
    ids=["userinfo", "query", "fragment", "path-param", "inner-path-param"],
)
def test_a_key_in_base_url_is_refused_and_written_nowhere(
    built, tmp_path, capsys, caplog, url, monkeypatch
):
    monkeypatch.setenv("LABELKIT_LOG_DIR", str(tmp_path / "logs"))
    out = tmp_path / "lab"
    args = ["label", built / "annotate", "--out", out, "--provider", "openai", "--model", "m",
            "--base-url", url]  # fmt: skip
    assert labelkit(*args) == 2
    captured = capsys.readouterr()
    assert KEY not in captured.out + captured.err
    assert "api_key_env" in captured.err and len(captured.err.strip().splitlines()) == 1
    cfg = tmp_path / "l.toml"
    cfg.write_text(
        f'[label]\n[[label.labelers]]\nname = "x"\nprovider = "openai"\nmodel = "m"\n'
        f'base_url = "{url}"\n'
    )
    assert labelkit("label", built / "annotate", cfg, "--out", out) == 2
    captured = capsys.readouterr()
    assert KEY not in captured.out + captured.err and "api_key_env" in captured.err
    assert not out.exists() and not (tmp_path / "logs").exists()
    assert _files_holding(tmp_path, KEY) == [cfg]  # only the file the user wrote
    assert KEY not in caplog.text


def test_httpx_request_logs_are_redacted(caplog):
    import logging

    from vlm_clients.urls import redact_logger

    redact_logger("httpx")
    redact_logger("httpx")  # once per logger
    assert sum(type(f).__name__ == "_RedactUrls" for f in logging.getLogger("httpx").filters) == 1
    with caplog.at_level("INFO", logger="httpx"):
        for url in (f"http://h/v1#key={KEY}", f"http://h/v1;token={KEY}", f"http://h/?sig={KEY}"):
            logging.getLogger("httpx").info('HTTP Request: %s %s "%s"', "POST", url, "200 OK")
    assert KEY not in caplog.text and caplog.text.count("=***") == 3


def test_the_internal_error_log_is_private_and_redacted(tmp_path, capsys, monkeypatch):
    import labelkit.commands as commands

    url = f"https://api.example.com/v1?api_key={KEY}"

    def broken(args):
        raise RuntimeError(f"could not reach {url}")

    monkeypatch.setattr(commands, "cmd_info", broken)
    monkeypatch.setenv("LABELKIT_LOG_DIR", str(tmp_path / "logs"))
    assert main(["info", str(tmp_path), "--verify"]) == 3
    err = capsys.readouterr().err
    assert KEY not in err and "api_key=***" in err
    (log,) = (tmp_path / "logs").iterdir()
    assert log.stat().st_mode & 0o777 == 0o600
    assert KEY not in log.read_text() and "api_key=***" in log.read_text()
    monkeypatch.delenv("LABELKIT_LOG_DIR")
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    assert main(["info", str(tmp_path)]) == 3
    folder = tmp_path / "state" / "labelkit" / "logs"
    assert folder.stat().st_mode & 0o777 == 0o700 and len(list(folder.iterdir())) == 1
    assert main(["--debug", "info", str(tmp_path)]) == 3
    err = capsys.readouterr().err
    assert "Traceback" in err and KEY not in err


def test_redact_urls_keeps_what_is_not_secret():
    from vlm_clients.urls import redact_urls, url_credential

    text = f"GET http://u:{KEY}@h:80/v1/x?model=m&key={KEY}&n=2 failed"
    assert redact_urls(text) == "GET http://***@h:80/v1/x?model=m&key=***&n=2 failed"
    assert url_credential("http://localhost:11434/v1?model=x") is None
    assert url_credential(f"https://h/v1?Token={KEY}") == "query parameter 'Token'"
    assert url_credential(f"https://h/v1#key={KEY}") == "fragment parameter 'key'"
    assert url_credential(f"https://h/v1;v=2;key={KEY}") == "path parameter 'key'"
    assert url_credential("https://h/v1;v=2#section") is None
    assert redact_urls(f"see https://h/v1;v=2;key={KEY}#sig={KEY}") == (
        "see https://h/v1;v=2;key=***#sig=***"
    )
