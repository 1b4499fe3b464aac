"""Closed-loop evaluation through the runner: episodes are committed shards, so a killed
or interrupted evaluation (or study cell) resumes, and any split of the run gives the
same episode logs and results (timing fields apart); ``--plan`` runs nothing."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from labelkit.closed_loop.report import TIMING_FIELDS
from tests.fixtures import start_cli

REPO = Path(__file__).resolve().parents[1]

EVAL_TOML = """
[eval]
policies = ["sph"]
difficulties = ["easy"]
episodes = {episodes}
progress = false

[eval.scene]
width = 64
height = 48
renderer = "tiny"
difficulty_objects = {{ easy = 3, moderate = 6, hard = 8 }}

[study.replanning]
intervals = [1]
"""


def _config(tmp_path: Path, episodes: int) -> Path:
    path = tmp_path / "eval.toml"
    path.write_text(EVAL_TOML.format(episodes=episodes))
    return path


def _start(args: list[str], cwd: Path) -> subprocess.Popen:
    return start_cli(args, cwd, TQDM_DISABLE="1")


def _committed(folder: Path) -> dict:
    try:
        data = json.loads((folder / "manifest.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}
    return {k: v for k, v in data["shards"].items() if v.get("status") == "done"}


def _signal_after_first_episode(proc: subprocess.Popen, folder: Path, signum: int) -> dict:
    """Send ``signum`` to the process group once an episode of ``folder`` is committed;
    the entries committed then."""
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None and not _committed(folder):
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be stopped"
    os.killpg(proc.pid, signum)
    return _committed(folder)


def _logs(out: Path) -> dict:
    return {p.relative_to(out): p.read_bytes() for p in (out / "episodes").rglob("*.jsonl")}


def _results(out: Path) -> list[dict]:
    rows = json.loads((out / "results.json").read_text())
    return [{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in rows]


def _run_eval(config: Path, out: Path, workers: int = 1, **changes):
    import dataclasses

    from labelkit.closed_loop.config import EvalConfig
    from labelkit.config import load_config
    from labelkit.evaluation import run_eval

    cfg = load_config(EvalConfig, config, section="eval", overrides=[])
    return run_eval(dataclasses.replace(cfg, workers=workers, **changes), out)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """An uninterrupted evaluation of 4 episodes in one process."""
    tmp = tmp_path_factory.mktemp("reference")
    out = tmp / "out"
    _run_eval(_config(tmp, 4), out)
    return out


def test_killed_evaluation_resumes_to_the_same_logs_and_results(tmp_path, reference):
    config, out = _config(tmp_path, 4), tmp_path / "out"
    proc = _start(["eval", str(config), "--out", str(out), "--workers", "2"], tmp_path)
    try:
        before = _signal_after_first_episode(proc, out, signal.SIGKILL)
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert 1 <= len(before) < 4 and not (out / "results.json").exists()
    report = _run_eval(config, out, workers=1)  # the rest in this process: 2 and 1 workers
    assert "already done" in report.summary
    after = _committed(out)
    for key, entry in before.items():  # committed episodes are not redone
        assert after[key] == entry
    assert _logs(out) == _logs(reference) and len(_logs(out)) == 4
    assert _results(out) == _results(reference)
    assert not list(out.rglob(".*.tmp"))


def test_ctrl_c_of_a_pooled_evaluation_exits_130_and_the_rerun_resumes(tmp_path, reference):
    config, out = _config(tmp_path, 4), tmp_path / "out"
    proc = _start(["eval", str(config), "--out", str(out), "--workers", "2"], tmp_path)
    try:
        _signal_after_first_episode(proc, out, signal.SIGINT)
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=60)
        seconds = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert "labelkit eval: interrupted" in err and "Traceback" not in err, err
    assert seconds < 15
    from labelkit.cli import main

    assert main(["eval", str(config), "--out", str(out), "--workers", "2", "-q"]) == 0
    assert _logs(out) == _logs(reference)
    assert _results(out) == _results(reference)


def test_a_study_killed_mid_cell_keeps_its_committed_episodes(tmp_path):
    from labelkit.cli import main

    config, out = _config(tmp_path, 4), tmp_path / "study"
    proc = _start(["study", "replanning", str(config), "--out", str(out)], tmp_path)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and not list(out.glob("runs/*/manifest.json")):
            time.sleep(0.05)
        (cell,) = out.glob("runs/*")
        before = _signal_after_first_episode(proc, cell, signal.SIGKILL)
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert 1 <= len(before) < 4 and not list(out.glob("cells/*.json"))
    assert main(["study", "replanning", str(config), "--out", str(out), "-q"]) == 0
    after = _committed(cell)
    assert len(after) == 4 and all(after[k] == v for k, v in before.items())
    assert (out / "replanning.json").is_file()


def test_eval_and_study_plans_print_estimates_and_write_nothing(tmp_path, capsys, reference):
    from labelkit.cli import main

    config = _config(tmp_path, 6)
    out = tmp_path / "never"
    assert main(["eval", str(config), "--out", str(out), "--plan", "--workers", "3"]) == 0
    text = capsys.readouterr().out
    assert "episodes: 6 in 1 cell(s), 6 to run (0 committed)" in text
    assert "core-h" in text and "on 3 worker(s)" in text and "logs" in text
    assert main(["study", "replanning", str(config), "--out", str(out), "--plan"]) == 0
    text = capsys.readouterr().out
    assert "1 eval cell(s), 0 kept" in text and "6 to run" in text
    assert not out.exists()
    # A folder holding some of the episodes: the plan counts them as done.
    config4 = _config(tmp_path, 6)
    before = sorted(p.name for p in reference.iterdir())
    mtime = (reference / "manifest.json").stat().st_mtime_ns
    assert main(["eval", str(config4), "--out", str(reference), "--plan"]) == 0
    assert "6 to run" in capsys.readouterr().out  # another protocol (6 episodes): nothing done
    assert sorted(p.name for p in reference.iterdir()) == before
    assert (reference / "manifest.json").stat().st_mtime_ns == mtime


@pytest.mark.ray
def test_a_local_ray_cluster_agrees_with_the_local_pool(tmp_path, reference):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    report = _run_eval(_config(tmp_path, 4), out, workers=2, executor="ray")
    assert "4 written" in report.summary
    assert _logs(out) == _logs(reference)
    assert _results(out) == _results(reference)


def test_an_episode_runs_openblas_on_one_thread_and_gives_the_threads_back(tmp_path, monkeypatch):
    import numpy  # noqa: F401  (loads numpy's OpenBLAS)
    from threadpoolctl import ThreadpoolController, threadpool_info

    from labelkit.evaluation import run_eval
    from labelkit.stages import evaluate
    from tests.fixtures.closed_loop import _cfg

    def openblas() -> list[int]:
        return [i["num_threads"] for i in threadpool_info() if i["internal_api"] == "openblas"]

    seen: list[list[int]] = []
    real = evaluate.run_one

    def recording(*args, **kwargs):
        seen.append(openblas())
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluate, "run_one", recording)
    two = ThreadpoolController().select(internal_api="openblas")
    with two.limit(limits=2):  # as on a 2-core machine, whatever this one has
        run_eval(_cfg(policies=["sph"], workers=1), tmp_path / "run")
        assert openblas() and set(openblas()) == {2}  # given back after the episode
    assert seen and all(threads and set(threads) == {1} for threads in seen)
