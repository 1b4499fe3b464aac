"""A toy stage used by ``tests/test_registry.py``: labels per sample, read from ``label``.

It shows what adding a stage takes: this module (a ``StageSpec``, a schema, ``prepare``
and ``shard_rows``) and one line in ``labelkit.stages.registry.REGISTRY``.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from labelkit.stages.base import StagePlan, StageSpec, input_shards, require_input
from schemas.arrow import SCHEMA_VERSION, SCHEMA_VERSION_KEY, TABLE_KIND_KEY
from schemas.io import read_table


@dataclass
class ToyConfig:
    """The ``[toy]`` section. scale: multiplies every count."""

    scale: int = 1


SCHEMA = pa.schema(
    [("sample_id", pa.string()), ("labels", pa.int32())],
    metadata={SCHEMA_VERSION_KEY: SCHEMA_VERSION.encode(), TABLE_KIND_KEY: b"toy"},
)

STAGE = StageSpec("toy", "toy", ToyConfig, reads={"labels": "label"}, output="toy")


def prepare(cfg: ToyConfig, out_dir: Path, inputs: dict[str, Path]) -> StagePlan:
    labels = Path(inputs["labels"])
    return StagePlan(input_shards(labels, "label"), inputs={"labels": str(labels.absolute())})


def shard_rows(cfg: ToyConfig, plan: StagePlan, index: int, stats: dict):
    table = read_table(require_input(plan.inputs["labels"], index), ["sample_id"])
    counts = Counter(table.column("sample_id").to_pylist())
    for sample_id in sorted(counts):
        yield {"sample_id": sample_id, "labels": counts[sample_id] * cfg.scale}
