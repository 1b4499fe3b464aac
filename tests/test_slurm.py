"""``scripts/slurm-array.sh`` against a stand-in ``sbatch`` that runs each array task in
turn: the recipe builds the same bytes as ``labelkit build``."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.fixtures import digest_tree, labelkit, tiny_config

REPO = Path(__file__).resolve().parents[1]

FAKE_SBATCH = """#!/usr/bin/env bash
# Stand-in for sbatch: runs --wrap once per --array index (or once), prints a job id.
array=""; wrap=""
for a in "$@"; do
  case "$a" in --array=*) array="${a#--array=}";; --wrap=*) wrap="${a#--wrap=}";; esac
done
if [ -n "$array" ]; then
  for i in $(seq "${array%-*}" "${array#*-}"); do SLURM_ARRAY_TASK_ID=$i bash -c "$wrap" >&2; done
else
  bash -c "$wrap" >&2
fi
echo $RANDOM
"""


@pytest.mark.timeout(300)
def test_slurm_recipe_builds_the_same_bytes(tmp_path):
    if shutil.which("bash") is None:
        pytest.skip("needs bash")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "sbatch").write_text(FAKE_SBATCH)
    (bin_dir / "labelkit").write_text(f'#!/bin/sh\nexec {sys.executable} -m labelkit.cli "$@"\n')
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    cfg = tiny_config(tmp_path, easy=2, moderate=2)  # two shards: one per difficulty
    env = {
        **os.environ,
        "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
        "PYTHONPATH": str(REPO),
        "CONFIG": str(cfg),
        "OUT": str(tmp_path / "slurm"),
    }
    done = subprocess.run(
        ["bash", str(REPO / "scripts" / "slurm-array.sh")], env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert labelkit("build", cfg, "--out", tmp_path / "ref", "--workers", "1") == 0
    assert digest_tree(tmp_path / "slurm") == digest_tree(tmp_path / "ref")
