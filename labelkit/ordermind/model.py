"""The OrderMind reference model (Method 3.2 of the paper), in one short file.

    image (B, 4, H, W) RGB-D ──► ResNet-style encoder ──► FPN to stride 4 ──► heads:
        heatmap (B, C, h, w), offset (B, 2, h, w), depth (B, 1, h, w),
        log size (B, 3, h, w), rot6 (B, 6, h, w)          [CenterNet, "objects as points"]
    top-K peaks ──► boxes (camera -> world with T_wc) + visual tokens at the peaks
    OrderHead: attribute + visual + robot-relative embeddings ──► kNN graph
        max_j Linear(concat(f_i, f_j - f_i)) ──► G = maxpool(tokens)
        ──► Self-Attn([Q, G]) ──► Cross-Attn(Q', [G, F]) ──► one priority score per object

The order is the scores sorted descending. ``PrivilegedOrderMind`` is the ordering
head alone, fed with ground-truth boxes instead of detections. Frames: camera OpenCV,
world z up; metres; rotations act on column vectors; quaternions xyzw.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from labelkit.ordermind.geometry import matrix_to_rot6, quat_to_matrix, rot6_to_matrix
from schemas.records import SIM_CATEGORIES

STRIDE = 4
"""Output stride of the dense heads (CenterNet): one heatmap cell per 4 x 4 input pixels."""

ATTR_DIM = 3 + 3 + 6 + 5  # centre, log extent, rot6, box geometry (+ class probabilities)
GEOM_DIM = 3 + 3 + 2 + 6  # centre, world-axis half extents, top / bottom z, footprint generators
EDGE_DIM = 3 + 1 + 2 + 2  # offset, planar distance, footprint gap / separation, top / bottom
CONTEXT_DIM = 3  # nearest footprint gap, highest overlapping neighbour, neighbours above
ROBOT_DIM = 3 + 1 + 6  # centre in the end-effector frame, its distance, relative rot6


@dataclass
class OrderMindConfig:
    """Architecture of one OrderMind model; stored in every checkpoint.

    ``variant``: ``vision`` (RGB-D in) or ``privileged`` (ground-truth boxes in, ordering
    head only). Encoder: ``stage_channels`` / ``stage_blocks`` at strides 4, 8, 16, 32.
    ``memory_size``: (rows, cols) the visual features F are average-pooled to before the
    cross-attention. ``depth_mean`` / ``depth_std`` (metres) normalise the depth channel.

    Ordering-head inputs are normalised before the first layer: positions (world centres,
    centres in the end-effector frame, distances) are divided by ``position_scale``
    (metres per unit) and log extents are centred on ``log_extent_mean`` (log metres),
    so that the few-centimetre differences that decide "on top of" and "isolated" reach
    the network at order 1.

    Ablation switches (the paper's Table 5, on by default):
    ``spatial_graph`` (SCU, spatial context understanding): the kNN graph and the
    robot-relative embedding; off, objects are embedded from their own attributes only.
    ``priority_tokens`` (TPS, temporal priority structuring): the global token G and the
    self- / cross-attention blocks; off, scores are read from the object embeddings
    directly. The third switch (SPOL, labels with the spatial priors) is a training
    setting: ``TrainConfig.label_order``.

    ``rot6_sign_free`` (vision): the rot6 head is read up to the signs of its two columns.
    Flipping two axes of a box gives the same box, and its four twins are exactly the four
    sign pairs of (column 0, column 1), so the rot6 loss takes, per column, the nearer of
    +/- the target (``loss.rot6_loss``). Off, the head regresses the one canonical twin of
    ``geometry.canonical_box_rotation``, whose choice jumps where a box axis crosses the
    image's vertical or the table plane: the L1 target is discontinuous there and the head
    learns the average of the two sides (configs/vision-smoke.toml: final rot6 loss 0.333
    against 0.272, val BEV mAP@50 0.45 against 0.56). The paper says "L1 box losses" and
    nothing on the symmetry.
    """

    variant: Literal["vision", "privileged"] = "vision"
    num_classes: int = len(SIM_CATEGORIES)
    stem_channels: int = 32
    stage_channels: tuple[int, int, int, int] = (64, 128, 256, 512)
    stage_blocks: tuple[int, int, int, int] = (2, 2, 2, 2)
    neck_channels: int = 64
    head_channels: int = 64
    d_model: int = 256
    n_heads: int = 8
    order_layers: int = 2
    knn_k: int = 8
    memory_size: tuple[int, int] = (16, 22)
    max_objects: int = 64
    score_threshold: float = 0.3
    dropout: float = 0.0
    depth_mean: float = 0.9
    depth_std: float = 0.1
    position_scale: float = 0.1
    log_extent_mean: float = -2.8
    spatial_graph: bool = True
    priority_tokens: bool = True
    rot6_sign_free: bool = True

    def __post_init__(self) -> None:
        positive = ("num_classes", "stem_channels", "neck_channels", "head_channels", "d_model")
        for name in (*positive, "n_heads", "order_layers", "knn_k", "max_objects"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if len(self.stage_channels) != 4 or len(self.stage_blocks) != 4:
            raise ValueError("stage_channels and stage_blocks must have 4 entries (strides 4..32)")
        if min(self.stage_channels) < 1 or min(self.stage_blocks) < 1:
            raise ValueError("stage_channels and stage_blocks entries must be >= 1")
        if self.d_model % self.n_heads:
            raise ValueError(
                f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})"
            )
        if not 0.0 < self.score_threshold < 1.0:
            raise ValueError(f"score_threshold must be in (0, 1), got {self.score_threshold}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.depth_std <= 0:
            raise ValueError(f"depth_std must be > 0, got {self.depth_std}")
        if self.position_scale <= 0:
            raise ValueError(f"position_scale must be > 0, got {self.position_scale}")
        self.stage_channels = tuple(self.stage_channels)
        self.stage_blocks = tuple(self.stage_blocks)
        self.memory_size = tuple(self.memory_size)

    @classmethod
    def preset(cls, name: str, **overrides) -> OrderMindConfig:
        """``mini`` (real-time) or ``full``; keyword overrides replace preset fields."""
        if name not in PRESETS:
            raise ValueError(f"unknown OrderMind size {name!r}; expected one of {sorted(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})


PRESETS: dict[str, dict] = {
    # mini: narrow at high resolution (cheap), deep at low resolution (where the parameters are).
    "mini": dict(stem_channels=32, stage_channels=(48, 96, 320, 768), stage_blocks=(2, 2, 8, 2),
                 neck_channels=64, head_channels=64, d_model=256, order_layers=2),
    # full: wider at strides 4 and 8 and in the neck and heads: ~4x the compute of mini.
    "full": dict(stem_channels=64, stage_channels=(96, 192, 384, 704), stage_blocks=(3, 4, 7, 2),
                 neck_channels=128, head_channels=128, d_model=256, order_layers=3),
}  # fmt: skip
"""Sizes tuned so the parameter counts sit near the paper's 35.2M (mini) and 41.8M (full)."""


# ----------------------------------------------------------------------------- encoder


def conv_bn(c_in: int, c_out: int, stride: int = 1, k: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, k, stride, k // 2, bias=False), nn.BatchNorm2d(c_out), nn.ReLU()
    )


class BasicBlock(nn.Module):
    """Two 3 x 3 convolutions with a residual connection (ResNet)."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = conv_bn(c_in, c_out, stride)
        self.conv2 = nn.Sequential(
            nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False), nn.BatchNorm2d(c_out)
        )
        self.skip = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.skip = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.conv2(self.conv1(x)) + self.skip(x))


class Backbone(nn.Module):
    """RGB-D encoder (strides 4..32) and a top-down FPN back to stride 4."""

    def __init__(self, cfg: OrderMindConfig) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            conv_bn(4, cfg.stem_channels, 2), conv_bn(cfg.stem_channels, cfg.stem_channels, 2)
        )
        stages, c_in = [], cfg.stem_channels
        for i, (c, n) in enumerate(zip(cfg.stage_channels, cfg.stage_blocks, strict=True)):
            blocks = [
                BasicBlock(c_in if j == 0 else c, c, 2 if (i > 0 and j == 0) else 1)
                for j in range(n)
            ]
            stages.append(nn.Sequential(*blocks))
            c_in = c
        self.stages = nn.ModuleList(stages)
        self.lateral = nn.ModuleList(nn.Conv2d(c, cfg.neck_channels, 1) for c in cfg.stage_channels)
        self.smooth = nn.ModuleList(conv_bn(cfg.neck_channels, cfg.neck_channels) for _ in range(3))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 4, H, W) normalised RGB-D -> (B, neck, H/4, W/4)."""
        x = self.stem(x)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)  # strides 4, 8, 16, 32
        p = self.lateral[3](feats[3])
        for i in (2, 1, 0):
            lat = self.lateral[i](feats[i])
            p = self.smooth[i](F.interpolate(p, size=lat.shape[-2:], mode="nearest") + lat)
        return p


HEAD_OUTPUTS = {"heatmap": None, "offset": 2, "depth": 1, "log_size": 3, "rot6": 6}


class DenseHeads(nn.Module):
    """CenterNet heads: 3 x 3 conv + ReLU + 1 x 1 conv each, on the stride-4 features."""

    def __init__(self, cfg: OrderMindConfig) -> None:
        super().__init__()
        outs = {k: (cfg.num_classes if v is None else v) for k, v in HEAD_OUTPUTS.items()}
        self.heads = nn.ModuleDict(
            {
                k: nn.Sequential(
                    nn.Conv2d(cfg.neck_channels, cfg.head_channels, 3, 1, 1), nn.ReLU(),
                    nn.Conv2d(cfg.head_channels, c, 1),
                )
                for k, c in outs.items()
            }
        )  # fmt: skip
        nn.init.constant_(self.heads["heatmap"][-1].bias, -2.19)  # prior p = 0.1 (CenterNet)

    def forward(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        return {k: head(feat) for k, head in self.heads.items()}


# ----------------------------------------------------------------------------- ordering


def mlp(c_in: int, d: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(c_in, d), nn.GELU(), nn.Linear(d, d))


def canonical_world_rotation(rots: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) box rotations (world) -> the axis-sign-flip twin with box z pointing up
    (non-negative world z) and then box x towards +world x: one rotation per physical box,
    so that the network cannot tell apart (or memorise) the simulator's arbitrary twin."""
    one = torch.ones_like(rots[..., 0, :1])
    s_z = torch.where(rots[..., 2, 2:3] < 0, -one, one)  # (..., 1): flip box z and y
    rots = rots * torch.cat([one, s_z, s_z], dim=-1)[..., None, :]
    s_x = torch.where(rots[..., 0, 0:1] < 0, -one, one)  # flip box x and y
    return rots * torch.cat([s_x, s_x, one], dim=-1)[..., None, :]


def box_geometry(centers: torch.Tensor, extents: torch.Tensor, rots: torch.Tensor) -> torch.Tensor:
    """(B, K, GEOM_DIM) metres, world: centre (3), half extents of the world-axis-aligned
    box around the object (3), its top and bottom z, and the three half axes of the box
    projected on the table (3 x 2: the generators of its footprint, a zonotope). The same
    for every symmetric twin of a box's rotation (up to generator signs, which no use of
    them sees)."""
    axes = rots * (extents[..., None, :] / 2)  # (B, K, 3 xyz, 3 axes): half-axis vectors
    half = axes.abs().sum(dim=-1)  # (B, K, 3)
    z = centers[..., 2:3]
    gen = axes[..., :2, :].transpose(-1, -2).flatten(-2)  # (B, K, 6)
    return torch.cat([centers, half, z + half[..., 2:3], z - half[..., 2:3], gen], dim=-1)


def footprint_separation(geom_i: torch.Tensor, geom_j: torch.Tensor) -> torch.Tensor:
    """(...,) metres: the largest separation of the two footprints along the six edge
    normals of the zonotopes (separating-axis theorem): > 0 exactly when the footprints
    are disjoint (then it is a lower bound of their distance), <= 0 when they overlap."""
    geom_i, geom_j = torch.broadcast_tensors(geom_i, geom_j)
    gi = geom_i[..., 8:14].unflatten(-1, (3, 2))  # (..., 3, 2) generators
    gj = geom_j[..., 8:14].unflatten(-1, (3, 2))
    normals = torch.cat([gi, gj], dim=-2).flip(-1) * torch.tensor([-1.0, 1.0], device=gi.device)
    length = normals.norm(dim=-1)  # (..., 6)
    support = (normals[..., :, None, :] * torch.cat([gi, gj], dim=-2)[..., None, :, :]).sum(-1)
    reach = support[..., :3].abs().sum(-1) + support[..., 3:].abs().sum(-1)  # (..., 6)
    d = (geom_j[..., None, :2] - geom_i[..., None, :2]) * normals  # (..., 6, 2)
    sep = (d.sum(-1).abs() - reach) / length.clamp_min(1e-9)
    sep = torch.where(length > 1e-6, sep, torch.full_like(sep, -1.0))  # degenerate axis
    return sep.amax(dim=-1)


def edge_geometry(geom_i: torch.Tensor, geom_j: torch.Tensor, scale: float) -> torch.Tensor:
    """(..., GEOM_DIM) from ``box_geometry`` of i and its neighbour j -> (..., EDGE_DIM),
    units of ``scale`` metres: offset p_j - p_i, planar distance, the footprint gap
    (``footprint_separation`` clamped at 0) and the signed separation, top_j - top_i and
    bottom_j - top_i (> 0: j lies above i's top)."""
    off = geom_j[..., :3] - geom_i[..., :3]
    sep = footprint_separation(geom_i, geom_j)[..., None]
    tops = torch.stack([geom_j[..., 6] - geom_i[..., 6], geom_j[..., 7] - geom_i[..., 6]], -1)
    planar = off[..., :2].norm(dim=-1, keepdim=True)
    return torch.cat([off, planar, sep.clamp_min(0.0), sep, tops], dim=-1) / scale


def neighbourhood_context(g_ij: torch.Tensor, valid: torch.Tensor, scale: float) -> torch.Tensor:
    """(B, K, CONTEXT_DIM) pooled edge geometry, units of ``scale`` metres: the nearest
    footprint gap (the isolation prior's distance), the highest top of a neighbour whose
    footprint overlaps, relative to the object's top (> 0: something reaches above it;
    the topmost prior), and the fraction of neighbours that overlap and rise more than
    1 cm above its top. g_ij (B, K, k, EDGE_DIM) from ``edge_geometry``; valid (B, K, k)."""
    big = torch.full_like(g_ij[..., 0], 4.0)
    gap = torch.where(valid, g_ij[..., 4], big).amin(dim=-1)
    overlap = valid & (g_ij[..., 5] <= 0)
    above = torch.where(overlap, g_ij[..., 6], -big).amax(dim=-1)
    n_above = (overlap & (g_ij[..., 6] > 0.01 / scale)).float().mean(dim=-1)
    return torch.stack([gap.clamp(max=4.0), above.clamp(-4.0, 4.0), n_above], dim=-1)


class SpatialGraph(nn.Module):
    """kNN graph over object centres: f_i + max_j Linear(concat(f_i, f_j - f_i, g_ij)) (Eq. 1).

    g_ij (``edge_geometry``) is the geometry of the edge (offset, footprint gaps, relative
    heights): the paper's edges "encode geometric proximity", and the embedded f_j - f_i
    alone carries it only through a learned non-linear map, which 200 training scenes do
    not pin down (val Kendall tau 0.3 without it, BENCHMARKS.md). The edge layer is one
    ``Linear(2d, d)`` with weight [W1 | W2], evaluated as (W1 - W2) f_i + W2 f_j + b: the
    same function, with the products taken once per object instead of once per edge.
    """

    def __init__(self, d: int, k: int, position_scale: float = 0.1) -> None:
        super().__init__()
        self.k, self.scale = k, position_scale
        self.edge = nn.Sequential(nn.Linear(2 * d, d), nn.GELU())  # applied factorised below
        self.edge_geom = nn.Linear(EDGE_DIM, d, bias=False)
        self.context = nn.Linear(CONTEXT_DIM, d)
        self.norm = nn.LayerNorm(d)

    def forward(
        self,
        f: torch.Tensor,
        centers: torch.Tensor,
        mask: torch.Tensor,
        geom: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """f (B, K, d), centers (B, K, 3) metres world, mask (B, K) bool, geom (B, K, 8)
        ``box_geometry`` (None: centres only, zero extents) -> (B, K, d)."""
        B, K, d = f.shape
        k = min(self.k, K - 1)
        if k < 1:
            return f
        if geom is None:  # points: zero extents
            z = centers[..., 2:3]
            geom = torch.cat(
                [
                    centers,
                    torch.zeros_like(centers),
                    z,
                    z,
                    torch.zeros_like(centers).repeat(1, 1, 2),
                ],
                dim=-1,
            )
        dist = torch.cdist(centers.float(), centers.float())  # (B, K, K)
        invalid = ~mask[:, None, :] | torch.eye(K, dtype=torch.bool, device=f.device)[None]
        dist = dist.masked_fill(invalid, float("inf"))
        nd, idx = dist.topk(k, dim=-1, largest=False)  # (B, K, k)
        lin = self.edge[0]
        w1, w2 = lin.weight[:, :d], lin.weight[:, d:]  # (d, d) each
        own = F.linear(f, w1 - w2, lin.bias)  # (B, K, d): (W1 - W2) f_i + b
        other = F.linear(f, w2).reshape(B * K, d)  # W2 f_j
        flat = idx + torch.arange(B, device=f.device)[:, None, None] * K  # (B, K, k) rows
        g_ij = edge_geometry(geom[:, :, None], geom.reshape(B * K, -1)[flat], self.scale)
        e = self.edge[1](own[:, :, None] + other[flat] + self.edge_geom(g_ij))  # (B, K, k, d)
        valid = torch.isfinite(nd)  # (B, K, k)
        e = e.masked_fill(~valid[..., None], float("-inf")).amax(dim=2)  # (B, K, d)
        e = torch.where(torch.isfinite(e), e, torch.zeros_like(e))
        return self.norm(f + e + self.context(neighbourhood_context(g_ij, valid, self.scale)))


class PriorityBlock(nn.Module):
    """[Q', G] = Self-Attn([Q, G]); Q'' = Cross-Attn(Q', [G, F]); pre-norm, with FFNs."""

    def __init__(self, d: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.norm1, self.norm2, self.norm_kv = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.norm3 = nn.LayerNorm(d)
        self.self_attn = nn.MultiheadAttention(d, n_heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(d, n_heads, dropout=dropout, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))

    def forward(
        self,
        q: torch.Tensor,
        g: torch.Tensor,
        mem: torch.Tensor,
        pad: torch.Tensor,
        mem_pad: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """q (B, K, d), g (B, 1, d), mem (B, L, d) = F; pad (B, K), mem_pad (B, L) True = ignore."""
        x = torch.cat([q, g], dim=1)  # (B, K + 1, d)
        x_pad = torch.cat([pad, torch.zeros_like(pad[:, :1])], dim=1)  # G is never padding
        h = self.norm1(x)
        x = x + self.self_attn(h, h, h, key_padding_mask=x_pad, need_weights=False)[0]
        q, g = x[:, :-1], x[:, -1:]
        kv = self.norm_kv(torch.cat([g, mem], dim=1))  # (B, 1 + L, d) = [G, F]
        kv_pad = torch.cat([torch.zeros_like(pad[:, :1]), mem_pad], dim=1)
        q = (
            q
            + self.cross_attn(self.norm2(q), kv, kv, key_padding_mask=kv_pad, need_weights=False)[0]
        )
        q = q + self.ffn(self.norm3(q))
        return q, g


class OrderHead(nn.Module):
    """Object boxes (+ visual tokens) + end-effector pose -> one priority score per object.

    Modules present depend on the ablation switches: ``robot`` and ``graph`` only with
    ``spatial_graph``, ``blocks`` (empty otherwise) only with ``priority_tokens``.
    """

    def __init__(self, cfg: OrderMindConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.attr = mlp(ATTR_DIM + cfg.num_classes, d)
        self.robot = mlp(ROBOT_DIM, d) if cfg.spatial_graph else None
        self.graph = SpatialGraph(d, cfg.knn_k, cfg.position_scale) if cfg.spatial_graph else None
        layers = cfg.order_layers if cfg.priority_tokens else 0
        self.blocks = nn.ModuleList(
            PriorityBlock(d, cfg.n_heads, cfg.dropout) for _ in range(layers)
        )
        self.score = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d), nn.GELU(), nn.Linear(d, 1))

    def embed(self, centers, extents, rots, class_probs, mask, ee_pose) -> torch.Tensor:
        """Object tokens Q (B, K, d) from normalised attributes (+ robot-relative, + kNN graph)."""
        s = self.cfg.position_scale
        rots = canonical_world_rotation(rots)
        log_ext = torch.log(extents.clamp_min(1e-3)) - self.cfg.log_extent_mean
        geom = box_geometry(centers, extents, rots)[..., 3:8]  # half extents, top, bottom z
        flat = rots[..., 2, :].abs().amax(dim=-1, keepdim=True)  # cos of the tilt (1 = flat)
        attrs = [centers / s, log_ext, matrix_to_rot6(rots), geom[..., :4] / s, flat, class_probs]
        q = self.attr(torch.cat(attrs, dim=-1))
        if self.graph is not None:
            rel = robot_relative(centers, rots, ee_pose)
            q = q + self.robot(torch.cat([rel[..., :4] / s, rel[..., 4:]], dim=-1))
        return q

    def forward(
        self,
        centers: torch.Tensor,
        extents: torch.Tensor,
        rots: torch.Tensor,
        class_probs: torch.Tensor,
        mask: torch.Tensor,
        ee_pose: torch.Tensor,
        visual: torch.Tensor | None = None,
        memory: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Scores (B, K) float32, higher = pick earlier; padded slots are arbitrary.

        centers (B, K, 3) m world; extents (B, K, 3) m; rots (B, K, 3, 3) world;
        class_probs (B, K, C); mask (B, K) bool; ee_pose (B, 7) xyz + xyzw world;
        visual (B, K, d) tokens at the objects; memory (B, L, d) the visual features F.
        Without ``memory`` (privileged) the cross-attention reads [G, Q].
        """
        q = self.embed(centers, extents, rots, class_probs, mask, ee_pose)
        if visual is not None:
            q = q + visual
        if self.graph is not None:
            q = self.graph(q, centers, mask, box_geometry(centers, extents, rots))
        if len(self.blocks):
            g = q.masked_fill(~mask[..., None], float("-inf")).amax(
                dim=1, keepdim=True
            )  # (B, 1, d)
            g = torch.where(torch.isfinite(g), g, torch.zeros_like(g))
            mem, mem_pad = (
                (q, ~mask)
                if memory is None
                else (memory, torch.zeros_like(memory[..., 0], dtype=torch.bool))
            )
            for block in self.blocks:
                q, g = block(q, g, mem, ~mask, mem_pad)
        return self.score(q).squeeze(-1)  # (B, K)


def robot_relative(
    centers: torch.Tensor, rots: torch.Tensor, ee_pose: torch.Tensor
) -> torch.Tensor:
    """(B, K, 10): object centre in the end-effector frame (m), its distance, R_ee^T R_obj as rot6."""
    r_ee = quat_to_matrix(ee_pose[:, 3:7])  # (B, 3, 3)
    rel = torch.einsum("bji,bkj->bki", r_ee, centers - ee_pose[:, None, :3])  # R^T (p - t)
    rel_rot = torch.einsum("bji,bkjl->bkil", r_ee, rots)  # (B, K, 3, 3)
    return torch.cat([rel, rel.norm(dim=-1, keepdim=True), matrix_to_rot6(rel_rot)], dim=-1)


# ----------------------------------------------------------------------------- models


class OrderMind(nn.Module):
    """The vision model: RGB-D + end-effector pose -> 3D boxes and their priority scores."""

    def __init__(self, cfg: OrderMindConfig) -> None:
        super().__init__()
        if cfg.variant != "vision":
            raise ValueError("OrderMind needs variant='vision'; use PrivilegedOrderMind")
        self.cfg = cfg
        self.backbone = Backbone(cfg)
        self.heads = DenseHeads(cfg)
        self.token_proj = nn.Linear(cfg.neck_channels, cfg.d_model)
        # F is read only by the cross-attention, absent without the priority tokens (TPS)
        self.memory_proj = (
            nn.Linear(cfg.neck_channels, cfg.d_model) if cfg.priority_tokens else None
        )
        self.order_head = OrderHead(cfg)

    def normalise(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 4, H, W): RGB in [0, 1] and depth in metres (0 = missing) -> network input."""
        rgb = (image[:, :3] - 0.45) / 0.25
        depth = image[:, 3:4]
        depth = torch.where(depth > 0, (depth - self.cfg.depth_mean) / self.cfg.depth_std, 0.0)
        return torch.cat([rgb, depth], dim=1)

    def dense(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """(B, 4, H, W) -> head maps at (H/4, W/4) plus ``features`` (B, neck, h, w)."""
        feat = self.backbone(self.normalise(image))
        out = self.heads(feat)
        out["features"] = feat
        return out

    def memory(self, feat: torch.Tensor) -> torch.Tensor:
        """(B, neck, h, w) -> F as (B, rows * cols, d) tokens."""
        pooled = F.adaptive_avg_pool2d(feat, self.cfg.memory_size)  # (B, neck, rows, cols)
        return self.memory_proj(pooled.flatten(2).transpose(1, 2))  # (B, rows * cols, d)

    def order(self, dense: dict, boxes: dict, ee_pose: torch.Tensor) -> torch.Tensor:
        """Priority scores (B, K) for objects at flat stride-4 cells ``boxes['ind']`` (B, K)."""
        visual = self.token_proj(gather_cells(dense["features"], boxes["ind"]))  # (B, K, d)
        memory = self.memory(dense["features"]) if self.memory_proj is not None else None
        return self.order_head(
            boxes["center_world"], boxes["extent"], boxes["rot_world"], boxes["class_probs"],
            boxes["mask"], ee_pose, visual=visual, memory=memory,
        )  # fmt: skip

    def forward(
        self,
        image: torch.Tensor,
        ee_pose: torch.Tensor,
        intrinsics: torch.Tensor,
        cam_to_world: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """Inference: detections (``decode_boxes`` keys, K = max_objects) and ``scores`` (B, K)."""
        dense = self.dense(image)
        boxes = decode_boxes(dense, self.cfg.max_objects, intrinsics, cam_to_world)
        boxes["mask"] = boxes["score"] >= self.cfg.score_threshold
        boxes["scores"] = self.order(dense, boxes, ee_pose)
        return boxes


class PrivilegedOrderMind(nn.Module):
    """The ordering head alone, on ground-truth boxes (the paper's 'privileged' setting)."""

    def __init__(self, cfg: OrderMindConfig) -> None:
        super().__init__()
        if cfg.variant != "privileged":
            raise ValueError("PrivilegedOrderMind needs variant='privileged'")
        self.cfg = cfg
        self.order_head = OrderHead(cfg)

    def forward(
        self,
        centers: torch.Tensor,
        extents: torch.Tensor,
        rots: torch.Tensor,
        classes: torch.Tensor,
        mask: torch.Tensor,
        ee_pose: torch.Tensor,
    ) -> torch.Tensor:
        """Scores (B, K); classes (B, K) int64 category indices, other args as ``OrderHead``."""
        probs = F.one_hot(classes.clamp_min(0), self.cfg.num_classes).float()  # (B, K, C)
        return self.order_head(centers, extents, rots, probs, mask, ee_pose)


def build_model(cfg: OrderMindConfig) -> nn.Module:
    return OrderMind(cfg) if cfg.variant == "vision" else PrivilegedOrderMind(cfg)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# ----------------------------------------------------------------------------- decoding


def gather_cells(fmap: torch.Tensor, ind: torch.Tensor) -> torch.Tensor:
    """fmap (B, C, h, w), ind (B, K) flat indices y * w + x -> (B, K, C)."""
    B, C = fmap.shape[:2]
    flat = fmap.flatten(2)  # (B, C, h * w)
    return torch.gather(flat, 2, ind[:, None, :].expand(B, C, ind.shape[1])).transpose(1, 2)


def lift_boxes(
    dense: dict, ind: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor
) -> dict[str, torch.Tensor]:
    """3D boxes read from the head maps at flat cells ``ind`` (B, K).

    Returns center_cam / center_world (B, K, 3) m, extent (B, K, 3) m, rot_cam / rot_world
    (B, K, 3, 3), uv (B, K, 2) input pixels of the projected centre.
    """
    w = dense["heatmap"].shape[-1]
    xy = torch.stack([ind % w, ind // w], dim=-1).float()  # (B, K, 2) cell x, y
    uv = (xy + gather_cells(dense["offset"], ind)) * STRIDE  # (B, K, 2) pixels
    z = gather_cells(dense["depth"], ind)  # (B, K, 1) metres along the optical axis
    ones = torch.ones_like(uv[..., :1])
    rays = torch.einsum("bij,bkj->bki", torch.linalg.inv(intrinsics), torch.cat([uv, ones], -1))
    center_cam = rays * z  # (B, K, 3)
    rot_cam = rot6_to_matrix(gather_cells(dense["rot6"], ind))  # (B, K, 3, 3)
    r_wc, t_wc = cam_to_world[:, :3, :3], cam_to_world[:, :3, 3]
    return {
        "uv": uv,
        "center_cam": center_cam,
        "center_world": torch.einsum("bij,bkj->bki", r_wc, center_cam) + t_wc[:, None],
        "extent": gather_cells(dense["log_size"], ind).exp(),
        "rot_cam": rot_cam,
        "rot_world": torch.einsum("bij,bkjl->bkil", r_wc, rot_cam),
    }


def decode_boxes(
    dense: dict, k: int, intrinsics: torch.Tensor, cam_to_world: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Top-k heatmap peaks (3 x 3 max-pool NMS) -> ``lift_boxes`` keys plus ind (B, k),
    score (B, k) in [0, 1], cls (B, k) int64 and class_probs (B, k, C)."""
    heat = dense["heatmap"].sigmoid()  # (B, C, h, w)
    peaks = heat * (F.max_pool2d(heat, 3, 1, 1) == heat)
    B, C, h, w = heat.shape
    score, flat = peaks.flatten(1).topk(min(k, C * h * w), dim=1)  # over (C * h * w)
    ind = flat % (h * w)
    boxes = lift_boxes(dense, ind, intrinsics, cam_to_world)
    probs = gather_cells(heat, ind)  # (B, k, C)
    boxes.update(ind=ind, score=score, cls=flat // (h * w), class_probs=probs)
    return boxes
