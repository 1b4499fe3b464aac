"""The ablation switches of Table 5: each one removes its module (parameters and forward path)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from labelkit.ordermind.model import (  # noqa: E402
    OrderMind,
    OrderMindConfig,
    PriorityBlock,
    PrivilegedOrderMind,
    SpatialGraph,
    count_parameters,
)
from labelkit.ordermind.privileged import ObjectTable  # noqa: E402
from labelkit.ordermind.train_config import TrainConfig  # noqa: E402
from priors import workspace  # noqa: E402
from tests.fixtures.synthetic_samples import synthetic_sample  # noqa: E402

TINY = dict(stem_channels=8, stage_channels=(8, 16, 16, 32), stage_blocks=(1, 1, 1, 1), neck_channels=16,
            head_channels=16, d_model=32, n_heads=4, order_layers=2, knn_k=3, memory_size=(2, 3),
            max_objects=10)  # fmt: skip
H, W = 48, 64


def privileged(**switches) -> PrivilegedOrderMind:
    torch.manual_seed(0)
    return PrivilegedOrderMind(OrderMindConfig(variant="privileged", **TINY, **switches)).eval()


def modules(model, kind) -> int:
    return sum(isinstance(m, kind) for m in model.modules())


def params(module) -> int:
    return count_parameters(module) if module is not None else 0


@pytest.fixture(scope="module")
def batch():
    samples = [synthetic_sample(np.random.default_rng(i), W, H, 6, i) for i in range(2)]
    return ObjectTable.from_samples(samples).batch(np.arange(2), 10)


def scores(model, b):
    return model(b["obj_center_world"], b["obj_extent"], b["obj_rot_world"], b["obj_class"],
                 b["obj_mask"], b["ee_pose"])  # fmt: skip


def test_spatial_graph_switch_removes_the_knn_graph_and_robot_embedding(batch):
    full, off = privileged(), privileged(spatial_graph=False)
    assert modules(full, SpatialGraph) == 1 and modules(off, SpatialGraph) == 0
    head = full.order_head
    removed = params(head.graph) + params(head.robot)
    assert removed > 0 and count_parameters(full) - count_parameters(off) == removed
    assert off.order_head.graph is None and off.order_head.robot is None
    assert scores(off, batch).shape == scores(full, batch).shape == (2, 6)


def test_priority_token_switch_removes_the_attention_blocks(batch):
    full, off = privileged(), privileged(priority_tokens=False)
    assert modules(full, PriorityBlock) == 2 and modules(off, PriorityBlock) == 0
    removed = sum(count_parameters(b) for b in full.order_head.blocks)
    assert count_parameters(full) - count_parameters(off) == removed
    assert modules(off, torch.nn.MultiheadAttention) == 0
    assert torch.isfinite(scores(off, batch)).all() and scores(off, batch).shape == (2, 6)


def test_both_switches_off_leave_a_per_object_scorer(batch):
    off = privileged(spatial_graph=False, priority_tokens=False)
    b = {k: v.clone() for k, v in batch.items()}
    s = scores(off, b)
    b["obj_center_world"][0, 1:] += 0.05  # move the others: object 0's score must not change
    assert torch.allclose(scores(off, b)[0, 0], s[0, 0], atol=1e-6)
    full = privileged()
    assert not torch.allclose(scores(full, b)[0, 0], scores(full, batch)[0, 0], atol=1e-6)


def test_vision_model_without_priority_tokens_has_no_memory_projection():
    cfg = OrderMindConfig(**TINY)
    full, off = OrderMind(cfg), OrderMind(OrderMindConfig(**TINY, priority_tokens=False))
    assert off.memory_proj is None and full.memory_proj is not None
    blocks = sum(count_parameters(b) for b in full.order_head.blocks)
    assert count_parameters(full) - count_parameters(off) == blocks + count_parameters(
        full.memory_proj
    )
    k = torch.tensor(workspace.intrinsics(W, H), dtype=torch.float32)[None]
    t = torch.tensor(workspace.cam_to_world(), dtype=torch.float32)[None]
    ee = torch.tensor(workspace.ee_start_pose(W, H), dtype=torch.float32)[None]
    out = off.eval()(torch.rand(1, 4, H, W), ee, k, t)
    assert out["scores"].shape == (1, 10)


def test_switches_are_reachable_from_model_overrides():
    cfg = TrainConfig(
        variant="privileged", model_overrides={"spatial_graph": False, "priority_tokens": False}
    )
    mc = cfg.model_config()
    assert not mc.spatial_graph and not mc.priority_tokens
    assert TrainConfig(label_order="distance").label_order == "distance"
