"""scripts/gpu-check.sh runs end to end on CPU with --smoke and writes its one JSON file."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_check_smoke_writes_every_section(tmp_path):
    out = tmp_path / "gpu.json"
    env = {**os.environ, "PYTHON": sys.executable, "OMP_NUM_THREADS": "1"}
    subprocess.run([str(ROOT / "scripts" / "gpu-check.sh"), "--smoke", str(out)], env=env,
                   check=True, capture_output=True, timeout=300)  # fmt: skip
    report = json.loads(out.read_text())
    assert report["smoke"] is True
    for section in ("inference", "train", "vision_training"):
        assert "error" not in report[section], report[section]
    assert report["inference"]["mini"]["fps"] > 0 and report["train"]["samples_per_s"] > 0
    assert report["vision_training"]["steps"] > 0
