"""Privileged OrderMind training throughput on CPU: today's data path against the box-only one.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_privileged.py BENCHMARK [--steps 20]

Rows, all in this run, on the train split of BENCHMARK, batch 24, the trainer's own
step (``compute_loss``, backward, AdamW):

- baseline: the image data path the trainer used before (``make_dataset`` /
  ``make_loader``: PNG decode, resize to scale 0.5, CenterNet targets), torch's default
  threads;
- boxes: ``ObjectBatches`` (five narrow columns, no image), default threads;
- boxes, 1 thread: the same with ``torch.set_num_threads(1)`` (the trainer's CPU default).

Also the data path alone (samples/s of batches without a model step). Medians of
per-step wall times after 2 warm-up steps; quote ``uptime`` with the figures.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from labelkit.ordermind.data import DataConfig, make_dataset, make_loader
from labelkit.ordermind.model import build_model
from labelkit.ordermind.objective import compute_loss
from labelkit.ordermind.privileged import ObjectBatches, ObjectTable
from labelkit.ordermind.train_config import TrainConfig
from labelkit.ordermind.train_data import split_folder


def step_rate(cfg: TrainConfig, batches, steps: int, model_step: bool) -> float:
    """Median samples/s over ``steps`` batches (after 2 warm-up ones)."""
    torch.manual_seed(0)
    model = build_model(cfg.model_config())
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    it, times = iter(batches), []
    for i in range(steps + 2):
        t0 = time.perf_counter()
        batch = next(it)
        if model_step:
            loss, _ = compute_loss(model, batch, cfg, "end_to_end")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        if i >= 2:
            times.append((time.perf_counter() - t0) / len(batch["ee_pose"]))
    return 1.0 / statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("benchmark")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=24)
    ap.add_argument("--d-model", type=int, default=256)
    args = ap.parse_args()
    overrides = {"d_model": args.d_model, "n_heads": 8 if args.d_model % 8 == 0 else 4}
    data = DataConfig(scale=0.5, batch_size=args.batch)
    cfg = TrainConfig(variant="privileged", data=data, model_overrides=overrides, progress=False)
    default_threads = torch.get_num_threads()
    print(f"load average {os.getloadavg()[0]:.2f}, torch threads {default_threads}, "
          f"batch {args.batch}, d_model {args.d_model}, {args.steps} steps\n")  # fmt: skip

    def images():
        ds = make_dataset(split_folder(args.benchmark, "train"), data, 0, train=True)
        return make_loader(ds, data, 0, shuffle=True)

    def boxes():
        table = ObjectTable.from_benchmark(args.benchmark, "train")
        return ObjectBatches(table, args.batch, data.max_objects, 0, shuffle=True)

    rows = []
    for name, make, threads in [
        ("baseline: image data path", images, default_threads),
        ("boxes only", boxes, default_threads),
        ("boxes only, 1 thread", boxes, 1),
    ]:
        torch.set_num_threads(threads)
        data_rate = step_rate(cfg, make(), args.steps, model_step=False)
        train_rate = step_rate(cfg, make(), args.steps, model_step=True)
        rows.append((name, threads, data_rate, train_rate))
    base = rows[0][3]
    print("| data path | threads | data alone (samples/s) | train (samples/s) | vs baseline |")
    print("|---|---|---|---|---|")
    for name, threads, d, t in rows:
        print(f"| {name} | {threads} | {d:.0f} | {t:.1f} | {t / base:.1f}x |")
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
