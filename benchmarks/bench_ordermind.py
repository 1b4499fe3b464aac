"""OrderMind speed at the benchmark resolution: training samples/s and inference FPS.

    .venv/bin/python benchmarks/bench_ordermind.py                 # CPU, few iterations
    .venv/bin/python benchmarks/bench_ordermind.py --device cuda   # GPU: bf16 + compile
    .venv/bin/python benchmarks/bench_ordermind.py --sizes mini configs/vision-cpu.toml \
        --inference-only                                # CPU inference: mini and a recipe's model

A ``--sizes`` entry is a preset (``mini``, ``full``) or a training config whose
``[train]`` names the model (``size`` and ``model_overrides``, e.g. the CPU vision
recipe's narrow mini); every model reads the benchmark's full 1408 x 1024 image.

Baseline in the same run: the detector alone (backbone + dense heads), so the ratio
column is the cost of the ordering head (tokens, kNN graph, attention). Reports
medians over ``--iters`` timed iterations after ``--warmup``; the paper's FPS
(RTX 4090) is 21.3 for mini and 5.6 for full.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from contextlib import nullcontext

import torch

from labelkit.ordermind.model import OrderMind, OrderMindConfig, count_parameters
from priors import workspace

PAPER = {"mini": (35.2e6, 21.3), "full": (41.8e6, 5.6)}


def timed(fn, device: torch.device, warmup: int, iters: int) -> float:
    """Median seconds of ``fn()``."""
    times = []
    for i in range(warmup + iters):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def inputs(batch: int, device: torch.device) -> tuple:
    w, h = workspace.IMAGE_WIDTH, workspace.IMAGE_HEIGHT
    image = torch.rand(batch, 4, h, w, device=device)
    k = torch.tensor(workspace.intrinsics(w, h), dtype=torch.float32, device=device).expand(
        batch, 3, 3
    )
    t = torch.tensor(workspace.cam_to_world(), dtype=torch.float32, device=device).expand(
        batch, 4, 4
    )
    ee = torch.tensor(workspace.ee_start_pose(w, h), dtype=torch.float32, device=device).expand(
        batch, 7
    )
    return image, ee, k, t


def model_config(size: str) -> OrderMindConfig:
    """A preset, or the model of a training config's ``[train]`` (a path ending .toml)."""
    if not size.endswith(".toml"):
        return OrderMindConfig.preset(size)
    from labelkit.config import load_config
    from labelkit.ordermind.train_config import TrainConfig

    return load_config(TrainConfig, size, section="train").model_config()


def bench_size(size: str, device: torch.device, args) -> dict:
    torch.manual_seed(0)
    model = OrderMind(model_config(size)).to(device)
    if device.type == "cuda":
        model.backbone.compile()
    amp = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else nullcontext()
    image, ee, k, t = inputs(1, device)
    model.eval()
    with torch.no_grad(), amp:
        det = timed(lambda: model.dense(image), device, args.warmup, args.iters)
        full = timed(lambda: model(image, ee, k, t), device, args.warmup, args.iters)
    result = {"size": size, "params": count_parameters(model), "det_fps": 1 / det,
              "fps": 1 / full, "train_sps": math.nan}  # fmt: skip
    if args.inference_only:
        return result
    model.train()
    timg, tee, tk, tt = inputs(args.train_batch, device)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-4, weight_decay=0.01)

    def step() -> None:
        with amp:
            out = model(timg, tee, tk, tt)
            loss = out["scores"].float().square().mean() + sum(
                v.float().mean() for v in model.dense(timg).values()
            )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    result["train_sps"] = args.train_batch / timed(step, device, 1, args.train_iters)
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", nargs="+", default=["mini", "full"])
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--train-iters", type=int, default=2)
    ap.add_argument("--train-batch", type=int, default=1)
    ap.add_argument("--inference-only", action="store_true", help="skip the training step")
    ap.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"device {device} ({torch.cuda.get_device_name() if device.type == 'cuda' else 'cpu'}), "
          f"threads {torch.get_num_threads()}, input 1 x 4 x {workspace.IMAGE_HEIGHT} x {workspace.IMAGE_WIDTH}\n")  # fmt: skip
    print("| model | params (M) | paper params (M) | detector-only FPS (baseline) | full FPS | "
          "ratio full/detector time | paper FPS (4090) | train samples/s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for size in args.sizes:
        r = bench_size(size, device, args)
        pp, pf = PAPER.get(size, (math.nan, ""))
        paper = "" if math.isnan(pp) else f"{pp / 1e6:.1f}"
        sps = "" if math.isnan(r["train_sps"]) else f"{r['train_sps']:.3f}"
        print(f"| {size} | {r['params'] / 1e6:.2f} | {paper} | {r['det_fps']:.2f} | {r['fps']:.2f} | "
              f"{r['det_fps'] / r['fps']:.2f} | {pf} | {sps} |")  # fmt: skip


if __name__ == "__main__":
    main()
