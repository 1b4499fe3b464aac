"""Plackett-Luce fusion: estimators against choix, recovery, partial/single/conflicting."""

from __future__ import annotations

import math

import choix
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import spearmanr

from labelkit.fusion import (
    FusionConfig,
    build_events,
    fit_strengths,
    fuse,
    fuse_labels,
    kendall_tau,
    pairwise_agreement,
)
from schemas.records import Label


def pl_rankings(theta: np.ndarray, k: int, rng: np.random.Generator) -> list[list[int]]:
    """K rankings of indices drawn from PL(theta): sort by theta + Gumbel noise."""
    return [list(np.argsort(-(theta + rng.gumbel(size=theta.size)))) for _ in range(k)]


def top1_events(rankings: list[list[int]], n: int) -> list[tuple[int, list[int]]]:
    """Prefix reading as choix top-1 data: each listed id beats every id not yet listed."""
    data = []
    for r in rankings:
        for i, winner in enumerate(r):
            losers = [x for x in range(n) if x not in r[: i + 1]]
            if losers:
                data.append((winner, losers))
    return data


def centred(x: np.ndarray) -> np.ndarray:
    return np.asarray(x) - np.mean(x)


# ----------------------------------------------------------------- equality with choix

N_SMALL = 12
ALPHA = 0.05


@pytest.fixture
def small_rankings() -> list[list[int]]:
    rng = np.random.default_rng(7)
    return pl_rankings(rng.normal(0.0, 1.0, N_SMALL), 4, rng)


def test_map_equals_choix_opt_rankings_full(small_rankings):
    ours, _ = fit_strengths(small_rankings, N_SMALL, FusionConfig(estimator="map", alpha=ALPHA))
    ref = choix.opt_rankings(N_SMALL, small_rankings, alpha=ALPHA, tol=1e-10)
    np.testing.assert_allclose(ours, centred(ref), atol=1e-6)


def test_ilsr_equals_choix_ilsr_rankings_full(small_rankings):
    ours, _ = fit_strengths(small_rankings, N_SMALL, FusionConfig(estimator="ilsr", alpha=ALPHA))
    ref = choix.ilsr_rankings(N_SMALL, small_rankings, alpha=ALPHA)
    np.testing.assert_allclose(ours, centred(ref), atol=1e-6)


@pytest.mark.parametrize("estimator", ["map", "ilsr"])
def test_subset_partial_equals_choix(small_rankings, estimator):
    partial = [r[:5] for r in small_rankings] + [small_rankings[0][3:9]]
    cfg = FusionConfig(estimator=estimator, alpha=ALPHA, partial="subset")
    ours, _ = fit_strengths(partial, N_SMALL, cfg)
    if estimator == "map":
        ref = choix.opt_rankings(N_SMALL, partial, alpha=ALPHA, tol=1e-10)
    else:
        ref = choix.ilsr_rankings(N_SMALL, partial, alpha=ALPHA)
    np.testing.assert_allclose(ours, centred(ref), atol=1e-6)


@pytest.mark.parametrize("estimator", ["map", "ilsr"])
def test_prefix_partial_equals_choix_top1(small_rankings, estimator):
    prefixes = [r[:4] for r in small_rankings]
    ours, _ = fit_strengths(prefixes, N_SMALL, FusionConfig(estimator=estimator, alpha=ALPHA))
    data = top1_events(prefixes, N_SMALL)
    if estimator == "map":
        ref = choix.opt_top1(N_SMALL, data, alpha=ALPHA, tol=1e-10)
    else:
        ref = choix.ilsr_top1(N_SMALL, data, alpha=ALPHA)
    np.testing.assert_allclose(ours, centred(ref), atol=1e-6)


def test_events_of_a_prefix():
    events = build_events([[2, 0]], 4, "prefix")
    np.testing.assert_array_equal(events.winners, [2, 0])
    np.testing.assert_array_equal(events.members, [[1, 1, 1, 1], [1, 1, 0, 1]])
    np.testing.assert_array_equal(events.wins, [1, 0, 1, 0])


# ----------------------------------------------------------------- recovery

RECOVERY_BOUNDS = {1: 0.5, 3: 0.8, 5: 0.85, 10: 0.9}
"""Lower bounds on the mean Spearman correlation of fitted vs true strengths
(30 objects, theta ~ N(0, 1), 8 scenes; measured means 0.59 / 0.86 / 0.90 / 0.94)."""


def test_recovers_known_pl_strengths_better_with_more_rankings():
    n = 30
    means = {}
    for k in RECOVERY_BOUNDS:
        corr = []
        for rep in range(8):
            rng = np.random.default_rng(100 + rep)
            theta = rng.normal(0.0, 1.0, n)
            result = fuse(pl_rankings(theta, k, rng), list(range(n)), FusionConfig())
            corr.append(spearmanr(result.scores, theta).statistic)
        means[k] = float(np.mean(corr))
    for k, bound in RECOVERY_BOUNDS.items():
        assert means[k] > bound, (k, means)
    ks = sorted(means)
    assert all(means[a] < means[b] for a, b in zip(ks[:-1], ks[1:], strict=True)), means


def test_recovers_exact_order_when_labels_are_nearly_noiseless():
    rng = np.random.default_rng(3)
    ids = [10 + 3 * i for i in range(20)]
    theta = -np.arange(20) * 3.0  # strongly separated: index 0 strongest
    rankings = [[ids[j] for j in r] for r in pl_rankings(theta, 5, rng)]
    assert fuse(rankings, ids, FusionConfig()).order == ids


# ----------------------------------------------------------------- partial, single, conflicting


@pytest.mark.parametrize("estimator", ["map", "ilsr"])
def test_single_full_ranking_is_its_own_consensus(estimator):
    ranking = [5, 3, 9, 1, 7, 2]
    result = fuse([ranking], sorted(ranking), FusionConfig(estimator=estimator))
    assert result.order == ranking
    assert result.agreement == 1.0
    assert math.isnan(result.pairwise_agreement)
    assert result.num_rankings == 1 and not result.flagged
    scores = dict(zip(sorted(ranking), result.scores, strict=True))
    assert all(scores[a] > scores[b] for a, b in zip(ranking[:-1], ranking[1:], strict=True))
    assert abs(result.scores.mean()) < 1e-12


def test_prefix_rankings_put_unmentioned_last_in_id_order():
    ids = [1, 2, 3, 4, 5, 6]
    result = fuse([[4, 2], [4, 2, 6]], ids, FusionConfig())
    assert result.order[:3] == [4, 2, 6]
    assert result.order[3:] == [1, 3, 5]  # never mentioned: tied, broken by id
    s = dict(zip(ids, result.scores, strict=True))
    assert s[1] == pytest.approx(s[3]) == pytest.approx(s[5])
    assert s[6] > s[1]


def test_subset_mode_places_unmentioned_below_with_gap():
    ids = [1, 2, 3, 4, 5]
    cfg = FusionConfig(partial="subset")
    result = fuse([[3, 1], [3, 1, 4]], ids, cfg)
    assert result.order == [3, 1, 4, 2, 5]
    s = dict(zip(ids, result.scores, strict=True))
    assert s[2] == pytest.approx(s[5]) == pytest.approx(min(s[1], s[3], s[4]) - 1.0)
    assert abs(result.scores.mean()) < 1e-12


def test_conflicting_rankings_tie_and_agree_zero():
    result = fuse([[1, 2, 3], [3, 2, 1]], [1, 2, 3], FusionConfig())
    # 1 and 3 each win once from three; 2 wins both of its two-way choices, so PL ranks
    # it first; 1 and 3 tie exactly and are broken by id
    assert result.order == [2, 1, 3]
    assert result.scores[0] == pytest.approx(result.scores[2], abs=1e-12)
    assert result.agreement == pytest.approx((1 / 3 - 1 / 3) / 2)
    assert result.pairwise_agreement == pytest.approx(-1.0)


def test_majority_wins_in_conflict():
    result = fuse([[1, 2, 3], [1, 2, 3], [3, 2, 1]], [1, 2, 3], FusionConfig())
    assert result.order == [1, 2, 3]
    assert result.agreement == pytest.approx((1 + 1 - 1) / 3)
    assert result.pairwise_agreement == pytest.approx((1 - 1 - 1) / 3)


@pytest.mark.parametrize(("tie_break", "expected"), [("id", [4, 1, 2, 3]), ("input", [4, 3, 1, 2])])
def test_tie_break(tie_break, expected):
    # after 4, the unmentioned 1, 2, 3 tie exactly
    assert fuse([[4]], [3, 1, 4, 2], FusionConfig(tie_break=tie_break)).order == expected


# ----------------------------------------------------------------- agreement


@pytest.mark.parametrize(
    ("a", "b", "tau"),
    [
        ([1, 2, 3], [1, 2, 3], 1.0),
        ([1, 2, 3], [3, 2, 1], -1.0),
        ([1, 2, 3], [1, 3, 2], 1 / 3),
        ([1, 2, 3, 4], [2, 1, 4, 3], 1 / 3),
        ([1, 2, 3], [3, 9, 1], -1.0),  # common ids {1, 3}
        ([1, 2, 3, 4], [4, 1, 2], -1 / 3),  # common {1, 2, 4}: (1,2) conc, (1,4) (2,4) disc
    ],
)
def test_kendall_tau_hand_examples(a, b, tau):
    assert kendall_tau(a, b) == pytest.approx(tau)
    assert kendall_tau(b, a) == pytest.approx(tau)


def test_kendall_tau_undefined_with_fewer_than_two_common_ids():
    assert math.isnan(kendall_tau([1, 2], [2, 5]))
    assert math.isnan(kendall_tau([], [1, 2]))
    assert math.isnan(pairwise_agreement([[1, 2]]))


def test_agreement_on_hand_example():
    rankings = [[1, 2, 3, 4], [1, 2, 4, 3], [2, 1, 3, 4]]
    result = fuse(rankings, [1, 2, 3, 4], FusionConfig())
    assert result.order == [1, 2, 3, 4]
    assert result.agreement == pytest.approx((1 + 2 / 3 + 2 / 3) / 3)
    assert result.pairwise_agreement == pytest.approx((2 / 3 + 2 / 3 + 1 / 3) / 3)


# ----------------------------------------------------------------- flags, cleaning, labels


def test_low_agreement_is_flagged_or_excluded():
    rankings = [[1, 2, 3], [3, 2, 1]]
    flagged = fuse(rankings, [1, 2, 3], FusionConfig(min_agreement=0.5))
    assert flagged.flagged and not flagged.excluded and "agreement" in flagged.flag_reason
    excluded = fuse(rankings, [1, 2, 3], FusionConfig(min_agreement=0.5, low_agreement="exclude"))
    assert excluded.flagged and excluded.excluded
    assert not fuse([[1, 2, 3]], [1, 2, 3], FusionConfig(min_agreement=0.5)).flagged


def test_no_usable_ranking_is_flagged_with_id_order():
    result = fuse([[], [99]], [4, 2, 7], FusionConfig())
    assert result.order == [2, 4, 7]
    assert result.num_input == 2 and result.num_rankings == 0
    assert result.invalid_fraction == 1.0
    assert result.flagged and result.flag_reason == "no usable ranking"
    np.testing.assert_array_equal(result.scores, 0.0)


def test_single_object_scene_is_not_flagged():
    result = fuse([[8], []], [8], FusionConfig(low_agreement="exclude"))
    assert result.order == [8] and not result.flagged and not result.excluded


def test_unknown_and_repeated_ids_are_dropped_and_counted():
    result = fuse([[3, 3, 99, 1, 2], [3, 1, 2]], [1, 2, 3], FusionConfig())
    assert result.rankings == [[3, 1, 2], [3, 1, 2]]
    assert result.num_repaired == 1 and result.order == [3, 1, 2]


def test_fuse_labels_skips_invalid_and_reports_fraction():
    def label(ranking: list[int], valid: bool) -> Label:
        return Label(
            labeler="offline", model="sim", prompt_version="v1", ranking=ranking, valid=valid
        )

    labels = [label([1, 2, 3], True), label([3, 2, 1], False), label([1, 3, 2], True)]
    result = fuse_labels(labels, [1, 2, 3], FusionConfig())
    assert result.num_rankings == 2 and result.invalid_fraction == pytest.approx(1 / 3)
    with_invalid = fuse_labels(labels, [1, 2, 3], FusionConfig(use_invalid_labels=True))
    assert with_invalid.num_rankings == 3 and with_invalid.invalid_fraction == 0.0


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("estimator", "em"),
        ("alpha", 0.0),
        ("partial", "top"),
        ("tie_break", "random"),
        ("min_agreement", 1.5),
        ("low_agreement", "drop"),
        ("max_iter", 0),
        ("tol", -1.0),
    ],
)
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        FusionConfig(**{field: value})


def test_duplicate_ids_rejected():
    with pytest.raises(ValueError, match="distinct"):
        fuse([[1, 2]], [1, 1, 2], FusionConfig())


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    n=st.integers(1, 9),
    data=st.data(),
    partial=st.sampled_from(["prefix", "subset"]),
    estimator=st.sampled_from(["map", "ilsr"]),
)
def test_order_is_a_permutation_and_scores_centred(n, data, partial, estimator):
    ids = list(range(100, 100 + n))
    rankings = data.draw(st.lists(st.lists(st.sampled_from(ids + [7]), max_size=n + 2), max_size=4))
    result = fuse(rankings, ids, FusionConfig(estimator=estimator, partial=partial))
    assert sorted(result.order) == ids
    assert result.scores.shape == (n,)
    assert abs(float(result.scores.mean())) < 1e-9
    assert result.num_rankings <= len(rankings)
