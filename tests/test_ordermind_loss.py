"""The pairwise order loss on hand values, focal loss, Hungarian matching, metrics."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from labelkit.ordermind.loss import focal_heatmap_loss, order_loss  # noqa: E402
from labelkit.ordermind.matching import hungarian_match  # noqa: E402
from labelkit.ordermind.metrics import (  # noqa: E402
    DetectionAccumulator,
    average_precision,
    kendall_tau,
    top1_agreement,
)


def softplus(x: float) -> float:
    return math.log1p(math.exp(x))


def test_order_loss_matches_the_formula_on_hand_values():
    s = torch.tensor([[2.0, 0.5, -1.0, 7.0]])
    ranks = torch.tensor([[0, 2, 1, -1]])  # object 3 unranked: ignored
    # pairs (j before k): (0,2) w=log2, (0,1) w=log3, (2,1) w=log2
    want = (
        math.log(2) * softplus(-1.0 - 2.0)
        + math.log(3) * softplus(0.5 - 2.0)
        + math.log(2) * softplus(0.5 - (-1.0))
    )
    assert order_loss(s, ranks, "sum").item() == pytest.approx(want, rel=1e-6)
    wsum = 2 * math.log(2) + math.log(3)
    assert order_loss(s, ranks, "mean").item() == pytest.approx(want / wsum, rel=1e-6)


def test_order_loss_vanishes_as_the_margin_grows_and_penalises_reversal():
    ranks = torch.tensor([[0, 1, 2, 3]])
    losses = [
        order_loss(torch.tensor([[3.0, 2.0, 1.0, 0.0]]) * m, ranks, "sum").item()
        for m in (1, 5, 20)
    ]
    assert losses[0] > losses[1] > losses[2] and losses[2] < 1e-6
    reversed_ = order_loss(torch.tensor([[0.0, 1.0, 2.0, 3.0]]), ranks, "sum").item()
    assert reversed_ > losses[0]


def test_order_loss_decreases_under_gradient_steps_and_sorts_the_scores():
    torch.manual_seed(0)
    s = torch.randn(1, 6, requires_grad=True)
    ranks = torch.tensor([[3, 0, 5, 1, 4, 2]])
    opt = torch.optim.SGD([s], lr=0.5)
    first = None
    for _ in range(100):
        loss = order_loss(s, ranks)
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.2 * first
    assert torch.argsort(s[0], descending=True).tolist() == torch.argsort(ranks[0]).tolist()


def test_order_loss_without_pairs_is_zero_with_gradient():
    s = torch.zeros(2, 3, requires_grad=True)
    loss = order_loss(s, torch.tensor([[0, -1, -1], [-1, -1, -1]]))
    loss.backward()
    assert loss.item() == 0.0 and s.grad is not None


def test_focal_loss_is_small_for_confident_correct_maps():
    target = torch.zeros(1, 1, 4, 4)
    target[0, 0, 1, 2] = 1.0
    good = torch.full_like(target, -8.0)
    good[0, 0, 1, 2] = 8.0
    assert focal_heatmap_loss(good, target).item() < 1e-3
    assert focal_heatmap_loss(-good, target).item() > 1.0


def test_hungarian_match_gates_far_pairs_and_prefers_the_same_class():
    pred = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.21, 0, 0]])
    gt = np.array([[0.2, 0, 0], [0.01, 0, 0]])
    pi, gi = hungarian_match(pred, np.array([0, 0, 1]), gt, np.array([1, 0]), max_distance=0.05)
    assert sorted(zip(pi.tolist(), gi.tolist(), strict=True)) == [(0, 1), (2, 0)]


def test_kendall_tau_and_top1():
    assert kendall_tau([1, 2, 3, 4], [1, 2, 3, 4]) == 1.0
    assert kendall_tau([4, 3, 2, 1], [1, 2, 3, 4]) == -1.0
    assert kendall_tau([2, 1, 3], [1, 2, 3]) == pytest.approx(1 / 3)
    assert kendall_tau([1, 9], [1, 2]) != kendall_tau([1, 9], [1, 2])  # NaN: one shared id
    assert top1_agreement([3, 1], [3, 2]) == 1.0 and top1_agreement([1, 3], [3, 1]) == 0.0


def test_bev_map_perfect_shifted_and_average_precision():
    boxes = {"centers": np.array([[0.0, 0, 0.05], [0.5, 0, 0.05]]), "extents": np.full((2, 3), 0.1),
             "rots": np.stack([np.eye(3)] * 2), "classes": np.array([0, 1]), "scores": np.array([0.9, 0.8])}  # fmt: skip
    acc = DetectionAccumulator(2)
    acc.add(boxes, boxes)
    assert acc.map() == pytest.approx(1.0)
    shifted = dict(boxes, centers=boxes["centers"] + [0.05, 0, 0])  # IoU = 1/3 < 0.5
    acc = DetectionAccumulator(2)
    acc.add(shifted, boxes)
    assert acc.map() == 0.0
    assert average_precision(np.array([0.9, 0.8]), np.array([True, False]), 2) == pytest.approx(0.5)
