"""kill -9 of ``cache`` or ``study`` leaves no pool worker behind (``labelkit.orphans``)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.fixtures import tiny_config

psutil = pytest.importorskip("psutil")
REPO = Path(__file__).resolve().parents[1]

# Runs a labelkit command whose pool tasks first sleep, so its workers are alive and busy
# when the test kills the parent. The sleeping function keeps the name of the one it
# replaces, so the pool pickles it by that name.
DRIVER = """
import importlib, sys, time
module = importlib.import_module(sys.argv[1])
real = getattr(module, sys.argv[2])
def slow(*args, **kwargs):
    time.sleep(120)
    return real(*args, **kwargs)
slow.__module__, slow.__qualname__ = module.__name__, sys.argv[2]
setattr(module, sys.argv[2], slow)
from labelkit.cli import main
sys.exit(main(sys.argv[3:]))
"""


def _kill_parent_then_wait(args: list[str], tmp_path: Path, workers: int = 2) -> list[int]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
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
        kids: list = []
        while time.monotonic() < deadline and len(kids) < workers:
            time.sleep(0.2)
            kids = [k for k in parent.children(recursive=True) if _is_worker(k)]
        assert len(kids) >= workers, "the pool workers never started"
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
