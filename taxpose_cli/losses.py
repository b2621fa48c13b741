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
