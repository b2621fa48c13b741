"""The numpy geometry (taxpose_cli.geometry) against the torch one (taxpose_cli.se3), and the geodesic angle's
accuracy at tiny and near-π angles, where arccos of the trace fails."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from taxpose_cli import se3
from taxpose_cli.geometry import apply_transform, rotation_angle


def _rotation(axis, angle):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def test_apply_transform_matches_se3_and_broadcasts():
    rng = np.random.default_rng(0)
    Ts = np.stack([np.eye(4)] * 5)
    for i in range(5):
        Ts[i, :3, :3] = _rotation(rng.normal(size=3), rng.uniform(0, math.pi))
        Ts[i, :3, 3] = rng.normal(size=3)
    P = rng.normal(size=(5, 40, 3))
    want = se3.transform_points(torch.from_numpy(Ts), torch.from_numpy(P)).numpy()
    np.testing.assert_allclose(apply_transform(Ts, P), want, atol=1e-12)
    np.testing.assert_allclose(apply_transform(Ts[2], P[2]), want[2], atol=1e-12)  # one (4, 4), one (N, 3)


@pytest.mark.parametrize("angle", [1e-9, 1e-6, 0.01, 1.0, 2.5, math.pi - 1e-7])
def test_rotation_angle_is_accurate_everywhere(angle):
    rng = np.random.default_rng(1)
    A = _rotation(rng.normal(size=3), 1.3)
    B = A @ _rotation(rng.normal(size=3), angle)
    assert rotation_angle(A, B) == pytest.approx(angle, rel=1e-6, abs=1e-12)
    torch_deg = se3.rotation_error_deg(torch.from_numpy(A), torch.from_numpy(B))
    assert float(torch_deg) == pytest.approx(math.degrees(angle), rel=1e-6, abs=1e-10)


def test_rotation_angle_batches():
    rng = np.random.default_rng(2)
    angles = np.array([0.1, 0.7, 2.0])
    A = np.stack([_rotation(rng.normal(size=3), 0.5) for _ in angles])
    B = np.stack([a @ _rotation(rng.normal(size=3), t) for a, t in zip(A, angles)])
    np.testing.assert_allclose(rotation_angle(A, B), angles, atol=1e-12)
