"""scripts/gpu-check.sh runs end to end on CPU with --smoke and writes its one JSON file."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[1]


def gpu_check_smoke(out: Path, *extra: str) -> dict:
    env = {**os.environ, "PYTHON": sys.executable, "OMP_NUM_THREADS": "1"}
    subprocess.run([str(ROOT / "scripts" / "gpu-check.sh"), "--smoke", str(out), *extra],
                   env=env, check=True, capture_output=True, timeout=300)  # fmt: skip
    return json.loads(out.read_text())


def test_gpu_check_smoke_writes_every_section(tmp_path):
    out = tmp_path / "gpu.json"
    report = gpu_check_smoke(out, "--sections", "inference,train,vision_training")
    assert report["smoke"] is True
    for section in ("inference", "train", "vision_training"):
        assert "error" not in report[section], report[section]
    assert report["inference"]["mini"]["fps"] > 0 and report["train"]["samples_per_s"] > 0
    assert report["vision_training"]["steps"] > 0


def test_gpu_check_smoke_runs_the_gpu_recipe_short(tmp_path):
    pytest.importorskip("pybullet")
    recipe = ROOT / "configs" / "ordermind-gpu.toml"
    report = gpu_check_smoke(tmp_path / "gpu.json", "--sections", "recipe", "--recipe", str(recipe))
    r = report["recipe"]
    assert "error" not in r, r
    assert r["samples_per_s_all_steps"] > 0 and r["model_fps"] > 0 and r["steps"] == 4
    assert r["closed_loop"]["episodes"] == 1 and 0.0 <= r["closed_loop"]["sr"] <= 100.0
    assert set(r["val_pick"]) >= {"matched", "centre_median", "normal_within"}


@pytest.mark.slow
def test_gpu_check_smoke_data_parallel_runs_one_and_two_processes(tmp_path):
    report = gpu_check_smoke(tmp_path / "gpu.json", "--sections", "data_parallel")
    dp = report["data_parallel"]
    assert "error" not in dp and "inference" not in report
    for key in ("nproc_1", "nproc_2"):
        assert "error" not in dp[key], dp[key]
        assert dp[key]["samples_per_s"] > 0 and dp[key]["steps"] == 12
    assert dp["nproc_2"]["per_process_batch"] == 2 and dp["processes"] == 2
    assert abs(dp["nproc_2"]["final_loss"] - dp["nproc_1"]["final_loss"]) < 1e-4
