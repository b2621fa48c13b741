"""The Goal Flow baseline network (taxpose_cli.model.goal_flow)."""

from __future__ import annotations

import math

import pytest
import torch

from taxpose_cli import se3
from taxpose_cli.model.goal_flow import GoalFlow, GoalFlowConfig, ball_query, farthest_points, goal_flow_loss

TINY = dict(sa1_npoint=32, sa1_radius=0.3, sa1_nsample=8, sa1_width=16, sa2_npoint=8, sa2_radius=0.6,
            sa2_nsample=8, sa2_width=32, global_width=64, fp_width=32, head_width=16)


def _pair(seed=0, B=1):
    g = torch.Generator().manual_seed(seed)
    P_a = torch.rand(B, 64, 3, generator=g) * 0.1 + torch.tensor([-0.5, 0.3, 0.15])
    P_b = torch.rand(B, 256, 3, generator=g) * torch.tensor([0.8, 1.0, 1.0]) + torch.tensor([-0.4, -0.5, 0.0])
    R = se3.axis_angle_to_matrix(torch.tensor([[0.0, 0, 1]]), torch.tensor([0.2])).expand(B, 3, 3)
    T_gt = se3.make_transform(R, torch.tensor([[0.6, -0.4, 0.5]]).expand(B, 3)).float()
    return P_a, P_b, T_gt


def test_config_is_validated():
    with pytest.raises(ValueError, match="sa1_radius"):
        GoalFlowConfig(sa1_radius=0.0)
    with pytest.raises(ValueError, match="sa2_npoint"):
        GoalFlowConfig(sa1_npoint=8, sa2_npoint=16)
    with pytest.raises(ValueError, match="num_goals"):
        GoalFlowConfig(num_goals=-1)
    assert GoalFlowConfig(**TINY).to_dict()["sa1_npoint"] == 32


def test_prediction_shapes_and_consistent_b_side():
    torch.manual_seed(0)
    net = GoalFlow(GoalFlowConfig(**TINY)).eval()
    P_a, P_b, _ = _pair(B=2)
    pred = net(P_a, P_b)
    assert pred.T_ab.shape == (2, 4, 4) and pred.V_a.shape == (2, 64, 3) and pred.V_b.shape == (2, 256, 3)
    assert pred.w_a.shape == (2, 64) and torch.allclose(pred.w_a.sum(1), torch.ones(2))
    assert pred.attn_ab.shape == (2, 64, 256) and pred.attn_ba.shape == (2, 256, 64)
    assert se3.is_rigid(pred.T_ab.double())
    assert torch.allclose(pred.V_b, se3.transform_points(se3.invert(pred.T_ab), P_b), atol=1e-5)
    assert torch.allclose(pred.T_ab[:1], net(P_a[:1], P_b[:1]).T_ab, atol=1e-5)  # per-sample norms: batch-independent


def test_goal_conditioning():
    net = GoalFlow(GoalFlowConfig(**TINY, num_goals=4)).eval()
    P_a, P_b, _ = _pair(B=2)
    with pytest.raises(ValueError, match="goal-conditioned"):
        net(P_a, P_b)
    with pytest.raises(ValueError, match="out of range"):
        net(P_a, P_b, torch.tensor([0, 4]))
    a, b = net(P_a, P_b, torch.tensor([0, 0])), net(P_a, P_b, torch.tensor([3, 3]))
    assert not torch.allclose(a.V_a, b.V_a)


def test_translation_equivariance():
    torch.manual_seed(1)
    net = GoalFlow(GoalFlowConfig(**TINY)).eval()
    P_a, P_b, _ = _pair()
    d = torch.tensor([0.7, -1.2, 0.3])
    S = se3.make_transform(torch.eye(3)[None], d[None])
    T, T_moved = net(P_a, P_b).T_ab, net(P_a + d, P_b + d).T_ab
    assert torch.allclose(T_moved, S @ T @ se3.invert(S), atol=1e-4)


def test_sampling_helpers():
    xyz = torch.tensor([[[0.0, 0, 0], [0.01, 0, 0], [1.0, 0, 0], [0, 1.0, 0]]])
    assert farthest_points(xyz, 3).tolist() == [[0, 2, 3]]
    idx = ball_query(xyz, xyz[:, :1], radius=0.1, nsample=3)
    assert idx.tolist() == [[[0, 1, 0]]]  # the short ball repeats its first point


def test_loss_terms():
    """Known flows give known losses: exact flow 0; every point off by a 3-4-0 cm vector 0.05² m²;
    one point of N off by 1 cm, 1e-4 / N; and the gradient reaches the flow head."""
    net = GoalFlow(GoalFlowConfig(**TINY))
    P_a, P_b, T_gt = _pair()
    pred = net(P_a, P_b)
    target = se3.transform_points(T_gt, P_a)
    exact = goal_flow_loss(pred._replace(V_a=target), T_gt, P_a, P_b)
    assert float(exact.total) < 1e-12 and exact.cons == 0
    shifted = goal_flow_loss(pred._replace(V_a=target + torch.tensor([0.03, 0.04, 0.0])), T_gt, P_a, P_b)
    assert float(shifted.total) == pytest.approx(0.05**2, rel=1e-4)
    one = target.clone()
    one[0, 0, 2] += 0.01
    single = goal_flow_loss(pred._replace(V_a=one), T_gt, P_a, P_b)
    assert float(single.total) == pytest.approx(1e-4 / (one.shape[0] * one.shape[1]), rel=1e-3)
    terms = goal_flow_loss(pred, T_gt, P_a, P_b)
    assert not terms.disp.requires_grad
    terms.total.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.head.parameters())


def test_overfits_one_pair():
    torch.manual_seed(0)
    net = GoalFlow(GoalFlowConfig(**TINY))
    P_a, P_b, T_gt = _pair()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(150):
        loss = goal_flow_loss(net(P_a, P_b), T_gt, P_a, P_b).total
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        pred = net(P_a, P_b)
    err = (pred.V_a - se3.transform_points(T_gt, P_a)).norm(dim=-1).mean()
    assert err < 0.02, f"mean flow error {float(err):.4f} m"
    rot = se3.rotation_error_deg(pred.T_ab[0, :3, :3].double(), T_gt[0, :3, :3].double())
    assert rot < math.degrees(0.2) / 2
