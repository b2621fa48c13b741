"""Pointwise heads on the cross-attended embedding ψ (B, N, C): residuals g_R and importance weights α."""

from __future__ import annotations

import torch
from torch import nn

from taxpose_cli.model.dgcnn import pointwise_mlp


class ResidualHead(nn.Module):
    """g_R (Eq. 10): ψ (B, N, C) -> δ (B, N, 3); MLP C→256→128→64 (conv+BN+ReLU), then linear to 3."""

    def __init__(self, dims: int = 512):
        super().__init__()
        self.mlp = pointwise_mlp([dims, 256, 128, 64])
        self.out = nn.Linear(64, 3)

    def forward(self, psi: torch.Tensor) -> torch.Tensor:
        return self.out(self.mlp(psi))


class WeightHead(nn.Module):
    """Importance logits (App. A.2): ψ (B, N, C) -> (B, N); MLP C→64→64→64→128→512, linear to 1."""

    def __init__(self, dims: int = 512):
        super().__init__()
        self.mlp = pointwise_mlp([dims, 64, 64, 64, 128, 512])
        self.out = nn.Linear(512, 1)

    def forward(self, psi: torch.Tensor) -> torch.Tensor:
        return self.out(self.mlp(psi)).squeeze(-1)


def normalise_weights(logits: torch.Tensor, mode: str, temperature: float = 0.1) -> torch.Tensor:
    """Per-point weights α (B, N) summing to 1 over each cloud, from logits (B, N).

    - ``l1_sigmoid``: σ(l) / Σ σ(l)   (the authors' place models)
    - ``softmax``:    softmax(σ(l) / τ) (the authors' grasp models; τ = ``temperature``)
    - ``uniform``:    1 / N           (the "unweighted SVD" ablation, App. F.1.1 item 3)
    """
    logits = logits.float()
    if mode == "l1_sigmoid":
        s = torch.sigmoid(logits)
        return s / s.sum(dim=-1, keepdim=True).clamp_min(1e-12)
    if mode == "softmax":
        return torch.softmax(torch.sigmoid(logits) / temperature, dim=-1)
    if mode == "uniform":
        return torch.full_like(logits, 1.0 / logits.shape[-1])
    raise ValueError(f"unknown weight normalisation {mode!r}")
