#!/usr/bin/env bash
# OrderMind on one GPU (and on all of a multi-GPU machine), in one JSON file (< 10 min on an H100):
#   inference FPS of mini and full at 1408 x 1024, bf16, batch 1 (paper: 21.3 / 5.6 on a 4090),
#   vision training samples/s at batch 24, a short vision training whose detection loss falls,
#   and `labelkit train` samples/s at 1 process and at every visible GPU (--nproc N, NCCL).
#
#   scripts/gpu-check.sh [OUT.json]            # on a CUDA machine
#   scripts/gpu-check.sh --smoke [OUT.json]    # on CPU at toy sizes (tests the script)
#   scripts/gpu-check.sh OUT.json --sections data_parallel    # a subset of the sections
#   scripts/gpu-check.sh OUT.json --sections recipe --recipe configs/ordermind-gpu.toml
#       # a short run of the GPU recipe at 1408 x 1024: build 64 easy samples, train 60 steps
#       # (samples/s), model FPS and val pick-face errors, 5 closed-loop easy episodes
#
# Copy the JSON's figures into BENCHMARKS.md (model section) with the machine and date.
set -euo pipefail
cd "$(dirname "$0")/.."
smoke=()
if [[ "${1:-}" == "--smoke" ]]; then smoke=(--smoke); shift; fi
out="${1:-out/gpu-check.json}"
shift || true
python="${PYTHON:-.venv/bin/python}"
[[ -x "$python" ]] || python="$(command -v python3)"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
timeout 590 "$python" benchmarks/bench_gpu_check.py --out "$out" "${smoke[@]}" "$@"
