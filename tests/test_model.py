"""The network's invariances (App. B), its switches, its losses at the ground truth, and an overfit test.

Tests taking the ``device`` fixture run on TAXPOSE_TEST_DEVICE (cpu by default; `make bench-gpu` sets cuda)."""

import math

import numpy as np
import pytest
import torch

from taxpose_cli import se3
from taxpose_cli.losses import LossConfig, taxpose_loss
from taxpose_cli.model.taxpose import ModelConfig, Prediction, TAXPose, precision_context
from conftest import make_demo

SMALL = dict(emb_dims=32, ff_dims=64, k=8)


def clouds(seed=0, n=96, m=128):
    g = torch.Generator().manual_seed(seed)
    P_a = torch.randn(2, n, 3, generator=g) * 0.05 + 0.3
    P_b = torch.randn(2, m, 3, generator=g) * 0.1 - 0.2
    return P_a, P_b


def trans(t):
    T = torch.eye(4).expand(t.shape[0], 4, 4).clone()
    T[:, :3, 3] = t
    return T


@pytest.mark.parametrize("cfg", [ModelConfig(**SMALL), ModelConfig(**SMALL, weights="softmax"),
                                 ModelConfig(**SMALL, cross="mlp"), ModelConfig(**SMALL, correspondence="dot"),
                                 ModelConfig(**SMALL, residuals=False, weights="uniform")])
def test_translation_equivariance(cfg, device):
    """Translating the inputs by t_α, t_β changes the prediction to Trans(t_β) T Trans(−t_α) (App. B).

    In float64, so the check is tight even where the untrained model's SVD is ill-conditioned.
    """
    torch.manual_seed(0)
    model = TAXPose(cfg).double().eval().to(device)
    P_a, P_b = (p.double().to(device) for p in clouds())
    t_a = torch.tensor([[0.5, -1.0, 2.0], [3.0, 0.2, -0.7]], dtype=torch.float64, device=device)
    t_b = torch.tensor([[-2.0, 1.0, 0.3], [0.1, -4.0, 1.0]], dtype=torch.float64, device=device)
    with torch.no_grad():
        T = model(P_a, P_b).T_ab
        T_moved = model(P_a + t_a[:, None], P_b + t_b[:, None]).T_ab
    expected = trans(t_b).double() @ T @ trans(-t_a).double()
    assert torch.allclose(T_moved, expected, atol=1e-5)
    assert not torch.allclose(T_moved, T, atol=1e-2)  # the translation really changed the answer


def test_equivariance_also_in_training_mode(device):
    torch.manual_seed(1)
    model = TAXPose(ModelConfig(**SMALL)).train().to(device)
    P_a, P_b = (p.to(device) for p in clouds(1))
    t_a, t_b = (torch.tensor(t * 2, device=device) for t in ([[1.0, 2.0, 3.0]], [[-1.0, 0.0, 0.5]]))
    T = model(P_a, P_b).T_ab
    T_moved = model(P_a + t_a[:, None], P_b + t_b[:, None]).T_ab
    assert torch.allclose(T_moved, trans(t_b) @ T @ trans(-t_a), atol=2e-4)


def test_prediction_does_not_depend_on_point_order(device):
    torch.manual_seed(0)
    model = TAXPose(ModelConfig(**SMALL)).eval().to(device)
    P_a, P_b = (p.to(device) for p in clouds(2))
    perm_a, perm_b = torch.randperm(P_a.shape[1]), torch.randperm(P_b.shape[1])
    with torch.no_grad():
        out = model(P_a, P_b)
        out_p = model(P_a[:, perm_a], P_b[:, perm_b])
    assert torch.allclose(out.V_a[:, perm_a], out_p.V_a, atol=1e-6)
    assert torch.allclose(out.V_b[:, perm_b], out_p.V_b, atol=1e-6)
    # the untrained model's correspondences are near-constant, so its SVD amplifies the summation order's
    # float rounding (1e-7 in V) about a hundredfold
    assert torch.allclose(out.T_ab, out_p.T_ab, atol=5e-5)


def test_outputs_shapes_and_normalisation(device):
    model = TAXPose(ModelConfig(**SMALL)).eval().to(device)
    P_a, P_b = (p.to(device) for p in clouds(3, n=40, m=70))
    with torch.no_grad():
        out = model(P_a, P_b, need_weights=True)
    assert out.T_ab.shape == (2, 4, 4) and out.V_a.shape == (2, 40, 3) and out.V_b.shape == (2, 70, 3)
    assert out.attn_ab.shape == (2, 40, 70) and out.attn_ba.shape == (2, 70, 40)
    assert torch.allclose(out.attn_ab.sum(-1), torch.ones(2, 40, device=device), atol=1e-5)
    assert torch.allclose(out.w_a.sum(-1), torch.ones(2, device=device), atol=1e-5)
    assert se3.is_rigid(out.T_ab)


def _run(model, P_a, P_b, T_gt, precision: str, need_weights: bool):
    from taxpose_cli.model.taxpose import precision_context

    model.zero_grad()
    with precision_context(P_a.device, precision):
        out = model(P_a, P_b, need_weights=need_weights)
        loss = taxpose_loss(out, T_gt, P_a, P_b, LossConfig()).total
    loss.backward()
    return out, torch.cat([p.grad.flatten() for p in model.parameters()])


def _carried_setup(device="cpu"):
    torch.manual_seed(3)
    model = TAXPose(ModelConfig(**SMALL)).train()
    P_a, P_b = clouds(5, n=40, m=70)
    P_b = P_b + torch.tensor([2.0, -1.0, 0.5])  # far from the origin: the carried points are centred
    T_gt = se3.make_transform(se3.random_rotation(2, dtype=torch.float32), torch.randn(2, 3))
    return model.to(device), P_a.to(device), P_b.to(device), T_gt.to(device)


def test_carried_correspondences_equal_the_weights_path(device):
    """Without need_weights the soft correspondences ride through the fused attention (no (N, M) weights):
    the same V, T_ab and gradients as W_AB · P_B from the explicit weights."""
    model, P_a, P_b, T_gt = _carried_setup(device)
    ref, g_ref = _run(model, P_a, P_b, T_gt, "fp32", True)
    got, g_got = _run(model, P_a, P_b, T_gt, "fp32", False)
    assert got.attn_ab is None and ref.attn_ab is not None
    for a, b in ((got.V_a, ref.V_a), (got.V_b, ref.V_b), (got.T_ab, ref.T_ab)):
        assert (a - b).abs().max() < 1e-5, (a - b).abs().max()
    assert (g_got - g_ref).norm() / g_ref.norm() < 1e-4


def test_carried_correspondences_in_bf16_are_as_close_to_fp32_as_the_weights_path(device):
    """Under bf16 both paths differ from fp32 (the attention itself runs in bf16); the carried one no more
    than the explicit weights do (its sums come out of the kernel rounded to bf16)."""
    model, P_a, P_b, T_gt = _carried_setup(device)
    ref, g_ref = _run(model, P_a, P_b, T_gt, "fp32", True)
    runs = {need: _run(model, P_a, P_b, T_gt, "bf16", need) for need in (True, False)}
    (w, g_w), (c, g_c) = runs[True], runs[False]
    for name in ("V_a", "V_b", "T_ab"):
        e_w = (getattr(w, name) - getattr(ref, name)).abs().max().item()
        e_c = (getattr(c, name) - getattr(ref, name)).abs().max().item()
        assert e_c < 1.5 * e_w + 2e-3, (name, e_c, e_w)
    rel = lambda g: ((g - g_ref).norm() / g_ref.norm()).item()
    assert rel(g_c) < 1.5 * rel(g_w) + 0.01, (rel(g_c), rel(g_w))


def test_switches_change_the_architecture():
    base = TAXPose(ModelConfig(**SMALL))
    assert base.action.residual is not None and base.action.weight is not None
    assert TAXPose(ModelConfig(**SMALL, residuals=False)).action.residual is None
    assert TAXPose(ModelConfig(**SMALL, weights="uniform")).action.weight is None
    mlp = TAXPose(ModelConfig(**SMALL, cross="mlp"))
    assert mlp.cfg.correspondence == "dot" and not hasattr(mlp.action.cross, "decoder")
    assert TAXPose(ModelConfig(emb_dims=16, ff_dims=32, k=8)).action.embed.project[0].out_features == 16
    P_a, P_b = clouds(4)
    out = TAXPose(ModelConfig(**SMALL, translation_only=True)).eval()(P_a, P_b)
    assert torch.allclose(out.T_ab[:, :3, :3], torch.eye(3).expand(2, 3, 3))
    with pytest.raises(ValueError, match="model.cross"):
        ModelConfig(cross="gnn")


def test_goal_conditioning_changes_the_prediction(device):
    torch.manual_seed(0)
    model = TAXPose(ModelConfig(**SMALL, num_goals=3)).eval().to(device)
    P_a, P_b = (p.to(device) for p in clouds(5))
    with torch.no_grad():
        T0 = model(P_a, P_b, torch.tensor([0, 0], device=device)).T_ab
        T2 = model(P_a, P_b, torch.tensor([2, 2], device=device)).T_ab
    assert not torch.allclose(T0, T2, atol=1e-4)
    with pytest.raises(ValueError, match="goal"):
        model(P_a, P_b)


def test_losses_vanish_at_the_ground_truth():
    g = torch.Generator().manual_seed(0)
    T = se3.make_transform(se3.random_rotation(2, math.pi, g), se3.random_translation(2, 1.0, g)).float()
    P_a, P_b = clouds(6)
    V_a, V_b = se3.transform_points(T, P_a), se3.transform_points(se3.invert(T), P_b)
    pred = Prediction(T, V_a, V_b, None, None, None, None)
    terms = taxpose_loss(pred, T, P_a, P_b, LossConfig())
    for value in terms:
        assert float(value) < 1e-10
    off = Prediction(T @ trans(torch.tensor([[0.1, 0, 0]] * 2)), V_a + 0.01, V_b, None, None, None, None)
    bad = taxpose_loss(off, T, P_a, P_b, LossConfig())
    assert bad.disp > 1e-3 and bad.corr > 1e-5 and bad.cons > 1e-5
    zero = taxpose_loss(off, T, P_a, P_b, LossConfig(disp=0, cons=0, corr=1))
    assert float(zero.total) == pytest.approx(float(bad.corr))


def test_bf16_keeps_the_geometry_in_fp32(device):
    """Under bf16 autocast the correspondences, weights and pose come out in fp32 (the SVD never runs in bf16).

    How close they are to fp32's is checked on a trained model (test_small_model_overfits_one_pair): an
    untrained one's attention is near-uniform, so its correspondences sit at the anchor's centroid whatever
    the precision and no bound on them could fail."""
    torch.manual_seed(0)
    model = TAXPose(ModelConfig(**SMALL)).eval().to(device)
    P_a, P_b = (p.to(device) for p in clouds(7))
    with torch.no_grad(), precision_context(device, "bf16"):
        out = model(P_a, P_b)
    assert {t.dtype for t in (out.T_ab, out.V_a, out.V_b, out.w_a, out.w_b)} == {torch.float32}


def test_small_model_overfits_one_pair(device):
    """A small TAX-Pose fits one pair with a non-trivial cross-pose to under 5° and 1 cm."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    demo = make_demo(rng)
    idx_a, idx_b = rng.choice(200, 96, replace=False), rng.choice(600, 128, replace=False)
    P_a = torch.from_numpy(demo.action_points[idx_a])[None]
    P_b = torch.from_numpy(demo.anchor_points[idx_b])[None]
    g = torch.Generator().manual_seed(3)
    T_alpha = se3.make_transform(se3.random_rotation(1, math.radians(120), g), se3.random_translation(1, 0.3, g)).float()
    P_a = se3.transform_points(T_alpha, P_a)
    T_gt = se3.invert(T_alpha)  # demo in task pose: T_AB = T_β T_α⁻¹ with T_β = I
    P_a, P_b, T_gt = P_a.to(device), P_b.to(device), T_gt.to(device)
    model = TAXPose(ModelConfig(**SMALL)).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    for step in range(400):
        pred = model(P_a, P_b)
        loss = taxpose_loss(pred, T_gt, P_a, P_b, LossConfig()).total
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 20 == 19:
            with torch.no_grad():
                T = model.eval()(P_a, P_b).T_ab
            model.train()
            rot = se3.rotation_error_deg(T[:, :3, :3], T_gt[:, :3, :3]).item()
            tr = se3.translation_error(T[:, :3, 3], T_gt[:, :3, 3]).item()
            if rot < 5.0 and tr < 0.01:
                break
    assert rot < 5.0 and tr < 0.01, f"after {step + 1} steps: {rot:.2f}° {tr * 100:.2f} cm"
    model.eval()
    with torch.no_grad():
        out32 = model(P_a, P_b)
        with precision_context(device, "bf16"):
            out16 = model(P_a, P_b)
    # bf16 against fp32 on the trained model: its correspondences spread over centimetres (the fitted
    # residuals), so a bf16 path that moved them (a head, the attention, a cast) by anything like that would
    # show; bf16 itself moves them by a few mm (measured: median 2-3 mm, the worst point 8-11 mm)
    for name in ("V_a", "V_b"):
        v32, v16 = getattr(out32, name), getattr(out16, name)
        spread = (v32 - v32.mean(dim=1, keepdim=True)).norm(dim=-1).median().item()
        err = (v16 - v32).norm(dim=-1)
        assert spread > 0.02, (name, spread)
        assert err.median().item() < 0.1 * spread and err.max().item() < 0.3 * spread, (name, spread, err)
    T16 = out16.T_ab
    assert se3.rotation_error_deg(T16[:, :3, :3], T_gt[:, :3, :3]).item() < 5.0
    assert se3.translation_error(T16[:, :3, 3], T_gt[:, :3, 3]).item() < 0.01


def test_farthest_point_sampling_spreads_points_and_keeps_small_clouds():
    from taxpose_cli.sampling import farthest_point_sample

    rng = np.random.default_rng(0)
    # two tight clusters far apart: FPS must take points from both even when asked for 2
    cloud = np.concatenate([rng.normal(size=(500, 3)) * 0.01, rng.normal(size=(20, 3)) * 0.01 + 5.0])
    two = farthest_point_sample([cloud], 2, rng)[0]
    assert abs(two[0, 0] - two[1, 0]) > 4.0
    small = rng.normal(size=(30, 3))
    out = farthest_point_sample([cloud, small], 64, rng)
    assert out.shape == (2, 64, 3)
    assert len(np.unique(out[0], axis=0)) == 64  # distinct picks from the big cloud
    assert {tuple(p) for p in out[1]} == {tuple(p) for p in small.astype(np.float32)}  # all 30 kept, padded
    # FPS covers the cloud: every point is near a sample, much nearer than with a random subset
    dense = rng.uniform(-1, 1, size=(4000, 3))
    fps = farthest_point_sample([dense], 100, rng)[0]
    rand = dense[rng.choice(4000, 100, replace=False)]
    cover = lambda s: np.sqrt(((dense[:, None] - s[None]) ** 2).sum(-1)).min(1).max()  # noqa: E731
    assert cover(fps) < 0.8 * cover(rand)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_inference_with_concurrent_branches_equals_one_thread(precision):
    """prepare_for_inference runs the two objects' branches at once, one thread each: the very numbers
    of the same model run on one thread (the worker thread re-enters autocast and inference mode)."""
    import copy

    from taxpose_cli.model.taxpose import precision_context, prepare_for_inference

    torch.manual_seed(0)
    model = TAXPose(ModelConfig(**SMALL))
    model.train()
    P_a, P_b = clouds(7, n=64, m=80)
    model(P_a, P_b)  # BatchNorm statistics
    model.eval()
    ready = prepare_for_inference(copy.deepcopy(model), precision)
    assert ready.concurrent_branches and not model.concurrent_branches
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        with torch.inference_mode(), precision_context("cpu", precision):
            ref = ready(P_a, P_b)  # one thread: sequential
        torch.set_num_threads(2)
        for mode in (torch.inference_mode, torch.no_grad):
            with mode(), precision_context("cpu", precision):
                got = ready(P_a, P_b)
            for a, b in zip(got[:5], ref[:5]):
                assert torch.equal(a, b)
        with torch.inference_mode(), precision_context("cpu", precision):
            plain = model(P_a, P_b)  # not prepared: autocast casts the weights, the same values
        assert torch.allclose(plain.T_ab, got.T_ab, atol=0.05 if precision == "bf16" else 1e-4)
    finally:
        torch.set_num_threads(threads)
