"""Data-parallel training: one process per device, launched by ``torchrun``.

``labelkit train --nproc N`` (or ``torchrun --nproc-per-node N -m labelkit train ...``)
starts N processes; ``init_from_env`` joins them into one process group (NCCL on CUDA,
gloo on CPU) from the variables torchrun sets (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``MASTER_ADDR``, ``MASTER_PORT``).

What makes N processes train like one (``tests/test_ordermind_ddp.py``):

- ``data.batch_size`` is the **global** batch. Every process computes the same epoch
  order of rows (seeded by ``(seed, epoch)``, independent of the number of processes),
  cuts it into global batches and takes its share of each (``share``): rank r of W takes
  rows ``[ceil(r n / W), ceil((r + 1) n / W))`` of a batch of n rows, so the per-process
  batch is ``batch_size / W`` (shares differ by one row when W does not divide it).
- Each loss is a mean over the batch's items (``loss.BatchSum``); ``GlobalLoss`` divides
  each process's sum by the item count of the whole global batch (one ``all_reduce`` of
  the counts), and DistributedDataParallel averages the gradients, so the gradient is
  the one of a single process on the global batch.
- Batch normalisation uses the statistics of the global batch: torch's
  ``SyncBatchNorm`` on CUDA, ``GlobalBatchNorm2d`` (below) on CPU, where torch's refuses
  to run.
- A global batch with fewer rows than processes (only ever the last of an epoch) leaves
  some processes without a row: they run a copy of the batch's first row with weight 0,
  so that every process takes part in every collective.

Bounds and clean-up: on CPU, ``check_cpu_processes`` refuses more processes than the
machine has cores, or than its available memory holds at ``CPU_PROCESS_MEMORY_BYTES``
each, before torchrun starts. torchrun starts every process in a session of its own, so
a torchrun that dies (killed, out of memory) would leave them running: each process
started by torchrun watches its launcher and ends when it is gone (``watch_launcher``).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn as nn

from labelkit.ordermind.loss import BatchSum


@dataclass(frozen=True)
class Dist:
    """This process's place in the run: rank, world size, local rank, and its device."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        """Rank 0: the only process that writes checkpoints, metrics and the summary."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world_size > 1


def current(device: str | torch.device) -> Dist:
    """The ``Dist`` of an initialised process group (else one process on ``device``).

    Under a group a CUDA device becomes ``cuda:LOCAL_RANK`` (one device per process).
    """
    dev = torch.device(device)
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return Dist(device=dev)
    local = int(os.environ.get("LOCAL_RANK", dist.get_rank()))
    if dev.type == "cuda":
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    return Dist(dist.get_rank(), dist.get_world_size(), local, dev)


def launched_by_torchrun() -> bool:
    """True in a process that torchrun started as one of several."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1 and "LOCAL_RANK" in os.environ


CPU_PROCESS_MEMORY_BYTES = 512 * 2**20
"""Memory one CPU training process is assumed to need (≈ 360 MB resident measured for a
privileged model on the tiny benchmark, rounded up for larger batches)."""


def check_cpu_processes(nproc: int, device: str) -> None:
    """Refuse ``--nproc N`` on CPU when N exceeds the cores this process may run on or
    the available memory at ``CPU_PROCESS_MEMORY_BYTES`` per process (``UsageError``)."""
    from labelkit.errors import UsageError

    if device.startswith("cuda") or nproc <= 1:
        return
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if cores and nproc > cores:
        raise UsageError(
            f"--nproc {nproc}: this machine has {cores} CPU core(s) for training; "
            f"use at most --nproc {cores} on --device {device}"
        )
    free = available_memory_bytes()
    if free is not None and nproc * CPU_PROCESS_MEMORY_BYTES > free:
        fits = max(1, free // CPU_PROCESS_MEMORY_BYTES)
        raise UsageError(
            f"--nproc {nproc}: {nproc} training processes need about "
            f"{nproc * CPU_PROCESS_MEMORY_BYTES / 2**30:.1f} GiB and {free / 2**30:.1f} GiB "
            f"is available; use at most --nproc {fits}"
        )


def available_memory_bytes() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` in bytes (None where there is none)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def watch_launcher() -> None:
    """In a process torchrun started: end it once torchrun (its parent) is gone."""
    from labelkit.orphans import exit_with_parent

    exit_with_parent()


def init_from_env(device: str) -> bool:
    """Join the process group torchrun describes (NCCL for CUDA, else gloo); False when
    this process was not started as one of several. The process ends if torchrun dies
    (``watch_launcher``)."""
    if not launched_by_torchrun() or dist.is_initialized():
        return False
    watch_launcher()
    backend = "nccl" if device.startswith("cuda") else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ["LOCAL_RANK"]))
    dist.init_process_group(backend)
    return True


def shutdown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def share(n: int, world_size: int, rank: int) -> tuple[int, int]:
    """The rows [lo, hi) of a global batch of ``n`` rows that ``rank`` of ``world_size``
    trains: ``[ceil(rank * n / world_size), ceil((rank + 1) * n / world_size))``, so that
    the shares differ by at most one row and an empty one falls on the last ranks."""
    return -(-rank * n // world_size), -(-(rank + 1) * n // world_size)


class GlobalLoss:
    """Turns per-process ``BatchSum`` parts into the global batch's loss.

    ``__call__(sums, weights, empty)`` -> (the tensor to back-propagate, the global loss,
    {part: its global value}). The global value of a part is sum over processes of
    ``total_p / max(count, floor)`` with count the global batch's; the tensor to
    back-propagate is this process's term times the world size, since
    DistributedDataParallel averages gradients. ``empty``: this process holds a
    weight-0 stand-in row (its sums count for nothing).
    """

    def __init__(self, d: Dist) -> None:
        self.d = d

    def __call__(
        self, sums: dict[str, BatchSum], weights: dict[str, float], empty: bool = False
    ) -> tuple[torch.Tensor, float, dict[str, float]]:
        names = list(sums)
        totals = [sums[k].total * (0.0 if empty else 1.0) for k in names]
        counts = torch.stack([sums[k].count.detach().float() for k in names])
        if empty:
            counts = torch.zeros_like(counts)
        if self.d.active:
            dist.all_reduce(counts)
        values = [
            t / c.clamp_min(sums[k].floor) for t, c, k in zip(totals, counts, names, strict=True)
        ]
        local = sum(weights[k] * v for k, v in zip(names, values, strict=True))
        logged = torch.stack([v.detach().float() for v in values])
        if self.d.active:
            dist.all_reduce(logged)
        parts = dict(zip(names, logged.tolist(), strict=True))
        total = sum(weights[k] * parts[k] for k in names)
        return local * self.d.world_size, float(total), parts


class _SumOverProcesses(torch.autograd.Function):
    """y = the sum of x over the processes of ``group``; the gradient is summed likewise
    (each process's loss depends on every process's x through y)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, group) -> torch.Tensor:
        ctx.group = group
        y = x.clone()
        dist.all_reduce(y, group=group)
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        g = grad.clone()
        dist.all_reduce(g, group=ctx.group)
        return g, None


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d whose training statistics are those of the global batch, over gloo.

    The per-channel sums and sums of squares (float64, so the variance does not lose
    digits to cancellation) and the element count are summed over the processes of
    ``group`` (its own process group, so that these collectives never interleave with
    DistributedDataParallel's gradient buckets), with the gradient carried back to every
    process. Eval mode, and one process, are plain BatchNorm2d. The running statistics
    are updated as BatchNorm2d does (momentum, unbiased variance).
    """

    group = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or not (dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        xd = x.double()
        n = torch.tensor([x.numel() // x.shape[1]], dtype=torch.float64, device=x.device)
        stats = torch.cat([xd.sum(dim=(0, 2, 3)), (xd * xd).sum(dim=(0, 2, 3)), n])
        stats = _SumOverProcesses.apply(stats, self.group)
        c = x.shape[1]
        count = stats[2 * c]
        mean = stats[:c] / count
        var = (stats[c : 2 * c] / count - mean * mean).clamp_min(0.0)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = (
                    self.momentum
                    if self.momentum is not None
                    else 1.0 / float(self.num_batches_tracked)
                )
                unbiased = var * count / (count - 1).clamp_min(1.0)
                self.running_mean.mul_(1 - m).add_(mean.to(self.running_mean.dtype), alpha=m)
                self.running_var.mul_(1 - m).add_(unbiased.to(self.running_var.dtype), alpha=m)
        inv = torch.rsqrt(var + self.eps)
        y = ((xd - mean[None, :, None, None]) * inv[None, :, None, None]).to(x.dtype)
        if self.affine:
            y = y * self.weight[None, :, None, None] + self.bias[None, :, None, None]
        return y


def sync_batch_norm(model: nn.Module, d: Dist) -> nn.Module:
    """``model`` with every BatchNorm2d computing global-batch statistics (in place)."""
    if not d.active:
        return model
    if d.device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(model)
    if any(isinstance(m, nn.BatchNorm2d) for m in model.modules()):
        _replace_batch_norm(model, dist.new_group())  # every rank creates the group
    return model


def _replace_batch_norm(module: nn.Module, group) -> None:
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d) and not isinstance(child, GlobalBatchNorm2d):
            new = GlobalBatchNorm2d(child.num_features, child.eps, child.momentum, child.affine,
                                    child.track_running_stats)  # fmt: skip
            new.load_state_dict(child.state_dict())
            new.to(child.weight.device if child.affine else child.running_mean.device)
            new.group = group
            setattr(module, name, new)
        else:
            _replace_batch_norm(child, group)


def wrap(module: nn.Module, d: Dist, find_unused: bool) -> nn.Module:
    """``module`` in DistributedDataParallel under a process group (else itself).

    ``find_unused``: some parameters may get no gradient in a step (the vision model's
    ordering head in the detector stage, or on a process whose batch has no matched
    detection); it costs a graph traversal per step, so the privileged model, which uses
    every parameter, goes without.
    """
    if not d.active:
        return module
    from torch.nn.parallel import DistributedDataParallel

    ids = [d.device.index] if d.device.type == "cuda" else None
    return DistributedDataParallel(module, device_ids=ids, find_unused_parameters=find_unused)


def torchrun_command(nproc: int, argv: list[str]) -> list[str]:
    """``torchrun --standalone --nproc-per-node N -m labelkit ARGV`` with this Python.

    ``--standalone``: one node, a rendezvous on a free local port (so that two runs on
    one machine do not collide). Several nodes: run torchrun yourself with
    ``--nnodes``, ``--rdzv-endpoint`` and the same ``-m labelkit train ...``.
    """
    return [sys.executable, "-m", "torch.distributed.run", "--standalone",
            f"--nproc-per-node={nproc}", "-m", "labelkit", *argv]  # fmt: skip


def launch(nproc: int, argv: list[str]) -> int:
    """Run ``torchrun_command`` and wait; its exit code (0 when every process succeeded).

    torchrun stops every process when one fails (an exception, a kill -9) and exits
    non-zero; the processes' own output and torchrun's report stay on the terminal.
    """
    return subprocess.call(torchrun_command(nproc, argv))


_COMMUNICATION = re.compile(r"gloo|nccl|connection|socket|peer|process ?group|timed? ?out", re.I)


def is_communication_error(error: BaseException) -> bool:
    """A collective failed: torch's ``DistError``, or gloo's plain RuntimeError
    ("Read error ...: Connection reset by peer") when another process died."""
    return isinstance(error, dist.DistError) or bool(_COMMUNICATION.search(str(error)))


def lost_process_message(error: BaseException, rank: int) -> str:
    """The one line a process prints when a collective fails because another one died."""
    first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
    return (
        f"training process {rank}: another training process stopped ({first[:160]}); "
        "rerun the same command to resume from the run folder's last.pt"
    )
