"""PyTorch datasets over benchmark shards (the ``torch`` extra; the only torch module in schemas).

- ``BenchmarkDataset``: map-style, random access by index (reads one row group at a
  time and keeps the last one), or over an in-memory list of ``Sample``.
- ``StreamingBenchmark``: an ``IterableDataset`` that streams row groups (never the
  whole benchmark in memory), shuffles the row-group order and the rows inside each
  row group with ``(seed, epoch)``, and splits row groups over distributed ranks and
  DataLoader workers. It can resume mid-epoch: every item carries its ``stream`` and
  ``position`` and ``set_epoch(epoch, skip=..., phase=...)`` fast-forwards without
  decoding the skipped rows.

Both read either benchmark shards (Parquet, PNG images) or a training cache folder
written by ``labelkit cache`` (``schemas.cache``: decoded, resized arrays; no PNG
decoding), chosen by what the path holds. A cache is read at its own scale: ``scale``
may be left out (``None``), equal the cache's, or be smaller (the rest is resized).

Both decode images lazily (in the worker that needs them), then apply ``Augment``
(image and boxes together: horizontal flip of the camera image with the matching
mirror of every pose, colour jitter) with a generator seeded by
``(seed, epoch, row index)``, so an item's augmentation does not depend on which
worker reads it, and finally a ``transform(Sample) -> dict``
(default ``sample_arrays``).

The torch-free parts live beside this module: ``schemas.augment`` (``Augment``,
``hflip_sample``, ``color_jitter``), ``schemas.arrays`` (``sample_arrays``,
``object_ranks``) and ``schemas.row_groups`` (``RowGroup``, ``list_row_groups``, the
row-group reader). ``Augment``, ``sample_arrays`` and ``list_row_groups`` are also
importable from here, as the README shows.
"""

from __future__ import annotations

import bisect
import os
from collections.abc import Callable, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, IterableDataset, get_worker_info

from schemas.arrays import sample_arrays
from schemas.augment import Augment
from schemas.cache import resize_sample
from schemas.records import Sample
from schemas.row_groups import RowGroup, RowReader, decode_item, list_row_groups, source_scale

Transform = Callable[[Sample], dict]


def image_from_compact(batch: dict) -> torch.Tensor:
    """(B, 4, H, W) float32 ``image`` from a compact batch's ``rgb`` (B, 3, H, W) uint8 and
    ``depth`` (B, 1, H, W) float32, on their device; equal to ``sample_arrays``' image."""
    return torch.cat([batch["rgb"].float() / 255.0, batch["depth"].float()], dim=1)


def _resolve_scale(scale: float | None, stored: float) -> float:
    """The resize still to apply to stored images for the requested ``scale``."""
    if scale is None:
        return 1.0
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"scale must be in (0, 1], got {scale}")
    if scale > stored + 1e-9:
        raise ValueError(
            f"scale {scale}: this cache holds images at scale {stored}; pass scale={stored} "
            "(or less), or rebuild it with labelkit cache --scale"
        )
    return 1.0 if abs(scale - stored) <= 1e-9 else scale / stored


class _Pipeline:
    """decode -> resize -> augment -> transform, shared by both datasets.

    scale: the trainer's downscale factor of the original images (None = as stored);
    stored: the scale of the stored images (1.0 for shards, a cache's own scale).
    """

    def __init__(
        self,
        transform: Transform | None,
        augment: Augment | None,
        scale: float | None,
        seed: int,
        stored: float = 1.0,
    ) -> None:
        self.transform = transform or sample_arrays
        self.augment, self.seed = augment, seed
        self.resize = _resolve_scale(scale, stored)
        self.epoch = 0

    def __call__(self, sample: Sample, row: int) -> dict:
        sample = resize_sample(sample, self.resize)
        if self.augment is not None:
            sample = self.augment(sample, np.random.default_rng([self.seed, self.epoch, row]))
        return self.transform(sample)


class BenchmarkDataset(Dataset):
    """Map-style dataset over benchmark shards or a cache folder (``path``), or a list of
    ``Sample``.

    ``scale`` downsizes every image (the trainer's downscale factor of the original
    images; None = as stored); ``augment`` is seeded by ``(seed, epoch, index)``; call
    ``set_epoch`` to vary it per epoch.
    """

    def __init__(
        self,
        source: str | os.PathLike | Sequence[Sample],
        transform: Transform | None = None,
        augment: Augment | None = None,
        scale: float | None = None,
        seed: int = 0,
    ) -> None:
        self.samples: Sequence[Sample] | None = None
        self.groups: list[RowGroup] = []
        stored = 1.0
        if isinstance(source, (str, os.PathLike)):
            self.groups = list_row_groups(source)
            stored = source_scale(source)
        else:
            self.samples = list(source)
        self.pipeline = _Pipeline(transform, augment, scale, seed, stored)
        self._starts = [g.start for g in self.groups]
        self._reader = RowReader()
        self._cache: tuple[RowGroup | None, list] = (None, [])

    def set_epoch(self, epoch: int) -> None:
        self.pipeline.epoch = int(epoch)

    def __len__(self) -> int:
        if self.samples is not None:
            return len(self.samples)
        return sum(g.rows for g in self.groups)

    def sample(self, index: int) -> Sample:
        """The decoded, un-augmented sample at ``index``."""
        if self.samples is not None:
            return self.samples[index]
        if not 0 <= index < len(self):
            raise IndexError(index)
        group = self.groups[bisect.bisect_right(self._starts, index) - 1]
        if self._cache[0] != group:
            self._cache = (group, self._reader.rows(group))
        return decode_item(self._cache[1][index - group.start])

    def __getitem__(self, index: int) -> dict:
        return self.pipeline(self.sample(index), index)


class StreamingBenchmark(IterableDataset):
    """Streams benchmark shards row group by row group (or a cache folder sample by
    sample); see the module docstring. ``scale`` as in ``BenchmarkDataset``.

    rank / world_size: this process's place among distributed ranks (default: from
    ``torch.distributed`` when initialised, else 0 / 1). With several ranks every rank
    yields the same number of rows per epoch (a few rows are dropped) so that
    distributed steps stay in lockstep.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        transform: Transform | None = None,
        augment: Augment | None = None,
        scale: float | None = None,
        seed: int = 0,
        shuffle: bool = True,
        rank: int | None = None,
        world_size: int | None = None,
    ) -> None:
        super().__init__()
        self.groups = list_row_groups(path)
        self.pipeline = _Pipeline(transform, augment, scale, seed, source_scale(path))
        self._reader = RowReader()
        self.seed, self.shuffle = seed, shuffle
        dist = torch.distributed
        initialised = dist.is_available() and dist.is_initialized()
        self.rank = rank if rank is not None else (dist.get_rank() if initialised else 0)
        self.world_size = (
            world_size if world_size is not None else (dist.get_world_size() if initialised else 1)
        )
        if not 0 <= self.rank < self.world_size:
            raise ValueError(f"rank {self.rank} not in [0, world_size={self.world_size})")
        self.skip: dict[int, int] = {}
        self.phase = 0

    def set_epoch(self, epoch: int, skip: dict[int, int] | None = None, phase: int = 0) -> None:
        """Start ``epoch``; ``skip[stream]`` rows already consumed per stream; ``phase``
        rotates streams over workers so a resumed loader continues the same round robin."""
        self.pipeline.epoch = int(epoch)
        self.skip = dict(skip or {})
        self.phase = int(phase)

    def __len__(self) -> int:
        """Rows this rank yields per epoch (with several ranks and workers, at most this)."""
        if self.world_size > 1:
            return self._stream_limit(0, 1)
        return sum(g.rows for g in self.groups)

    def _epoch_groups(self) -> list[RowGroup]:
        if not self.shuffle:
            return list(self.groups)
        perm = np.random.default_rng([self.seed, self.pipeline.epoch]).permutation(len(self.groups))
        return [self.groups[i] for i in perm]

    def _rank_groups(self, rank: int) -> list[RowGroup]:
        return self._epoch_groups()[rank :: self.world_size]

    def _stream_limit(self, stream: int, num_streams: int) -> int:
        counts = [
            sum(g.rows for g in self._rank_groups(r)[stream::num_streams])
            for r in range(self.world_size)
        ]
        return min(counts)

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        worker, num_workers = (info.id, info.num_workers) if info is not None else (0, 1)
        stream = (worker + self.phase) % num_workers
        groups = self._rank_groups(self.rank)[stream::num_workers]
        limit = self._stream_limit(stream, num_workers) if self.world_size > 1 else None
        position, skip = 0, self.skip.get(stream, 0)
        for group in groups:
            if position + group.rows <= skip:  # fast-forward without reading
                position += group.rows
                continue
            rows = self._reader.rows(group)
            order = np.arange(group.rows)
            if self.shuffle:
                order = np.random.default_rng(
                    [self.seed, self.pipeline.epoch, group.start]
                ).permutation(group.rows)
            for i in order:
                if limit is not None and position >= limit:
                    return
                if position >= skip:
                    item = self.pipeline(decode_item(rows[i]), group.start + int(i))
                    item.update(stream=stream, position=position)
                    yield item
                position += 1


class GlobalBatches(IterableDataset):
    """Training batches in an order that does not depend on processes or workers.

    The epoch's rows: row groups permuted by ``(seed, epoch)``, the rows of each group
    by ``(seed, epoch, group start)`` (the order ``StreamingBenchmark`` yields with one
    rank and one worker; identity when not ``shuffle``). Global batch i is rows
    ``[i * batch_size, (i + 1) * batch_size)`` of it. Rank r of ``world_size`` (W) takes
    rows ``[ceil(r n / W), ceil((r + 1) n / W))`` of each global batch of n rows (a
    process reads the row groups that hold its rows and decodes only those), and
    DataLoader worker w of K the global batches i with ``(i - first) % K == w``, which
    the DataLoader's round robin hands back in order. So the same seed gives the same
    global batches on 1 or N processes, with 0 or K workers, and a run can resume on
    another number of processes.

    Items are collated batches (use ``DataLoader(..., batch_size=None)``) with, besides
    the transform's keys, ``batch_rows`` (the global batch's row count) and
    ``empty_share`` (True: this rank's share was empty and the batch holds the global
    batch's first row as a weight-0 stand-in, so that every process takes every step).
    ``set_epoch(epoch, start)`` starts at row ``start`` of the epoch's order (a multiple
    of ``batch_size``: the rows consumed before a checkpoint).

    ``source``: a benchmark or cache folder (or file), or a list of ``Sample`` (each its
    own group of one row, so its order is ``permutation(len(source))`` by ``(seed,
    epoch)``).
    """

    def __init__(
        self,
        source: str | os.PathLike | Sequence[Sample],
        batch_size: int,
        transform: Transform | None = None,
        augment: Augment | None = None,
        scale: float | None = None,
        seed: int = 0,
        shuffle: bool = True,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        super().__init__()
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} not in [0, world_size={world_size})")
        self.samples: list[Sample] | None = None
        stored = 1.0
        if isinstance(source, (str, os.PathLike)):
            self.groups = list_row_groups(source)
            stored = source_scale(source)
        else:
            self.samples = list(source)
            self.groups = [RowGroup("", i, 1, i) for i in range(len(self.samples))]
        self.pipeline = _Pipeline(transform, augment, scale, seed, stored)
        self.batch_size, self.seed, self.shuffle = batch_size, seed, shuffle
        self.rank, self.world_size = rank, world_size
        self.start = 0
        self._reader = RowReader()
        self._last: tuple[int, list] = (-1, [])

    @property
    def rows(self) -> int:
        return sum(g.rows for g in self.groups)

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.pipeline.epoch, self.start = int(epoch), int(start)

    def __len__(self) -> int:
        """Global batches left in this epoch (each process yields one per global batch)."""
        return -(-max(self.rows - self.start, 0) // self.batch_size)

    def epoch_order(self) -> np.ndarray:
        """(rows, 2) int64: (group index, row in group) of the epoch's rows, in order."""
        idx = np.arange(len(self.groups))
        if self.shuffle:
            idx = np.random.default_rng([self.seed, self.pipeline.epoch]).permutation(len(idx))
        parts = []
        for g in idx:
            group = self.groups[g]
            rows = np.arange(group.rows)
            if self.shuffle and group.rows > 1:
                rows = np.random.default_rng(
                    [self.seed, self.pipeline.epoch, group.start]
                ).permutation(group.rows)
            parts.append(np.stack([np.full(group.rows, g), rows], axis=1))
        return np.concatenate(parts) if parts else np.zeros((0, 2), np.int64)

    def _item(self, g: int, i: int) -> dict:
        group = self.groups[g]
        if self.samples is not None:
            sample = self.samples[g]
        else:
            if self._last[0] != g:
                self._last = (g, self._reader.rows(group))
            sample = decode_item(self._last[1][i])
        return self.pipeline(sample, group.start + int(i))

    def __iter__(self) -> Iterator[dict]:
        from torch.utils.data import default_collate

        info = get_worker_info()
        worker, num_workers = (info.id, info.num_workers) if info is not None else (0, 1)
        order, bs, w = self.epoch_order(), self.batch_size, self.world_size
        for k, i in enumerate(range(self.start, len(order), bs)):
            if k % num_workers != worker:
                continue
            rows = order[i : i + bs]
            lo, hi = -(-self.rank * len(rows) // w), -(-(self.rank + 1) * len(rows) // w)
            mine = rows[lo:hi] if hi > lo else rows[:1]
            batch = default_collate([self._item(int(g), int(j)) for g, j in mine])
            batch.update(batch_rows=len(rows), empty_share=hi == lo)
            yield batch
