"""Label noise: exact realised fraction of flipped pairs, uniformity, reproducibility."""

from __future__ import annotations

from collections import Counter
from itertools import permutations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labelkit.fusion import FusionConfig
from labelkit.noise import (
    InversionSampler,
    NoiseConfig,
    apply_noise,
    discordant_fraction,
    flips_for_ratio,
    num_pairs,
    perturb_labels,
    perturb_ranking,
    perturb_rankings,
    sample_rng,
)
from schemas.records import Label


def inversions(perm: np.ndarray) -> int:
    p = np.asarray(perm)
    return int(sum((p[i] > p[i + 1 :]).sum() for i in range(p.size)))


@pytest.mark.parametrize("n", [2, 5, 24, 60])
@pytest.mark.parametrize("ratio", [0.0, 0.1, 0.2, 0.5, 0.7, 1.0])
def test_realised_fraction_matches_ratio(n, ratio):
    ranking = list(range(1000, 1000 + n))
    noisy = perturb_ranking(ranking, ratio, np.random.default_rng(n))
    assert sorted(noisy) == ranking
    realised = discordant_fraction(ranking, noisy)
    assert realised == pytest.approx(flips_for_ratio(n, ratio) / num_pairs(n))
    assert abs(realised - ratio) <= 0.5 / num_pairs(n) + 1e-12


def test_extremes_keep_and_reverse():
    ranking = [4, 9, 1, 7]
    rng = np.random.default_rng(0)
    assert perturb_ranking(ranking, 0.0, rng) == ranking
    assert perturb_ranking(ranking, 1.0, rng) == ranking[::-1]
    assert perturb_ranking([3], 0.5, rng) == [3]
    assert perturb_ranking([], 0.5, rng) == []


def test_seed_reproducible_and_seed_dependent():
    ranking = list(range(30))
    a = perturb_ranking(ranking, 0.3, np.random.default_rng(11))
    b = perturb_ranking(ranking, 0.3, np.random.default_rng(11))
    c = perturb_ranking(ranking, 0.3, np.random.default_rng(12))
    assert a == b
    assert a != c


def test_uniform_over_permutations_with_that_many_inversions():
    sampler = InversionSampler(4)
    rng = np.random.default_rng(5)
    draws = Counter(tuple(sampler.sample(3, rng).tolist()) for _ in range(3000))
    expected = {p for p in permutations(range(4)) if inversions(np.array(p)) == 3}
    assert set(draws) == expected and len(expected) == 6
    freq = np.array(list(draws.values())) / 3000
    assert np.all(np.abs(freq - 1 / 6) < 0.03), draws


@settings(max_examples=60, deadline=None, derandomize=True)
@given(n=st.integers(0, 40), ratio=st.floats(0.0, 1.0), seed=st.integers(0, 2**32 - 1))
def test_sampler_hits_the_requested_inversions(n, ratio, seed):
    sampler = InversionSampler(n)
    d = flips_for_ratio(n, ratio)
    perm = sampler.sample(d, np.random.default_rng(seed))
    assert sorted(perm.tolist()) == list(range(n))
    assert inversions(perm) == d


def test_batch_matches_sequential_calls_and_mixed_lengths():
    rankings = [list(range(10)), [5, 6], [1], list(range(20, 35))]
    batch = perturb_rankings(rankings, 0.4, np.random.default_rng(3))
    rng = np.random.default_rng(3)
    assert batch == [perturb_ranking(r, 0.4, rng) for r in rankings]
    for r, noisy in zip(rankings[:2] + rankings[3:], batch[:2] + batch[3:], strict=True):
        assert discordant_fraction(r, noisy) == pytest.approx(
            flips_for_ratio(len(r), 0.4) / num_pairs(len(r))
        )


def test_sample_rng_depends_on_seed_and_sample_id():
    x = sample_rng(1, "sim-hard-s0000001-t00").random(3)
    np.testing.assert_array_equal(x, sample_rng(1, "sim-hard-s0000001-t00").random(3))
    assert not np.array_equal(x, sample_rng(1, "sim-hard-s0000001-t01").random(3))
    assert not np.array_equal(x, sample_rng(2, "sim-hard-s0000001-t00").random(3))


def _labels(rankings: list[list[int]]) -> list[Label]:
    return [
        Label(labeler="offline", model="sim", prompt_version="v1", ranking=r, valid=True)
        for r in rankings
    ]


def test_perturb_labels_keeps_other_fields():
    labels = _labels([list(range(12)), list(range(12))[::-1]])
    noisy = perturb_labels(labels, 0.25, np.random.default_rng(0))
    for before, after in zip(labels, noisy, strict=True):
        assert after.labeler == before.labeler and after.prompt_version == before.prompt_version
        assert discordant_fraction(before.ranking, after.ranking) == pytest.approx(
            flips_for_ratio(12, 0.25) / num_pairs(12)
        )
    assert labels[0].ranking == list(range(12))  # inputs untouched


def test_apply_noise_to_labels_refuses_consensus():
    ids = list(range(1, 16))
    labels = _labels([ids, ids, ids])
    noise = NoiseConfig(ratio=0.2, seed=4, target="labels", mode="flip")
    out = apply_noise(labels, ids, ids, noise, FusionConfig(), sample_rng(4, "s"))
    assert all(discordant_fraction(ids, lab.ranking) == pytest.approx(0.2) for lab in out.labels)
    assert sorted(out.fusion.order) == ids
    assert out.consensus_discordance == pytest.approx(discordant_fraction(ids, out.fusion.order))
    assert out.consensus_discordance < 0.2  # fusing three noisy labels removes some noise


def test_apply_noise_to_order_flips_exactly_that_fraction():
    ids = list(range(1, 16))
    labels = _labels([ids, ids])
    noise = NoiseConfig(ratio=0.5, seed=0, target="order", mode="flip")
    out = apply_noise(labels, ids, ids, noise, FusionConfig(), np.random.default_rng(0))
    assert out.labels == labels
    expected = flips_for_ratio(15, 0.5) / num_pairs(15)
    assert out.consensus_discordance == pytest.approx(expected)
    assert out.fusion.agreement == pytest.approx(1.0 - 2.0 * expected)


def test_randomize_mode_redraws_the_chosen_pairs():
    n, ratio = 40, 0.7
    ranking = list(range(n))
    rng = np.random.default_rng(3)
    fractions = [
        discordant_fraction(ranking, perturb_ranking(ranking, ratio, rng, mode="randomize"))
        for _ in range(200)
    ]
    chosen = flips_for_ratio(n, ratio) / num_pairs(n)
    assert np.mean(fractions) == pytest.approx(chosen / 2, abs=0.01)  # tau ~ 1 - r = 0.3
    assert np.std(fractions) > 0  # D is drawn, not fixed
    full = [discordant_fraction(ranking, perturb_ranking(ranking, 1.0, rng, mode="randomize"))
            for _ in range(50)]  # fmt: skip
    assert np.mean(full) == pytest.approx(0.5, abs=0.02)  # r = 1 is a shuffle


def test_randomize_at_07_is_near_random_and_flip_is_anti_correlated():
    assert NoiseConfig().mode == "flip"  # `labelkit noise --ratio r` flips exactly r
    ids = list(range(1, 21))
    cfg = NoiseConfig(ratio=0.7, target="order", mode="randomize")
    out = apply_noise(_labels([ids]), ids, ids, cfg,
                      FusionConfig(), np.random.default_rng(0))  # fmt: skip
    flipped = apply_noise(_labels([ids]), ids, ids, NoiseConfig(ratio=0.7, target="order", mode="flip"),
                          FusionConfig(), np.random.default_rng(0))  # fmt: skip
    assert out.consensus_discordance < 0.5 < flipped.consensus_discordance


@pytest.mark.parametrize(
    ("field", "value"), [("ratio", 1.5), ("seed", -1), ("target", "x"), ("mode", "swap")]
)
def test_noise_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        NoiseConfig(**{field: value})
