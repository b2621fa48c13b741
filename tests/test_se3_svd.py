"""Property tests of the SE(3) helpers and the bidirectional weighted SVD (App. D, Eq. 13-15)."""

import math

import pytest
import torch

from taxpose_cli import se3
from taxpose_cli.svd import rotation_from_covariance, weighted_svd


def random_T(n, gen, max_t=1.0):
    return se3.make_transform(se3.random_rotation(n, math.pi, gen), se3.random_translation(n, max_t, gen))


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(0)


def test_random_rotations_are_proper_and_bounded(gen):
    for max_deg in (10.0, 90.0, 180.0):
        R = se3.random_rotation(500, math.radians(max_deg), gen)
        assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3, dtype=R.dtype).expand(500, 3, 3), atol=1e-10)
        assert torch.allclose(torch.det(R), torch.ones(500, dtype=R.dtype), atol=1e-10)
        angles = se3.rotation_error_deg(R, torch.eye(3, dtype=R.dtype).expand(500, 3, 3))
        assert angles.max() <= max_deg + 1e-6
        assert angles.max() > 0.8 * max_deg  # the bound is reached, not just respected


def test_uniform_rotation_angle_distribution(gen):
    # Haar measure: the angle's CDF is (θ − sin θ)/π; its mean is π/2 + 2/π.
    R = se3.random_rotation(20000, math.pi, gen)
    theta = torch.deg2rad(se3.rotation_error_deg(R, torch.eye(3, dtype=R.dtype).expand_as(R)))
    assert abs(theta.mean().item() - (math.pi / 2 + 2 / math.pi)) < 0.02


def test_yaw_rotates_about_z_only(gen):
    R = se3.random_yaw(100, math.pi, gen)
    z = torch.tensor([0.0, 0.0, 1.0], dtype=R.dtype)
    assert torch.allclose(R @ z, z.expand(100, 3), atol=1e-12)


def test_tilt_leans_z_by_its_angle_and_never_spins(gen):
    max_angle = math.radians(75)
    R = se3.random_tilt(4000, max_angle, gen)
    z = torch.tensor([0.0, 0.0, 1.0], dtype=R.dtype)
    assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3, dtype=R.dtype).expand_as(R), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(4000, dtype=R.dtype), atol=1e-12)
    lean = torch.arccos((R @ z)[:, 2].clamp(-1, 1))  # how far z tips: the rotation's whole angle
    angle = torch.deg2rad(se3.rotation_error_deg(R, torch.eye(3, dtype=R.dtype).expand_as(R)))
    assert torch.allclose(lean, angle, atol=1e-6)  # all of it is tilt: the axis is horizontal
    assert lean.max() <= max_angle + 1e-9 and lean.max() > 0.97 * max_angle
    assert abs(lean.mean().item() - max_angle / 2) < 0.03  # uniform in [0, max]
    tipped = (R @ z)[:, :2]  # every direction of lean, evenly
    assert tipped.mean(0).norm() < 0.03


def test_yaw_tilt_gives_any_heading_at_a_lean_up_to_the_max(gen):
    from taxpose_cli.samples import random_transforms

    T = random_transforms(4000, "yaw_tilt", 75.0, 0.0, gen)
    R = T[:, :3, :3]
    assert torch.allclose(T[:, :3, 3], torch.zeros(4000, 3, dtype=T.dtype))
    assert torch.allclose(torch.linalg.det(R), torch.ones(4000, dtype=R.dtype), atol=1e-12)
    lean = torch.rad2deg(torch.arccos(R[:, 2, 2].clamp(-1, 1)))  # how far the object's z tips from vertical
    assert lean.max() <= 75.0 + 1e-9 and abs(lean.mean().item() - 37.5) < 1.5  # the tilt: uniform in [0, 75°]
    heading = torch.atan2(R[:, 1, 0], R[:, 0, 0])  # where the object's x points, seen from above
    assert torch.stack([heading.cos(), heading.sin()]).mean(1).norm() < 0.05  # every heading (a tilt alone: ~1)
    assert torch.histc(heading, 4, -math.pi, math.pi).min() > 900  # each quarter of the circle, about evenly


def test_invert_and_transform_round_trip(gen):
    T = random_T(8, gen)
    P = torch.randn(8, 50, 3, dtype=torch.float64, generator=gen)
    back = se3.transform_points(se3.invert(T), se3.transform_points(T, P))
    assert torch.allclose(back, P, atol=1e-12)
    assert torch.allclose(T @ se3.invert(T), torch.eye(4, dtype=T.dtype).expand(8, 4, 4), atol=1e-12)


def test_rotation_error_known_value():
    axis = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    R = se3.axis_angle_to_matrix(axis, torch.tensor([math.radians(30)], dtype=torch.float64))
    assert se3.rotation_error_deg(R, torch.eye(3, dtype=torch.float64)[None]).item() == pytest.approx(30.0)
    assert se3.translation_error(torch.tensor([1.0, 2.0, 2.0]), torch.zeros(3)).item() == pytest.approx(3.0)


def test_svd_recovers_random_transforms_exactly(gen):
    T = random_T(16, gen)
    P_a = torch.randn(16, 100, 3, dtype=torch.float64, generator=gen)
    P_b = torch.randn(16, 80, 3, dtype=torch.float64, generator=gen)
    V_a = se3.transform_points(T, P_a)  # where A's points go
    V_b = se3.transform_points(se3.invert(T), P_b)  # where B's points sit relative to A
    w_a = torch.rand(16, 100, dtype=torch.float64, generator=gen)
    w_b = torch.rand(16, 80, dtype=torch.float64, generator=gen)
    for args in ((P_a, V_a, w_a, P_b, V_b, w_b), (P_a, V_a, None, P_b, V_b, None), (P_a, V_a)):
        assert torch.allclose(weighted_svd(*args), T, atol=1e-9)


def test_svd_det_is_plus_one_for_reflected_input(gen):
    P = torch.randn(4, 60, 3, dtype=torch.float64, generator=gen)
    mirror = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    T = weighted_svd(P, P @ mirror)  # the best fit would be a reflection
    assert torch.allclose(torch.det(T[:, :3, :3]), torch.ones(4, dtype=torch.float64), atol=1e-9)
    H = torch.randn(32, 3, 3, dtype=torch.float64, generator=gen)
    R = rotation_from_covariance(H)
    assert torch.allclose(torch.det(R), torch.ones(32, dtype=torch.float64), atol=1e-9)


def test_weights_lower_the_error_on_noisy_points(gen):
    T = random_T(8, gen)
    P = torch.randn(8, 200, 3, dtype=torch.float64, generator=gen)
    V = se3.transform_points(T, P)
    noisy = torch.zeros(8, 200, dtype=torch.bool)
    noisy[:, :60] = True
    V = V + noisy.unsqueeze(-1) * torch.randn(8, 200, 3, dtype=torch.float64, generator=gen)
    w = torch.where(noisy, 1e-3, 1.0).double()
    err = lambda T_hat: se3.rotation_error_deg(T_hat[:, :3, :3], T[:, :3, :3]).mean()  # noqa: E731
    assert err(weighted_svd(P, V, w)) < 0.1 * err(weighted_svd(P, V))
    assert err(weighted_svd(P, V, w)) < 1.0


def test_translation_only_mode(gen):
    t = torch.randn(4, 3, dtype=torch.float64, generator=gen)
    P = torch.randn(4, 30, 3, dtype=torch.float64, generator=gen)
    T = weighted_svd(P, P + t[:, None], translation_only=True)
    assert torch.equal(T[:, :3, :3], torch.eye(3, dtype=torch.float64).expand(4, 3, 3))
    assert torch.allclose(T[:, :3, 3], t, atol=1e-12)


def test_svd_gradients_are_finite_and_correct(gen):
    P = torch.randn(1, 12, 3, dtype=torch.float64, generator=gen)
    V = (se3.transform_points(random_T(1, gen), P) + 0.05 * torch.randn(1, 12, 3, dtype=torch.float64,
                                                                        generator=gen)).requires_grad_()
    w = torch.rand(1, 12, dtype=torch.float64, generator=gen).requires_grad_()
    assert torch.autograd.gradcheck(lambda V, w: weighted_svd(P, V, w), (V, w))
    # the fp32 path (what training runs) gives the fp64 gradients to fp32 accuracy
    V.grad = w.grad = None
    weighted_svd(P, V, w).sum().backward()
    V32, w32 = V.detach().float().requires_grad_(), w.detach().float().requires_grad_()
    weighted_svd(P.float(), V32, w32).sum().backward()
    assert torch.isfinite(V32.grad).all() and torch.isfinite(w32.grad).all()
    torch.testing.assert_close(V32.grad.double(), V.grad, rtol=1e-3, atol=1e-4)
    torch.testing.assert_close(w32.grad.double(), w.grad, rtol=1e-3, atol=1e-4)


def test_bidirectional_translation_weighs_halves_by_point_count(gen):
    """App. D, Eq. 14a: the halves agree on R but not on t; t = N_A/N t_A + N_B/N t_B, each half's
    translation taken from its own weighted centroids (weights inside a half move only its centroid)."""
    R = random_T(1, gen)[:, :3, :3]
    t_a, t_b = torch.tensor([[0.3, 0.0, 0.0]], dtype=torch.float64), torch.tensor([[0.0, -0.2, 0.1]], dtype=torch.float64)
    P_A = torch.randn(1, 30, 3, dtype=torch.float64, generator=gen)
    P_B = torch.randn(1, 90, 3, dtype=torch.float64, generator=gen)
    V_A = se3.transform_points(se3.make_transform(R, t_a), P_A)  # A's half says (R, t_a)
    V_B = se3.transform_points(se3.invert(se3.make_transform(R, t_b)), P_B)  # B's half says (R, t_b)
    w_A = torch.rand(1, 30, dtype=torch.float64, generator=gen)
    w_B = torch.rand(1, 90, dtype=torch.float64, generator=gen)
    T = weighted_svd(P_A, V_A, w_A / w_A.sum(), P_B, V_B, w_B / w_B.sum())
    torch.testing.assert_close(T[:, :3, :3], R, atol=1e-10, rtol=0)
    torch.testing.assert_close(T[:, :3, 3], 0.25 * t_a + 0.75 * t_b, atol=1e-10, rtol=0)


def test_svd_stays_fp32_under_bf16_autocast(gen):
    T = random_T(2, gen)
    P = torch.randn(2, 64, 3, generator=gen)
    V = se3.transform_points(T.float(), P)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        T_hat = weighted_svd(P, V)
    assert T_hat.dtype == torch.float32
    assert torch.allclose(T_hat, T.float(), atol=1e-4)
