"""Cross-object attention (App. C): DCP's Transformer, one per direction, and the MLP ablation.

For the direction A -> B the encoder runs self-attention over B's embedding, the decoder runs
self-attention over A's, then cross-attention (queries from A, keys/values from the encoder
output), then a feed-forward layer; pre-norm residual sublayers, 4 heads, feed-forward 1024.
Its output T(φ_A, φ_B) is added to the embedding: ψ_A = φ_A + T(φ_A, φ_B).

The cross-attention's softmax(Q Kᵀ/√d_k), averaged over heads, is returned: these are the
soft-correspondence weights w_ij of Eq. 11. All other attentions use the fused kernel
(``scaled_dot_product_attention``), which never forms the weights.
"""

from __future__ import annotations

import math

import torch
from torch import nn
import torch.nn.functional as F


class MultiHeadAttention(nn.Module):
    def __init__(self, dims: int, heads: int):
        super().__init__()
        if dims % heads:
            raise ValueError(f"emb_dims {dims} is not divisible by {heads} heads")
        self.heads, self.d_k = heads, dims // heads
        self.q, self.k, self.v, self.out = (nn.Linear(dims, dims) for _ in range(4))

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        B, N, _ = x.shape
        return x.reshape(B, N, self.heads, self.d_k).transpose(1, 2)  # (B, H, N, d_k)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, need_weights: bool = False):
        """x (B, N, C) attends to memory (B, M, C) -> (B, N, C) [, weights (B, N, M) head-averaged]."""
        q, k, v = self._split(self.q(x)), self._split(self.k(memory)), self._split(self.v(memory))
        if need_weights:
            scores = (q * (1.0 / math.sqrt(self.d_k))) @ k.transpose(-1, -2)  # (B, H, N, M)
            attn = torch.softmax(scores, dim=-1)  # in the compute dtype (bf16 under autocast)
            y = attn @ v
            weights = attn.mean(dim=1, dtype=torch.float32)  # (B, N, M) head average (Eq. 11)
        else:
            y, weights = F.scaled_dot_product_attention(q, k, v), None
        B, H, N, d = y.shape
        return self.out(y.transpose(1, 2).reshape(B, N, H * d)), weights


class FeedForward(nn.Sequential):
    def __init__(self, dims: int, ff_dims: int):
        super().__init__(nn.Linear(dims, ff_dims), nn.ReLU(), nn.Linear(ff_dims, dims))


class EncoderBlock(nn.Module):
    def __init__(self, dims: int, heads: int, ff_dims: int):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dims), nn.LayerNorm(dims)
        self.attn, self.ff = MultiHeadAttention(dims, heads), FeedForward(dims, ff_dims)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, h)[0]
        return x + self.ff(self.norm2(x))


class DecoderBlock(nn.Module):
    def __init__(self, dims: int, heads: int, ff_dims: int):
        super().__init__()
        self.norm1, self.norm2, self.norm3 = (nn.LayerNorm(dims) for _ in range(3))
        self.self_attn = MultiHeadAttention(dims, heads)
        self.cross_attn = MultiHeadAttention(dims, heads)
        self.ff = FeedForward(dims, ff_dims)

    def forward(self, x: torch.Tensor, memory: torch.Tensor):
        h = self.norm1(x)
        x = x + self.self_attn(h, h)[0]
        y, weights = self.cross_attn(self.norm2(x), memory, need_weights=True)
        x = x + y
        return x + self.ff(self.norm3(x)), weights


class CrossObjectTransformer(nn.Module):
    """g_T for one direction: (φ_A (B, N, C), φ_B (B, M, C)) -> (T(φ_A, φ_B) (B, N, C), w (B, N, M))."""

    def __init__(self, dims: int = 512, heads: int = 4, ff_dims: int = 1024):
        super().__init__()
        self.encoder = EncoderBlock(dims, heads, ff_dims)
        self.decoder = DecoderBlock(dims, heads, ff_dims)
        self.enc_norm, self.dec_norm = nn.LayerNorm(dims), nn.LayerNorm(dims)

    def forward(self, phi_a: torch.Tensor, phi_b: torch.Tensor):
        memory = self.enc_norm(self.encoder(phi_b))  # (B, M, C)
        y, weights = self.decoder(phi_a, memory)  # (B, N, C), (B, N, M)
        return self.dec_norm(y), weights


class MLPCross(nn.Module):
    """Ablation (App. F.1.1, item 5): a 3-layer pointwise MLP (hidden 256, ReLU) instead of g_T.

    It sees only its own object's embedding, so it returns no attention weights; the model then
    takes correspondences from the embedding dot-product (Eq. 12).
    """

    def __init__(self, dims: int = 512, hidden: int = 256):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dims, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, dims))

    def forward(self, phi_a: torch.Tensor, phi_b: torch.Tensor):
        return self.mlp(phi_a), None
