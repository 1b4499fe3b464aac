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


def _three_difficulty_sizes(per: int = 40, states: int = 4) -> tuple[dict, dict]:
    sizes, difficulty = {}, {}
    for d in ("easy", "moderate", "hard"):
        for s in range(per):
            sid = scene_id_for("sim", d, s)
            sizes[sid], difficulty[sid] = states, d
    return sizes, difficulty


def test_val_split_is_stratified_by_difficulty():
    sizes, difficulty = _three_difficulty_sizes()
    for seed in range(5):
        split = assign_splits(sizes, 48, seed=seed, difficulty_of=difficulty)
        val = [s for s, v in split.items() if v == "val"]
        assert sum(sizes[s] for s in val) == 48  # exact, whole scenes
        per = {
            d: sum(sizes[s] for s in val if difficulty[s] == d)
            for d in ("easy", "moderate", "hard")
        }
        assert per == {"easy": 16, "moderate": 16, "hard": 16}, per


def test_stratified_paper_split_is_exact_and_balanced():
    cfgs = load_stage_configs(REPO / "configs" / "ordermind-sim.toml", [])
    g = cfgs.generate
    sizes, difficulty = {}, {}
    for d in g.samples:
        for s in range(g.num_scenes(d)):
            sid = scene_id_for("sim", d, s)
            sizes[sid], difficulty[sid] = g.states_of(d, s), d
    split = assign_splits(sizes, 1500, seed=0, difficulty_of=difficulty)
    val = [s for s, v in split.items() if v == "val"]
    assert sum(sizes[s] for s in val) == 1500
    per = sorted(sum(sizes[s] for s in val if difficulty[s] == d) for d in g.samples)
    assert per[-1] - per[0] <= 15  # one scene of 15 apart at most


def test_unequal_difficulties_get_proportional_quotas():
    sizes, difficulty = _three_difficulty_sizes(per=10)
    for s in range(10, 30):  # twice as many hard scenes
        sid = scene_id_for("sim", "hard", s)
        sizes[sid], difficulty[sid] = 4, "hard"
    split = assign_splits(sizes, 32, seed=3, difficulty_of=difficulty)
    val = [s for s, v in split.items() if v == "val"]
    per = {
        d: sum(sizes[s] for s in val if difficulty[s] == d) for d in ("easy", "moderate", "hard")
    }
    assert sum(per.values()) == 32
    exact = {"easy": 32 * 40 / 200, "moderate": 32 * 40 / 200, "hard": 32 * 120 / 200}
    assert all(abs(per[d] - exact[d]) < 4 for d in per), per  # within one scene of its share
