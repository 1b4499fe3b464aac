"""The TOML -> dataclass loader: types, unknown keys, overrides, validation messages."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import pytest

from labelkit.config import ConfigError, config_hash, load_config, to_dict


@dataclass
class Inner:
    width: int = 64
    renderer: Literal["auto", "egl", "tiny"] = "auto"

    def __post_init__(self):
        if self.width <= 0:
            raise ValueError(f"width must be > 0, got {self.width}")


@dataclass
class Outer:
    seed: int = 0
    scale: float = 1.0
    scenes: dict[str, int] = field(default_factory=lambda: {"easy": 1})
    inner: Inner = field(default_factory=Inner)
    name: str | None = None


def write(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_loads_nested_and_overrides(tmp_path):
    p = write(tmp_path, "[stage]\nseed = 3\nscale = 2\n[stage.inner]\nwidth = 10\n")
    cfg = load_config(Outer, p, "stage", ["inner.renderer=tiny", "scenes.hard=2"])
    assert cfg.seed == 3 and cfg.scale == 2.0 and isinstance(cfg.scale, float)
    assert cfg.inner == Inner(10, "tiny")
    assert cfg.scenes == {"hard": 2}


def test_unknown_key_named_with_file(tmp_path):
    p = write(tmp_path, "[stage.inner]\nwidht = 10\n")
    with pytest.raises(ConfigError, match=r"c.toml \[stage\]: unknown key 'inner.widht'"):
        load_config(Outer, p, "stage")


@pytest.mark.parametrize(
    "text, pattern",
    [
        ("seed = 'x'", "seed must be an integer"),
        ("[inner]\nrenderer = 'vulkan'", "inner.renderer = 'vulkan'; expected one of"),
        ("[inner]\nwidth = -1", "inner.width must be > 0"),
        ("seed = [", "not valid TOML"),
    ],
)
def test_bad_values(tmp_path, text, pattern):
    with pytest.raises(ConfigError, match=pattern):
        load_config(Outer, write(tmp_path, text))


def test_missing_file():
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(Outer, "/nonexistent/x.toml")


def test_hash_is_stable_and_sensitive():
    a, b = Outer(), Outer()
    assert config_hash(a) == config_hash(b)
    b.inner.width = 65
    assert config_hash(a) != config_hash(b)
    assert to_dict(a)["inner"] == {"width": 64, "renderer": "auto"}


def test_fields_marked_hash_if_set_change_the_hash_only_when_set():
    import dataclasses

    from labelkit.config import HASH_IF_SET, config_hash

    @dataclasses.dataclass
    class Old:
        a: int = 1

    @dataclasses.dataclass
    class New:
        a: int = 1
        added: list = dataclasses.field(default_factory=list, metadata=HASH_IF_SET)

    assert config_hash(New()) == config_hash(Old())
    assert config_hash(New(added=["x"])) != config_hash(Old())
    assert config_hash(New(a=2)) == config_hash(Old(a=2))


def test_new_sections_keep_the_hash_of_builds_made_before_them():
    from labelkit.config import config_hash, to_dict
    from labelkit.stages.aggregate import AggregateConfig
    from labelkit.stages.label import LabelStageConfig

    for cfg, added in (
        (LabelStageConfig(), ("physics",)),
        (AggregateConfig(), ("labelers", "real_split", "license")),
    ):
        before = {k: v for k, v in to_dict(cfg).items() if k not in added}
        if "labelers" in added:
            before["fusion"] = {k: v for k, v in before["fusion"].items() if k != "weights"}
        import hashlib
        import json

        blob = json.dumps(before, sort_keys=True, separators=(",", ":")).encode()
        assert config_hash(cfg) == hashlib.sha256(blob).hexdigest()[:16]
