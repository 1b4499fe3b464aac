"""No process is left behind and nothing hangs: kill -9 of ``cache`` or ``study`` leaves
no pool worker (``labelkit.orphans``); Ctrl-C of a pooled command ends it with exit 130
and no worker; a process that has rendered can still run a pool (``labelkit.executors``
starts workers from a clean forkserver)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.fixtures import start_cli, tiny_config

psutil = pytest.importorskip("psutil")
REPO = Path(__file__).resolve().parents[1]

# Runs a labelkit command whose pool tasks first sleep, so its workers are alive and busy
# when the test kills the parent. The sleeping function keeps the name of the one it
# replaces, so the pool pickles it by that name. Pool workers start from a forkserver,
# not as forks of the driver, so the patch is a module the forkserver preloads.
SLOW_PATCH = """
import importlib, os, time
module = importlib.import_module(os.environ["SLOW_PATCH_MODULE"])
name = os.environ["SLOW_PATCH_NAME"]
real = getattr(module, name)
def slow(*args, **kwargs):
    time.sleep(120)
    return real(*args, **kwargs)
slow.__module__, slow.__qualname__ = module.__name__, name
setattr(module, name, slow)
"""
DRIVER = """
import sys
from multiprocessing import forkserver
preload = forkserver.set_forkserver_preload  # labelkit names its own modules; add the patch
forkserver.set_forkserver_preload = lambda names: preload([*names, "_slow_patch"])
import _slow_patch
from labelkit.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _kill_parent_then_wait(args: list[str], tmp_path: Path, workers: int = 2) -> list[int]:
    (tmp_path / "_slow_patch.py").write_text(SLOW_PATCH)
    module, name, *args = args
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{tmp_path}"}
    env.update(SLOW_PATCH_MODULE=module, SLOW_PATCH_NAME=name)
    proc = subprocess.Popen(
        [sys.executable, "-c", DRIVER, *args],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        parent = psutil.Process(proc.pid)
        deadline = time.monotonic() + 120
        kids: list = []  # the pool's workers, and the forkserver they start from
        while time.monotonic() < deadline and _not_forkserver(kids, proc.pid) < workers:
            time.sleep(0.2)
            kids = [k for k in parent.children(recursive=True) if _is_worker(k)]
        assert _not_forkserver(kids, proc.pid) >= workers, "the pool workers never started"
        time.sleep(1.0)  # the workers are inside their (sleeping) task
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        _, alive = psutil.wait_procs(kids, timeout=15)
        left = [k.pid for k in alive]
    finally:
        if proc.poll() is None:
            proc.kill()
    for pid in left:  # clean up what the test itself started before failing
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    return left


def _not_forkserver(procs: list, root: int) -> int:
    """How many of ``procs`` are pool workers: not the forkserver, the child of ``root``
    they are forked from (and whose command line they share)."""
    return sum(not _is_forkserver(p, root) for p in procs)


def _is_forkserver(p, root: int) -> bool:
    try:
        return p.ppid() == root and "forkserver" in " ".join(p.cmdline())
    except psutil.Error:
        return False


def _is_worker(p) -> bool:
    try:
        return p.status() != psutil.STATUS_ZOMBIE and "resource_tracker" not in " ".join(
            p.cmdline()
        )
    except psutil.Error:
        return False


@pytest.mark.slow
def test_kill9_of_cache_leaves_no_worker(tmp_path):
    from labelkit.cli import main

    out = tmp_path / "out"
    assert main(["build", str(tiny_config(tmp_path)), "--out", str(out), "--workers", "1"]) == 0
    args = ["labelkit.executors", "run_shard", "cache", str(out / "benchmark"), "--out",
            str(tmp_path / "cache"), "--workers", "2"]  # fmt: skip
    assert _kill_parent_then_wait(args, tmp_path) == []


@pytest.mark.slow
def test_kill9_of_study_leaves_no_worker(tmp_path):
    cfg = REPO / "configs" / "study-tiny.toml"
    args = ["labelkit.executors", "run_shard", "study", "main", str(cfg), "--out",
            str(tmp_path / "study"), "--workers", "2"]  # fmt: skip
    assert _kill_parent_then_wait(args, tmp_path) == []


# ----------------------------------------------------------------------------- Ctrl-C


def _descendants(proc: subprocess.Popen) -> list:
    try:
        return psutil.Process(proc.pid).children(recursive=True)
    except psutil.Error:
        return []


def _pool_workers(proc: subprocess.Popen) -> list:
    return [p for p in _descendants(proc) if _is_worker(p) and not _is_forkserver(p, proc.pid)]


@pytest.mark.parametrize(
    "command, workers",
    [("build", "1"), ("build", "2"), ("generate", "1"), ("generate", "2")],
)
def test_ctrl_c_of_a_pooled_command_exits_130_and_leaves_nothing(tmp_path, command, workers):
    # enough scenes that the command is still running a second after its first worker
    # (or, inline, its output folder) appears: 12 samples ran out in under a second
    cfg = tiny_config(tmp_path, easy=48, moderate=24)
    args = [command, str(cfg), "--out", str(tmp_path / "o"), "--workers", workers]
    proc = start_cli(args, tmp_path)
    seen: list = []
    try:
        deadline = time.monotonic() + 120
        inline = command == "generate" and workers == "1"  # one worker runs in-process
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
            seen = _descendants(proc)
            if inline and (tmp_path / "o").exists() or not inline and _pool_workers(proc):
                break
        assert proc.poll() is None, "the command ended before it could be interrupted"
        time.sleep(1.0)  # inside a shard
        seen = _descendants(proc)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        _, alive = psutil.wait_procs(seen, timeout=15)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    for p in alive:  # clean up what the test itself started before failing
        with contextlib.suppress(psutil.Error):
            p.kill()
    assert proc.returncode == 130, err
    assert f"labelkit {command}: interrupted" in err and "Traceback" not in err, err
    assert [p.pid for p in alive] == []


# ----------------------------------------------------------------------------- pools after rendering

RENDER_THEN_BUILD = """
import sys
import numpy as np
from generators.bullet import BulletClient
from generators.sim.config import SimConfig
from generators.sim.object_sets import load_object_set
from generators.sim.render import Camera, render
from generators.sim.scene import build_scene
from labelkit.cli import main

client = BulletClient(renderer="auto")  # left open, as a notebook would
cfg = SimConfig(width=96, height=72, states_per_scene=2, renderer="auto",
                difficulty_objects={"easy": 6, "moderate": 9, "hard": 12})
scene = build_scene(client, cfg, 6, np.random.default_rng(5), specs=load_object_set("primitives"))
frame = render(client, Camera.top_down(96, 72, cfg.fov_y_deg), scene)
print("rendered with", client.renderer, flush=True)
sys.exit(main(sys.argv[1:]))
"""


def test_a_process_that_has_rendered_can_run_a_pool(tmp_path):
    pytest.importorskip("pybullet")
    cfg = tiny_config(tmp_path, easy=2, moderate=2, renderer="auto")
    args = ["build", str(cfg), "--out", str(tmp_path / "o"), "--workers", "2"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run(
        [sys.executable, "-c", RENDER_THEN_BUILD, *args, "--stages", "generate"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,  # a pool of forks of a rendering process never finishes
        start_new_session=True,
    )
    assert done.returncode == 0, done.stderr
    assert "rendered with" in done.stdout
    assert list((tmp_path / "o" / "generate").rglob("*.parquet"))


@pytest.mark.slow
def test_the_scene_tests_then_the_pipeline_tests_in_one_process(tmp_path):
    """The order that once hung: the scene tests render (EGL where it loads), then the
    pipeline tests run pools in the same process."""
    tests = [str(REPO / "tests" / "test_sim_scene.py"), str(REPO / "tests" / "test_pipeline.py")]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            *tests,
            "-q",
            "-x",
            "-p",
            "no:cacheprovider",
            "-m",
            "not slow and not ray",
            "--basetemp",
            str(tmp_path / "t"),
        ],  # fmt: skip
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=1200,
        start_new_session=True,
    )
    assert done.returncode == 0, done.stdout[-3000:]
