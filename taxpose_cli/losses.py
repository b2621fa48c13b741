"""The training losses of App. E.1 (Eq. 16–18), combined as in Eq. 22.

Each term is the mean over points of the squared point distance, averaged over the batch
(the authors sum instead of averaging; with Adam only the relative weights matter, and means
keep the learning rate independent of batch size and point count). Both directions count
equally: the A term moves the action's points with T_AB, the B term moves the anchor's points
with T_AB⁻¹.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from taxpose_cli.se3 import invert, transform_points


@dataclass
class LossConfig:
    """Weights of Eq. 22: L = disp·L_disp + cons·L_cons + corr·L_corr (the paper's λ1 = cons, λ2 = corr)."""

    disp: float = 1.0  # point displacement loss, Eq. 16 (Table 6 "No L_disp": 0)
    cons: float = 0.1  # correspondence consistency loss, Eq. 18 (λ1)
    corr: float = 1.0  # direct correspondence loss, Eq. 17 (λ2)

    def __post_init__(self):
        for name in ("disp", "cons", "corr"):
            if getattr(self, name) < 0:
                raise ValueError(f"loss.{name} = {getattr(self, name)}; expected ≥ 0")


class LossTerms(NamedTuple):
    total: torch.Tensor
    disp: torch.Tensor
    corr: torch.Tensor
    cons: torch.Tensor


def _sq(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Mean over batch and points of the squared distance between (B, N, 3) clouds."""
    return ((x - y) ** 2).sum(dim=-1).mean()


def displacement_loss(T_pred, T_gt, P_a, P_b) -> torch.Tensor:
    """L_disp (Eq. 16): ‖T̂ P_A − T P_A‖² + ‖T̂⁻¹ P_B − T⁻¹ P_B‖²."""
    return (_sq(transform_points(T_pred, P_a), transform_points(T_gt, P_a))
            + _sq(transform_points(invert(T_pred), P_b), transform_points(invert(T_gt), P_b)))


def correspondence_loss(V_a, V_b, T_gt, P_a, P_b) -> torch.Tensor:
    """L_corr (Eq. 17): ‖Ṽ_A − T P_A‖² + ‖Ṽ_B − T⁻¹ P_B‖², on the full corrected flow."""
    return _sq(V_a, transform_points(T_gt, P_a)) + _sq(V_b, transform_points(invert(T_gt), P_b))


def consistency_loss(V_a, V_b, T_pred, P_a, P_b) -> torch.Tensor:
    """L_cons (Eq. 18): ‖Ṽ_A − T̂ P_A‖² + ‖Ṽ_B − T̂⁻¹ P_B‖², with T̂ detached (a target, not a path)."""
    T_pred = T_pred.detach()
    return _sq(V_a, transform_points(T_pred, P_a)) + _sq(V_b, transform_points(invert(T_pred), P_b))


def taxpose_loss(pred, T_gt: torch.Tensor, P_a: torch.Tensor, P_b: torch.Tensor, cfg: LossConfig) -> LossTerms:
    """L_net (Eq. 22) for a :class:`~taxpose_cli.model.taxpose.Prediction` and ground truth T_AB (B, 4, 4)."""
    P_a, P_b, T_gt = P_a.float(), P_b.float(), T_gt.float()
    disp = displacement_loss(pred.T_ab, T_gt, P_a, P_b)
    corr = correspondence_loss(pred.V_a, pred.V_b, T_gt, P_a, P_b)
    cons = consistency_loss(pred.V_a, pred.V_b, pred.T_ab, P_a, P_b)
    total = cfg.disp * disp + cfg.cons * cons + cfg.corr * corr
    return LossTerms(total, disp.detach(), corr.detach(), cons.detach())


def weighted_infonce(phi: torch.Tensor, psi: torch.Tensor, points: torch.Tensor,
                     lam: float = 10.0, tau: float = 0.1) -> torch.Tensor:
    """The weighted contrastive pretraining loss L_wc (App. E.2, Eq. 19–21), mean over points and batch.

    phi (B, N, C): embedding of a cloud; psi (B, N, C): embedding of the same points after a random
    SE(3) transform; points (B, N, 3): the cloud. Features are L2-normalised per point and similarities
    divided by the temperature τ (as the authors do). The logit of a negative pair (i, j ≠ i) is scaled
    by d_ij = tanh(λ‖p_i − p_j‖) / μ with μ the largest such value of the cloud (Eq. 20–21), so that
    near neighbours, which are legitimately similar, are pushed apart less; the positive keeps weight 1.
    """
    phi = torch.nn.functional.normalize(phi.float(), dim=-1)
    psi = torch.nn.functional.normalize(psi.float(), dim=-1)
    sim = phi @ psi.transpose(1, 2) / tau  # (B, N, N): φ_iᵀψ_j / τ
    dist = torch.cdist(points.float(), points.float())  # (B, N, N)
    d = torch.tanh(lam * dist)
    d = d / d.amax(dim=(1, 2), keepdim=True).clamp_min(1e-12)  # Eq. 21: μ = max tanh(λ‖p_i − p_j‖)
    eye = torch.eye(points.shape[1], dtype=torch.bool, device=points.device)
    d = torch.where(eye, torch.ones_like(d), d)  # Eq. 20: 1 on the diagonal
    logits = d * sim
    target = torch.arange(points.shape[1], device=points.device).expand(points.shape[0], -1)
    return torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), target.reshape(-1))
