"""Plackett–Luce fusion of several rankings of one scene into a consensus pick order.

Each labeller returns a ranking of object ids, first pick first. The K rankings of a
scene are read as observations of a Plackett–Luce (PL) model: object ``i`` has a
log-strength ``theta_i`` and a ranking is built by repeatedly choosing the next object
from the remaining choice set with probability ``exp(theta_i) / sum_j exp(theta_j)``.
The consensus order sorts the fitted strengths, strongest (first pick) first.

Estimators (``FusionConfig.estimator``), both vectorised numpy over the "choice
events" of all rankings (one event per ranking position: a winner and its choice set):

- ``"map"`` (default): the maximum a-posteriori strengths under the penalty
  ``alpha * sum(theta**2)`` (a Gaussian prior of variance ``1 / (2 alpha)``), found by
  Newton's method with backtracking. The objective is strictly concave, so the answer
  is unique and exists for any input, single rankings included. Same objective as
  ``choix.opt_rankings(n, data, alpha)`` (and ``choix.opt_top1`` for prefixes); it
  converges in a handful of iterations where choix's scipy optimiser loops in Python.
- ``"ilsr"``: iterative Luce spectral ranking, the fixed point of
  ``choix.ilsr_rankings(n, data, alpha)`` (``alpha`` added to every rate of the Markov
  chain), with the chain built by one matrix product per iteration and a warm start
  from mean rank.

Labeller weights (``FusionConfig.weights``, TOML ``[aggregate.fusion] weights =
{ physics = 5.0 }``): labeller name -> weight (> 0, finite; names not listed weigh 1).
The fit maximises a *weighted likelihood*: every choice event of a ranking adds its
log-likelihood times its labeller's weight, in both estimators (``map``: the objective,
gradient and Hessian terms; ``ilsr``: the event's Markov-chain rates). This is not a
repeat count (no rounding, any real weight works), but an integer weight w gives the
same fit as the labeller's ranking listed w times. Unit weights give bit-identical
results to a fit without weights. ``agreement`` and the low-agreement verdict stay
unweighted: every used ranking counts once there.

Partial rankings (``FusionConfig.partial``):

- ``"prefix"`` (default): a ranking that lists k < N ids is a top-k prefix; each listed
  object was chosen over every object not yet listed, the unlisted ones included. An
  object that no ranking mentions therefore still enters the fit (as a loser of every
  event) and is placed after the mentioned objects by its fitted strength.
- ``"subset"``: a ranking only orders the ids it lists (choix's reading of short
  rankings). Objects that no usable ranking mentions carry no information; they are
  placed after all mentioned objects with score ``min(mentioned) - UNMENTIONED_GAP``.

Ties in strength (within ``TIE_DECIMALS``) are broken by ``FusionConfig.tie_break``:
``"id"`` (smaller id first) or ``"input"`` (the order of ``ids`` as given, so a caller
can pass the ids sorted by a prior, e.g. the SPH heuristic order). Scores are centred
(mean 0 over all ``ids``).

Rankings are cleaned before fitting: ids not in ``ids`` and repeated ids (after their
first occurrence) are dropped and the ranking is counted in ``num_repaired``; a ranking
left without a choice event (empty, or one id in subset mode) is not used.

Label quality: ``agreement`` is the mean Kendall tau (``kendall_tau``) of each used
ranking to the consensus, ``pairwise_agreement`` the mean tau over pairs of rankings.
A scene of two or more objects whose agreement is below ``min_agreement`` (or undefined,
or without a usable ranking) is ``flagged``; with ``low_agreement = "exclude"`` it is also ``excluded``,
and the export stage leaves it out and counts it. Nothing is dropped silently.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from labelkit.config import HASH_IF_SET
from labelkit.plackett_luce import (  # noqa: F401  (re-exported: one import for callers)
    ChoiceEvents,
    build_events,
    clean_rankings,
    fit_ilsr,
    fit_map,
    fit_strengths,
    mean_rank_start,
)
from priors.ranking import agreement_to, kendall_tau, pairwise_agreement  # noqa: F401
from schemas.records import Label

ESTIMATORS = ("map", "ilsr")
PARTIAL_MODES = ("prefix", "subset")
TIE_BREAKS = ("id", "input")
LOW_AGREEMENT_ACTIONS = ("flag", "exclude")

UNMENTIONED_GAP = 1.0
"""Subset mode: score gap (log-strength units) below the weakest mentioned object."""

TIE_DECIMALS = 9
"""Scores equal after rounding to this many decimals count as tied."""


@dataclass
class FusionConfig:
    """How the K rankings of a scene are fused (see the module docstring).

    alpha: regularisation strength, > 0 (``map``: penalty ``alpha * sum(theta**2)``;
        ``ilsr``: rate added to every pair of the Markov chain, as in choix). The
        default 0.01 is a weak prior: it keeps the fit finite for single or
        separable rankings and barely moves it otherwise (strength recovery on PL
        data is the same from 0.001 to 1).
    use_invalid_labels: ``fuse_labels`` also fits labels marked invalid (their
        cleaned, possibly partial rankings) instead of leaving them out.
    min_agreement: scenes with mean Kendall tau to the consensus below this are
        flagged, in [-1, 1].
    max_iter, tol: iteration cap and convergence tolerance (``map``: largest Newton
        step in log-strength; ``ilsr``: mean absolute change of the centred
        log-strengths, choix's test). Not converging raises ``RuntimeError``.
    weights: labeller name (``Label.labeler``) -> weight of its rankings in the
        weighted likelihood (module docstring); > 0 and finite, unlisted names 1.0.
    """

    estimator: str = "map"
    alpha: float = 0.01
    partial: str = "prefix"
    tie_break: str = "id"
    min_agreement: float = 0.0
    low_agreement: str = "flag"
    use_invalid_labels: bool = False
    max_iter: int = 100
    tol: float = 1e-8
    weights: dict[str, float] = field(default_factory=dict, metadata=HASH_IF_SET)

    def __post_init__(self) -> None:
        _check_choice("estimator", self.estimator, ESTIMATORS)
        _check_choice("partial", self.partial, PARTIAL_MODES)
        _check_choice("tie_break", self.tie_break, TIE_BREAKS)
        _check_choice("low_agreement", self.low_agreement, LOW_AGREEMENT_ACTIONS)
        if not (math.isfinite(self.alpha) and self.alpha > 0.0):
            raise ValueError(f"alpha must be a finite number > 0, got {self.alpha!r}")
        if not -1.0 <= self.min_agreement <= 1.0:
            raise ValueError(f"min_agreement must lie in [-1, 1], got {self.min_agreement!r}")
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter!r}")
        if not (math.isfinite(self.tol) and self.tol > 0.0):
            raise ValueError(f"tol must be a finite number > 0, got {self.tol!r}")
        for name, weight in self.weights.items():
            if not (isinstance(weight, (int, float)) and math.isfinite(weight) and weight > 0):
                raise ValueError(
                    f"weights.{name} must be a finite number > 0 (a labeller's weight), "
                    f"got {weight!r}"
                )


def _check_choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")


@dataclass
class FusionResult:
    """The consensus of one scene.

    order: object ids, first pick first (every id of ``ids`` exactly once).
    scores: (N,) float64 PL log-strengths aligned with ``ids``, centred (mean 0);
        higher = earlier pick.
    agreement: mean Kendall tau of the used rankings to ``order`` (nan if undefined).
    pairwise_agreement: mean Kendall tau over pairs of used rankings (nan if < 2).
    num_input: rankings given; num_rankings: rankings used in the fit;
    num_repaired: used rankings that had unknown or repeated ids removed.
    invalid_fraction: fraction of the given rankings or labels that were not used.
    flagged / excluded / flag_reason: the low-agreement verdict (module docstring).
    iterations: estimator iterations run.
    """

    order: list[int]
    scores: np.ndarray
    agreement: float
    pairwise_agreement: float
    num_input: int
    num_rankings: int
    num_repaired: int = 0
    invalid_fraction: float = 0.0
    flagged: bool = False
    excluded: bool = False
    flag_reason: str = ""
    iterations: int = 0
    rankings: list[list[int]] = field(default_factory=list)


# --------------------------------------------------------------------------- fusion


def _is_usable(ranking: Sequence[int], num_ids: int, partial: str) -> bool:
    """A ranking is usable when it yields at least one choice event."""
    if partial == "prefix":
        return len(ranking) >= 1 and num_ids >= 2
    return len(ranking) >= 2


def _scene_scores(
    used: list[list[int]], ids: list[int], cfg: FusionConfig, weights: list[float] | None
) -> tuple[np.ndarray, int]:
    """Scores (N,) aligned with ``ids`` and iterations, with unmentioned items handled."""
    index_of = {x: i for i, x in enumerate(ids)}
    if cfg.partial == "prefix":
        index_rankings = [[index_of[x] for x in r] for r in used]
        return fit_strengths(index_rankings, len(ids), cfg, weights)
    mentioned = sorted({index_of[x] for r in used for x in r})
    sub_index = {item: k for k, item in enumerate(mentioned)}
    sub_scores, iterations = fit_strengths(
        [[sub_index[index_of[x]] for x in r] for r in used], len(mentioned), cfg, weights
    )
    scores = np.zeros(len(ids))
    if mentioned:
        scores[:] = sub_scores.min() - UNMENTIONED_GAP
        scores[mentioned] = sub_scores
    return scores - scores.mean(), iterations


def consensus_order(
    scores: np.ndarray, ids: Sequence[int], tie_key: np.ndarray | None = None
) -> list[int]:
    """Ids sorted by descending score; ties (``TIE_DECIMALS``) by ``tie_key`` then id.

    scores: (N,) float64 aligned with ids. tie_key: (N,) float64, smaller first, or None.
    """
    ids_arr = np.asarray(ids, dtype=np.int64)
    rounded = np.round(np.asarray(scores, dtype=np.float64), TIE_DECIMALS)
    keys = [ids_arr] + ([tie_key] if tie_key is not None else []) + [-rounded]
    return [int(ids_arr[i]) for i in np.lexsort(keys)]


def _verdict(agreement: float, num_used: int, num_ids: int, cfg: FusionConfig) -> tuple[bool, str]:
    if num_ids < 2:
        return False, ""  # one object or none: nothing to order, nothing to disagree on
    if num_used == 0:
        return True, "no usable ranking"
    if math.isnan(agreement):
        return True, "agreement undefined (no ranking orders two objects)"
    if agreement < cfg.min_agreement:
        return True, f"agreement {agreement:.3f} < min_agreement {cfg.min_agreement:.3f}"
    return False, ""


def fuse(
    rankings: Sequence[Sequence[int]],
    ids: Sequence[int],
    cfg: FusionConfig,
    weights: Sequence[float] | None = None,
) -> FusionResult:
    """Fuse K rankings of a scene's objects into a consensus order and PL scores.

    rankings: K lists of object ids, first pick first (full, partial, or K = 1).
    ids: the scene's N object ids (distinct); ``scores`` are aligned with it.
    weights: (K,) weight of each ranking in the weighted likelihood (> 0, finite), or
        None for all 1 (``fuse_labels`` passes its labellers' ``cfg.weights``).
    """
    id_list = [int(x) for x in ids]
    if len(set(id_list)) != len(id_list):
        raise ValueError("ids must be distinct")
    if weights is not None and len(weights) != len(rankings):
        raise ValueError(f"weights: expected one per ranking ({len(rankings)}), got {len(weights)}")
    cleaned = clean_rankings(rankings, id_list)
    usable = [_is_usable(r, len(id_list), cfg.partial) for r in cleaned]
    used = [r for r, ok in zip(cleaned, usable, strict=True) if ok]
    used_weights = (
        None if weights is None else [float(w) for w, ok in zip(weights, usable, strict=True) if ok]
    )
    num_repaired = sum(
        1 for r, raw, ok in zip(cleaned, rankings, usable, strict=True) if ok and len(r) != len(raw)
    )
    scores, iterations = _scene_scores(used, id_list, cfg, used_weights)
    tie_key = np.arange(len(id_list), dtype=np.float64) if cfg.tie_break == "input" else None
    order = consensus_order(scores, id_list, tie_key)
    agreement = agreement_to(used, order)
    flagged, reason = _verdict(agreement, len(used), len(id_list), cfg)
    num_input = len(rankings)
    return FusionResult(
        order=order,
        scores=scores,
        agreement=agreement,
        pairwise_agreement=pairwise_agreement(used),
        num_input=num_input,
        num_rankings=len(used),
        num_repaired=num_repaired,
        invalid_fraction=(num_input - len(used)) / num_input if num_input else 0.0,
        flagged=flagged,
        excluded=flagged and cfg.low_agreement == "exclude",
        flag_reason=reason,
        iterations=iterations,
        rankings=used,
    )


def fuse_labels(labels: Sequence[Label], ids: Sequence[int], cfg: FusionConfig) -> FusionResult:
    """``fuse`` over a sample's labels: valid ones, plus invalid partial ones if
    ``cfg.use_invalid_labels``, each weighted by ``cfg.weights[label.labeler]`` (1.0
    when not listed). ``invalid_fraction`` counts labels marked invalid or not usable,
    over all labels."""
    chosen = [lab for lab in labels if lab.valid or cfg.use_invalid_labels]
    weights = _label_weights(chosen, cfg.weights)
    result = fuse([lab.ranking for lab in chosen], ids, cfg, weights)
    if labels:
        result.invalid_fraction = (len(labels) - result.num_rankings) / len(labels)
    return result


def _label_weights(labels: Sequence[Label], weights: Mapping[str, float]) -> list[float] | None:
    """Each label's weight from its labeller's name; None when every one is 1."""
    if not weights:
        return None
    out = [float(weights.get(lab.labeler, 1.0)) for lab in labels]
    return None if all(w == 1.0 for w in out) else out
