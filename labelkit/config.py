"""Typed configs: TOML -> nested dataclasses, unknown keys rejected, CLI overrides.

Every stage has one config dataclass that validates itself in ``__post_init__``
(raising ``ValueError`` that names the field). This module turns a TOML table into
such a dataclass, recursively, checking types and rejecting unknown keys with the
key's dotted name and the file it came from:

    cfg = load_config(GenerateConfig, "configs/demo.toml", section="generate",
                      overrides=["sim.width=320", "scenes.easy=2"])

Overrides are ``dotted.key=value`` with the value parsed as a TOML value
(``sim.renderer="tiny"`` or plain ``sim.renderer=tiny``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar, get_args, get_origin, get_type_hints

from labelkit.errors import ConfigError

T = TypeVar("T")

__all__ = ["ConfigError", "config_hash", "from_dict", "load_config", "load_toml", "to_dict"]


def load_toml(path: str | Path) -> dict:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    try:
        with open(p, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None


def load_config(
    cls: type[T],
    source: str | Path | dict | None = None,
    section: str | None = None,
    overrides: list[str] | None = None,
) -> T:
    """Build ``cls`` from a TOML file (or dict), optionally one ``[section]`` of it."""
    where = str(source) if isinstance(source, (str, Path)) else "<config>"
    if source is None:
        data: dict = {}
    elif isinstance(source, dict):
        data = source
    else:
        data = load_toml(source)
    check_finite(data, where)
    if section is not None:
        data = data.get(section, {})
        where = f"{where} [{section}]"
    data = _deep_copy(data)
    for item in overrides or []:
        apply_override(data, item)
    check_finite(data, f"{where} (with --set)" if overrides else where)
    return from_dict(cls, data, where=where)


def check_finite(data: Any, where: str, key: str = "") -> None:
    """Refuse ``nan`` and ``inf`` anywhere in a config (TOML allows both; no labelkit
    setting means either, and a NaN slips through every ``<=`` check)."""
    if isinstance(data, float) and not math.isfinite(data):
        raise ConfigError(f"{where}: {key or 'value'} = {data}; expected a finite number")
    if isinstance(data, dict):
        for k, v in data.items():
            check_finite(v, where, f"{key}.{k}" if key else str(k))
    elif isinstance(data, (list, tuple)):
        for i, v in enumerate(data):
            check_finite(v, where, f"{key}[{i}]")


def apply_override(data: dict, item: str) -> None:
    key, sep, raw = item.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"override {item!r}: expected dotted.key=value")
    set_value(data, key.strip(), parse_value(raw.strip()), what=f"override {item!r}")


def set_value(data: dict, key: str, value: Any, what: str = "") -> None:
    """Set ``dotted.key`` of the nested tables ``data`` to ``value`` (a Python value, not
    TOML text), creating the tables on the way."""
    parts = key.split(".")
    node = data
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{what or key}: {part!r} is not a table")
    node[parts[-1]] = value


def parse_value(raw: str) -> Any:
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def from_dict(cls: type[T], data: dict, where: str = "<config>", prefix: str = "") -> T:
    if not isinstance(data, dict):
        raise ConfigError(
            f"{where}: {prefix or 'config'} must be a table, got {type(data).__name__}"
        )
    if not prefix:
        check_finite(data, where)
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key '{prefix}{unknown[0]}'; expected one of: {', '.join(sorted(fields))}"
        )
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, where, f"{prefix}{name}")
    try:
        return cls(**kwargs)
    except ValueError as e:
        raise ConfigError(f"{where}: {prefix}{e}") from None
    except TypeError as e:
        raise ConfigError(f"{where}: {prefix.rstrip('.') or cls.__name__}: {e}") from None


def _coerce(tp: Any, value: Any, where: str, key: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if value is None:
            return None
        errors = []
        for a in args:
            try:
                return _coerce(a, value, where, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0])
    if origin is typing.Literal:
        if value not in get_args(tp):
            choices = ", ".join(repr(a) for a in get_args(tp))
            raise ConfigError(f"{where}: {key} = {value!r}; expected one of {choices}")
        return value
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where, prefix=f"{key}.")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: {key} must be a list, got {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: {key} must have {len(args)} items, got {len(value)}")
            return tuple(
                _coerce(a, v, where, f"{key}[{i}]")
                for i, (a, v) in enumerate(zip(args, value, strict=True))
            )
        inner = args[0] if args else Any
        items = [_coerce(inner, v, where, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: {key} must be a table, got {value!r}")
        kt, vt = get_args(tp) or (Any, Any)
        return {k: _coerce(vt, v, where, f"{key}.{k}") for k, v in value.items()}
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: {key} must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: {key} must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: {key} must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: {key} must be a string, got {value!r}")
        return value
    if tp is Path:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: {key} must be a path string, got {value!r}")
        return Path(value)
    return value


def to_dict(cfg: Any) -> Any:
    """A config dataclass -> plain JSON-able data (paths as strings, tuples as lists)."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, dict):
        return {str(k): to_dict(v) for k, v in cfg.items()}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, Path):
        return str(cfg)
    return cfg


def set_fields_dict(cfg: Any) -> Any:
    """``to_dict(cfg)`` without the fields marked ``KEY_IF_SET`` that hold their default,
    in nested dataclasses too: what a study's cell key hashes, so that a field added later
    with that mark (off by default) leaves the keys of earlier cells as they were."""
    if not dataclasses.is_dataclass(cfg):
        return to_dict(cfg)
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.metadata.get("labelkit_key_if_set") and to_dict(value) == to_dict(_default(f)):
            continue
        out[f.name] = set_fields_dict(value)
    return out


HASH_IF_SET = {"labelkit_hash_if_set": True}
"""``dataclasses.field(metadata=HASH_IF_SET)``: a field that enters ``config_hash`` only
when it differs from its default. Fields added to a section after builds were made with
it carry this mark, so upgrading labelkit keeps those builds' folders (and their paid
labels) valid: a new field changes a section's hash only once someone sets it."""


HASH_CHANGES = {"labelkit_hash_changes": True}
"""``dataclasses.field(metadata=HASH_CHANGES)``: a (flat) dataclass field that enters
``config_hash`` as the table of its fields that differ from their defaults: the hash a
plain-dict table of the same keys had, so typing a table that used to be a ``dict``
(``[generate.real]``, ``[annotate.real]``) keeps the folders made with it valid."""


KEY_IF_SET = {"labelkit_hash_if_set": True, "labelkit_key_if_set": True}
"""``HASH_IF_SET`` that also keeps the field out of the studies' cell keys while it holds
its default (``set_fields_dict``): for a field added to a config after cells were made
with it (``PerceptionConfig.fp_blobs``), so that those cells are still reused."""


HASH_AS = "labelkit_hash_as"
"""``dataclasses.field(metadata={HASH_AS: key})``: a field that enters ``config_hash`` as
``key(value)`` instead of its value: a path whose file's content decides the output
(``SimConfig.object_set``: a set file hashes with its categories, so editing it rebuilds)."""


HASH_WHEN = "labelkit_hash_when"
"""``dataclasses.field(metadata={HASH_WHEN: test})``: a field that enters ``config_hash``
only when ``test(section)`` holds, and then with every value it has, defaults included
(``GenerateConfig.pick``: the pick rollout's settings count only under
``rollout_mode = "pick"``, and there a changed default changes the hash)."""


def _never(section: Any) -> bool:
    return False


RUN_ONLY = {HASH_WHEN: _never}
"""``dataclasses.field(metadata=RUN_ONLY)``: a field that never enters ``config_hash``:
how a run is carried out (worker processes, executor, progress bars, plan estimates),
not what it makes, so a rerun with other values resumes the same folder."""


def config_hash(cfg: Any) -> str:
    """sha256 of the canonical JSON of a config: equal configs, equal hashes (fields
    marked ``HASH_IF_SET`` are left out while at their default)."""
    blob = json.dumps(_hashed(cfg), sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _hashed(cfg: Any) -> Any:
    if not dataclasses.is_dataclass(cfg):
        if isinstance(cfg, dict):
            return {str(k): _hashed(v) for k, v in cfg.items()}
        if isinstance(cfg, (list, tuple)):
            return [_hashed(v) for v in cfg]
        return to_dict(cfg)
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.metadata.get("labelkit_hash_if_set") and to_dict(value) == to_dict(_default(f)):
            continue
        if HASH_WHEN in f.metadata:
            if f.metadata[HASH_WHEN](cfg):
                out[f.name] = to_dict(value)
            continue
        if f.metadata.get("labelkit_hash_changes") and dataclasses.is_dataclass(value):
            out[f.name] = _changed_fields(value)
            continue
        if HASH_AS in f.metadata:
            out[f.name] = f.metadata[HASH_AS](value)
            continue
        out[f.name] = _hashed(value)
    return out


def _changed_fields(cfg: Any) -> dict:
    """The fields of a dataclass that differ from their defaults (hashed)."""
    return {
        f.name: _hashed(getattr(cfg, f.name))
        for f in dataclasses.fields(cfg)
        if to_dict(getattr(cfg, f.name)) != to_dict(_default(f))
    }


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _deep_copy(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _deep_copy(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_deep_copy(v) for v in d]
    return d
