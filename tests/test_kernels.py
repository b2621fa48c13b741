"""Device-portable kernels (``model.kernels``), the CUDA-specific settings, and the DCP-form DGCNN.

No GPU here: the portable path runs on the CPU and is compared with the CPU fast path; a training step
and a prediction under ``portable`` must not reach any CPU-only op (sparse CSR tensors, the sparse
``amax`` reduction, scipy's k-d tree, numpy round-trips inside the network).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode
from typer.testing import CliRunner

from taxpose_cli.losses import LossConfig, taxpose_loss
from taxpose_cli.model.dgcnn import DGCNN, build_graph, fast_kernels
from taxpose_cli.model.taxpose import ModelConfig, TAXPose, precision_context

B, N, K = 2, 96, 8
SMALL = dict(emb_dims=32, ff_dims=64, k=K)


def _cloud(seed=0, b=B, n=N):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, n, 3, generator=g) * torch.tensor([0.2, 0.1, 0.05])


def _rel(a, b) -> float:
    """max |a − b| relative to max |b| (a scale-free 'equal to' for outputs and gradients)."""
    a, b = a.detach().double(), b.detach().double()
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-30)).item()


def _dgcnn_run(net: DGCNN, P: torch.Tensor, g: torch.Tensor, precision: str = "fp32"):
    """Output, gradient wrt the points and every parameter's gradient of <net(P), g>."""
    net.zero_grad()
    P = P.clone().requires_grad_()
    with precision_context("cpu", precision):
        out = net(P)
    (out.float() * g).sum().backward()
    return [out.float().detach(), P.grad] + [p.grad.clone() for p in net.parameters()]


def _pair(form: str, train: bool, seed: int = 1):
    torch.manual_seed(seed)
    fast = DGCNN(32, K, form=form, kernels="auto")
    with torch.no_grad():  # BN affine parameters of both signs (the fast path's min/max switch)
        for m in fast.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.weight.copy_(torch.randn(m.weight.shape))
                m.bias.copy_(torch.randn(m.bias.shape) * 0.3)
                m.running_mean.copy_(torch.randn(m.running_mean.shape) * 0.1)
                m.running_var.copy_(torch.rand(m.running_var.shape) + 0.5)
    portable = copy.deepcopy(fast)
    portable.kernels = "portable"
    fast.train(train), portable.train(train)
    return fast, portable


@pytest.mark.fast_path
def test_kernels_setting_is_validated_and_auto_means_fast_on_cpu_only():
    assert fast_kernels("auto", "cpu") and not fast_kernels("portable", "cpu")
    assert not fast_kernels("auto", "cuda") and not fast_kernels("auto", "meta")
    with pytest.raises(ValueError, match="model.kernels"):
        ModelConfig(kernels="fast")
    with pytest.raises(ValueError, match="model.dgcnn"):
        ModelConfig(dgcnn="dgcnn")
    assert ModelConfig().kernels == "auto" and ModelConfig().dgcnn == "chained"  # old behaviour by default
    assert build_graph(_cloud(), K).adj is not None
    assert build_graph(_cloud(), K, kernels="portable").adj is None


@pytest.mark.parametrize("train", [True, False])
@pytest.mark.parametrize("form", ["chained", "dcp"])
def test_portable_equals_fast_path_fp32(form, train):
    """Forward, gradients wrt points and all parameters, and BN running statistics: equal to 1e-5."""
    fast, portable = _pair(form, train)
    P = _cloud(2)
    g = torch.randn(B, N, 32, generator=torch.Generator().manual_seed(3))
    got, exp = _dgcnn_run(portable, P, g), _dgcnn_run(fast, P, g)
    names = ["output", "grad points"] + [f"grad {n}" for n, _ in fast.named_parameters()]
    for name, a, b in zip(names, got, exp):
        assert _rel(a, b) < 1e-5, (name, _rel(a, b))
    for (name, a), (_, b) in zip(portable.named_buffers(), fast.named_buffers()):
        assert torch.allclose(a.double(), b.double(), rtol=1e-5, atol=1e-7), name


def test_portable_equals_fast_path_whole_model_fp32():
    """The whole TAX-Pose model, loss and gradients: the kernels are the only difference. (Seed 1: with some
    untrained weights, e.g. seed 0, the SVD is so ill-conditioned that merely permuting the points moves
    the gradients by 2e-4; here that permutation moves them by 2e-6.)"""
    torch.manual_seed(1)
    fast = TAXPose(ModelConfig(**SMALL)).train()
    portable = TAXPose(ModelConfig(**SMALL, kernels="portable")).train()
    portable.load_state_dict(fast.state_dict())
    P_a, P_b = _cloud(5, n=80) + 0.3, _cloud(6, n=112) - 0.2
    T_gt = torch.eye(4).expand(B, 4, 4)
    results = []
    for model in (fast, portable):
        pred = model(P_a, P_b)
        loss = taxpose_loss(pred, T_gt, P_a, P_b, LossConfig()).total
        loss.backward()
        results.append((pred.T_ab.detach(), loss.detach(), torch.cat([p.grad.flatten() for p in model.parameters()])))
    (T_f, l_f, g_f), (T_p, l_p, g_p) = results
    assert _rel(T_p, T_f) < 1e-5 and _rel(l_p, l_f) < 1e-5
    assert ((g_p - g_f).norm() / g_f.norm()).item() < 1e-5


def _nrel(a, b) -> float:
    """‖a − b‖ / ‖b‖: the error of a whole output or gradient tensor."""
    a, b = a.detach().double(), b.detach().double()
    return ((a - b).norm() / b.norm().clamp_min(1e-30)).item()


# In bf16 both paths round the same bf16 quantities; they differ from each other only by the order of the
# fp32 sums (edge statistics) and by which of several bf16-tied neighbours takes a max's gradient: changes
# of one bf16 rounding, of either sign, next to errors (bf16 vs fp32) made of many such roundings. Over
# seeds 0-9, for the output and every gradient tensor, the ratio (portable error / fast error) measured
# 0.77-1.17 (chained) and 0.84-1.04 (dcp); 1.25 covers that spread. Summing the edge moments in bf16
# instead of fp32 in the portable path raises the ratio to 1.5, which fails.
BF16_FACTOR = 1.25


@pytest.mark.parametrize("form", ["chained", "dcp"])
def test_portable_bf16_no_farther_from_fp32_than_fast(form):
    fast, portable = _pair(form, True)
    P = _cloud(6)
    g = torch.randn(B, N, 32, generator=torch.Generator().manual_seed(7))
    ref = _dgcnn_run(copy.deepcopy(fast), P, g, "fp32")
    e_fast = [_nrel(a, b) for a, b in zip(_dgcnn_run(fast, P, g, "bf16"), ref)]
    e_port = [_nrel(a, b) for a, b in zip(_dgcnn_run(portable, P, g, "bf16"), ref)]
    assert 0 < e_fast[0] < 0.05  # bf16 really ran, and the fast path is close to fp32
    names = ["output", "grad points"] + [f"grad {n}" for n, _ in fast.named_parameters()]
    for name, ep, ef in zip(names, e_port, e_fast):
        assert ep <= BF16_FACTOR * ef + 1e-6, (name, ep, ef)


# ---------------------------------------------------------------------------------------------
# No CPU-only op under `portable`


class _NoSparse(TorchDispatchMode):
    """Raises on any op that takes or makes a non-strided (sparse) tensor; counts the ops it saw."""

    def __init__(self):
        super().__init__()
        self.ops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        self.ops += 1
        for t in torch.utils._pytree.tree_leaves((args, kwargs, out)):
            if isinstance(t, torch.Tensor) and t.layout != torch.strided:
                raise AssertionError(f"{func} uses a {t.layout} tensor (CPU-only kernels)")
        return out


@pytest.fixture
def cpu_only_ops_raise(monkeypatch):
    """torch.sparse.mm with reduce= (CSR on CPU only), sparse CSR tensors, scipy's k-d tree and, inside the
    network's forward and backward passes, numpy round-trips: each raises."""
    import scipy.spatial

    import taxpose_cli.model.edgeconv_fast as dg

    real_mm = torch.sparse.mm

    def sparse_mm(*args, **kwargs):
        if "reduce" in kwargs or len(args) > 2:
            raise AssertionError("torch.sparse.mm(..., reduce=) is CPU-only")
        return real_mm(*args, **kwargs)

    def forbidden(what):
        def f(*a, **k):
            raise AssertionError(f"{what} is CPU-only")
        return f

    monkeypatch.setattr(torch.sparse, "mm", sparse_mm)
    monkeypatch.setattr(torch, "sparse_csr_tensor", forbidden("torch.sparse_csr_tensor"))
    monkeypatch.setattr(scipy.spatial, "cKDTree", forbidden("scipy's cKDTree"))
    monkeypatch.setattr(dg, "_denormals_kept", forbidden("the denormal probe (a CPU tensor)"))

    in_net = [0]
    real_numpy, real_from_numpy = torch.Tensor.numpy, torch.from_numpy

    def tensor_numpy(self, *a, **k):
        assert not in_net[0], "Tensor.numpy() inside the network"
        return real_numpy(self, *a, **k)

    def from_numpy(arr):
        assert not in_net[0], "torch.from_numpy inside the network"
        return real_from_numpy(arr)

    def guarded(f):
        def g(*a, **k):
            in_net[0] += 1
            try:
                return f(*a, **k)
            finally:
                in_net[0] -= 1
        return g

    monkeypatch.setattr(torch.Tensor, "numpy", tensor_numpy)
    monkeypatch.setattr(torch, "from_numpy", from_numpy)
    monkeypatch.setattr(TAXPose, "forward", guarded(TAXPose.forward))
    monkeypatch.setattr(torch.Tensor, "backward", guarded(torch.Tensor.backward))
    return in_net


@pytest.mark.fast_path
def test_the_guards_catch_the_fast_path(cpu_only_ops_raise, monkeypatch):
    """The fixture's guards do fire on the CPU fast path and on a numpy round-trip inside the network
    (so the next test can fail), and let the portable model through."""
    with pytest.raises(AssertionError, match="CPU-only"):
        DGCNN(16, K)(_cloud())
    with pytest.raises(AssertionError, match="CPU-only"):
        with _NoSparse():
            build_graph(_cloud(), K, sparse=True, kernels="auto").adj.to_dense()
    model = TAXPose(ModelConfig(**SMALL, kernels="portable"))
    assert model(_cloud(), _cloud(1)).T_ab.shape == (B, 4, 4)
    real = DGCNN.forward
    monkeypatch.setattr(DGCNN, "forward", lambda self, P, goal=None: real(self, torch.from_numpy(P.numpy())))
    with pytest.raises(AssertionError, match="inside the network"):
        model(_cloud(), _cloud(1))


@pytest.mark.parametrize("form", ["chained", "dcp"])
def test_training_step_and_prediction_use_no_cpu_only_op(tmp_path, cpu_only_ops_raise, form):
    from conftest import make_demo
    from taxpose_cli.inference import Predictor
    from taxpose_cli.config import Config, apply_overrides
    from taxpose_cli.training import train

    rng = np.random.default_rng(0)
    demos = [make_demo(rng, i) for i in range(2)]
    cfg = apply_overrides(Config(), {"model.emb_dims": 32, "model.ff_dims": 64, "model.k": K,
                                     "model.kernels": "portable", "model.dgcnn": form, "sample.num_points": 64,
                                     "train.steps": 2, "train.batch_size": 2, "train.val_samples": 2,
                                     "train.val_every": 2, "train.log_every": 1})
    mode = _NoSparse()
    with mode:
        metrics = train(demos, cfg, tmp_path / "run", device="cpu", precision="bf16")
    assert mode.ops > 1000 and np.isfinite(metrics["fit_rot_err_deg"])  # the steps and a validation ran
    pred = Predictor(tmp_path / "run" / "model.pt", "cpu", "bf16", 0)
    assert pred.cfg.model.kernels == "portable"
    P_a, P_b = (pred.prepare(getattr(demos[0], f"{r}_points"), r, r) for r in ("action", "anchor"))
    with _NoSparse():
        T = pred.run(P_a, P_b, None)
    assert T.shape == (4, 4) and np.isfinite(T).all()


# ---------------------------------------------------------------------------------------------
# Devices and CUDA settings


def test_pretraining_probe_follows_the_clouds_device(monkeypatch):
    """invariance_score draws its transforms on the CPU generator and must move them (and its arange) to
    the clouds' device; recorded through the devices the DGCNN and the comparison receive."""
    from taxpose_cli import pretraining, se3

    seen = []
    real = se3.transform_points

    def transform_points(T, P):
        seen.append((T.device, P.device))
        return real(T, P)

    monkeypatch.setattr(pretraining.se3, "transform_points", transform_points)
    clouds = _cloud(8, b=2, n=48)
    score = pretraining.invariance_score(DGCNN(16, K, kernels="portable"), clouds, torch.Generator().manual_seed(0))
    assert 0.0 <= score <= 1.0 and seen == [(clouds.device, clouds.device)]
    import inspect
    src = inspect.getsource(pretraining.invariance_score)
    assert "torch.arange(clouds.shape[1], device=clouds.device)" in src
    assert "random_rigid(clouds.shape[0], gen).to(clouds.device)" in src


def test_svd_runs_without_tf32(monkeypatch):
    """TF32 (10 mantissa bits) is off inside the weighted SVD and the geometric part of the model, and
    the caller's setting is back afterwards."""
    from taxpose_cli import svd

    seen = []
    real = torch.linalg.svd

    def spy(H, *a, **k):
        seen.append((torch.backends.cuda.matmul.allow_tf32, torch.get_float32_matmul_precision()))
        return real(H, *a, **k)

    monkeypatch.setattr(torch.linalg, "svd", spy)
    previous = torch.get_float32_matmul_precision()
    torch.backends.cuda.matmul.allow_tf32 = True
    try:
        torch.manual_seed(0)
        TAXPose(ModelConfig(**SMALL)).eval()(_cloud(), _cloud(1))
        svd.weighted_svd(_cloud(), _cloud(1))
        assert torch.backends.cuda.matmul.allow_tf32  # restored
    finally:
        torch.set_float32_matmul_precision(previous)
    assert seen == [(False, "highest")] * 2


def test_process_group_backend():
    from taxpose_cli.training import process_group_backend

    assert process_group_backend(torch.device("cuda", 0)) == "nccl"
    assert process_group_backend(torch.device("cpu")) == "gloo"


@pytest.mark.filterwarnings("ignore:CUDA is not available")
def test_autocast_follows_the_device():
    ctx = precision_context(torch.device("cuda", 1), "bf16")
    assert isinstance(ctx, torch.autocast) and ctx.device == "cuda" and ctx.fast_dtype == torch.bfloat16
    assert precision_context("cpu", "bf16").device == "cpu"


@pytest.mark.skipif(torch.cuda.is_available(), reason="tests the message of a machine without CUDA")
@pytest.mark.parametrize("command", ["train", "predict", "pretrain"])
def test_device_cuda_without_cuda_is_one_line_and_exit_2(tmp_path, tiny_dataset, command):
    from conftest import TINY, untrained_checkpoint
    from taxpose_cli.cli import app

    if command == "train":
        argv = ["train", tiny_dataset, "-o", tmp_path / "r"] + [a for s in (*TINY, "train.steps=1") for a in ("--set", s)]
    elif command == "predict":
        cloud = tmp_path / "c.npy"
        np.save(cloud, np.random.default_rng(0).normal(size=(120, 3)).astype(np.float32))
        argv = ["predict", cloud, cloud, "-m", untrained_checkpoint(tmp_path / "m.pt", "test.place"),
                "-o", tmp_path / "p.json"]
    else:
        argv = ["pretrain", "--category", "mug", "-o", tmp_path / "e.pt"]
    result = CliRunner().invoke(app, [str(a) for a in argv] + ["--device", "cuda"])
    assert result.exit_code == 2, result.output
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: --device: cuda"), result.output
    assert not (tmp_path / "r" / "model.pt").exists() and not (tmp_path / "p.json").exists()


def test_resume_may_change_the_kernels_but_not_the_dgcnn_form(tmp_path, tiny_dataset):
    from conftest import TINY
    from taxpose_cli.cli import app

    def train(*extra):
        argv = ["train", str(tiny_dataset), "-o", str(tmp_path / "r")]
        for item in (*TINY, *extra):
            argv += ["--set", item]
        return CliRunner().invoke(app, argv + (["--resume"] if "train.steps=2" in extra else []))

    assert train("train.steps=1").exit_code == 0
    other_form = train("train.steps=2", "model.dgcnn=dcp")
    assert other_form.exit_code == 2 and "model settings" in other_form.output
    resumed = train("train.steps=2", "model.kernels=portable")
    assert resumed.exit_code == 0, resumed.output
    saved = torch.load(tmp_path / "r" / "model.pt", weights_only=True)
    assert saved["step"] == 2 and saved["config"]["model"]["kernels"] == "portable"


def test_shipped_place_model_predicts_the_same_on_the_portable_kernels(monkeypatch):
    """The shipped checkpoint (model.kernels absent: auto) predicts, in fp32, the same pose whichever kernels
    run its DGCNNs (what a GPU user gets from the same file)."""
    from taxpose_cli.checkpoint import shipped_model
    from taxpose_cli.inference import Predictor

    monkeypatch.delenv("TAXPOSE_MODELS", raising=False)
    pred = Predictor(shipped_model("ndf.mug_place"), "cpu", "fp32", 0, "ndf.mug_place")
    assert pred.cfg.model.kernels == "auto" and pred.cfg.model.dgcnn == "chained"
    rng = np.random.default_rng(1)
    P_a = pred.prepare(rng.normal(size=(1500, 3)) * [0.04, 0.04, 0.05], "a", "action")
    P_b = pred.prepare(rng.normal(size=(1500, 3)) * [0.1, 0.1, 0.2] + 0.3, "b", "anchor")
    T_fast = pred.run(P_a, P_b, None)
    embeds = [m for m in pred.net.modules() if isinstance(m, DGCNN)]
    assert len(embeds) == 2
    for m in embeds:
        m.kernels = "portable"
    T_port = pred.run(P_a, P_b, None)
    assert np.abs(T_port - T_fast).max() < 1e-4, np.abs(T_port - T_fast).max()
