"""Cross-object attention (App. C): DCP's Transformer, one per direction, and the MLP ablation.

For the direction A -> B the encoder runs self-attention over B's embedding, the decoder runs
self-attention over A's, then cross-attention (queries from A, keys/values from the encoder
output), then a feed-forward layer; pre-norm residual sublayers, 4 heads, feed-forward 1024.
Its output T(φ_A, φ_B) is added to the embedding: ψ_A = φ_A + T(φ_A, φ_B).

The cross-attention's softmax(Q Kᵀ/√d_k), averaged over heads, is returned: these are the
soft-correspondence weights w_ij of Eq. 11. All other attentions use the fused kernel
(``scaled_dot_product_attention``), which never forms the weights.

Speed notes. Q/K/V projections that read the same input run as one matmul on the concatenated
weights (the parameters stay the separate ``q``, ``k``, ``v`` Linears); the cross-attention's
1/√d_k is folded into the query projection; residual sums are written into the sublayer's fresh
output instead of a new tensor. The explicit attention (:class:`_AttentionWithWeights`) works
one (batch element, head) at a time, so each (N, M) block of scores stays cache-sized; its
backward recomputes the probabilities instead of keeping a (B, H, N, M) tensor alive between
the passes; the head average is accumulated in fp32, and its gradient joins the per-head one
inside the same backward.
"""

from __future__ import annotations

import math

import torch
from torch import nn
import torch.nn.functional as F


class _AttentionWithWeights(torch.autograd.Function):
    """softmax(q kᵀ) v per head, and the head-averaged probabilities (B, N, M) in fp32 (or q's dtype if wider).

    q (B, H, N, d) is already scaled by 1/√d; k, v (B, H, M, d); all contiguous, in one dtype.
    The probabilities are computed in that dtype (bf16 under autocast), as an explicit softmax
    would. One (batch element, head) at a time: each (N, M) block stays cache-sized; the backward
    recomputes it rather than keeping (B, H, N, M) probabilities alive between the passes.
    """

    @staticmethod
    def forward(ctx, q, k, v):
        B, H, N, d = q.shape
        M = k.shape[2]
        y = torch.empty(B, H, N, d, dtype=q.dtype, device=q.device)
        w = torch.empty(B, N, M, dtype=torch.promote_types(q.dtype, torch.float32), device=q.device)
        for b in range(B):
            for h in range(H):
                p = torch.softmax(torch.mm(q[b, h], k[b, h].t()), dim=-1)  # (N, M)
                torch.mm(p, v[b, h], out=y[b, h])
                if h == 0:  # the head sum, accumulated in fp32
                    w[b].copy_(p)
                else:
                    w[b].add_(p)
        w.mul_(1.0 / H)
        ctx.save_for_backward(q, k, v)
        ctx.set_materialize_grads(False)  # an unused output gets None, not a zero tensor
        return y, w

    @staticmethod
    def backward(ctx, dy, dw):
        q, k, v = ctx.saved_tensors
        B, H, N, d = q.shape
        dq, dk, dv = (torch.empty(t.shape, dtype=t.dtype, device=t.device) for t in (q, k, v))
        dy = dy.to(q.dtype).contiguous() if dy is not None else q.new_zeros(q.shape)
        for b in range(B):
            dwb = None if dw is None else dw[b].to(q.dtype)  # ∂/∂(head sum); each head gets dw / H
            for h in range(H):
                p = torch.softmax(torch.mm(q[b, h], k[b, h].t()), dim=-1)  # recomputed (N, M)
                torch.mm(p.t(), dy[b, h], out=dv[b, h])
                if dwb is None:
                    dp = torch.mm(dy[b, h], v[b, h].t())
                else:  # dp = dy vᵀ + dw / H
                    dp = torch.addmm(dwb, dy[b, h], v[b, h].t(), beta=1.0 / H)
                ds = torch._softmax_backward_data(dp, p, -1, q.dtype)
                torch.mm(ds, k[b, h], out=dq[b, h])
                torch.mm(ds.t(), q[b, h], out=dk[b, h])
        return dq, dk, dv


def attention_with_weights(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor):
    """(y (B, H, N, d), head-averaged weights (B, N, M) fp32) for pre-scaled q (B, H, N, d)."""
    dt = torch.promote_types(torch.promote_types(q.dtype, k.dtype), v.dtype)
    q, k, v = (t.to(dt).contiguous() for t in (q, k, v))  # (B, H, ·, d) blocks for the batched matmuls
    return _AttentionWithWeights.apply(q, k, v)


def attention_carrying(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, carry: torch.Tensor):
    """(y (B, H, N, d), carried (B, N, c) fp32): attention, and the head-averaged weights applied to ``carry``.

    carried = mean_h softmax(q_h k_hᵀ/√d) · carry, for per-key values carry (B, M, c) (the soft
    correspondences of Eq. 5/11 when carry holds the other cloud's points), without forming the (B, N, M)
    weights: ``carry`` rides along as extra value channels of the fused kernel. Those channels must
    match q and k in width, so q and k are zero-padded (which leaves q kᵀ unchanged). Under bf16 the carry
    goes in as a bf16 value and its bf16 remainder (hi + lo), so its own rounding drops out; the kernel's
    outputs are bf16, so each carried sum is still rounded once to bf16 (about 0.4 % of the cloud's extent):
    no farther from fp32 than the explicit bf16 weights are (tests/test_model.py).
    """
    B, H, M, d = k.shape
    dt = torch.promote_types(torch.promote_types(q.dtype, k.dtype), v.dtype)
    carry = carry.to(torch.promote_types(carry.dtype, torch.float32))
    parts = [carry.to(dt)]
    if dt.itemsize < 4:
        parts.append((carry - parts[0].to(carry.dtype)).to(dt))
    c = carry.shape[-1]
    extra = c * len(parts)
    pad = extra + (-(d + extra)) % 8
    ext = torch.cat([v.to(dt)] + [t.unsqueeze(1).expand(B, H, M, c) for t in parts]
                    + ([v.new_zeros(B, H, M, pad - extra, dtype=dt)] if pad > extra else []), -1)
    out = F.scaled_dot_product_attention(F.pad(q.to(dt), (0, pad)), F.pad(k.to(dt), (0, pad)), ext,
                                         scale=1.0 / math.sqrt(d))
    carried = sum(out[..., d + i * c:d + (i + 1) * c].to(carry.dtype) for i in range(len(parts)))
    return out[..., :d], carried.mean(dim=1)


class MultiHeadAttention(nn.Module):
    def __init__(self, dims: int, heads: int):
        super().__init__()
        if dims % heads:
            raise ValueError(f"emb_dims {dims} is not divisible by {heads} heads")
        self.heads, self.d_k = heads, dims // heads
        self.q, self.k, self.v, self.out = (nn.Linear(dims, dims) for _ in range(4))

    def _proj(self, mods: tuple[nn.Linear, ...], x: torch.Tensor, scale: float = 1.0):
        """x (B, N, C) through the Linears ``mods`` as one matmul -> (len(mods), B, H, N, d_k) views.

        ``scale`` multiplies the first Linear's output (folded into its weight and bias)."""
        ws, bs = [m.weight for m in mods], [m.bias for m in mods]
        if scale != 1.0:
            ws[0], bs[0] = ws[0] * scale, bs[0] * scale
        if len(mods) > 1:
            ws, bs = [torch.cat(ws)], [torch.cat(bs)]
        y = F.linear(x, ws[0], bs[0])  # (B, N, len·C)
        B, N, _ = y.shape
        return y.view(B, N, len(mods), self.heads, self.d_k).permute(2, 0, 3, 1, 4)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, need_weights: bool = False,
                carry: torch.Tensor | None = None):
        """x (B, N, C) attends to memory (B, M, C) -> (B, N, C), and in the second place the head-averaged
        weights (B, N, M) if ``need_weights``, else those weights applied to ``carry`` (B, M, c) if given
        (:func:`attention_carrying`), else None."""
        extra = None
        if need_weights:
            (q,) = self._proj((self.q,), x, scale=1.0 / math.sqrt(self.d_k))
            k, v = self._proj((self.k, self.v), memory)
            y, extra = attention_with_weights(q, k, v)  # (B, H, N, d), (B, N, M) fp32 (Eq. 11)
        elif carry is not None:
            (q,) = self._proj((self.q,), x)
            k, v = self._proj((self.k, self.v), memory)
            y, extra = attention_carrying(q, k, v, carry)  # (B, H, N, d), (B, N, c) fp32
        else:
            if memory is x:
                q, k, v = self._proj((self.q, self.k, self.v), x)
            else:
                (q,) = self._proj((self.q,), x)
                k, v = self._proj((self.k, self.v), memory)
            y = F.scaled_dot_product_attention(q, k, v)
        B, H, N, d = y.shape
        return self.out(y.transpose(1, 2).reshape(B, N, H * d)), extra


def _residual(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """x + y, written into y (a fresh Linear output that nothing saved) when the dtypes allow."""
    return y.add_(x) if y.dtype == torch.promote_types(x.dtype, y.dtype) else x + y


class FeedForward(nn.Sequential):
    def __init__(self, dims: int, ff_dims: int):
        super().__init__(nn.Linear(dims, ff_dims), nn.ReLU(), nn.Linear(ff_dims, dims))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self[2](F.relu_(self[0](x)))


class EncoderBlock(nn.Module):
    def __init__(self, dims: int, heads: int, ff_dims: int):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dims), nn.LayerNorm(dims)
        self.attn, self.ff = MultiHeadAttention(dims, heads), FeedForward(dims, ff_dims)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = _residual(x, self.attn(h, h)[0])
        return _residual(x, self.ff(self.norm2(x)))


class DecoderBlock(nn.Module):
    def __init__(self, dims: int, heads: int, ff_dims: int):
        super().__init__()
        self.norm1, self.norm2, self.norm3 = (nn.LayerNorm(dims) for _ in range(3))
        self.self_attn = MultiHeadAttention(dims, heads)
        self.cross_attn = MultiHeadAttention(dims, heads)
        self.ff = FeedForward(dims, ff_dims)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, carry: torch.Tensor | None = None):
        """-> (out, the cross-attention's weights, or with ``carry`` those weights applied to it)."""
        h = self.norm1(x)
        x = _residual(x, self.self_attn(h, h)[0])
        y, extra = self.cross_attn(self.norm2(x), memory, need_weights=carry is None, carry=carry)
        x = _residual(x, y)
        return _residual(x, self.ff(self.norm3(x))), extra


class CrossObjectTransformer(nn.Module):
    """g_T for one direction: (φ_A (B, N, C), φ_B (B, M, C)) -> (T(φ_A, φ_B) (B, N, C), w (B, N, M)), or,
    given ``carry`` (B, M, c), (T(φ_A, φ_B), w · carry (B, N, c)) without forming w."""

    def __init__(self, dims: int = 512, heads: int = 4, ff_dims: int = 1024):
        super().__init__()
        self.encoder = EncoderBlock(dims, heads, ff_dims)
        self.decoder = DecoderBlock(dims, heads, ff_dims)
        self.enc_norm, self.dec_norm = nn.LayerNorm(dims), nn.LayerNorm(dims)

    def forward(self, phi_a: torch.Tensor, phi_b: torch.Tensor, carry: torch.Tensor | None = None):
        memory = self.enc_norm(self.encoder(phi_b))  # (B, M, C)
        y, extra = self.decoder(phi_a, memory, carry)  # (B, N, C), (B, N, M) | (B, N, c)
        return self.dec_norm(y), extra


class MLPCross(nn.Module):
    """Ablation (App. F.1.1, item 5): a 3-layer pointwise MLP (hidden 256, ReLU) instead of g_T.

    It sees only its own object's embedding, so it returns no attention weights; the model then
    takes correspondences from the embedding dot-product (Eq. 12).
    """

    def __init__(self, dims: int = 512, hidden: int = 256):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dims, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, dims))

    def forward(self, phi_a: torch.Tensor, phi_b: torch.Tensor, carry: torch.Tensor | None = None):
        return self.mlp(phi_a), None
