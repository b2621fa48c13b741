"""DGCNN point embeddings with a static k-NN graph, in two forms (``model.dgcnn``).

Shapes: clouds are (B, N, 3), features (B, N, C). The graph is built once on xyz (k neighbours,
self included), never recomputed in feature space.

- ``chained`` (the default, :class:`EdgeConv`): every EdgeConv layer re-gathers the edge feature
  ``[x_j − x_i, x_i]`` (the DGCNN paper's) from the previous layer's pooled (B, N, C) features:
  the four layers see 1-, 2-, 3- and 4-hop neighbourhoods, and layers 2–4 have 2·C_in inputs.
- ``dcp`` (:class:`DCPEdgeLayer`, the authors' DCP DGCNN): one gather of ``[x_j, x_i]`` on xyz (the
  reference code's edge feature), then four per-edge 1×1 convs applied in sequence to the (B, N, k, C)
  edge features, each followed by a max over the neighbours; a 1-hop receptive field throughout.

:meth:`EdgeConv.plain` is the EdgeConv as defined, computed directly. What the network runs
(``EdgeConv.forward``) is the same layer rearranged so that it never builds the 2C-wide edge tensor,
and the k-NN graph and its CPU kernels (``model.kernels``): all of that is in
:mod:`taxpose_cli.model.edgeconv_fast`, tested against :meth:`EdgeConv.plain`.
"""

from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F

from taxpose_cli.model.edgeconv_fast import (  # noqa: F401  (the graph's names, re-exported for callers)
    KERNELS,
    NeighbourGraph,
    argmax_neighbour,
    build_graph,
    compute_dtype,
    fast_kernels,
    fused_edge_conv,
    gather_neighbours,
    knn,
    knn_topk,
)

DGCNN_FORMS = ("chained", "dcp")


# --------------------------------------------------------------------------------------------
# EdgeConv.


class EdgeConv(nn.Module):
    """conv1×1 ([x_j − x_i, x_i]) + BatchNorm over the edges + ReLU, max over the k neighbours.

    The 1×1 conv over the 2·C_in edge channels is two bias-free Linear maps, ``w_nbr`` on x_j − x_i and
    ``w_ctr`` on x_i (checkpoint names ``w_nbr.weight``, ``w_ctr.weight``, ``bn.*``). :meth:`plain` computes the
    layer as written; :meth:`forward` computes the same thing fused (:func:`~taxpose_cli.model.edgeconv_fast.fused_edge_conv`).
    """

    def __init__(self, c_in: int, c_out: int, eps: float = 1e-5, momentum: float = 0.1):
        super().__init__()
        self.w_nbr = nn.Linear(c_in, c_out, bias=False)  # acts on x_j − x_i
        self.w_ctr = nn.Linear(c_in, c_out, bias=False)  # acts on x_i
        self.bn = nn.BatchNorm1d(c_out, eps=eps, momentum=momentum)

    def plain(self, x: torch.Tensor, graph: NeighbourGraph) -> torch.Tensor:
        """x (B, N, C_in) -> (B, N, C_out), directly: the (B, N, k, 2C_in) edge tensor [x_j − x_i, x_i], the
        conv on every edge, BatchNorm over the B·N·k edges, ReLU, the max over each point's k neighbours."""
        B, N, _ = x.shape
        x_j = gather_neighbours(x, graph)  # (B, N, k, C_in): each point's neighbours
        x_i = x.unsqueeze(2).expand_as(x_j)  # (B, N, k, C_in): the point itself, once per edge
        edges = torch.cat([x_j - x_i, x_i], dim=-1)  # (B, N, k, 2 C_in)
        weight = torch.cat([self.w_nbr.weight, self.w_ctr.weight], dim=1)  # (C_out, 2 C_in)
        z = F.linear(edges, weight)  # (B, N, k, C_out)
        z = self.bn(z.reshape(-1, z.shape[-1])).view(z.shape)
        return F.relu(z).max(dim=2).values

    def forward(self, x: torch.Tensor, graph: NeighbourGraph) -> torch.Tensor:
        """:meth:`plain`'s outputs, gradients and BatchNorm statistics, computed without the edge tensor."""
        return fused_edge_conv(x, graph, self.w_nbr.weight, self.w_ctr.weight, self.bn, self.training)


# --------------------------------------------------------------------------------------------
# Pointwise layers.


class PointBN(nn.BatchNorm1d):
    """BatchNorm over the points of (B, N, C) features (as a 1×1-conv BN would)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        return super().forward(x.reshape(B * N, C)).reshape(B, N, C)


def _folded(lin: nn.Linear, bn: nn.BatchNorm1d):
    """Weight and bias of ``bn(lin(x))`` as one linear map (BN with running statistics)."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    bias = bn.bias - scale * bn.running_mean
    if lin.bias is not None:
        bias = bias + scale * lin.bias
    return lin.weight * scale.unsqueeze(1), bias


class PointwiseMLP(nn.Sequential):
    """[Linear (no bias), PointBN, ReLU] × L on (B, N, C). In eval mode each BN is folded into its
    Linear (one matmul + ReLU per layer)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mods = list(self)
        for i in range(0, len(mods), 3):
            lin, bn = mods[i], mods[i + 1]
            if bn.training or not bn.track_running_stats:
                x = F.relu_(bn(lin(x)))  # BN's backward does not need its output
            else:
                x = F.relu_(F.linear(x, *_folded(lin, bn)))
        return x


def pointwise_mlp(widths: list[int]) -> PointwiseMLP:
    """1×1 conv + BN + ReLU layers on (B, N, C) features: widths [c_in, c_1, ..., c_out]."""
    layers: list[nn.Module] = []
    for c_in, c_out in zip(widths[:-1], widths[1:]):
        layers += [nn.Linear(c_in, c_out, bias=False), PointBN(c_out), nn.ReLU()]
    return PointwiseMLP(*layers)


class DCPEdgeLayer(nn.Module):
    """One layer of the DCP-form DGCNN: a 1×1 conv (Linear, no bias) + BatchNorm over the B·N·k edges
    + ReLU on per-edge features (B, N, k, C_in) -> (B, N, k, C_out)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.lin = nn.Linear(c_in, c_out, bias=False)
        self.bn = nn.BatchNorm1d(c_out)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        z = self.lin(h)
        # out of place: an in-place ReLU on the view would add a CopySlices pass over the edges to the backward
        return F.relu(self.bn(z.reshape(-1, z.shape[-1]))).view(z.shape)


def _max_over_neighbours(h: torch.Tensor) -> torch.Tensor:
    """(B, N, k, C) -> (B, N, C). ``max`` rather than ``amax``: its backward scatters the gradient to one
    winner (ties: one of them, as the fast path does), where amax's compares, counts and divides over the
    whole edge tensor (measured: 0.56 s against 0.88 s for a (8, 1024, 20, 256) bf16 tensor on one core)."""
    return h.max(dim=2).values


class DGCNN(nn.Module):
    """Per-point embedding (B, N, 3) -> (B, N, emb_dims) of a mean-centred cloud.

    Widths 64, 64, 128, 256 (concatenated to 512), then a pointwise conv + BN + ReLU to
    ``emb_dims``. ``form``: ``"chained"`` (:class:`EdgeConv` layers, each re-gathering from the previous
    layer's pooled features) or ``"dcp"`` (:class:`DCPEdgeLayer` layers on the edge features of one
    gather); see the module docstring. Goal conditioning (App. E.3): a one-hot goal code
    (B, num_goals) is projected by a Linear layer and concatenated to every point's features before
    that last conv.
    """

    widths = (64, 64, 128, 256)

    def __init__(self, emb_dims: int = 512, k: int = 20, num_goals: int = 0, goal_dims: int = 64,
                 form: str = "chained", kernels: str = "auto"):
        super().__init__()
        if form not in DGCNN_FORMS:
            raise ValueError(f"model.dgcnn = {form!r}; expected one of {', '.join(DGCNN_FORMS)}")
        fast_kernels(kernels, "cpu")  # validates the name
        self.k, self.form, self.kernels = k, form, kernels
        if form == "chained":
            c_ins = (3,) + self.widths[:-1]
            self.edge_convs = nn.ModuleList(EdgeConv(ci, co) for ci, co in zip(c_ins, self.widths))
        else:  # the first layer sees [x_j, x_i] (6 channels), the others the previous layer's edge features
            c_ins = (6,) + self.widths[:-1]
            self.edge_convs = nn.ModuleList(DCPEdgeLayer(ci, co) for ci, co in zip(c_ins, self.widths))
        self.num_goals = num_goals
        self.goal_proj = nn.Linear(num_goals, goal_dims) if num_goals > 0 else None
        c_cat = sum(self.widths) + (goal_dims if num_goals > 0 else 0)
        self.project = pointwise_mlp([c_cat, emb_dims])

    def _chained(self, points: torch.Tensor) -> list[torch.Tensor]:
        graph = build_graph(points, self.k, kernels=self.kernels)  # static graph on xyz, shared by all layers
        feats, x = [], points
        for conv in self.edge_convs:
            x = conv(x, graph)  # (B, N, width)
            feats.append(x)
        return feats

    def _dcp(self, points: torch.Tensor) -> list[torch.Tensor]:
        graph = build_graph(points, self.k, kernels=self.kernels, sparse=False)  # only the indices are used
        out_dtype = compute_dtype(points)
        # the first layer (xyz input) in fp32 whatever the autocast, as in EdgeConv
        with torch.autocast(device_type=points.device.type, enabled=False):
            x = points.to(torch.promote_types(points.dtype, torch.float32))
            xj = gather_neighbours(x, graph)  # (B, N, k, 3)
            h = self.edge_convs[0](torch.cat([xj, x.unsqueeze(2).expand_as(xj)], dim=-1)).to(out_dtype)
        feats = [_max_over_neighbours(h)]  # max over the k neighbours: (B, N, 64)
        for layer in self.edge_convs[1:]:
            h = layer(h)  # (B, N, k, width), per edge
            feats.append(_max_over_neighbours(h).to(out_dtype))
        return feats

    def forward(self, points: torch.Tensor, goal: torch.Tensor | None = None) -> torch.Tensor:
        B, N, _ = points.shape  # (B, N, 3), already mean-centred by the caller
        if N < self.k:
            raise ValueError(f"a cloud of {N} points has fewer than k = {self.k} points")
        feats = self._chained(points) if self.form == "chained" else self._dcp(points)
        x = feats[-1]
        if self.goal_proj is not None:
            if goal is None:
                raise ValueError("this model is goal-conditioned: a goal code is required")
            g = self.goal_proj(goal.to(x.dtype))  # (B, goal_dims)
            feats.append(g.unsqueeze(1).expand(B, N, -1).to(x.dtype))
        return self.project(torch.cat(feats, dim=-1))  # (B, N, emb_dims)
