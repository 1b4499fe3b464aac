"""The trainer's data: the train split of a benchmark export, a training cache or samples.

Privileged: an ``ObjectBatches`` over the boxes alone (``privileged``, no image is read).
Vision: a ``GlobalBatches`` over the benchmark's (or cache's) ``data/train`` folder.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch

from labelkit.errors import UsageError
from labelkit.ordermind.checkpoint import RunState
from labelkit.ordermind.data import CenterNetTargets
from labelkit.ordermind.distributed import Dist
from labelkit.ordermind.privileged import ObjectBatches, ObjectTable, require_rows
from labelkit.ordermind.train_config import TrainConfig
from schemas.cache import cache_files, is_cache
from schemas.io import shard_files
from schemas.torch_dataset import GlobalBatches, list_row_groups


def card_categories(benchmark_dir: str | os.PathLike) -> tuple[str, ...]:
    """The categories a benchmark's dataset card (``README.md``, its ``| category |
    objects | share |`` table, ``labelkit.card``) lists, sorted by name; () without a card."""
    card = Path(benchmark_dir) / "README.md"
    if not card.is_file():
        return ()
    lines = card.read_text().splitlines()
    try:
        start = lines.index("| category | objects | share |") + 2
    except ValueError:
        return ()
    names = []
    for line in lines[start:]:
        if not line.startswith("| "):
            break
        names.append(line.split("|")[1].strip())
    return tuple(sorted(names))


def with_card_classes(source, cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with its class list taken from the benchmark's card when the card names a
    category that ``data.categories`` lacks (a set of the user's own objects): the card's
    categories become the classes and the model's ``num_classes``. A benchmark of known
    categories keeps ``cfg`` as it is."""
    if not isinstance(source, (str, os.PathLike)):
        return cfg
    cats = card_categories(source)
    if not cats or set(cats) <= set(cfg.data.categories):
        return cfg
    return dataclasses.replace(
        cfg,
        data=dataclasses.replace(cfg.data, categories=cats),
        model_overrides={**cfg.model_overrides, "num_classes": len(cats)},
    )


def with_cache_scale(source, cfg: TrainConfig, scale_given: bool = True) -> TrainConfig:
    """``cfg`` for a training cache (``labelkit cache``) at ``source``: ``data.scale`` is
    the cache's own scale unless ``scale_given`` (the user set it), and a given scale
    other than the cache's is refused (``UsageError``, one line), since the cache holds
    images at that scale only. Any other source keeps ``cfg`` as it is."""
    if not isinstance(source, (str, os.PathLike)) or not is_cache(source):
        return cfg
    _, stored = cache_files(source, verify=False)
    if not scale_given:
        return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, scale=stored))
    if abs(cfg.data.scale - stored) > 1e-9:
        raise UsageError(
            f"train.data.scale = {cfg.data.scale:g}: the cache {source} holds images at scale "
            f"{stored:g}; leave data.scale out (the cache's is taken), set it to {stored:g}, or "
            f"rebuild the cache with labelkit cache --scale {cfg.data.scale:g}"
        )
    return cfg


def make_train_data(source, cfg: TrainConfig, d: Dist | None = None):
    """(loader, dataset, rows) of the train split; ``UsageError`` when it has no row.

    Privileged: an ``ObjectBatches`` over the boxes alone (no image is read). Vision: a
    ``GlobalBatches`` over the benchmark's (or cache's) ``data/train`` folder, images
    decoded in the DataLoader's workers (a folder without split sub-folders is read
    whole). Both yield this process's share (``d``) of every global batch.
    """
    d = d or Dist()
    if cfg.variant == "privileged":
        if isinstance(source, (str, os.PathLike)) and is_cache(source):
            raise UsageError(
                f"{source}: a training cache holds the vision model's images; train the "
                "privileged model on the benchmark folder (it reads no image)"
            )
        if isinstance(source, (str, os.PathLike)):
            table = ObjectTable.from_benchmark(source, "train", cfg.data.categories)
        else:
            table = ObjectTable.from_samples(source, cfg.data.categories)
        require_rows(table, source if isinstance(source, (str, os.PathLike)) else "samples",
                     "train")  # fmt: skip
        loader = ObjectBatches(table, cfg.data.batch_size, cfg.data.max_objects, cfg.seed, True,
                               rank=d.rank, world_size=d.world_size)  # fmt: skip
        return loader, None, len(table)
    if isinstance(source, (str, os.PathLike)):
        source = split_folder(source, "train")
        if count_rows(source, "train") == 0:
            raise UsageError(f"{source}: the benchmark has no 'train' rows; nothing to train on")
    elif not source:
        raise UsageError("train: no samples given; nothing to train on")
    dataset = GlobalBatches(
        source, cfg.data.batch_size, CenterNetTargets(cfg.data), cfg.data.augment,
        cfg.data.scale, cfg.seed, shuffle=True, rank=d.rank, world_size=d.world_size,
    )  # fmt: skip
    g = torch.Generator().manual_seed(cfg.seed)  # worker seeds: never the global torch RNG
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=None, num_workers=cfg.data.num_workers, generator=g
    )
    return loader, dataset, dataset.rows


def split_folder(path: str | os.PathLike, split: str) -> Path:
    """``PATH/data/SPLIT`` of a benchmark export when it exists, else ``PATH`` itself."""
    p = Path(path)
    sub = p / "data" / split
    return sub if sub.is_dir() else p


def count_rows(path: str | os.PathLike, split: str) -> int:
    """Rows of ``split`` under ``path`` (reads the ``split`` column only); 0 if no shard.

    A training cache folder (``labelkit cache``) counts the rows of its files under
    ``path`` (its ``data/<split>`` folder holds that split alone)."""
    if is_cache(path):
        return sum(g.rows for g in list_row_groups(path))
    try:
        files = shard_files(path)
    except FileNotFoundError:
        return 0
    col = [pq.read_table(f, columns=["split"]).column("split") for f in files]
    return sum(int(pc.sum(pc.equal(c, split)).as_py() or 0) for c in col)


def set_data_position(loader, dataset, state: RunState) -> None:
    start = state.consumed.get(0, 0)
    if isinstance(loader, ObjectBatches):
        loader.set_epoch(state.epoch, start=start)
    else:
        dataset.set_epoch(state.epoch, start=start)
