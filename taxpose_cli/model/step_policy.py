"""The end-to-end baselines' step policy (App. G.2.4: E2E BC, E2E DAgger): one incremental 6-DoF step.

A PointNet++ (the Goal Flow network's set abstractions, the same widths: ``[goal_flow]``) sees the action and
the anchor clouds together, each point tagged "is action" (and with the goal's one-hot code when
goal-conditioned), and its global feature is mapped by an MLP to one step: a translation ``t`` (xyz) and a
rotation quaternion ``q`` (x, y, z, w; normalised, the identity at zero output). The step turns the action
about its own centroid ``c`` and moves it::

    p' = R(q) (p − c) + c + t            i.e. T_step = [[R, c + t − R c], [0, 1]]

Both clouds are shifted by the action's mean before the network, as Goal Flow's, so the step is equivariant
to a translation of the whole scene. Rolled out (``policy.max_steps`` > 0, :mod:`taxpose_cli.inference`),
the steps compose into the final pose, which is what the benchmark scores.

The result is a :class:`taxpose_cli.model.taxpose.Prediction` (T_ab = the step) so that the core's trainer
drives it on a dataset of expert steps (``taxpose data trajectories``), with :func:`step_loss`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn

from taxpose_cli.losses import LossTerms
from taxpose_cli.model.goal_flow import GoalFlowConfig, point_features, set_abstractions
from taxpose_cli.model.taxpose import Prediction
from taxpose_cli.se3 import invert, transform_points

POLICY_LABELS = ("", "e2e-bc", "e2e-dagger", "traj-flow")


@dataclass
class PolicyConfig:
    """How a step policy is rolled out (``max_steps`` = 0: the model predicts the goal in one shot)."""

    max_steps: int = 0  # steps of a rollout; > 0 marks a step policy (E2E BC / DAgger, Trajectory Flow)
    stop_m: float = 0.002  # a step moving the centroid less than this ...
    stop_deg: float = 0.5  # ... and turning less than this ends the rollout
    label: str = ""  # what trained it (results name it): e2e-bc, e2e-dagger, traj-flow; "" for one-shot models

    def __post_init__(self):
        if self.max_steps < 0:
            raise ValueError(f"policy.max_steps = {self.max_steps}; expected ≥ 0 (0 = one shot)")
        for name in ("stop_m", "stop_deg"):
            if not (getattr(self, name) >= 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"policy.{name} = {getattr(self, name)}; expected ≥ 0")
        if self.label not in POLICY_LABELS:
            raise ValueError(f"policy.label = {self.label!r}; expected one of {', '.join(POLICY_LABELS[1:])} or ''")

    def to_dict(self) -> dict:
        return asdict(self)


def quaternion_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) in (x, y, z, w) order (normalised here)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(*q.shape[:-1], 3, 3)


def step_transform(t: torch.Tensor, q: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """T (B, 4, 4) of a step: turn by R(q) about the centroid c (B, 3), then move by t (B, 3)."""
    R = quaternion_matrix(q)
    T = torch.eye(4, dtype=t.dtype, device=t.device).repeat(t.shape[0], 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3] = c + t - (R @ c.unsqueeze(-1)).squeeze(-1)
    return T


class StepPose(nn.Module):
    """PointNet++ global feature → MLP → one step (xyz + quaternion)."""

    def __init__(self, cfg: GoalFlowConfig | None = None):
        super().__init__()
        self.cfg = c = cfg or GoalFlowConfig()
        wg = c.global_width
        self.sa1, self.sa2, self.sa3 = set_abstractions(c)  # Goal Flow's encoder, up to its global feature
        h = c.head_width
        self.head = nn.Sequential(nn.Linear(wg, 2 * h), nn.GroupNorm(math.gcd(8, 2 * h), 2 * h), nn.ReLU(inplace=True),
                                  nn.Linear(2 * h, h), nn.ReLU(inplace=True), nn.Linear(h, 7))
        nn.init.zeros_(self.head[-1].weight)  # starts at the identity step
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, P_a: torch.Tensor, P_b: torch.Tensor, goal=None) -> Prediction:
        B, N, _ = P_a.shape
        M = P_b.shape[1]
        c = P_a.mean(dim=1)  # (B, 3)
        xyz = torch.cat([P_a, P_b], dim=1) - c.unsqueeze(1)
        feat = point_features(self.cfg.num_goals, P_a, P_b, goal)
        xyz1, f1 = self.sa1(xyz, feat)
        xyz2, f2 = self.sa2(xyz1, f1)
        _, f3 = self.sa3(xyz2, f2)  # (B, 1, wg)
        out = self.head(f3[:, 0]).float()  # (B, 7)
        with torch.autocast(device_type=P_a.device.type, enabled=False):
            t = out[:, :3]
            q = out[:, 3:] + out.new_tensor([0.0, 0.0, 0.0, 1.0])
            T = step_transform(t, q, c.float())
            P_a32, P_b32 = P_a.float(), P_b.float()
            V_a = transform_points(T, P_a32)
            V_b = transform_points(invert(T), P_b32)
        zero = P_a32.new_zeros(1, 1, 1)
        return Prediction(T, V_a, V_b, P_a32.new_full((B, N), 1.0 / N), P_a32.new_full((B, M), 1.0 / M),
                          zero.expand(B, N, M), zero.expand(B, M, N))


def step_loss(pred: Prediction, T_gt: torch.Tensor, P_a: torch.Tensor, P_b: torch.Tensor | None = None,
              cfg=None) -> LossTerms:
    """‖T̂ P_A − T* P_A‖² (mean squared point displacement of the step, the points' own scale: a wrong turn costs
    what it moves the object) as LossTerms: ``total`` = ``disp``; ``corr`` and ``cons`` are 0."""
    P_a, T_gt = P_a.float(), T_gt.float()
    err = ((transform_points(pred.T_ab.float(), P_a) - transform_points(T_gt, P_a)) ** 2).sum(dim=-1).mean()
    zero = torch.zeros((), device=P_a.device)
    return LossTerms(err, err.detach(), zero, zero)
