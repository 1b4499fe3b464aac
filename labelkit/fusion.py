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
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from schemas.records import Label

ESTIMATORS = ("map", "ilsr")
PARTIAL_MODES = ("prefix", "subset")
TIE_BREAKS = ("id", "input")
LOW_AGREEMENT_ACTIONS = ("flag", "exclude")

UNMENTIONED_GAP = 1.0
"""Subset mode: score gap (log-strength units) below the weakest mentioned object."""

TIE_DECIMALS = 9
"""Scores equal after rounding to this many decimals count as tied."""

_MAX_HALVINGS = 40
"""Newton backtracking: most step halvings before giving up on an ascent step."""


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


@dataclass(frozen=True)
class ChoiceEvents:
    """All choice events of a scene's rankings, over item indices 0..N-1.

    winners: (E,) int64 index of the object chosen at each event.
    members: (E, N) float64 0/1, the event's choice set (winner included).
    wins: (N,) float64 number of events each object won.
    """

    winners: np.ndarray
    members: np.ndarray
    wins: np.ndarray


# --------------------------------------------------------------------------- agreement


def kendall_tau(a: Sequence[int], b: Sequence[int]) -> float:
    """Kendall tau between two rankings of ids (first pick first), in [-1, 1].

    Partial rankings are compared over their common ids only: tau = (concordant -
    discordant) / (pairs of common ids). Returns nan when fewer than two ids are common.
    Each ranking must list an id at most once.
    """
    pos_b = {int(x): i for i, x in enumerate(b)}
    common = [int(x) for x in a if int(x) in pos_b]
    if len(common) < 2:
        return float("nan")
    pb = np.array([pos_b[x] for x in common], dtype=np.int64)  # (n,) positions in b, a's order
    n = pb.size
    upper = np.triu(np.ones((n, n), dtype=bool), k=1)
    concordant = (pb[None, :] > pb[:, None]) & upper  # (n, n): i before j in both
    num_pairs = n * (n - 1) // 2
    num_concordant = int(concordant.sum())
    return (2 * num_concordant - num_pairs) / num_pairs


def _nanmean(values: list[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else float("nan")


def agreement_to(rankings: Sequence[Sequence[int]], order: Sequence[int]) -> float:
    """Mean Kendall tau of each ranking to ``order`` (undefined taus skipped; nan if none)."""
    return _nanmean([kendall_tau(r, order) for r in rankings])


def pairwise_agreement(rankings: Sequence[Sequence[int]]) -> float:
    """Mean Kendall tau over all pairs of rankings (pairs with undefined tau skipped)."""
    taus = [
        kendall_tau(rankings[i], rankings[j])
        for i in range(len(rankings))
        for j in range(i + 1, len(rankings))
    ]
    return _nanmean(taus)


# --------------------------------------------------------------------------- events


def clean_rankings(rankings: Sequence[Sequence[int]], ids: Sequence[int]) -> list[list[int]]:
    """Each ranking without ids not in ``ids`` and without repeats (first one kept)."""
    known = {int(x) for x in ids}
    cleaned: list[list[int]] = []
    for ranking in rankings:
        seen: set[int] = set()
        kept = []
        for x in ranking:
            x = int(x)
            if x in known and x not in seen:
                kept.append(x)
                seen.add(x)
        cleaned.append(kept)
    return cleaned


def build_events(index_rankings: Sequence[Sequence[int]], n: int, partial: str) -> ChoiceEvents:
    """Choice events of rankings given as item indices in [0, n).

    prefix: ranking r yields events i < len(r) whose choice set is every item not in
    r[:i] (events with a one-item set carry no information and are skipped).
    subset: ranking r yields events i < len(r) - 1 with choice set r[i:].
    """
    winners: list[np.ndarray] = []
    members: list[np.ndarray] = []
    for ranking in index_rankings:
        r = np.asarray(ranking, dtype=np.int64)
        m = r.size
        steps = np.arange(m)  # (m,) event positions
        if partial == "prefix":
            pos = np.full(n, m, dtype=np.int64)  # unlisted items sit after the prefix
            pos[r] = steps
            keep = steps < n - 1
            sets = pos[None, :] >= steps[keep, None]  # (m', n)
        else:
            pos = np.full(n, -1, dtype=np.int64)  # -1: not in this ranking's subset
            pos[r] = steps
            keep = steps < m - 1
            sets = pos[None, :] >= steps[keep, None]
        winners.append(r[keep])
        members.append(sets)
    if winners:
        w = np.concatenate(winners)
        mem = np.concatenate(members).astype(np.float64)
    else:
        w = np.zeros(0, dtype=np.int64)
        mem = np.zeros((0, n), dtype=np.float64)
    wins = np.bincount(w, minlength=n).astype(np.float64)
    return ChoiceEvents(winners=w, members=mem, wins=wins)


def mean_rank_start(events: ChoiceEvents) -> np.ndarray:
    """Warm start: (N,) float64 centred log-strengths from wins minus expected wins.

    Each event credits its winner 1 and every member 1/|set| (what a uniform model
    expects); the sum is a Borda-like mean-rank score, scaled to unit spread.
    """
    n = events.members.shape[1]
    if events.winners.size == 0:
        return np.zeros(n)
    sizes = events.members.sum(axis=1)  # (E,)
    expected = (events.members / sizes[:, None]).sum(axis=0)  # (N,)
    score = events.wins - expected
    spread = float(np.std(score))
    return (score - score.mean()) / spread if spread > 0 else np.zeros(n)


# --------------------------------------------------------------------------- estimators


def _log_posterior(
    theta: np.ndarray, events: ChoiceEvents, alpha: float
) -> tuple[float, np.ndarray]:
    """Penalised PL log-likelihood and the (E, N) choice probabilities at ``theta``."""
    shifted = theta - theta.max()
    z = events.members * np.exp(shifted)[None, :]  # (E, N)
    totals = z.sum(axis=1)  # (E,)
    loglik = float(shifted[events.winners].sum() - np.log(totals).sum())
    return loglik - alpha * float(theta @ theta), z / totals[:, None]


def fit_map(
    events: ChoiceEvents, alpha: float, max_iter: int, tol: float
) -> tuple[np.ndarray, int]:
    """MAP log-strengths (N,) under penalty ``alpha * |theta|^2``; Newton + backtracking.

    Same objective as ``choix.opt_rankings`` / ``choix.opt_top1`` with that ``alpha``.
    Returns (theta centred, iterations).
    """
    n = events.members.shape[1]
    theta = mean_rank_start(events)
    value, probs = _log_posterior(theta, events, alpha)
    eye = np.eye(n)
    for iteration in range(1, max_iter + 1):
        expected = probs.sum(axis=0)  # (N,) expected wins
        grad = events.wins - expected - 2.0 * alpha * theta
        neg_hess = np.diag(expected) - probs.T @ probs + 2.0 * alpha * eye  # (N, N) SPD
        step = np.linalg.solve(neg_hess, grad)
        scale = 1.0
        for _ in range(_MAX_HALVINGS):
            new_theta = theta + scale * step
            new_value, new_probs = _log_posterior(new_theta, events, alpha)
            if new_value >= value - 1e-12 * abs(value):
                break
            scale *= 0.5
        theta, value, probs = new_theta, new_value, new_probs
        if float(np.max(np.abs(scale * step))) < tol:
            return theta - theta.mean(), iteration
    raise RuntimeError(f"MAP Plackett-Luce fit did not converge in {max_iter} iterations")


def _stationary(generator: np.ndarray) -> np.ndarray:
    """Stationary distribution (N,) of a CTMC generator, scaled to sum N."""
    n = generator.shape[0]
    system = generator.T.copy()
    system[-1, :] = 1.0  # replace one balance equation by the normalisation
    rhs = np.zeros(n)
    rhs[-1] = float(n)
    return np.linalg.solve(system, rhs)


def fit_ilsr(
    events: ChoiceEvents, alpha: float, max_iter: int, tol: float
) -> tuple[np.ndarray, int]:
    """I-LSR log-strengths (N,): the fixed point of ``choix.ilsr_rankings(alpha)``.

    Chain rate loser -> winner of each event is 1 / (sum of the set's weights), plus
    ``alpha`` on every pair. Converged when the mean absolute change of the centred
    log-strengths is <= ``tol`` (choix's test). Returns (theta centred, iterations).
    """
    n = events.members.shape[1]
    onehot = np.zeros((events.winners.size, n))  # (E, N)
    onehot[np.arange(events.winners.size), events.winners] = 1.0
    theta = mean_rank_start(events)
    for iteration in range(1, max_iter + 1):
        weights = np.exp(theta - theta.max())
        weights *= n / weights.sum()
        inv_totals = 1.0 / (events.members @ weights)  # (E,)
        chain = (events.members * inv_totals[:, None]).T @ onehot + alpha  # (N, N) [l, w]
        np.fill_diagonal(chain, 0.0)
        np.fill_diagonal(chain, -chain.sum(axis=1))
        new_theta = np.log(_stationary(chain))
        new_theta -= new_theta.mean()
        if float(np.abs(new_theta - theta).sum()) <= tol * n:
            return new_theta, iteration
        theta = new_theta
    raise RuntimeError(f"I-LSR Plackett-Luce fit did not converge in {max_iter} iterations")


_FITTERS = {"map": fit_map, "ilsr": fit_ilsr}


def fit_strengths(
    index_rankings: Sequence[Sequence[int]], n: int, cfg: FusionConfig
) -> tuple[np.ndarray, int]:
    """PL log-strengths (n,) float64, centred, from rankings of indices in [0, n)."""
    events = build_events(index_rankings, n, cfg.partial)
    if events.winners.size == 0:
        return np.zeros(n), 0
    return _FITTERS[cfg.estimator](events, cfg.alpha, cfg.max_iter, cfg.tol)


# --------------------------------------------------------------------------- fusion


def _is_usable(ranking: Sequence[int], num_ids: int, partial: str) -> bool:
    """A ranking is usable when it yields at least one choice event."""
    if partial == "prefix":
        return len(ranking) >= 1 and num_ids >= 2
    return len(ranking) >= 2


def _scene_scores(
    used: list[list[int]], ids: list[int], cfg: FusionConfig
) -> tuple[np.ndarray, int]:
    """Scores (N,) aligned with ``ids`` and iterations, with unmentioned items handled."""
    index_of = {x: i for i, x in enumerate(ids)}
    if cfg.partial == "prefix":
        scores, iterations = fit_strengths([[index_of[x] for x in r] for r in used], len(ids), cfg)
        return scores, iterations
    mentioned = sorted({index_of[x] for r in used for x in r})
    sub_index = {item: k for k, item in enumerate(mentioned)}
    sub_scores, iterations = fit_strengths(
        [[sub_index[index_of[x]] for x in r] for r in used], len(mentioned), cfg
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


def fuse(rankings: Sequence[Sequence[int]], ids: Sequence[int], cfg: FusionConfig) -> FusionResult:
    """Fuse K rankings of a scene's objects into a consensus order and PL scores.

    rankings: K lists of object ids, first pick first (full, partial, or K = 1).
    ids: the scene's N object ids (distinct); ``scores`` are aligned with it.
    """
    id_list = [int(x) for x in ids]
    if len(set(id_list)) != len(id_list):
        raise ValueError("ids must be distinct")
    cleaned = clean_rankings(rankings, id_list)
    usable = [_is_usable(r, len(id_list), cfg.partial) for r in cleaned]
    used = [r for r, ok in zip(cleaned, usable, strict=True) if ok]
    num_repaired = sum(
        1 for r, raw, ok in zip(cleaned, rankings, usable, strict=True) if ok and len(r) != len(raw)
    )
    scores, iterations = _scene_scores(used, id_list, cfg)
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
    ``cfg.use_invalid_labels``. ``invalid_fraction`` counts labels marked invalid or
    not usable, over all labels."""
    chosen = [lab.ranking for lab in labels if lab.valid or cfg.use_invalid_labels]
    result = fuse(chosen, ids, cfg)
    if labels:
        result.invalid_fraction = (len(labels) - result.num_rankings) / len(labels)
    return result
