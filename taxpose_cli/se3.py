"""Rigid-transform math on batched torch tensors: sampling, applying, inverting, errors.

Conventions (used everywhere in taxpose):
- point clouds are row arrays of shape (B, N, 3) (or (N, 3));
- a transform is a 4×4 homogeneous matrix ``T = [[R, t], [0, 1]]`` acting on column vectors,
  ``p' = R p + t``; on a row array that is ``P @ R.T + t``;
- names say which frame maps to which: ``T_ab`` applied to points of A gives them where the
  task wants them relative to B (the paper's cross-pose T_AB).
"""

from __future__ import annotations

import math

import torch


def make_transform(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Assemble (..., 4, 4) homogeneous matrices from R (..., 3, 3) and t (..., 3) (Eq. 15)."""
    T = torch.zeros(*R.shape[:-2], 4, 4, dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def transform_points(T: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """Apply T (..., 4, 4) to row-array points P (..., N, 3): ``P @ R.T + t``."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    return P @ R.transpose(-1, -2) + t.unsqueeze(-2)


def invert(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms (..., 4, 4): ``[[Rᵀ, -Rᵀ t], [0, 1]]``."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    Rt = R.transpose(-1, -2)
    return make_transform(Rt, -(Rt @ t.unsqueeze(-1)).squeeze(-1))


def axis_angle_to_matrix(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: unit axes (B, 3) and angles (B,) in radians -> rotations (B, 3, 3)."""
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*axis.shape[:-1], 3, 3)
    s, c = torch.sin(angle)[..., None, None], torch.cos(angle)[..., None, None]
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device).expand_as(K)
    return eye + s * K + (1 - c) * (K @ K)


def _unit_vectors(n: int, generator: torch.Generator | None, dtype) -> torch.Tensor:
    v = torch.randn(n, 3, generator=generator, dtype=dtype)
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def random_rotation(
    n: int, max_angle: float = math.pi, generator: torch.Generator | None = None, dtype=torch.float64
) -> torch.Tensor:
    """Rotations (n, 3, 3) uniform over SO(3) (Haar measure) restricted to angles ≤ ``max_angle``.

    The rotation angle of a Haar-uniform rotation has density ∝ (1 − cos θ) on [0, π]; we draw it
    by rejection from a uniform proposal on [0, max_angle], with a uniformly random axis.
    ``max_angle = π`` gives exactly the uniform distribution over SO(3).
    """
    max_angle = float(min(max(max_angle, 0.0), math.pi))
    if max_angle == 0.0:
        return torch.eye(3, dtype=dtype).expand(n, 3, 3).clone()
    peak = 1.0 - math.cos(max_angle)
    angles = torch.empty(0, dtype=dtype)
    while angles.numel() < n:
        theta = torch.rand(2 * n + 8, generator=generator, dtype=dtype) * max_angle
        accept = torch.rand(2 * n + 8, generator=generator, dtype=dtype) * peak < (1.0 - torch.cos(theta))
        angles = torch.cat([angles, theta[accept]])
    return axis_angle_to_matrix(_unit_vectors(n, generator, dtype), angles[:n])


def random_yaw(
    n: int, max_angle: float = math.pi, generator: torch.Generator | None = None, dtype=torch.float64
) -> torch.Tensor:
    """Rotations (n, 3, 3) about +z by angles uniform in [−max_angle, max_angle]."""
    angle = (torch.rand(n, generator=generator, dtype=dtype) * 2 - 1) * max_angle
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=dtype).expand(n, 3)
    return axis_angle_to_matrix(axis, angle)


def random_tilt(
    n: int, max_angle: float = math.pi / 2, generator: torch.Generator | None = None, dtype=torch.float64
) -> torch.Tensor:
    """Rotations (n, 3, 3) about a uniformly random horizontal axis (in the xy-plane) by angles uniform in
    [0, max_angle]: they tip +z away from vertical in any direction and never spin about z alone."""
    phi = torch.rand(n, generator=generator, dtype=dtype) * (2 * math.pi)
    angle = torch.rand(n, generator=generator, dtype=dtype) * max_angle
    axis = torch.stack([torch.cos(phi), torch.sin(phi), torch.zeros_like(phi)], -1)
    return axis_angle_to_matrix(axis, angle)


def random_translation(
    n: int, max_norm: float, generator: torch.Generator | None = None, dtype=torch.float64
) -> torch.Tensor:
    """Translations (n, 3): a uniformly random direction times a length uniform in [0, max_norm]."""
    length = torch.rand(n, 1, generator=generator, dtype=dtype) * max_norm
    return _unit_vectors(n, generator, dtype) * length


def rotation_error_deg(R_pred: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """Geodesic distance on SO(3) in degrees, ``arccos((tr(R_predᵀ R_gt) − 1) / 2)`` (App. G.2.2).

    The appendix prints an extra factor ½ in front of the arccos; we report the standard geodesic
    angle (the angle of the relative rotation), which is what "geodesic SO(3) distance" means. Computed
    as atan2 of the relative rotation's sine and cosine, which is accurate for tiny angles (arccos of the
    trace loses half the digits there) and gives the same angle everywhere else.
    """
    M = R_pred.transpose(-1, -2) @ R_gt
    cos = (M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    skew = M - M.transpose(-1, -2)
    sin = torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1).norm(dim=-1) / 2
    return torch.rad2deg(torch.atan2(sin, cos))


def translation_error(t_pred: torch.Tensor, t_gt: torch.Tensor) -> torch.Tensor:
    """L2 distance between translations (App. G.2.2), in the clouds' units (metres)."""
    return (t_pred - t_gt).norm(dim=-1)


def is_rigid(T: torch.Tensor, atol: float = 1e-4) -> bool:
    """Whether every (4, 4) matrix in T is a proper rigid transform."""
    R = T[..., :3, :3]
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    ok_r = torch.allclose(R.transpose(-1, -2) @ R, eye.expand_as(R), atol=atol)
    ok_det = bool(((torch.linalg.det(R) - 1).abs() < atol).all())
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype, device=T.device)
    ok_row = torch.allclose(T[..., 3, :], bottom.expand_as(T[..., 3, :]), atol=atol)
    return ok_r and ok_det and ok_row
