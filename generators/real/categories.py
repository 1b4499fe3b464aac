"""The optional categories file of a real-frame folder: which instance is a box or a bag.

``{"<frame>" | "*": {"<id>": "box" | "bag" | "unknown"}}`` as JSON or YAML; the ``"*"``
entry applies to every frame and a frame's own entries override it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from generators.real import readers
from generators.real.errors import RealDataError
from generators.real.layouts import FrameConfig, resolve_pattern
from schemas.records import REAL_CATEGORIES


@dataclass(frozen=True)
class Categories:
    """Instance categories per frame; ``shared`` (the file's ``"*"`` entry) applies to every frame."""

    shared: dict[int, str] = field(default_factory=dict)
    frames: dict[str, dict[int, str]] = field(default_factory=dict)

    def for_frame(self, name: str) -> dict[int, str]:
        """{instance id: category} for frame ``name`` (its own entries override the shared ones)."""
        return {**self.shared, **self.frames.get(name, {})}


def load_categories(root: Path, cfg: FrameConfig) -> Categories:
    """Read the optional categories file: ``{"<frame>" | "*": {"<id>": "box" | "bag" | "unknown"}}``.

    Unlisted instances are ``unknown``; any other category is an error.
    """
    path = _categories_file(root, cfg)
    if path is None:
        return Categories()
    data = readers.read_mapping(path, "*", "categories")
    shared = _category_table(data.get("*", {}), path)
    frames = {
        str(name): _category_table(table, path) for name, table in data.items() if name != "*"
    }
    return Categories(shared=shared, frames=frames)


def _category_table(table: object, path: Path) -> dict[int, str]:
    if not isinstance(table, dict):
        raise RealDataError(
            "*", f"categories file {path.name}: each entry must map ids to categories"
        )
    out = {}
    for key, value in table.items():
        if value not in REAL_CATEGORIES:
            raise RealDataError(
                "*", f"categories file {path.name}: {value!r} is not one of {REAL_CATEGORIES}"
            )
        out[int(key)] = str(value)
    return out


def _categories_file(root: Path, cfg: FrameConfig) -> Path | None:
    if cfg.categories_path is not None:
        path = Path(cfg.categories_path)
        path = path if path.is_absolute() else root / path
        if not path.is_file():
            raise RealDataError("*", f"categories file {path} does not exist")
        return path
    return resolve_pattern(root, cfg.layout_spec.categories, "")


def write_categories(path: Path, table: dict[str, dict[int, str]]) -> None:
    """Write a categories file (``{"<frame>" | "*": {"<id>": category}}``) as JSON."""
    data = {frame: {str(k): v for k, v in entries.items()} for frame, entries in table.items()}
    Path(path).write_text(json.dumps(data, indent=1), encoding="utf-8")
