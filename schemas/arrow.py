"""Arrow schemas of every stage's shards, and the schema version.

``SCHEMA_VERSION`` travels in the key-value metadata of every Parquet file we write
(key ``labelkit.schema_version``); readers refuse other major versions with a message
that says what to do (``schemas.io.check_schema``).

Tables:

- ``SAMPLE_SCHEMA``: one row per RGB-D image. Written by ``generate`` (labels, order
  empty) and, self-contained, by ``aggregate`` (the benchmark export).
- ``ANNOTATION_SCHEMA``: narrow, keyed by ``sample_id``: objects with their boxes,
  priors and attributes (written by ``annotate``; images are not copied).
- ``LABEL_SCHEMA``: one row per label (sample, labeller, sample index).

Image columns (``rgb``, ``depth``, ``instances``) are ``IMAGE_STRUCT``,
``struct<bytes: binary, path: string>`` with the PNG in ``bytes`` and ``path`` null: the
storage of Hugging Face's ``Image()`` feature, declared in the ``huggingface`` key of
the file metadata (``HF_METADATA_KEY``), so ``datasets`` decodes them as PIL images.

Versions: 1.x stored the PNGs as plain ``binary`` columns; 2.0 wraps them in
``IMAGE_STRUCT`` (the same PNG bytes) and gives each object a ``truncated`` flag (the
image border cuts it; 1.x objects upgrade with ``False``). ``python -m schemas.upgrade OLD NEW`` rewrites a
1.x folder as 2.0 without decoding any image. 2.1 (minor: 2.0 files still read, their
missing fields are empty) adds ``fit_flags`` to each object and ``note`` to its
``fit_quality``. 2.2 adds the object attribute ``reachable`` (centre in the workspace W,
pick face within the approach limit); older 2.x files read as they are, their objects'
``reachable`` null (``ObjectAttributes.reachable`` None), and ``labelkit info`` says so.
2.3 adds each object's ``scale`` (the factor its category was scaled by in simulation);
older 2.x files read with ``scale`` null, taken as 1.0. 2.4 adds ``confidence`` to each
real object's ``fit_quality`` (the share of its points on the fitted box's surface; the
fit flag ``low_confidence`` marks those under the floor); older files read it as 0.
"""

from __future__ import annotations

import json

import pyarrow as pa

SCHEMA_VERSION = "2.4"
SCHEMA_VERSION_KEY = b"labelkit.schema_version"
TABLE_KIND_KEY = b"labelkit.table"
HF_METADATA_KEY = b"huggingface"

MINOR_ADDITIONS: dict[str, tuple[str, ...]] = {
    "2.1": ("objects.fit_flags", "objects.fit_quality.note"),
    "2.2": (
        "objects.attributes.reachable (centre in the workspace W, pick face within the "
        "approach limit; annotate computes it, SPH ranks unreachable objects last)",
    ),
    "2.3": ("objects.scale (the factor a simulated object's category was scaled by; 1.0 if null)",),
    "2.4": (
        "objects.fit_quality.confidence (share of a real object's points on its fitted box; "
        "0 if null) and the fit flag low_confidence",
    ),
}
"""What each minor version added. Files of an older minor version of the same major read
as they are, the added fields null; ``missing_since`` lists what they lack."""


def missing_since(version: str) -> list[str]:
    """The fields a file written with schema ``version`` lacks against ``SCHEMA_VERSION``
    (same major only; another major is refused by the readers, not listed here)."""
    try:
        major, minor = (int(x) for x in str(version).split(".")[:2])
    except ValueError:
        return []
    current = tuple(int(x) for x in SCHEMA_VERSION.split(".")[:2])
    out = []
    for added, fields in sorted(MINOR_ADDITIONS.items()):
        a_major, a_minor = (int(x) for x in added.split("."))
        if a_major == major == current[0] and minor < a_minor <= current[1]:
            out += [f"{f} [schema {added}]" for f in fields]
    return out


IMAGE_COLUMNS = ("rgb", "depth", "instances")
"""PNG image columns: no dictionary encoding or statistics for them."""

IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
"""Hugging Face ``Image()`` storage: PNG bytes, ``path`` always null."""

HF_IMAGE_FEATURES = {"info": {"features": {c: {"_type": "Image"} for c in IMAGE_COLUMNS}}}
"""The ``huggingface`` metadata: ``datasets`` takes these columns as ``Image()`` and infers
every other feature from the Arrow type."""


def _vec(n: int) -> pa.DataType:
    return pa.list_(pa.float64(), n)


FIT_QUALITY_STRUCT = pa.struct(
    [
        ("inlier_ratio", pa.float64()),
        ("residual", pa.float64()),
        ("visible_fraction", pa.float64()),
        ("num_points", pa.int32()),
        ("reason", pa.string()),
        ("note", pa.string()),
        ("confidence", pa.float64()),
    ]
)

ATTRIBUTES_STRUCT = pa.struct(
    [
        ("is_isolated", pa.bool_()),
        ("is_local_highest", pa.bool_()),
        ("size", pa.string()),
        ("box_area", pa.string()),
        ("rotation_degree", pa.float64()),
        ("rotation_class", pa.string()),
        ("relative_position_to_robot", pa.float64()),
        ("min_footprint_distance", pa.float64()),
        ("z_max", pa.float64()),
        ("reachable", pa.bool_()),
    ]
)

OBJECT_STRUCT = pa.struct(
    [
        ("id", pa.int32()),
        ("category", pa.string()),
        ("center_world", _vec(3)),
        ("quat_world", _vec(4)),
        ("euler_world", _vec(3)),
        ("extent", _vec(3)),
        ("center_cam", _vec(3)),
        ("bbox_2d", _vec(4)),
        ("visible_px", pa.int32()),
        ("visibility", pa.float64()),
        ("truncated", pa.bool_()),
        ("fit_quality", FIT_QUALITY_STRUCT),
        ("attributes", ATTRIBUTES_STRUCT),
        ("fit_flags", pa.list_(pa.string())),
        ("scale", pa.float64()),
    ]
)

LABEL_FIELDS = [
    ("labeler", pa.string()),
    ("model", pa.string()),
    ("prompt_version", pa.string()),
    ("sample_index", pa.int32()),
    ("ranking", pa.list_(pa.int32())),
    ("valid", pa.bool_()),
    ("error", pa.string()),
    ("simulated", pa.bool_()),
    ("raw_text", pa.string()),
    ("latency_s", pa.float64()),
    ("input_tokens", pa.int64()),
    ("output_tokens", pa.int64()),
    ("cost_usd", pa.float64()),
]
LABEL_STRUCT = pa.struct(LABEL_FIELDS)

_KEY_FIELDS = [
    ("sample_id", pa.string()),
    ("scene_id", pa.string()),
    ("step", pa.int32()),
    ("source", pa.string()),
    ("difficulty", pa.string()),
]


def _with_meta(fields: list, kind: str) -> pa.Schema:
    meta = {SCHEMA_VERSION_KEY: SCHEMA_VERSION.encode(), TABLE_KIND_KEY: kind.encode()}
    if any(name in IMAGE_COLUMNS for name, _ in fields):
        meta[HF_METADATA_KEY] = json.dumps(HF_IMAGE_FEATURES, sort_keys=True).encode()
    return pa.schema(fields, metadata=meta)


SAMPLE_SCHEMA = _with_meta(
    [
        *_KEY_FIELDS,
        ("split", pa.string()),
        ("seed", pa.int64()),
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("rgb", IMAGE_STRUCT),
        ("depth", IMAGE_STRUCT),
        ("instances", IMAGE_STRUCT),
        ("depth_scale", pa.float64()),
        ("intrinsics", _vec(9)),
        ("cam_to_world", _vec(16)),
        ("ee_pose", _vec(7)),
        ("objects", pa.list_(OBJECT_STRUCT)),
        ("labels", pa.list_(LABEL_STRUCT)),
        ("order", pa.list_(pa.int32())),
        ("order_scores", pa.list_(pa.float64())),
        ("label_agreement", pa.float64()),
        ("label_flagged", pa.bool_()),
    ],
    "sample",
)

ANNOTATION_SCHEMA = _with_meta(
    [
        *_KEY_FIELDS,
        ("seed", pa.int64()),
        ("cam_to_world", _vec(16)),
        ("ee_pose", _vec(7)),
        ("objects", pa.list_(OBJECT_STRUCT)),
        ("sph_order", pa.list_(pa.int32())),
        ("depth_filled_fraction", pa.float64()),
    ],
    "annotation",
)

LABEL_SCHEMA = _with_meta([("sample_id", pa.string()), *LABEL_FIELDS], "label")

SCHEMAS = {"sample": SAMPLE_SCHEMA, "annotation": ANNOTATION_SCHEMA, "label": LABEL_SCHEMA}
