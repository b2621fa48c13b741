"""DGCNN point embedding (DCP variant) with a static k-NN graph and a fused EdgeConv.

Shapes: clouds are (B, N, 3), features (B, N, C). The graph is built once on xyz (k neighbours,
self included) and reused by every EdgeConv layer. Edge feature: ``[x_j − x_i, x_i]`` (the DGCNN
paper's choice; the authors' DCP code uses ``[x_j, x_i]``, an equivalent re-parametrisation).

Fused EdgeConv. A direct implementation gathers a (B, N, k, 2C) edge tensor and runs a 1×1 conv
on it: k times the FLOPs of a pointwise layer. Because the conv is linear,
``W [x_j − x_i; x_i] = W₁ x_j + (W₂ − W₁) x_i = a_j + b_i``: two pointwise matmuls on N points.
Batch-norm statistics over the B·N·k edges follow from per-point sums of the gathered a (and a²),
and since BN is a per-channel affine map followed by a monotone ReLU, ``max_j`` commutes with it:
the max over neighbours of ``relu(s (a_j + b_i) + c)`` is ``relu(s (max_j a_j + b_i) + c)`` where
s > 0, with min_j where s < 0. The result equals conv + BN + ReLU + max exactly, without the
2C-wide edge tensor or its matmul.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import torch
from torch import nn
import torch.nn.functional as F


class NeighbourGraph(NamedTuple):
    """The static k-NN graph of a batch of clouds, shared by every EdgeConv layer."""

    idx: torch.Tensor  # (B, N, k) neighbour indices, self included
    flat: torch.Tensor  # (B·N·k,) the same indices into the flattened (B·N) points
    adj: torch.Tensor  # (B·N, B·N) sparse CSR adjacency, row i has ones at i's neighbours
    indeg: torch.Tensor  # (B, N, 1) how many neighbourhoods each point belongs to

    @property
    def k(self) -> int:
        return self.idx.shape[-1]


def knn(points: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (B, N, k) of each point's k nearest neighbours in xyz, itself included."""
    with torch.autocast(device_type=points.device.type, enabled=False):
        p = points.float()
        d2 = torch.cdist(p, p)  # (B, N, N)
        return d2.topk(k, dim=-1, largest=False).indices


def build_graph(points: torch.Tensor, k: int) -> NeighbourGraph:
    B, N, _ = points.shape
    idx = knn(points, k)  # (B, N, k)
    rows = torch.arange(B * N + 1, device=points.device) * k  # CSR row pointers: k entries a row
    cols = (idx + (torch.arange(B, device=points.device) * N).view(B, 1, 1)).reshape(-1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
        adj = torch.sparse_csr_tensor(rows, cols, torch.ones(B * N * k, device=points.device), (B * N, B * N))
    indeg = torch.zeros(B * N, device=points.device).index_add_(0, cols, torch.ones_like(cols, dtype=torch.float))
    return NeighbourGraph(idx, cols, adj, indeg.view(B, N, 1))


def gather_neighbours(x: torch.Tensor, graph: NeighbourGraph) -> torch.Tensor:
    """x (B, N, C) -> neighbour features (B, N, k, C) (row copies, far faster than torch.gather)."""
    B, N, C = x.shape
    return x.reshape(B * N, C).index_select(0, graph.flat).view(B, N, graph.k, C)


class EdgeConv(nn.Module):
    """conv1×1 ([x_j − x_i, x_i]) + BatchNorm + ReLU, max over the k neighbours; fused (see module doc)."""

    def __init__(self, c_in: int, c_out: int, eps: float = 1e-5, momentum: float = 0.1):
        super().__init__()
        self.w_nbr = nn.Linear(c_in, c_out, bias=False)  # acts on x_j − x_i
        self.w_ctr = nn.Linear(c_in, c_out, bias=False)  # acts on x_i
        self.bn = nn.BatchNorm1d(c_out, eps=eps, momentum=momentum)

    def _edge_stats(self, a: torch.Tensor, b: torch.Tensor, graph: NeighbourGraph):
        """Mean and (biased) variance (C,) of z_ij = a_j + b_i over all B·N·k edges, in fp32."""
        B, N, C = a.shape
        k = graph.k
        af, bf = a.float(), b.float()
        with torch.autocast(device_type=a.device.type, enabled=False):
            s1 = (graph.adj @ af.reshape(B * N, C)).reshape(B, N, C)  # Σ_{j∈N(i)} a_j
        count = B * N * k
        mean = ((graph.indeg * af).sum(dim=(0, 1)) + k * bf.sum(dim=(0, 1))) / count
        ez2 = ((graph.indeg * af * af).sum(dim=(0, 1)) + 2 * (bf * s1).sum(dim=(0, 1))
               + k * (bf * bf).sum(dim=(0, 1))) / count
        return mean, (ez2 - mean * mean).clamp_min(0.0), count

    def forward(self, x: torch.Tensor, graph: NeighbourGraph) -> torch.Tensor:
        # W [x_j − x_i; x_i] = a_j + b_i with a = W_nbr x, b = (W_ctr − W_nbr) x
        a = self.w_nbr(x)  # (B, N, C)
        b = self.w_ctr(x) - a  # (B, N, C)
        bn = self.bn
        if self.training or not bn.track_running_stats:
            mean, var, count = self._edge_stats(a, b, graph)
            if self.training and bn.track_running_stats:
                with torch.no_grad():
                    bn.running_mean.lerp_(mean.detach(), bn.momentum)
                    bn.running_var.lerp_(var.detach() * count / max(count - 1, 1), bn.momentum)
                    bn.num_batches_tracked += 1
        else:
            mean, var = bn.running_mean, bn.running_var
        scale = bn.weight / torch.sqrt(var + bn.eps)  # (C,)
        shift = bn.bias - scale * mean
        with torch.no_grad():  # which neighbour attains max_j (scale > 0) or min_j (scale < 0)
            sign = torch.where(scale >= 0, 1.0, -1.0).to(a.dtype)
            pick = (gather_neighbours(a, graph) * sign).max(dim=2).indices  # (B, N, C) in [0, k)
            nbr = torch.gather(graph.idx, 2, pick)  # (B, N, C) point index per channel
        extreme = torch.gather(a, 1, nbr)  # (B, N, C): a at the chosen neighbour, with gradient
        return F.relu((extreme + b) * scale.to(a.dtype) + shift.to(a.dtype))


class PointBN(nn.BatchNorm1d):
    """BatchNorm over the points of (B, N, C) features (as a 1×1-conv BN would)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        return super().forward(x.reshape(B * N, C)).reshape(B, N, C)


def pointwise_mlp(widths: list[int]) -> nn.Sequential:
    """1×1 conv + BN + ReLU layers on (B, N, C) features: widths [c_in, c_1, ..., c_out]."""
    layers: list[nn.Module] = []
    for c_in, c_out in zip(widths[:-1], widths[1:]):
        layers += [nn.Linear(c_in, c_out, bias=False), PointBN(c_out), nn.ReLU()]
    return nn.Sequential(*layers)


class DGCNN(nn.Module):
    """Per-point embedding (B, N, 3) -> (B, N, emb_dims) of a mean-centred cloud.

    EdgeConv widths 64, 64, 128, 256 (concatenated to 512), then a pointwise conv + BN + ReLU to
    ``emb_dims``. Goal conditioning (App. E.3): a one-hot goal code (B, num_goals) is projected by a
    Linear layer and concatenated to every point's features before that last conv.
    """

    widths = (64, 64, 128, 256)

    def __init__(self, emb_dims: int = 512, k: int = 20, num_goals: int = 0, goal_dims: int = 64):
        super().__init__()
        self.k = k
        c_ins = (3,) + self.widths[:-1]
        self.edge_convs = nn.ModuleList(EdgeConv(ci, co) for ci, co in zip(c_ins, self.widths))
        self.num_goals = num_goals
        self.goal_proj = nn.Linear(num_goals, goal_dims) if num_goals > 0 else None
        c_cat = sum(self.widths) + (goal_dims if num_goals > 0 else 0)
        self.project = pointwise_mlp([c_cat, emb_dims])

    def forward(self, points: torch.Tensor, goal: torch.Tensor | None = None) -> torch.Tensor:
        B, N, _ = points.shape  # (B, N, 3), already mean-centred by the caller
        if N < self.k:
            raise ValueError(f"a cloud of {N} points has fewer than k = {self.k} points")
        graph = build_graph(points, self.k)  # static graph on xyz, shared by all layers
        feats, x = [], points
        for conv in self.edge_convs:
            x = conv(x, graph)  # (B, N, width)
            feats.append(x)
        if self.goal_proj is not None:
            if goal is None:
                raise ValueError("this model is goal-conditioned: a goal code is required")
            g = self.goal_proj(goal.to(x.dtype))  # (B, goal_dims)
            feats.append(g.unsqueeze(1).expand(B, N, -1).to(x.dtype))
        return self.project(torch.cat(feats, dim=-1))  # (B, N, emb_dims)
