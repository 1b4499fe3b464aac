"""The pairwise order loss on hand values, focal loss, Hungarian matching, metrics."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from labelkit.ordermind.loss import (  # noqa: E402
    first_pick_loss,
    focal_heatmap_loss,
    order_loss,
    order_terms,
)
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


def test_first_pick_loss_is_the_cross_entropy_of_the_first_pick_on_hand_values():
    s = torch.tensor([[2.0, 0.5, -1.0, 7.0], [0.0, 1.0, 3.0, 0.0]])
    ranks = torch.tensor([[2, 4, 1, -1], [-1, -1, 5, -1]])  # places 1, 2, 0; image 1: no pair
    want = math.log(sum(math.exp(v) for v in (2.0, 0.5, -1.0))) - (-1.0)
    assert first_pick_loss(s, ranks).item() == pytest.approx(want, rel=1e-6)
    # k = 2: mean of the first place over all three and the second over the last two
    second = math.log(math.exp(2.0) + math.exp(0.5)) - 2.0
    assert first_pick_loss(s, ranks, k=2).item() == pytest.approx((want + second) / 2, rel=1e-6)
    # k past the last informative place changes nothing
    assert first_pick_loss(s, ranks, k=9).item() == pytest.approx((want + second) / 2, rel=1e-6)


def test_first_pick_loss_prefers_scores_with_the_first_pick_on_top():
    ranks = torch.tensor([[1, 0, 2, 3]])
    on_top = first_pick_loss(torch.tensor([[2.0, 3.0, 1.0, 0.0]]), ranks).item()
    second = first_pick_loss(torch.tensor([[3.0, 2.0, 1.0, 0.0]]), ranks).item()
    assert on_top < second
    torch.manual_seed(0)
    s = torch.randn(1, 6, requires_grad=True)
    ranks = torch.tensor([[3, 0, 5, 1, 4, 2]])
    opt = torch.optim.SGD([s], lr=0.5)
    for _ in range(50):
        loss = first_pick_loss(s, ranks)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert int(torch.argmax(s[0])) == 1


def test_first_pick_loss_counts_tied_first_picks_together_and_needs_a_pair():
    s = torch.tensor([[1.0, 1.0, 0.0]])
    want = math.log(2 * math.e + 1.0) - math.log(2 * math.e)
    assert first_pick_loss(s, torch.tensor([[0, 0, 1]])).item() == pytest.approx(want, rel=1e-6)
    z = torch.zeros(1, 3, requires_grad=True)
    loss = first_pick_loss(z, torch.tensor([[-1, 0, -1]]))
    loss.backward()
    assert loss.item() == 0.0 and z.grad is not None
    with pytest.raises(ValueError, match="k must be"):
        first_pick_loss(z, torch.tensor([[0, 1, 2]]), k=0)


def test_order_terms_is_the_paper_loss_at_weight_zero_and_adds_the_first_pick_term():
    s = torch.tensor([[0.3, 1.2, -0.4, 2.0]])
    ranks = torch.tensor([[0, 2, 1, 3]])
    total, parts = order_terms(s, ranks, "mean")
    assert set(parts) == {"order"} and total.item() == order_loss(s, ranks).item()
    total, parts = order_terms(s, ranks, "mean", first_pick_weight=0.5, first_pick_k=2)
    want = order_loss(s, ranks).item() + 0.5 * first_pick_loss(s, ranks, 2).item()
    assert set(parts) == {"order", "first_pick"}
    assert total.item() == pytest.approx(want, rel=1e-6)


def test_train_config_first_pick_fields_default_to_the_paper_loss_and_are_checked():
    from labelkit.ordermind.train_config import TrainConfig

    cfg = TrainConfig()
    assert cfg.first_pick_weight == 0.0 and cfg.first_pick_k == 1
    with pytest.raises(ValueError, match="first_pick_weight"):
        TrainConfig(first_pick_weight=-1.0)
    with pytest.raises(ValueError, match="first_pick_k"):
        TrainConfig(first_pick_k=0)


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


def test_compute_loss_adds_the_first_pick_term_only_when_weighted():
    from labelkit.ordermind.model import OrderMindConfig, PrivilegedOrderMind
    from labelkit.ordermind.objective import compute_loss
    from labelkit.ordermind.privileged import ObjectTable
    from labelkit.ordermind.train_config import TrainConfig
    from tests.fixtures.synthetic_samples import synthetic_sample

    samples = [synthetic_sample(np.random.default_rng(i), 64, 48, 6, i) for i in range(2)]
    b = ObjectTable.from_samples(samples).batch(np.arange(2), 10)
    tiny = dict(d_model=32, n_heads=4, order_layers=1, knn_k=3, max_objects=10)
    torch.manual_seed(0)
    model = PrivilegedOrderMind(OrderMindConfig(variant="privileged", **tiny)).eval()
    base = dict(variant="privileged", model_overrides=tiny)
    paper, parts = compute_loss(model, b, TrainConfig(**base), "end_to_end")
    assert set(parts) == {"order"} and paper.item() == pytest.approx(5.0 * parts["order"])
    cfg = TrainConfig(**base, first_pick_weight=0.5)
    total, parts = compute_loss(model, b, cfg, "end_to_end")
    assert set(parts) == {"order", "first_pick"} and parts["first_pick"] > 0
    assert total.item() == pytest.approx(5.0 * (parts["order"] + 0.5 * parts["first_pick"]))
