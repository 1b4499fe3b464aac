"""The privileged model's data path: object boxes and ranks only, never an image.

``ObjectTable.from_benchmark`` reads five narrow columns of the benchmark export
(``sample_id``, ``split``, ``ee_pose``, ``objects``, ``order``) with pyarrow, one file
at a time, and keeps them as ragged numpy arrays: about 80 bytes per object, so the
paper's 163k samples (~40 objects each) take ~0.5 GB and the CPU study's 3,000 take
~10 MB. The RGB, depth and instance PNGs are not read at all (they are separate
Parquet column chunks).

``ObjectBatches`` turns the table into training batches: a permutation seeded by
``(seed, epoch)``, resumable from any row, each batch padded to the largest object
count it holds (not to ``max_objects``), which roughly halves the work on easy and
moderate scenes.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import torch

from labelkit.errors import UsageError
from labelkit.ordermind.geometry import quat_to_matrix_np
from schemas.codec import check_order
from schemas.io import check_schema, read_parquet, shard_files
from schemas.records import SIM_CATEGORIES, Sample

COLUMNS = ("sample_id", "split", "ee_pose", "objects", "order")
OBJECT_FIELDS = ("id", "category", "center_world", "extent", "quat_world")


@dataclass
class ObjectTable:
    """Ragged per-object arrays of S samples with T objects in all.

    offsets (S + 1,) int64: sample s owns objects offsets[s]:offsets[s + 1];
    center (T, 3) float32 m world; extent (T, 3) float32 m (full edge lengths);
    rot (T, 3, 3) float32 world rotation; cls (T,) int64 index into the categories
    (-1 = other); rank (T,) int64 position in the sample's order (-1 = not ranked);
    ids (T,) int64 object ids; ee_pose (S, 7) float32 xyz + quaternion xyzw world.
    """

    sample_ids: list[str]
    offsets: np.ndarray
    center: np.ndarray
    extent: np.ndarray
    rot: np.ndarray
    cls: np.ndarray
    rank: np.ndarray
    ids: np.ndarray
    ee_pose: np.ndarray

    def __len__(self) -> int:
        return len(self.sample_ids)

    @property
    def counts(self) -> np.ndarray:
        """(S,) int64 objects per sample."""
        return np.diff(self.offsets)

    @classmethod
    def from_benchmark(
        cls,
        path: str | os.PathLike,
        split: str | None = "train",
        categories: Sequence[str] = SIM_CATEGORIES,
    ) -> ObjectTable:
        """The rows of ``split`` (None = all) of a benchmark folder or shard file."""
        parts = []
        for f in shard_files(path):
            check_schema(f)
            t = read_parquet(f, columns=list(COLUMNS))
            if split is not None:
                t = t.filter(pa.compute.equal(t.column("split"), split))
            if t.num_rows:
                parts.append(t)
        if not parts:
            return cls.from_samples([], categories)
        return cls._from_arrow(pa.concat_tables(parts).combine_chunks(), categories)

    @classmethod
    def _from_arrow(cls, t: pa.Table, categories: Sequence[str]) -> ObjectTable:
        objs = t.column("objects").chunk(0)
        offsets = objs.offsets.to_numpy().astype(np.int64)
        offsets = offsets - offsets[0]
        flat = objs.flatten()

        def vec(name: str, width: int) -> np.ndarray:
            values = flat.field(name).flatten().to_numpy(zero_copy_only=False)
            return values.reshape(-1, width).astype(np.float32)

        cat_index = {c: i for i, c in enumerate(categories)}
        names = flat.field("category").to_pylist()
        ids = flat.field("id").to_numpy(zero_copy_only=False).astype(np.int64)
        orders = t.column("order").to_pylist()
        held = None
        if "fit_flags" in {flat.type.field(i).name for i in range(flat.type.num_fields)}:
            held = np.array(["held" in (f or []) for f in flat.field("fit_flags").to_pylist()])
        return cls(
            sample_ids=t.column("sample_id").to_pylist(),
            offsets=offsets,
            center=vec("center_world", 3),
            extent=vec("extent", 3),
            rot=quat_to_matrix_np(vec("quat_world", 4).astype(np.float64)).astype(np.float32),
            cls=np.array([cat_index.get(c, -1) for c in names], np.int64),
            rank=_ranks(ids, offsets, orders, t.column("sample_id").to_pylist(), held),
            ids=ids,
            ee_pose=np.asarray(t.column("ee_pose").to_pylist(), np.float32).reshape(-1, 7),
        )

    @classmethod
    def from_samples(
        cls, samples: Sequence[Sample], categories: Sequence[str] = SIM_CATEGORIES
    ) -> ObjectTable:
        """The same arrays from decoded samples (tests, in-memory training)."""
        objs = [o for s in samples for o in s.objects]
        counts = [len(s.objects) for s in samples]
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        ids = np.array([o.id for o in objs], np.int64)
        cat_index = {c: i for i, c in enumerate(categories)}
        quats = np.array([o.quat_world for o in objs], np.float64).reshape(-1, 4)
        return cls(
            sample_ids=[s.sample_id for s in samples],
            offsets=offsets,
            center=np.array([o.center_world for o in objs], np.float32).reshape(-1, 3),
            extent=np.array([o.extent for o in objs], np.float32).reshape(-1, 3),
            rot=quat_to_matrix_np(quats).astype(np.float32).reshape(-1, 3, 3),
            cls=np.array([cat_index.get(o.category, -1) for o in objs], np.int64),
            rank=_ranks(ids, offsets, [list(s.order) for s in samples]),
            ids=ids,
            ee_pose=np.array([s.ee_pose for s in samples], np.float32).reshape(-1, 7),
        )

    def batch(self, rows: np.ndarray, max_objects: int) -> dict[str, torch.Tensor]:
        """Samples ``rows`` (B,) padded to M = their largest object count (<= max_objects).

        Keys as ``schemas.torch_dataset.sample_arrays`` uses them: obj_mask (B, M) bool,
        obj_center_world / obj_extent (B, M, 3), obj_rot_world (B, M, 3, 3), obj_class,
        obj_rank, obj_id (B, M) int64, ee_pose (B, 7); padding: identity rotation,
        unit-free zeros, class and rank -1.
        """
        counts = self.counts[rows]
        m = int(counts.max()) if len(rows) else 0
        if m > max_objects:
            raise ValueError(f"a sample has {m} objects > max_objects={max_objects}; raise it")
        b = len(rows)
        slot = np.arange(m)[None, :]
        mask = slot < counts[:, None]  # (B, M)
        src = (self.offsets[rows][:, None] + slot)[mask]  # flat object indices, row-major

        def pad(values: np.ndarray, fill: float | int) -> np.ndarray:
            out = np.full((b, m, *values.shape[1:]), fill, values.dtype)
            out[mask] = values[src]
            return out

        rot = np.broadcast_to(np.eye(3, dtype=np.float32), (b, m, 3, 3)).copy()
        rot[mask] = self.rot[src]
        return {
            "obj_mask": torch.from_numpy(mask),
            "obj_center_world": torch.from_numpy(pad(self.center, 0.0)),
            "obj_extent": torch.from_numpy(pad(self.extent, 0.0)),
            "obj_rot_world": torch.from_numpy(rot),
            "obj_class": torch.from_numpy(pad(self.cls, -1)),
            "obj_rank": torch.from_numpy(pad(self.rank, -1)),
            "obj_id": torch.from_numpy(pad(self.ids, 0)),
            "ee_pose": torch.from_numpy(self.ee_pose[rows]),
        }


def _ranks(
    ids: np.ndarray,
    offsets: np.ndarray,
    orders: list[list[int]],
    names: list[str] | None = None,
    held: np.ndarray | None = None,
) -> np.ndarray:
    """(T,) int64: each object's position in its sample's order (-1 = absent).

    With ``names`` (the sample ids of rows read from files), every non-empty order is
    checked to be a permutation of its sample's object ids, less the held ones (``held``:
    (T,) bool; ``InvalidOrder`` if not).
    """
    rank = np.full(len(ids), -1, np.int64)
    for s, order in enumerate(orders):
        lo, hi = int(offsets[s]), int(offsets[s + 1])
        if names is not None:
            gone = ids[lo:hi][held[lo:hi]].tolist() if held is not None else []
            check_order(order or [], ids[lo:hi].tolist(), names[s], gone)
        if not order or hi == lo:
            continue
        pos = {int(i): r for r, i in enumerate(order)}
        rank[lo:hi] = [pos.get(int(i), -1) for i in ids[lo:hi]]
    return rank


class ObjectBatches:
    """Training batches over an ``ObjectTable``; iterate one epoch after ``set_epoch``.

    An epoch's row order is fixed by ``(seed, epoch)``: a permutation (identity when not
    ``shuffle``), cut into windows of ``bucket`` batches, each window sorted by object
    count and cut into batches, and the full batches shuffled; a short last batch stays
    last. Batches of similar counts pad less (the mixes of 24 and 60 objects would
    otherwise pad every batch to 60). ``set_epoch(epoch, start)`` skips the first
    ``start`` rows of that order, so a resumed run sees the batches the uninterrupted run
    would have seen.

    rank / world_size (data-parallel training): ``batch_size`` is the global batch and
    the order does not depend on the number of processes; each yields its share of every
    global batch (``distributed.share``), padded to the share's own largest scene. Every
    batch carries ``batch_rows`` (the global batch's row count, an int) and
    ``empty_share`` (True: the share had no row and holds the global batch's first row
    as a weight-0 stand-in).
    """

    def __init__(
        self,
        table: ObjectTable,
        batch_size: int,
        max_objects: int,
        seed: int,
        shuffle: bool,
        bucket: int = 16,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} not in [0, world_size={world_size})")
        self.table, self.batch_size, self.max_objects = table, batch_size, max_objects
        self.seed, self.shuffle, self.bucket = seed, shuffle, bucket
        self.rank, self.world_size = rank, world_size
        self.epoch, self.start = 0, 0

    def __len__(self) -> int:
        return -(-(len(self.table) - self.start) // self.batch_size)

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = int(epoch), int(start)

    def epoch_order(self) -> np.ndarray:
        """(S,) int64 row indices of this epoch, batch after batch."""
        n, bs = len(self.table), self.batch_size
        if not self.shuffle:
            return np.arange(n)
        rng = np.random.default_rng([self.seed, self.epoch])
        order = rng.permutation(n)
        counts = self.table.counts
        window = bs * max(self.bucket, 1)
        for lo in range(0, n, window):
            chunk = order[lo : lo + window]
            order[lo : lo + window] = chunk[np.argsort(counts[chunk], kind="stable")]
        full = n // bs
        batches = order[: full * bs].reshape(full, bs)[rng.permutation(full)]
        return np.concatenate([batches.reshape(-1), order[full * bs :]])

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        from labelkit.ordermind.distributed import share

        order = self.epoch_order()
        for i in range(self.start, len(order), self.batch_size):
            rows = order[i : i + self.batch_size]
            lo, hi = share(len(rows), self.world_size, self.rank)
            mine = rows[lo:hi] if hi > lo else rows[:1]
            batch = self.table.batch(mine, self.max_objects)
            yield {**batch, "batch_rows": len(rows), "empty_share": hi == lo}


def require_rows(table: ObjectTable, source: str | os.PathLike, split: str | None) -> None:
    """Raise ``UsageError`` when ``table`` is empty (nothing to train on)."""
    if len(table) == 0:
        what = f"no '{split}' rows" if split else "no rows"
        raise UsageError(f"{source}: the benchmark has {what}; build one with samples first")
