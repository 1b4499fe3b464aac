"""Hugging Face ``datasets`` features of our tables, written without importing ``datasets``.

The dataset card declares every column in its ``dataset_info`` block (the form that
``datasets.DatasetInfo._to_yaml_dict`` writes), with the image columns as ``image``:

    dataset_info:
      config_name: default
      features:
      - name: rgb
        dtype: image
      - name: intrinsics
        list: float64
        length: 9

``hf_features`` maps an Arrow schema to that list; ``features_yaml`` prints it. Types we
use: strings, bools, ints, floats, variable and fixed-size lists, structs, and
``IMAGE_STRUCT`` columns named in ``IMAGE_COLUMNS``.
"""

from __future__ import annotations

import pyarrow as pa

from schemas.arrow import IMAGE_COLUMNS, IMAGE_STRUCT

_SCALARS = {
    pa.string(): "string",
    pa.binary(): "binary",
    pa.bool_(): "bool",
    pa.int32(): "int32",
    pa.int64(): "int64",
    pa.float32(): "float32",
    pa.float64(): "float64",
}


def _feature(dtype: pa.DataType) -> str | list | dict:
    """The YAML value of one type: a dtype name, a list of named fields, or a list spec."""
    if dtype in _SCALARS:
        return _SCALARS[dtype]
    if pa.types.is_struct(dtype):
        return [_named(dtype.field(i).name, dtype.field(i).type) for i in range(dtype.num_fields)]
    if pa.types.is_fixed_size_list(dtype) or pa.types.is_list(dtype):
        spec: dict = {"list": _feature(dtype.value_type)}
        if pa.types.is_fixed_size_list(dtype):
            spec["length"] = dtype.list_size
        return spec
    raise TypeError(f"no Hugging Face feature for Arrow type {dtype}")


def _named(name: str, dtype: pa.DataType, image: bool = False) -> dict:
    if image:
        return {"name": name, "dtype": "image"}
    value = _feature(dtype)
    if isinstance(value, str):
        return {"name": name, "dtype": value}
    if isinstance(value, list):
        return {"name": name, "struct": value}
    return {"name": name, **value}


def hf_features(schema: pa.Schema) -> list[dict]:
    """Every column of ``schema`` as a ``dataset_info.features`` entry (images as ``image``)."""
    return [
        _named(f.name, f.type, image=f.name in IMAGE_COLUMNS and f.type == IMAGE_STRUCT)
        for f in schema
    ]


def _yaml_scalar(value: object) -> str:
    return str(value)


def _yaml_entries(entries: list[dict], indent: int) -> list[str]:
    """A YAML block sequence of mappings whose values are scalars, lists or nested lists."""
    pad = " " * indent
    lines = []
    for entry in entries:
        first = True
        for key, value in entry.items():
            lead = f"{pad}- " if first else f"{pad}  "
            first = False
            if isinstance(value, list):
                lines.append(f"{lead}{key}:")
                lines += _yaml_entries(value, indent + 2)
            else:
                lines.append(f"{lead}{key}: {_yaml_scalar(value)}")
    return lines


def features_yaml(schema: pa.Schema, config_name: str = "default") -> list[str]:
    """The card's ``dataset_info`` block (lines, no trailing newline) for ``schema``."""
    return [
        "dataset_info:",
        f"  config_name: {config_name}",
        "  features:",
        *_yaml_entries(hf_features(schema), 2),
    ]
