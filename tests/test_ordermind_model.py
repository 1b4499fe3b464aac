"""Shapes through every OrderMind module, presets' parameter counts, config validation."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from labelkit.ordermind import geometry  # noqa: E402
from labelkit.ordermind.model import (  # noqa: E402
    STRIDE,
    OrderMind,
    OrderMindConfig,
    PrivilegedOrderMind,
    SpatialGraph,
    count_parameters,
    decode_boxes,
    edge_geometry,
    neighbourhood_context,
    robot_relative,
)
from priors import workspace  # noqa: E402

TINY = dict(stem_channels=8, stage_channels=(8, 16, 16, 32), stage_blocks=(1, 1, 1, 1), neck_channels=16,
            head_channels=16, d_model=32, n_heads=4, order_layers=1, knn_k=3, memory_size=(2, 3),
            max_objects=10)  # fmt: skip
H, W, B = 48, 64, 2


def camera(b: int) -> tuple:
    k = torch.tensor(workspace.intrinsics(W, H), dtype=torch.float32).expand(b, 3, 3)
    t = torch.tensor(workspace.cam_to_world(), dtype=torch.float32).expand(b, 4, 4)
    ee = torch.tensor(workspace.ee_start_pose(W, H), dtype=torch.float32).expand(b, 7)
    return k, t, ee


def test_vision_model_shapes_through_every_module():
    torch.manual_seed(0)
    m = OrderMind(OrderMindConfig(**TINY)).eval()
    image = torch.rand(B, 4, H, W)
    dense = m.dense(image)
    h, w = H // STRIDE, W // STRIDE
    assert dense["heatmap"].shape == (B, 5, h, w)
    assert dense["offset"].shape == (B, 2, h, w) and dense["depth"].shape == (B, 1, h, w)
    assert dense["log_size"].shape == (B, 3, h, w) and dense["rot6"].shape == (B, 6, h, w)
    assert dense["features"].shape == (B, 16, h, w)
    assert m.memory(dense["features"]).shape == (B, 6, 32)
    k, t, ee = camera(B)
    boxes = decode_boxes(dense, 10, k, t)
    assert boxes["center_world"].shape == (B, 10, 3) and boxes["rot_world"].shape == (B, 10, 3, 3)
    rot = boxes["rot_world"]
    eye = torch.eye(3).expand_as(rot)
    assert torch.allclose(rot.transpose(-1, -2) @ rot, eye, atol=1e-5)
    out = m(image, ee, k, t)
    assert out["scores"].shape == (B, 10) and out["mask"].dtype == torch.bool
    assert torch.isfinite(out["scores"]).all()


def test_privileged_model_ignores_padding_slots():
    torch.manual_seed(0)
    m = PrivilegedOrderMind(OrderMindConfig(variant="privileged", **TINY)).eval()
    _, _, ee = camera(1)
    n, pad = 5, 3
    centers = torch.rand(1, n + pad, 3)
    extents = torch.rand(1, n + pad, 3) * 0.1 + 0.02
    rots = torch.eye(3).expand(1, n + pad, 3, 3)
    classes = torch.randint(0, 5, (1, n + pad))
    mask = torch.arange(n + pad)[None] < n
    s1 = m(centers, extents, rots, classes, mask, ee)
    centers2 = centers.clone()
    centers2[:, n:] += 10.0  # changing padding must not change the real objects' scores
    s2 = m(centers2, extents, rots, classes, mask, ee)
    assert s1.shape == (1, n + pad)
    torch.testing.assert_close(s1[:, :n], s2[:, :n])


def test_spatial_graph_takes_max_over_nearest_neighbours_only():
    torch.manual_seed(0)
    g = SpatialGraph(d=4, k=1)
    f = torch.randn(1, 3, 4)
    centers = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [5.0, 0, 0]]])
    out = g(f, centers, torch.ones(1, 3, dtype=torch.bool))
    z, zeros = centers[..., 2:], torch.zeros(1, 3, 9)
    geom = torch.cat([centers, zeros[..., :3], z, z, zeros[..., :6]], -1)  # points: no extent
    g_01 = g.edge_geom(edge_geometry(geom[:, 0], geom[:, 1], g.scale))
    edge01 = g.edge[1](g.edge[0](torch.cat([f[:, 0], f[:, 1] - f[:, 0]], -1)) + g_01)
    e01 = edge_geometry(geom[:, 0], geom[:, 1], g.scale)  # (1, EDGE_DIM)
    one = torch.ones(1, 1, 1, dtype=torch.bool)
    ctx = g.context(neighbourhood_context(e01[:, None, None], one, g.scale))[:, 0]  # (1, 4)
    torch.testing.assert_close(out[:, 0], g.norm(f[:, 0] + edge01 + ctx))
    alone = g(f, centers, torch.tensor([[True, False, False]]))  # no valid neighbour
    empty = g.context(torch.tensor([[4.0, -4.0, 0.0]]))
    torch.testing.assert_close(alone[:, 0], g.norm(f[:, 0] + empty))


def test_robot_relative_features_in_end_effector_frame():
    ee = torch.tensor(
        [[1.0, 2.0, 0.5, 0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]], dtype=torch.float32
    )
    centers = torch.tensor([[[1.0, 3.0, 0.5]]])  # 1 m along world +y = ee +x
    feats = robot_relative(centers, torch.eye(3).expand(1, 1, 3, 3), ee)
    torch.testing.assert_close(
        feats[0, 0, :4], torch.tensor([1.0, 0.0, 0.0, 1.0]), atol=1e-6, rtol=0
    )


def test_rot6_round_trip_and_canonical_rotation_is_a_box_twin():
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    r = Rotation.random(20, random_state=1).as_matrix()
    canon = geometry.canonical_box_rotation(r)
    assert np.all(canon[:, 2, 2] <= 0) and np.all(canon[:, 0, 0] >= 0)
    flips = np.einsum("nji,njk->nik", r, canon)  # R^T R' must be diag(+-1) with det 1
    assert np.allclose(np.abs(flips), np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(canon), 1)
    m = torch.tensor(canon, dtype=torch.float64)
    torch.testing.assert_close(geometry.rot6_to_matrix(geometry.matrix_to_rot6(m)), m)
    q = rng.normal(size=(5, 4))
    torch.testing.assert_close(
        geometry.quat_to_matrix(torch.tensor(q)),
        torch.tensor(geometry.quat_to_matrix_np(q / np.linalg.norm(q, axis=1, keepdims=True))),
    )


@pytest.mark.parametrize("size,paper", [("mini", 35.2e6), ("full", 41.8e6)])
def test_preset_parameter_counts_near_the_paper(size, paper):
    n = count_parameters(OrderMind(OrderMindConfig.preset(size)))
    assert abs(n - paper) / paper < 0.05


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="d_model"):
        OrderMindConfig(d_model=30, n_heads=4)
    with pytest.raises(ValueError, match="score_threshold"):
        OrderMindConfig(score_threshold=1.5)
    with pytest.raises(ValueError, match="unknown OrderMind size"):
        OrderMindConfig.preset("huge")
