"""The fast EdgeConv and the k-NN graph it runs on: the speed machinery behind :class:`~taxpose_cli.model.dgcnn.EdgeConv`.

:class:`~taxpose_cli.model.dgcnn.EdgeConv` is defined plainly in ``dgcnn.py`` (``EdgeConv.plain``: gather the
(B, N, k, 2C) edge tensor ``[x_j − x_i, x_i]``, 1×1 conv, BatchNorm over the B·N·k edges, ReLU, max over the
k neighbours); its ``forward`` is :func:`fused_edge_conv` here, which computes the same outputs, gradients and
BatchNorm running statistics without the edge tensor (tests/test_model_parity.py compares the two).

Shapes: clouds are (B, N, 3), features (B, N, C). The graph is built once on xyz (k neighbours,
self included), never recomputed in feature space.

Kernels (``model.kernels``). ``auto`` runs the CPU specialisations below on CPU tensors (the k-d tree
k-NN, sparse CSR sums and the packed-key ``torch.sparse.mm(..., reduce="amax")``, which PyTorch
implements for CSR on the CPU only) and the portable ones elsewhere; ``portable`` always runs the
portable ones: top-k k-NN on ``torch.cdist`` blocks, neighbour sums and maxima by gathering the
(B, N, k, C) neighbour tensor (``index_select``) and reducing it, backward passes by autograd or
``scatter_add``. Both compute the same quantities (tests/test_kernels.py).

Fused EdgeConv. A direct implementation gathers a (B, N, k, 2C) edge tensor and runs a 1×1 conv
on it: k times the FLOPs of a pointwise layer. Because the conv is linear,
``W [x_j − x_i; x_i] = W₁ x_j + (W₂ − W₁) x_i = a_j + b_i``: two pointwise matmuls on N points.
Batch-norm statistics over the B·N·k edges follow from per-point sums of the gathered a (and a²),
and since BN is a per-channel affine map followed by a monotone ReLU, ``max_j`` commutes with it:
the max over neighbours of ``relu(s (a_j + b_i) + c)`` is ``relu(s (max_j a_j + b_i) + c)`` where
s > 0, with min_j where s < 0. The result equals conv + BN + ReLU + max exactly, without the
2C-wide edge tensor or its matmul.

How the pieces are computed on the CPU fast path (all exact rearrangements, checked by
tests/test_model_parity.py):

- edge statistics: one autograd function (:class:`_EdgeMoments`) with a hand-written backward;
  the neighbour sums ``Σ_{j∈N(i)} a_j`` and their transpose ``Σ_{i: j∈N(i)} b_i`` are sparse
  CSR matmuls (MKL), the transposed adjacency is built once per graph;
- which neighbour attains the max: each value of ``s·a`` is widened (bf16 -> fp32, fp32 -> fp64)
  and the point's index is written into the freed low mantissa bits; the max over neighbours of
  these keys is one sparse CSR matmul with ``reduce="amax"`` on the adjacency (no (B·N·k, C)
  tensor; ``max(dim)`` with indices over a gathered tensor is ~10-20× slower on CPUs) and yields
  both the extreme value and its neighbour's index (:class:`_NeighbourExtreme`); the gradient is
  scattered back to the chosen neighbours, so only (B, N, C) tensors carry gradients. Where
  denormals are flushed to zero (the packed ±0 are denormals) an integer-key running max is used;
- the first layer (3 input channels) runs in fp32 even under autocast: its matmul is negligible,
  and ``a_j + b_i`` cancels most where neighbour offsets are small next to positions.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F


def compute_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype matmuls run in here: autocast's lower precision when it is on, else x's dtype."""
    if torch.is_autocast_enabled(x.device.type):
        return torch.get_autocast_dtype(x.device.type)
    return x.dtype


# --------------------------------------------------------------------------------------------
# The graph.


class NeighbourGraph(NamedTuple):
    """The static k-NN graph of a batch of clouds, shared by every EdgeConv layer."""

    idx: torch.Tensor  # (B, N, k) neighbour indices, self included
    flat: torch.Tensor  # (B·N·k,) the same indices into the flattened (B·N) points
    adj: torch.Tensor | None  # (B·N, B·N) sparse CSR adjacency, row i has ones at i's neighbours;
    #                           None: a graph for the portable kernels (no sparse tensors)
    indeg: torch.Tensor  # (B, N, 1) how many neighbourhoods each point belongs to
    adj_t: torch.Tensor | None = None  # adjᵀ as sparse CSR (for backward passes); None in inference

    @property
    def k(self) -> int:
        return self.idx.shape[-1]

    @property
    def fast(self) -> bool:
        """Whether the CPU fast path's kernels run on this graph (it has a sparse adjacency)."""
        return self.adj is not None


KERNELS = ("auto", "portable")


def fast_kernels(kernels: str, device: torch.device | str) -> bool:
    """Whether ``model.kernels`` selects the CPU fast path for tensors on ``device``."""
    if kernels not in KERNELS:
        raise ValueError(f"model.kernels = {kernels!r}; expected one of {', '.join(KERNELS)}")
    return kernels == "auto" and torch.device(device).type == "cpu"


_KNN_BLOCK = 16  # candidate blocks of the k-NN pre-selection


def knn(points: torch.Tensor, k: int, kernels: str = "auto") -> torch.Tensor:
    """Indices (B, N, k) of each point's k nearest neighbours in xyz, itself included (unordered).

    The fast path (CPU tensors, ``kernels="auto"``): a k-d tree (scipy's ``cKDTree``, on as many
    threads as torch uses), about twice as fast as the top-k below; otherwise :func:`knn_topk`.
    """
    if not fast_kernels(kernels, points.device) or k > points.shape[1]:
        return knn_topk(points, k)
    from scipy.spatial import cKDTree

    p = points.detach().to(torch.float64).numpy()
    out = np.empty((*p.shape[:2], k), dtype=np.int64)
    workers = torch.get_num_threads()
    for i in range(len(p)):
        out[i] = cKDTree(p[i]).query(p[i], k, workers=workers)[1].reshape(-1, k)
    return torch.from_numpy(out)


def knn_topk(points: torch.Tensor, k: int) -> torch.Tensor:
    """:func:`knn` by distances and top-k on any device (the portable k-NN).

    Distances are computed directly (``cdist`` without its matmul expansion ‖p‖² − 2pq + ‖q‖², whose
    cancellation, and TF32 on GPUs, would perturb near-ties). One cloud at a time (an (N, N) block of distances, not (B, N, N)). Exact two-stage selection:
    each row of distances is cut into blocks of ``_KNN_BLOCK``; the k blocks with the smallest
    minima contain k nearest neighbours (a block holding one of them has its minimum among the k
    smallest block minima), so the final top-k runs over k·block candidates instead of all N
    points (``topk`` dominates the cost of the graph).
    """
    B, N, _ = points.shape
    G = _KNN_BLOCK
    out = torch.empty(B, N, k, dtype=torch.long, device=points.device)
    with torch.autocast(device_type=points.device.type, enabled=False):
        p = points.to(torch.promote_types(points.dtype, torch.float32))
        for i in range(B):
            d = torch.cdist(p[i], p[i], compute_mode="donot_use_mm_for_euclid_dist")  # (N, N)
            if N % G or N // G < 2 * k:
                out[i] = d.topk(k, dim=-1, largest=False, sorted=False).indices
                continue
            block_min = d.view(N, N // G, G).amin(dim=-1)  # (N, N/G)
            blocks = block_min.topk(k, dim=-1, largest=False, sorted=False).indices  # (N, k)
            cand = (blocks.unsqueeze(-1) * G + torch.arange(G, device=d.device)).view(N, k * G)
            pick = d.gather(-1, cand).topk(k, dim=-1, largest=False, sorted=False).indices
            torch.gather(cand, -1, pick, out=out[i])
    return out


def _csr(rows: torch.Tensor, cols: torch.Tensor, n: int, device) -> torch.Tensor:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
        return torch.sparse_csr_tensor(rows, cols, torch.ones(cols.numel(), device=device), (n, n))


def build_graph(points: torch.Tensor, k: int, transpose: bool | None = None, kernels: str = "auto",
                sparse: bool = True) -> NeighbourGraph:
    """The k-NN graph of ``points`` (B, N, 3). On the fast path (:func:`fast_kernels`) it carries the
    sparse adjacency (unless ``sparse=False``) and, if ``transpose`` (default: whether grad is
    enabled), adjᵀ, which the backward pass of the fast edge statistics needs; a portable graph has
    neither."""
    B, N, _ = points.shape
    dev = points.device
    fast = fast_kernels(kernels, dev)
    idx = knn(points, k, kernels)  # (B, N, k)
    cols = (idx + (torch.arange(B, device=dev) * N).view(B, 1, 1)).reshape(-1)
    counts = torch.bincount(cols, minlength=B * N)
    if not (fast and sparse):
        return NeighbourGraph(idx, cols, None, counts.to(torch.float32).view(B, N, 1), None)
    rows = torch.arange(B * N + 1, device=dev) * k  # CSR row pointers: k entries a row
    adj = _csr(rows, cols, B * N, dev)
    if transpose is None:
        transpose = torch.is_grad_enabled()
    adj_t = None
    if transpose:
        order = torch.argsort(cols, stable=True)  # edges grouped by their neighbour j
        crow = torch.zeros(B * N + 1, dtype=torch.long, device=dev)
        torch.cumsum(counts, 0, out=crow[1:])
        adj_t = _csr(crow, torch.div(order, k, rounding_mode="floor"), B * N, dev)
    return NeighbourGraph(idx, cols, adj, counts.to(torch.float32).view(B, N, 1), adj_t)


def gather_neighbours(x: torch.Tensor, graph: NeighbourGraph) -> torch.Tensor:
    """x (B, N, C) -> neighbour features (B, N, k, C) (row copies, far faster than torch.gather)."""
    B, N, C = x.shape
    return x.reshape(B * N, C).index_select(0, graph.flat).view(B, N, graph.k, C)


# --------------------------------------------------------------------------------------------
# Fused EdgeConv.


class _EdgeMoments(torch.autograd.Function):
    """Σ z and Σ z² (C,) over all edges z_ij = a_j + b_i, in fp32, with a hand-written backward.

    Σ z = Σ_j indeg_j a_j + k Σ_i b_i;  Σ z² = Σ_j indeg_j a_j² + 2 Σ_i b_i (adj a)_i + k Σ_i b_i².
    """

    @staticmethod
    def forward(ctx, a, b, adj, adj_t, indeg, k: int):
        BN, C = a.shape
        acc = torch.promote_types(a.dtype, torch.float32)
        af, bf = a.to(acc), b.to(acc)
        w = indeg.view(1, BN).to(acc)
        s1 = adj.to(acc) @ af  # (BN, C): Σ_{j∈N(i)} a_j
        sum_z = (w @ af).view(C) + k * bf.sum(0)
        sum_z2 = (w @ (af * af)).view(C) + 2 * (bf * s1).sum(0) + k * (bf * bf).sum(0)
        ctx.save_for_backward(af, bf, s1, w)
        ctx.adj_t, ctx.k, ctx.dtypes = adj_t, k, (a.dtype, b.dtype)
        return sum_z, sum_z2

    @staticmethod
    def backward(ctx, g1, g2):
        af, bf, s1, w = ctx.saved_tensors
        k = ctx.k
        if ctx.adj_t is None:
            raise RuntimeError("EdgeConv backward needs the graph's transposed adjacency "
                               "(build_graph(..., transpose=True))")
        g1, g2 = g1.view(1, -1), g2.view(1, -1)
        ga = w.view(-1, 1) * (g1 + 2 * g2 * af) + (2 * g2) * (ctx.adj_t.to(bf.dtype) @ bf)  # ∂/∂a_j
        gb = k * g1 + (2 * g2) * (s1 + k * bf)  # ∂/∂b_i
        return ga.to(ctx.dtypes[0]), gb.to(ctx.dtypes[1]), None, None, None, None


def _edge_moments_portable(a: torch.Tensor, b: torch.Tensor, graph: NeighbourGraph):
    """:class:`_EdgeMoments` on any device, the same sums by gathering (autograd backward)."""
    acc = torch.promote_types(a.dtype, torch.float32)
    af, bf = a.to(acc), b.to(acc)  # (B, N, C)
    w = graph.indeg.to(acc)  # (B, N, 1)
    s1 = gather_neighbours(af, graph).sum(dim=2)  # (B, N, C): Σ_{j∈N(i)} a_j
    sum_z = (w * af).sum((0, 1)) + graph.k * bf.sum((0, 1))
    sum_z2 = (w * af * af).sum((0, 1)) + 2 * (bf * s1).sum((0, 1)) + graph.k * (bf * bf).sum((0, 1))
    return sum_z, sum_z2


def _order_keys(v: torch.Tensor) -> torch.Tensor:
    """Integer keys (B·N, C) of v (B, N, C) that order like v, with the point index in the low bits.

    bf16 values: int32 keys ``bits·2^16 + index`` (index < 2^16); fp16/fp32: int64 keys
    ``bits·2^32 + index`` (of the value widened to fp32). Sign-magnitude float bits become
    two's-complement order by flipping the magnitude bits of negative values (an involution:
    :func:`_key_values` undoes it). The fallback of :func:`_neighbour_max` when denormals are flushed.
    """
    B, N, C = v.shape
    if v.dtype == torch.bfloat16 and N <= (1 << 16):
        bits = v.float().view(torch.int32)  # the 16-bit pattern in the high half, zeros below
        bits = bits ^ ((bits >> 31) & 0x7FFF0000)
        pos = torch.arange(N, dtype=torch.int32, device=v.device).view(1, N, 1)
        return (bits | pos).view(B * N, C)
    bits = v.float().view(torch.int32)
    bits = (bits ^ ((bits >> 31) & 0x7FFFFFFF)).to(torch.int64)
    pos = torch.arange(N, dtype=torch.int64, device=v.device).view(1, N, 1)
    return ((bits << 32) | pos).view(B * N, C)


def _key_values(best: torch.Tensor) -> torch.Tensor:
    """The fp32 values encoded in keys from :func:`_order_keys`."""
    if best.dtype == torch.int32:
        bits = best & -65536
        return (bits ^ ((bits >> 31) & 0x7FFF0000)).view(torch.float32)
    bits = (best >> 32).to(torch.int32)
    return (bits ^ ((bits >> 31) & 0x7FFFFFFF)).view(torch.float32)


def _key_index(best: torch.Tensor) -> torch.Tensor:
    return (best & (0xFFFF if best.dtype == torch.int32 else 0xFFFFFFFF)).long()


_GROUP_BYTES = 4 << 20  # neighbour keys gathered per step of the running max (a few MB: cache-sized)


def _neighbour_max_keys(keys: torch.Tensor, graph: NeighbourGraph) -> torch.Tensor:
    """keys (B·N, C) -> (B·N, C): per point and channel, the largest key over its k neighbours."""
    BN, C = keys.shape
    k = graph.k
    # a running max over groups of g neighbours: buffers of g·B·N·C keys, never a (B·N·k, C) block
    g = max(1, min(k, _GROUP_BYTES // max(1, keys.numel() * keys.element_size())))
    by_rank = graph.flat.view(BN, k).t().contiguous()  # (k, B·N): the j-th neighbour of every point
    best = torch.empty_like(keys)
    buf = keys.new_empty(g, BN, C)
    part = torch.empty_like(keys) if g > 1 else None
    for j in range(0, k, g):
        n = min(g, k - j)
        blk = buf[:n]
        torch.index_select(keys, 0, by_rank[j:j + n].reshape(-1), out=blk.view(n * BN, C))
        if j == 0:
            torch.amax(blk, dim=0, out=best) if n > 1 else best.copy_(blk[0])
        elif n > 1:
            torch.amax(blk, dim=0, out=part)
            torch.maximum(best, part, out=best)
        else:
            torch.maximum(best, blk[0], out=best)
    return best


def _denormals_kept() -> bool:
    """False when denormals are flushed to zero (``torch.set_flush_denormal(True)``)."""
    return bool(torch.tensor([1e-40]).mul_(1.0).item() != 0.0)


def _float_keys(v: torch.Tensor) -> torch.Tensor:
    """Floats (B·N, C) that order like v (B, N, C) and carry the point index in their low bits.

    A bf16 value widened to fp32 has 16 zero mantissa bits, an fp32 value widened to fp64 has 29:
    the index goes there. It perturbs a value by less than one of its own ulps, so distinct values
    keep their order (ties go to one of the tied points), and the value is recovered exactly by
    clearing those bits. ±0 become denormals, which compare correctly unless denormals are flushed.
    """
    B, N, C = v.shape
    if v.dtype == torch.bfloat16 and N <= (1 << 16):
        pos = torch.arange(N, dtype=torch.int32, device=v.device).view(1, N, 1)
        return (v.float().view(torch.int32) | pos).view(torch.float32).view(B * N, C)
    pos = torch.arange(N, dtype=torch.int64, device=v.device).view(1, N, 1)
    return (v.double().view(torch.int64) | pos).view(torch.float64).view(B * N, C)


def _float_key_value_index(best: torch.Tensor):
    """(values, point indices) encoded in keys from :func:`_float_keys`."""
    if best.dtype == torch.float32:
        bits = best.view(torch.int32)
        return (bits & -65536).view(torch.float32), (bits & 0xFFFF).long()
    bits = best.view(torch.int64)
    low = (1 << 29) - 1
    return (bits & ~low).view(torch.float64), (bits & low)


def _neighbour_max(v: torch.Tensor, graph: NeighbourGraph, need_index: bool):
    """Per point and channel, the largest v (B, N, C) over the point's neighbours, and (if asked)
    the neighbour's point index (B, N, C): one sparse CSR max-reduction (``reduce="amax"``) over
    the packed keys of :func:`_float_keys`, or the integer-key running max where denormals are
    flushed to zero. On a portable graph (or for fp64) a gathered max (:func:`_neighbour_max_portable`)."""
    if not graph.fast or v.dtype not in (torch.bfloat16, torch.float16, torch.float32):
        return _neighbour_max_portable(v, graph, need_index)
    if _denormals_kept():
        keys = _float_keys(v)
        adj = graph.adj if keys.dtype == graph.adj.dtype else graph.adj.to(keys.dtype)
        value, index = _float_key_value_index(torch.sparse.mm(adj, keys, reduce="amax"))
    else:
        best = _neighbour_max_keys(_order_keys(v), graph)
        value, index = _key_values(best), (_key_index(best) if need_index else None)
    return value.view(v.shape).to(v.dtype), (index.view(v.shape) if need_index else None)


def _neighbour_max_portable(v: torch.Tensor, graph: NeighbourGraph, need_index: bool):
    """:func:`_neighbour_max` on any device: gather the (B, N, k, C) neighbour values, then max over k."""
    if not need_index:
        return gather_neighbours(v, graph).amax(dim=2), None
    best, j = gather_neighbours(v, graph).max(dim=2)  # j: the neighbour's rank (B, N, C)
    return best, torch.gather(graph.idx, 2, j)  # its point index


@torch.no_grad()
def argmax_neighbour(v: torch.Tensor, graph: NeighbourGraph) -> torch.Tensor:
    """For v (B, N, C): the point index (B, N, C) of each point's neighbour with the largest v per channel."""
    return _neighbour_max(v, graph, need_index=True)[1]


class _NeighbourExtreme(torch.autograd.Function):
    """a (B, N, C), sign (C,) of ±1 -> e (B, N, C), e_ic = a_jc for the neighbour j of i that
    maximises sign_c · a_jc: the max over neighbours where sign > 0, the min where sign < 0.
    The value comes out of the winning key itself (no gather); the gradient goes to that a_jc."""

    @staticmethod
    def forward(ctx, a, sign, graph):
        with torch.no_grad():
            s = sign.to(a.dtype)
            value, nbr = _neighbour_max(a * s, graph, need_index=ctx.needs_input_grad[0])
            if nbr is not None:
                ctx.save_for_backward(nbr)
            return value * s  # exact: a value times ±1

    @staticmethod
    def backward(ctx, grad):
        (nbr,) = ctx.saved_tensors
        return torch.zeros(nbr.shape, dtype=grad.dtype, device=grad.device).scatter_add_(1, nbr, grad), None, None


def _edge_stats(a: torch.Tensor, b: torch.Tensor, graph: NeighbourGraph):
    """Mean and (biased) variance (C,) of z_ij = a_j + b_i over all B·N·k edges, in fp32; and the edge count."""
    B, N, C = a.shape
    count = B * N * graph.k
    with torch.autocast(device_type=a.device.type, enabled=False):
        if graph.fast:
            s1, s2 = _EdgeMoments.apply(a.reshape(B * N, C), b.reshape(B * N, C), graph.adj,
                                        graph.adj_t, graph.indeg, graph.k)
        else:
            s1, s2 = _edge_moments_portable(a, b, graph)
        mean = s1 / count
        return mean, (s2 / count - mean * mean).clamp_min(0.0), count


def fused_edge_conv(x: torch.Tensor, graph: NeighbourGraph, w_nbr: torch.Tensor, w_ctr: torch.Tensor,
                    bn: nn.BatchNorm1d, training: bool) -> torch.Tensor:
    """EdgeConv (conv1×1 ``[x_j − x_i, x_i]`` with weights ``[w_nbr, w_ctr]``, BatchNorm ``bn`` over the edges,
    ReLU, max over the k neighbours) of x (B, N, C_in) -> (B, N, C_out), fused (see the module docstring).
    In ``training`` it uses the batch's edge statistics and updates ``bn``'s running ones, as ``bn`` would."""
    out_dtype = compute_dtype(x)
    # the first layer (xyz input) in fp32 whatever the autocast: see the module docstring
    dt = torch.promote_types(out_dtype, torch.float32) if x.shape[-1] <= 3 else out_dtype
    # W [x_j − x_i; x_i] = a_j + b_i with a = W_nbr x, b = (W_ctr − W_nbr) x
    w_a, w_b = w_nbr.to(dt), (w_ctr - w_nbr).to(dt)
    with torch.autocast(device_type=x.device.type, enabled=False):
        xd = x.to(dt)
        a, b = F.linear(xd, w_a), F.linear(xd, w_b)  # (B, N, C) each
        if training or not bn.track_running_stats:
            mean, var, count = _edge_stats(a, b, graph)
            if training and bn.track_running_stats:
                with torch.no_grad():
                    m = bn.momentum if bn.momentum is not None else 1.0 / float(bn.num_batches_tracked + 1)
                    bn.running_mean.lerp_(mean.detach(), m)
                    bn.running_var.lerp_(var.detach() * count / max(count - 1, 1), m)
                    bn.num_batches_tracked += 1
        else:
            mean, var = bn.running_mean, bn.running_var
        scale = bn.weight / torch.sqrt(var + bn.eps)  # (C,)
        shift = bn.bias - scale * mean
        # a at the neighbour attaining max_j (scale > 0) or min_j (scale < 0), per channel
        sign = torch.where(scale.detach() >= 0, 1.0, -1.0)
        extreme = _NeighbourExtreme.apply(a, sign, graph)  # (B, N, C), gradient to the chosen a_j
        y = torch.addcmul(shift.to(dt), extreme + b, scale.to(dt))
        return F.relu_(y).to(out_dtype)
