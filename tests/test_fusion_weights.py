"""Per-labeller fusion weights: weighted likelihood in both estimators."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labelkit.config import ConfigError, load_config
from labelkit.fusion import FusionConfig, fit_strengths, fuse, fuse_labels
from labelkit.stages.aggregate import AggregateConfig
from schemas.records import Label

N = 8


def rankings_of(seed: int, k: int, n: int = N) -> list[list[int]]:
    rng = np.random.default_rng(seed)
    theta = rng.normal(0.0, 1.0, n)
    return [list(np.argsort(-(theta + rng.gumbel(size=n)))) for _ in range(k)]


def label(labeler: str, ranking: list[int], valid: bool = True) -> Label:
    return Label(labeler=labeler, model="m", prompt_version="p", ranking=ranking, valid=valid)


ESTIMATORS = [("map", 1e-12), ("ilsr", 1e-13)]


@pytest.mark.parametrize(("estimator", "tol"), ESTIMATORS)
@pytest.mark.parametrize("partial", ["prefix", "subset"])
def test_weight_two_equals_ranking_repeated(estimator, tol, partial):
    rankings = rankings_of(3, 3)
    rankings[2] = rankings[2][:5]  # a partial ranking among them
    cfg = FusionConfig(estimator=estimator, partial=partial, tol=tol, max_iter=500)
    weighted, _ = fit_strengths(rankings, N, cfg, weights=[1.0, 2.0, 1.0])
    repeated, _ = fit_strengths(rankings + [rankings[1]], N, cfg)
    np.testing.assert_allclose(weighted, repeated, rtol=0, atol=1e-9)


@pytest.mark.parametrize("estimator", ["map", "ilsr"])
def test_unit_weights_bit_identical(estimator):
    rankings = rankings_of(5, 4)
    cfg = FusionConfig(estimator=estimator)
    plain = fuse(rankings, list(range(N)), cfg)
    ones = fuse(rankings, list(range(N)), cfg, weights=[1.0] * 4)
    assert plain.order == ones.order
    assert np.array_equal(plain.scores, ones.scores)
    assert plain.iterations == ones.iterations


def test_unit_weights_in_config_bit_identical():
    labels = [label(name, r) for name, r in zip("abc", rankings_of(9, 3), strict=True)]
    plain = fuse_labels(labels, list(range(N)), FusionConfig())
    listed = fuse_labels(labels, list(range(N)), FusionConfig(weights={"a": 1.0, "b": 1}))
    assert np.array_equal(plain.scores, listed.scores)


@pytest.mark.parametrize("estimator", ["map", "ilsr"])
def test_scaling_every_weight_is_rescaling_alpha(estimator):
    """c * loglik - alpha |theta|^2 has the optimum of loglik - (alpha / c) |theta|^2
    (and the I-LSR chain c * rates + alpha that of rates + alpha / c): a real, not a
    repeat-count, weight."""
    rankings = rankings_of(11, 3)
    half, _ = fit_strengths(
        rankings, N, FusionConfig(estimator=estimator, alpha=0.01, tol=1e-12), [0.5] * 3
    )
    ref, _ = fit_strengths(rankings, N, FusionConfig(estimator=estimator, alpha=0.02, tol=1e-12))
    np.testing.assert_allclose(half, ref, rtol=0, atol=1e-9)


def test_fuse_labels_weights_by_labeller_name():
    ids = [1, 2, 3, 4]
    labels = [
        label("vlm", [1, 2, 3, 4]),
        label("vlm", [1, 2, 3, 4], valid=False),  # not used: invalid
        label("vlm2", [1, 2, 3, 4]),
        label("physics", [4, 3, 2, 1]),
    ]
    assert fuse_labels(labels, ids, FusionConfig()).order == [1, 2, 3, 4]
    heavy = fuse_labels(labels, ids, FusionConfig(weights={"physics": 5.0}))
    assert heavy.order == [4, 3, 2, 1]
    twice = fuse([[1, 2, 3, 4], [1, 2, 3, 4]] + [[4, 3, 2, 1]] * 5, ids, FusionConfig())
    np.testing.assert_allclose(heavy.scores, twice.scores, rtol=0, atol=1e-9)
    assert heavy.num_rankings == 3  # agreement and counts stay per ranking


@pytest.mark.parametrize("bad", [0.0, -1.0, math.inf, math.nan])
def test_bad_weight_rejected(bad):
    with pytest.raises(ValueError, match="weights.physics"):
        FusionConfig(weights={"physics": bad})


def test_weights_length_must_match_rankings():
    with pytest.raises(ValueError, match="one per ranking"):
        fuse([[0, 1], [1, 0]], [0, 1], FusionConfig(), weights=[1.0])


def test_weights_from_toml(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[aggregate.fusion]\nweights = { physics = 5, vlm = 0.5 }\n")
    cfg = load_config(AggregateConfig, path, section="aggregate")
    assert cfg.fusion.weights == {"physics": 5.0, "vlm": 0.5}
    path.write_text('[aggregate.fusion]\nweights = { physics = "high" }\n')
    with pytest.raises(ConfigError, match="weights.physics"):
        load_config(AggregateConfig, path, section="aggregate")
    path.write_text("[aggregate.fusion]\nweights = { physics = -2.0 }\n")
    with pytest.raises(ConfigError, match="weights.physics"):
        load_config(AggregateConfig, path, section="aggregate")
