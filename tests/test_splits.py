"""Scene-level train/val split: exact sizes, determinism, no scene in both splits."""

from __future__ import annotations

from pathlib import Path

from labelkit.build import load_stage_configs
from labelkit.stages.aggregate import assign_splits
from schemas.records import scene_id_for

REPO = Path(__file__).resolve().parents[1]


def paper_scene_sizes() -> dict[str, int]:
    cfgs = load_stage_configs(REPO / "configs" / "ordermind-sim.toml", [])
    g = cfgs.generate
    return {
        scene_id_for("sim", d, s): g.states_of(d, s)
        for d in g.samples
        for s in range(g.num_scenes(d))
    }


def test_paper_config_gives_the_papers_split_sizes():
    sizes = paper_scene_sizes()
    assert sum(sizes.values()) == 163_222
    split = assign_splits(sizes, 1500, seed=0)
    val = sum(n for s, n in sizes.items() if split[s] == "val")
    train = sum(n for s, n in sizes.items() if split[s] == "train")
    assert (train, val) == (161_722, 1_500)
    assert split == assign_splits(sizes, 1500, seed=0)
    assert split != assign_splits(sizes, 1500, seed=1)


def test_never_every_scene_in_val():
    sizes = {"a": 3, "b": 3}
    split = assign_splits(sizes, 100, seed=0)
    assert sorted(split.values()) == ["train", "val"]
    assert assign_splits({"a": 3}, 100, seed=0) == {"a": "train"}
