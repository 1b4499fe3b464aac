"""The command edge: one error base, typed ``[*.real]`` sections, flags that never go
through TOML text, and bad stored data reported as bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from labelkit.cli import main
from labelkit.config import load_config
from labelkit.errors import ConfigError, UsageError
from schemas.errors import InputError

SCENE = """
[generate]
frames_per_shard = 4

[annotate.real]
{real}
"""


def _frames(root, count=2):
    """A folder of tiny generic-layout RGB-D frames (a plane and one raised patch)."""
    root.mkdir(parents=True)
    k = {"fx": 40.0, "fy": 40.0, "cx": 15.5, "cy": 11.5}
    (root / "intrinsics.json").write_text(json.dumps(k))
    for n in range(count):
        folder = root / f"frame{n}"
        folder.mkdir()
        rng = np.random.default_rng(n)
        cv2.imwrite(str(folder / "rgb.png"), rng.integers(0, 255, (24, 32, 3), dtype=np.uint8))
        depth = np.full((24, 32), 800, np.uint16)
        depth[8:14, 10:20] = 750
        cv2.imwrite(str(folder / "depth.png"), depth)
        labels = np.zeros((24, 32), np.uint16)
        labels[8:14, 10:20] = 3
        cv2.imwrite(str(folder / "masks.png"), labels)
    return root


def test_every_bad_input_error_has_one_base():
    from generators.real.errors import RealDataError
    from labelkit.errors import DamagedShard, ManifestMismatch
    from schemas.cache import CacheError
    from schemas.codec import DecodeError
    from schemas.errors import DamagedFile, DataError, InvalidOrder
    from schemas.io import SchemaVersionError
    from schemas.upgrade import UpgradeError
    from vlm_clients.calls import MissingCredentials

    family = [UsageError, ConfigError, ManifestMismatch, DamagedShard, RealDataError,
              DataError, DamagedFile, InvalidOrder, DecodeError, SchemaVersionError,
              CacheError, UpgradeError, MissingCredentials]  # fmt: skip
    assert [c for c in family if not issubclass(c, InputError)] == []


def test_a_typo_under_annotate_real_is_refused_at_load_time(tmp_path, capsys):
    cfg = tmp_path / "real.toml"
    cfg.write_text(SCENE.format(real="face_ransac_iterz = 10"))
    with pytest.raises(ConfigError, match=r"real\.toml \[annotate\]: unknown key 'real\.face_"):
        load_config(__import__("labelkit.stages.annotate").stages.annotate.AnnotateConfig,
                    cfg, section="annotate")  # fmt: skip
    assert main(["build", str(cfg), "--out", str(tmp_path / "o"), "--plan"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "real.face_ransac_iterz" in err and "real.toml" in err
    assert not (tmp_path / "o").exists()
    cfg.write_text(SCENE.format(real="face_ransac_iters = 10"))
    from labelkit.stages.annotate import AnnotateConfig

    typed = load_config(AnnotateConfig, cfg, section="annotate")
    assert typed.real.face_ransac_iters == 10


def test_an_unset_real_table_leaves_the_config_hash_alone():
    from labelkit.config import config_hash
    from labelkit.stages.annotate import AnnotateConfig
    from priors import PriorsConfig

    assert config_hash(AnnotateConfig()) == config_hash({"priors": PriorsConfig(), "real": {}})


def test_from_real_takes_a_path_with_a_quote_and_a_backslash(tmp_path, capsys):
    frames = _frames(tmp_path / 'it\'s a \\ "frame" folder')
    out = tmp_path / "scenes"
    assert main(["generate", "--from-real", str(frames), "--out", str(out)]) == 0, (
        capsys.readouterr().err
    )
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["real_dir"] == str(frames)
    assert "generate  1/1 shards" in capsys.readouterr().out


def test_an_undecodable_image_makes_show_exit_2_with_one_line(tmp_path, capsys):
    from schemas.arrow import SAMPLE_SCHEMA
    from schemas.codec import encode_sample
    from schemas.io import ShardWriter, shard_path
    from tests.fixtures.synthetic_samples import synthetic_sample

    row = encode_sample(synthetic_sample(np.random.default_rng(0), 32, 24, 3, 0))
    row["rgb"] = {"bytes": b"\x89PNG not an image", "path": None}
    with ShardWriter(shard_path(tmp_path / "bench", 0), SAMPLE_SCHEMA) as w:
        w.write_rows([row])
    assert main(["show", str(tmp_path / "bench"), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("labelkit show: error:")
    assert not (tmp_path / "x.png").exists()


def test_a_set_real_key_hashes_like_the_untyped_table():
    from generators.real.config import RealConfig
    from labelkit.config import config_hash
    from labelkit.stages.annotate import AnnotateConfig
    from priors import PriorsConfig

    typed = AnnotateConfig(real=RealConfig(face_ransac_iters=10))
    assert config_hash(typed) == config_hash(
        {"priors": PriorsConfig(), "real": {"face_ransac_iters": 10}}
    )


def _help_of(command: str) -> str:
    from labelkit.cli import build_parser

    sub = next(a for a in build_parser(command)._actions if a.dest == "command")
    return " ".join(sub.choices[command].format_help().split())


def _stages_with_a_section() -> list[str]:
    from labelkit.stages.registry import REGISTRY, spec

    return [name for name in REGISTRY if spec(name).section is not None]


@pytest.mark.parametrize("command", _stages_with_a_section())
def test_each_stage_help_example_of_set_is_valid_alone_and_over_the_demo(command):
    from pathlib import Path

    from labelkit.stages.registry import stage_module

    example = stage_module(command).SET_EXAMPLE
    assert f"--set {example}" in _help_of(command)
    spec = stage_module(command).STAGE
    demo = Path(__file__).resolve().parents[1] / "configs" / "demo.toml"
    key, _, value = example.partition("=")
    for config in (None, demo):
        cfg = load_config(spec.config, config, section=spec.section, overrides=[example])
        for part in key.split("."):
            cfg = cfg[part] if isinstance(cfg, dict) else getattr(cfg, part)
        assert str(cfg) == value or float(cfg) == float(value), (command, cfg)


def test_build_train_eval_and_study_help_examples_of_set_are_valid(tmp_path, capsys):
    import argparse
    from pathlib import Path

    from labelkit.cli import SET_EXAMPLES
    from labelkit.closed_loop.config import EvalConfig
    from labelkit.ordermind.train_config import TrainConfig
    from labelkit.studies import settings_registry
    from labelkit.studies.library import load_study

    repo = Path(__file__).resolve().parents[1]
    for command in ("build", "train", "eval", "study"):
        assert f"--set {SET_EXAMPLES[command]}" in _help_of(command), command
    demo = repo / "configs" / "demo.toml"
    assert main(["build", str(demo), "--plan", "--set", SET_EXAMPLES["build"]]) == 0
    assert "easy" in capsys.readouterr().out
    assert (
        load_config(TrainConfig, None, section="train", overrides=[SET_EXAMPLES["train"]]).lr
        == 3e-4
    )
    eval_cfg = load_config(EvalConfig, None, section="eval", overrides=[SET_EXAMPLES["eval"]])
    assert eval_cfg.episodes == 5
    args = argparse.Namespace(
        name="main", config=repo / "configs" / "study-cpu.toml", out=tmp_path / "s",
        overrides=[SET_EXAMPLES["study"]], workers=None, nproc=None, mode=None,
        study_settings=settings_registry(),
    )  # fmt: skip
    assert load_study(args).data["eval"]["episodes"] == 2


def test_a_portrait_image_names_the_fields_that_change_together(capsys):
    from pathlib import Path

    demo = str(Path(__file__).resolve().parents[1] / "configs" / "demo.toml")
    assert main(["build", demo, "--plan", "--set", "generate.sim.width=352"]) == 2
    err = capsys.readouterr().err
    assert "width 352 x height 512 pixels is portrait" in err and "height must be <= 354" in err
    assert "width, height and fov_y_deg change together" in err and "at least 76.1" in err
    both = ["--set", "generate.sim.width=352", "--set", "generate.sim.height=256"]
    assert main(["build", demo, "--plan", *both]) == 0  # the README's pair
