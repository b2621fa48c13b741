"""The Goal Flow baseline (App. G.2.4): one dense flow from the action's start to its goal, then an SVD.

A PointNet++ (single-scale grouping, segmentation layout) sees the action and the anchor clouds together,
each point tagged with a one-hot "is action" feature (and the goal's one-hot code, if goal-conditioned), and
predicts a 3D flow for every action point; the cross-pose is the rigid transform best fitting
P_A -> P_A + flow (unweighted SVD)::

    [P_A; P_B] (N+M, 3) ─ centre on mean(P_A) ─ SA1 (FPS, ball query, MLP, max) ─ SA2 ─ SA global ─┐
          features [is_action, goal]           FP1 ◄─ FP2 ◄─ FP3 (inverse-distance interpolation) ◄┘
    FP1[:N] ─ head ─ flow (N, 3);  V_A = P_A + flow;  T_AB = weighted_svd(P_A, V_A)   (uniform weights)

Both clouds are shifted by the action's mean before the network, so the flow is invariant and T_AB
equivariant to a translation of the whole scene (the paper's baseline is not; this one is, by design).
The result is a :class:`taxpose_cli.model.taxpose.Prediction` so that the core's trainer can drive it:
the B-side fields are filled consistently (V_B = T_AB⁻¹ P_B, uniform weights, zero attention: stride-0
views of one zero, no memory) and the loss is :func:`goal_flow_loss`, the flow MSE ‖V_A − T_gt P_A‖².
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn

from taxpose_cli.losses import LossTerms
from taxpose_cli.model.taxpose import Prediction
from taxpose_cli.se3 import invert, transform_points
from taxpose_cli.svd import weighted_svd


@dataclass
class GoalFlowConfig:
    """Architecture of the Goal Flow network (defaults: PointNet++ SSG widths, radii for metre-scale scenes).

    Scalar fields only, so that ``--set goal_flow.sa1_radius=0.3`` works like every other setting.
    """

    sa1_npoint: int = 512  # centres of the first set abstraction (farthest-point sampled)
    sa1_radius: float = 0.2  # its ball-query radius, metres
    sa1_nsample: int = 32  # neighbours per ball
    sa1_width: int = 128  # its MLP: width/2, width/2, width
    sa2_npoint: int = 128
    sa2_radius: float = 0.4
    sa2_nsample: int = 64
    sa2_width: int = 256
    global_width: int = 1024  # the global set abstraction's MLP: width/4, width/2, width
    fp_width: int = 256  # feature propagation widths: (w, w), (w, w/2), (w/2, w/2, w/2)
    head_width: int = 128  # per-point head: conv to head_width, then to 3
    num_goals: int = 0  # > 0: goal-conditioned, the goal's one-hot code is a per-point input feature

    def __post_init__(self):
        for name in ("sa1_npoint", "sa1_nsample", "sa1_width", "sa2_npoint", "sa2_nsample", "sa2_width",
                     "global_width", "fp_width", "head_width"):
            if getattr(self, name) < 1:
                raise ValueError(f"goal_flow.{name} = {getattr(self, name)}; expected a positive integer")
        for name in ("sa1_width", "sa2_width", "fp_width"):
            if getattr(self, name) < 2:
                raise ValueError(f"goal_flow.{name} = {getattr(self, name)}; expected ≥ 2")
        if self.global_width < 4:
            raise ValueError(f"goal_flow.global_width = {self.global_width}; expected ≥ 4")
        for name in ("sa1_radius", "sa2_radius"):
            if not getattr(self, name) > 0:
                raise ValueError(f"goal_flow.{name} = {getattr(self, name)}; expected > 0")
        if self.sa2_npoint > self.sa1_npoint:
            raise ValueError(f"goal_flow.sa2_npoint = {self.sa2_npoint} exceeds sa1_npoint = {self.sa1_npoint}")
        if self.num_goals < 0:
            raise ValueError(f"goal_flow.num_goals = {self.num_goals}; expected ≥ 0")

    def to_dict(self) -> dict:
        return asdict(self)


def farthest_points(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """Indices (B, npoint) of a farthest-point sample of xyz (B, K, 3), starting at point 0 (deterministic)."""
    B, K, _ = xyz.shape
    npoint = min(npoint, K)
    idx = torch.zeros(B, npoint, dtype=torch.long, device=xyz.device)
    dist = torch.full((B, K), float("inf"), device=xyz.device, dtype=xyz.dtype)
    cur = torch.zeros(B, dtype=torch.long, device=xyz.device)
    ar = torch.arange(B, device=xyz.device)
    for j in range(npoint):
        idx[:, j] = cur
        d = ((xyz - xyz[ar, cur].unsqueeze(1)) ** 2).sum(-1)  # (B, K)
        dist = torch.minimum(dist, d)
        cur = dist.argmax(dim=1)
    return idx


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, K, C) indexed by idx (B, ...) -> (B, ..., C)."""
    B = x.shape[0]
    flat = idx.reshape(B, -1)
    out = torch.gather(x, 1, flat.unsqueeze(-1).expand(-1, -1, x.shape[-1]))
    return out.reshape(*idx.shape, x.shape[-1])


def ball_query(xyz: torch.Tensor, centres: torch.Tensor, radius: float, nsample: int) -> torch.Tensor:
    """Indices (B, S, nsample) of up to ``nsample`` points of xyz (B, K, 3) within ``radius`` of each centre
    (B, S, 3), in index order; short balls repeat their first point (each centre is one of the points)."""
    K = xyz.shape[1]
    d2 = torch.cdist(centres, xyz) ** 2  # (B, S, K)
    idx = torch.arange(K, device=xyz.device).expand_as(d2).clone()
    idx[d2 > radius**2] = K
    idx = idx.sort(dim=-1).values[..., : min(nsample, K)]
    first = idx[..., :1].expand_as(idx)
    idx = torch.where(idx == K, first, idx)
    if idx.shape[-1] < nsample:
        idx = torch.cat([idx, first[..., :1].expand(*idx.shape[:-1], nsample - idx.shape[-1])], dim=-1)
    return idx


def _norm(width: int) -> nn.GroupNorm:
    """GroupNorm, not PointNet++'s BatchNorm: per-sample statistics, the same in training and evaluation.
    (The flow is nearly constant over a scene's points; batch statistics of small batches made eval-mode
    outputs diverge from training-mode ones.)"""
    return nn.GroupNorm(math.gcd(8, width), width)


def _mlp(widths: list[int], conv=nn.Conv2d) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [conv(a, b, 1, bias=False), _norm(b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    """FPS centres, ball-query groups (relative xyz + features), shared MLP, max pool; ``npoint=None``: global."""

    def __init__(self, npoint: int | None, radius: float, nsample: int, in_dims: int, widths: list[int]):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.mlp = _mlp([in_dims + 3, *widths])

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor):
        """xyz (B, K, 3), feat (B, K, C) -> centres (B, S, 3), features (B, S, C')."""
        if self.npoint is None:
            centres = xyz.new_zeros(xyz.shape[0], 1, 3)
            grouped = torch.cat([xyz, feat], dim=-1).unsqueeze(1)  # (B, 1, K, 3 + C)
        else:
            centres = gather(xyz, farthest_points(xyz.detach(), self.npoint))  # (B, S, 3)
            idx = ball_query(xyz.detach(), centres.detach(), self.radius, self.nsample)  # (B, S, ns)
            grouped = torch.cat([gather(xyz, idx) - centres.unsqueeze(2), gather(feat, idx)], dim=-1)
        h = self.mlp(grouped.permute(0, 3, 1, 2))  # (B, C', S, ns), laid out channels-last: (B, S, ns, C')
        # pooled over ns in that layout, C' contiguous: h.max(dim=-1) strides by C' and is 3-4x slower on a
        # CPU; amax, not max: no indices to compute (the same values)
        return centres, h.permute(0, 2, 3, 1).amax(dim=2)  # (B, S, C')


class FeaturePropagation(nn.Module):
    """Inverse-distance interpolation (3 nearest) of coarse features onto finer points, skip concat, MLP."""

    def __init__(self, in_dims: int, widths: list[int]):
        super().__init__()
        self.mlp = _mlp([in_dims, *widths], nn.Conv1d)

    def forward(self, xyz: torch.Tensor, src_xyz: torch.Tensor, skip: torch.Tensor | None, src: torch.Tensor):
        """xyz (B, K, 3), src_xyz (B, S, 3), skip (B, K, C1) or None, src (B, S, C2) -> (B, K, C')."""
        if src.shape[1] == 1:
            interp = src.expand(-1, xyz.shape[1], -1)
        else:
            d2, idx = (torch.cdist(xyz, src_xyz) ** 2).topk(min(3, src.shape[1]), dim=-1, largest=False)
            w = 1.0 / d2.clamp_min(1e-10)
            w = w / w.sum(dim=-1, keepdim=True)  # (B, K, 3)
            interp = (gather(src, idx) * w.unsqueeze(-1)).sum(dim=2)  # (B, K, C2)
        h = interp if skip is None else torch.cat([skip, interp], dim=-1)
        return self.mlp(h.transpose(1, 2)).transpose(1, 2)


def set_abstractions(c: "GoalFlowConfig") -> tuple[SetAbstraction, SetAbstraction, SetAbstraction]:
    """The three PointNet++ set-abstraction levels (the last one global) shared by Goal Flow and the step
    policies, on the joint cloud with its per-point input features (:func:`point_features`)."""
    f_in = 1 + c.num_goals  # is_action flag + goal code
    w1, w2, wg = c.sa1_width, c.sa2_width, c.global_width
    return (SetAbstraction(c.sa1_npoint, c.sa1_radius, c.sa1_nsample, f_in, [w1 // 2, w1 // 2, w1]),
            SetAbstraction(c.sa2_npoint, c.sa2_radius, c.sa2_nsample, w1, [w2 // 2, w2 // 2, w2]),
            SetAbstraction(None, 0.0, 0, w2, [wg // 4, wg // 2, wg]))


def point_features(num_goals: int, P_a: torch.Tensor, P_b: torch.Tensor, goal) -> torch.Tensor:
    """Per-point input features (B, N+M, 1 + num_goals) of the joint cloud [P_a; P_b]: 1 on action points, 0 on
    anchor points, then the goal's one-hot code (goal-conditioned models only; ``goal`` (B,) indices)."""
    B, N, _ = P_a.shape
    M = P_b.shape[1]
    flag = torch.cat([P_a.new_ones(B, N, 1), P_a.new_zeros(B, M, 1)], dim=1)  # (B, N+M, 1)
    if num_goals == 0:
        return flag
    if goal is None:
        raise ValueError("this model is goal-conditioned: pass a goal index per pair")
    goal = torch.as_tensor(goal, device=P_a.device).long().reshape(-1).expand(B)
    if (goal < 0).any() or (goal >= num_goals).any():
        raise ValueError(f"goal index out of range for {num_goals} goals")
    code = nn.functional.one_hot(goal, num_goals).to(P_a.dtype)  # (B, G)
    return torch.cat([flag, code.unsqueeze(1).expand(B, N + M, -1)], dim=-1)


class GoalFlow(nn.Module):
    def __init__(self, cfg: GoalFlowConfig | None = None):
        super().__init__()
        self.cfg = c = cfg or GoalFlowConfig()
        f_in = 1 + c.num_goals  # is_action flag + goal code
        w1, w2, wg, wf = c.sa1_width, c.sa2_width, c.global_width, c.fp_width
        self.sa1, self.sa2, self.sa3 = set_abstractions(c)
        self.fp3 = FeaturePropagation(w2 + wg, [wf, wf])
        self.fp2 = FeaturePropagation(w1 + wf, [wf, wf // 2])
        self.fp1 = FeaturePropagation(3 + f_in + wf // 2, [wf // 2, wf // 2, wf // 2])
        self.head = nn.Sequential(nn.Conv1d(wf // 2, c.head_width, 1, bias=False), _norm(c.head_width),
                                  nn.ReLU(inplace=True), nn.Conv1d(c.head_width, 3, 1))

    def flow(self, P_a: torch.Tensor, P_b: torch.Tensor, goal=None) -> torch.Tensor:
        """Per-point flow (B, N, 3) of the action points (translation-invariant)."""
        N = P_a.shape[1]
        c = P_a.mean(dim=1, keepdim=True)
        xyz = torch.cat([P_a, P_b], dim=1) - c  # (B, N+M, 3)
        feat = point_features(self.cfg.num_goals, P_a, P_b, goal)
        xyz1, f1 = self.sa1(xyz, feat)  # (B, S1, 3), (B, S1, w1)
        xyz2, f2 = self.sa2(xyz1, f1)  # (B, S2, 3), (B, S2, w2)
        xyz3, f3 = self.sa3(xyz2, f2)  # (B, 1, 3), (B, 1, wg)
        f2 = self.fp3(xyz2, xyz3, f2, f3)  # (B, S2, wf)
        f1 = self.fp2(xyz1, xyz2, f1, f2)  # (B, S1, wf/2)
        f0 = self.fp1(xyz, xyz1, torch.cat([xyz, feat], dim=-1), f1)  # (B, N+M, wf/2)
        return self.head(f0[:, :N].transpose(1, 2)).transpose(1, 2)  # (B, N, 3)

    def forward(self, P_a: torch.Tensor, P_b: torch.Tensor, goal=None) -> Prediction:
        """P_a (B, N, 3) action points, P_b (B, M, 3) anchor points, goal (B,) indices if goal-conditioned."""
        B, N, _ = P_a.shape
        M = P_b.shape[1]
        flow = self.flow(P_a, P_b, goal)
        with torch.autocast(device_type=P_a.device.type, enabled=False):
            P_a32, P_b32 = P_a.float(), P_b.float()
            V_a = P_a32 + flow.float()  # (B, N, 3)
            T_ab = weighted_svd(P_a32, V_a)  # unweighted
            V_b = transform_points(invert(T_ab), P_b32)  # (B, M, 3), consistent with T_ab
        w_a = P_a32.new_full((B, N), 1.0 / N)
        w_b = P_a32.new_full((B, M), 1.0 / M)
        zero = P_a32.new_zeros(1, 1, 1)
        return Prediction(T_ab, V_a, V_b, w_a, w_b, zero.expand(B, N, M), zero.expand(B, M, N))


def goal_flow_loss(pred: Prediction, T_gt: torch.Tensor, P_a: torch.Tensor, P_b: torch.Tensor | None = None,
                   cfg=None) -> LossTerms:
    """The flow MSE ‖V_A − T_gt P_A‖² (mean over batch and points of the squared distance) as LossTerms:
    ``total`` and ``corr`` are that loss; ``disp`` logs the SVD pose's ‖T̂ P_A − T_gt P_A‖² (no gradient);
    ``cons`` is 0. Same signature as ``taxpose_loss`` (``P_b`` and ``cfg`` unused)."""
    P_a, T_gt = P_a.float(), T_gt.float()
    target = transform_points(T_gt, P_a)  # (B, N, 3)
    flow_err = ((pred.V_a.float() - target) ** 2).sum(dim=-1).mean()
    with torch.no_grad():
        disp = ((transform_points(pred.T_ab.float(), P_a) - target) ** 2).sum(dim=-1).mean()
    return LossTerms(flow_err, disp, flow_err.detach(), torch.zeros((), device=P_a.device))
