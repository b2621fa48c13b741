"""A symmetric action's ground truth (sample.action_symmetry = "z"): the least rotation among the right ones."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from taxpose_cli import se3
from taxpose_cli.config import SampleConfig
from taxpose_cli.dataset import Demo
from taxpose_cli.samples import PairSampler, least_rotation_about_axis, random_transforms

Z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)


def _spin(theta: torch.Tensor) -> torch.Tensor:
    """S_θ: (B, 4, 4) rotations by θ about z through the origin (the centred action's axis)."""
    return se3.make_transform(se3.axis_angle_to_matrix(Z.expand(len(theta), 3), theta),
                              torch.zeros(len(theta), 3, dtype=torch.float64))


def _angle(T: torch.Tensor) -> torch.Tensor:
    return se3.rotation_error_deg(T[:, :3, :3], torch.eye(3, dtype=torch.float64).expand(len(T), 3, 3))


@pytest.fixture
def draw():
    gen = torch.Generator().manual_seed(0)
    return lambda n: (random_transforms(n, "so3", 180.0, 0.5, gen), random_transforms(n, "so3", 180.0, 0.5, gen), gen)


def test_it_is_a_right_answer_with_the_least_rotation(draw):
    T_gt, T_alpha, gen = draw(64)
    T = least_rotation_about_axis(T_gt, T_alpha)
    axis = torch.stack([se3.transform_points(T_alpha, (h * Z).expand(64, 1, 3))[:, 0] for h in (-0.1, 0.0, 0.2)], 1)
    # the action's axis (through its centroid) lands where T_gt puts it: only the spin about it differs
    assert torch.allclose(se3.transform_points(T, axis), se3.transform_points(T_gt, axis), atol=1e-9)
    for theta in torch.linspace(-math.pi, math.pi, 73, dtype=torch.float64):
        other = T_gt @ T_alpha @ _spin(theta.expand(64)) @ se3.invert(T_alpha)
        assert (_angle(T) <= _angle(other) + 1e-6).all()
    assert (_angle(T) < _angle(T_gt) - 1.0).float().mean() > 0.5  # it changes most samples


def test_it_depends_only_on_what_the_clouds_show(draw):
    """A start turned about the action's own axis (T_α S_φ: the same cloud) gives the same ground truth."""
    T_gt, T_alpha, gen = draw(32)
    phi = torch.rand(32, generator=gen, dtype=torch.float64) * 2 * math.pi - math.pi
    T_alpha2 = T_alpha @ _spin(phi)
    T_gt2 = T_gt @ T_alpha @ _spin(-phi) @ se3.invert(T_alpha)  # T_β T_demo (T_α S_φ)⁻¹
    assert not torch.allclose(T_gt, T_gt2, atol=1e-3)
    assert torch.allclose(least_rotation_about_axis(T_gt, T_alpha), least_rotation_about_axis(T_gt2, T_alpha2),
                          atol=1e-9)


def test_the_sampler_applies_it_only_when_asked():
    rng = np.random.default_rng(0)
    ring = np.concatenate([np.c_[np.cos(a), np.sin(a), np.full_like(a, z)] * [0.05, 0.05, 1.0]
                           for z in (0.0, 0.05, 0.1) for a in [np.linspace(0, 2 * np.pi, 60, endpoint=False)]])
    demo = Demo(ring.astype(np.float32), rng.normal(size=(200, 3)).astype(np.float32) * 0.1)
    batches = {sym: PairSampler([demo], SampleConfig(num_points=64, action_symmetry=sym), seed=3).batch(16)
               for sym in ("none", "z")}
    none, z = batches["none"], batches["z"]
    assert torch.equal(none.P_a, z.P_a) and torch.equal(none.P_b, z.P_b)  # same draws, other ground truth
    assert (_angle(z.T_gt.double()) <= _angle(none.T_gt.double()) + 1e-3).all()
    assert (_angle(z.T_gt.double()) < _angle(none.T_gt.double()) - 1.0).any()
    with pytest.raises(ValueError, match="action_symmetry"):
        SampleConfig(action_symmetry="y")


def test_occlusion_probabilities_are_checked():
    for name in ("ball_prob", "plane_prob"):
        with pytest.raises(ValueError, match=f"sample.{name}.*probability"):
            SampleConfig(**{name: 1.5})
