"""Parity of the fast model code with straightforward implementations (fp32, small sizes).

The references here are written the obvious way: the EdgeConv is EdgeConv.plain, which gathers the
(B, N, k, 2C) edge tensor [x_j − x_i, x_i] and runs Linear + BatchNorm1d over the B·N·k edges + ReLU +
max over k (itself checked point by point against the definition);
attention weights are softmax(QKᵀ/√d) averaged over heads; pointwise MLPs are Linear + BN + ReLU.
"""

from __future__ import annotations

import copy
import math

import pytest
import torch
import torch.nn.functional as F

from taxpose_cli.model.dgcnn import DGCNN, EdgeConv, argmax_neighbour, build_graph, gather_neighbours, pointwise_mlp
from taxpose_cli.model.heads import ResidualHead, WeightHead
from taxpose_cli.model.taxpose import ModelConfig, TAXPose
from taxpose_cli.model.transformer import CrossObjectTransformer, MultiHeadAttention

B, N, K = 2, 96, 8


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def _cloud(b=B, n=N):
    return torch.randn(b, n, 3) * torch.tensor([0.2, 0.1, 0.05])


def _close(a, b, rtol=1e-4, atol=1e-5, what=""):
    a, b = a.detach().double(), b.detach().double()
    err = (a - b).abs().max().item()
    assert torch.allclose(a, b, rtol=rtol, atol=atol), f"{what}: max |Δ| = {err:.3g} (scale {b.abs().max().item():.3g})"


# ---------------------------------------------------------------------------------------------
# EdgeConv


def test_plain_edgeconv_is_the_definition():
    """EdgeConv.plain, the reference of the fused layer, against the definition point by point (eval BN):
    y_i = max_j relu(BN(W_nbr (x_j − x_i) + W_ctr x_i)) over i's k neighbours."""
    conv, _ = _edge_pair(4, 5, "mixed")
    conv.eval()
    x = torch.randn(1, 10, 4)
    graph = build_graph(torch.randn(1, 10, 3), 3)
    bn = conv.bn
    want = torch.empty(1, 10, 5)
    for i in range(10):
        z = torch.stack([conv.w_nbr.weight @ (x[0, j] - x[0, i]) + conv.w_ctr.weight @ x[0, i]
                         for j in graph.idx[0, i].tolist()])  # (k, 5)
        z = (z - bn.running_mean) / torch.sqrt(bn.running_var + bn.eps) * bn.weight + bn.bias
        want[0, i] = z.relu().max(dim=0).values
    _close(conv.plain(x, graph), want, what="plain EdgeConv")


def _edge_pair(c_in, c_out, signs):
    """An EdgeConv with BN affine parameters and running statistics of the given signs, and a copy of it
    (the copy computes EdgeConv.plain, with its own, identical BN)."""
    conv = EdgeConv(c_in, c_out)
    with torch.no_grad():
        mag = torch.rand(c_out) * 1.5 + 0.2
        sign = {"pos": torch.ones(c_out), "neg": -torch.ones(c_out),
                "mixed": torch.where(torch.rand(c_out) < 0.5, -1.0, 1.0)}[signs]
        conv.bn.weight.copy_(mag * sign)
        conv.bn.bias.copy_(torch.randn(c_out) * 0.3)
        conv.bn.running_mean.copy_(torch.randn(c_out) * 0.1)
        conv.bn.running_var.copy_(torch.rand(c_out) + 0.5)
    return conv, copy.deepcopy(conv)


@pytest.mark.parametrize("kernels", ["auto", "portable"])
@pytest.mark.parametrize("signs", ["pos", "neg", "mixed"])
@pytest.mark.parametrize("c_in", [3, 16])
def test_edgeconv_train_matches_plain(signs, c_in, kernels):
    """The fused EdgeConv (forward) against EdgeConv.plain on the same weights, on the fast path's graph and
    on the portable one: outputs, gradients wrt the input and every parameter, BN running statistics."""
    conv, ref = _edge_pair(c_in, 24, signs)
    conv.train(), ref.train()
    x = (_cloud() if c_in == 3 else torch.randn(B, N, c_in)).requires_grad_()
    pts = x.detach()[..., :3].contiguous() if c_in == 3 else torch.randn(B, N, 3)
    graph = build_graph(pts, K, kernels=kernels)
    from taxpose_cli.model import edgeconv_fast

    assert graph.fast == edgeconv_fast.fast_kernels(kernels, "cpu")  # (under --kernels=portable: never)
    out = conv(x, graph)
    exp = ref.plain(x, graph)
    _close(out, exp, what="output")
    g = torch.randn_like(out)
    names = ["w_nbr.weight", "w_ctr.weight", "bn.weight", "bn.bias"]
    got = torch.autograd.grad(out, [x] + [conv.get_parameter(n) for n in names], g)
    want = torch.autograd.grad(exp, [x] + [ref.get_parameter(n) for n in names], g)
    for name, a, b in zip(["x", *names], got, want):
        _close(a, b, rtol=1e-3, atol=1e-4, what=f"grad {name}")
    _close(conv.bn.running_mean, ref.bn.running_mean, what="running_mean")
    _close(conv.bn.running_var, ref.bn.running_var, what="running_var")
    assert conv.bn.num_batches_tracked.item() == ref.bn.num_batches_tracked.item() == 1


@pytest.mark.parametrize("signs", ["pos", "neg", "mixed"])
def test_edgeconv_eval_matches_plain(signs):
    conv, ref = _edge_pair(16, 24, signs)
    conv.eval(), ref.eval()
    x = torch.randn(B, N, 16, requires_grad=True)
    graph_pts = torch.randn(B, N, 3)
    graph = build_graph(graph_pts, K)
    out = conv(x, graph)
    exp = ref.plain(x, graph)
    _close(out, exp, what="eval output")
    g = torch.randn_like(out)
    a, b = (torch.autograd.grad(o, x, g)[0] for o in (out, exp))
    _close(a, b, rtol=1e-3, atol=1e-4, what="eval grad x")
    with torch.inference_mode():
        _close(conv(x, build_graph(graph_pts, K)), exp.detach(), what="inference output")


@pytest.mark.parametrize("flushed", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16, torch.float64])
def test_argmax_neighbour_finds_a_maximum(dtype, flushed, monkeypatch):
    import taxpose_cli.model.edgeconv_fast as dg
    monkeypatch.setattr(dg, "_denormals_kept", lambda: not flushed)
    graph = build_graph(torch.randn(B, N, 3), K)
    # few distinct values: ties, zeros of both signs, negatives
    v = (torch.randint(-3, 4, (B, N, 5)).float() * 0.5).to(dtype)
    v[0, :4, 0] = -0.0
    v = torch.cat([v, torch.randn(B, N, 3).to(dtype) * 1e3], dim=-1)
    nbr = argmax_neighbour(v, graph)
    chosen = torch.gather(v, 1, nbr)
    best = gather_neighbours(v, graph).max(dim=2).values
    assert torch.equal(chosen.float(), best.float())
    # the chosen point really is a neighbour
    assert (nbr.unsqueeze(2) == graph.idx.unsqueeze(-1)).any(dim=2).all()


@pytest.mark.parametrize("zeros", [False, True])
def test_flush_denormal_fallback_matches(zeros):
    """With denormals flushed, EdgeConv switches to integer keys and still matches the reference
    (with all-zero feature rows, exact ties at ±0: outputs only, as tied gradients may differ)."""
    conv, ref_conv = _edge_pair(16, 24, "mixed")
    conv.train(), ref_conv.train()
    x = torch.randn(B, N, 16)
    if zeros:
        x[0, :10] = 0.0
    x.requires_grad_()
    graph = build_graph(torch.randn(B, N, 3), K)
    torch.set_flush_denormal(True)
    try:
        out = conv(x, graph)
    finally:
        torch.set_flush_denormal(False)
    ref = ref_conv.plain(x, graph)
    _close(out, ref, what="output with flushed denormals")
    if not zeros:
        g = torch.randn_like(out)
        _close(torch.autograd.grad(out, x, g)[0], torch.autograd.grad(ref, x, g)[0], rtol=1e-3, atol=1e-4,
               what="grad with flushed denormals")


def test_edgeconv_bf16_close_to_fp32_reference():
    conv, ref_conv = _edge_pair(16, 32, "mixed")
    conv.train(), ref_conv.train()
    x = torch.randn(B, N, 16)
    graph = build_graph(torch.randn(B, N, 3), K)
    ref = ref_conv.plain(x, graph)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = conv(x, graph)
    assert out.dtype == torch.bfloat16
    rel = ((out.float() - ref).norm() / ref.norm()).item()
    assert rel < 0.02, rel


def test_dgcnn_runs_and_backprops_in_both_precisions():
    net = DGCNN(emb_dims=32, k=K)
    P = _cloud()
    out = net(P)
    out.square().mean().backward()
    assert out.shape == (B, N, 32) and all(p.grad is not None for p in net.parameters())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out16 = net(P)
    assert torch.isfinite(out16.float()).all()


# ---------------------------------------------------------------------------------------------
# Attention


def reference_mha(m: MultiHeadAttention, x, memory):
    """Separate Q/K/V Linears, explicit softmax(QKᵀ/√d) per head, head-averaged weights."""
    b, n, c = x.shape
    h, d = m.heads, m.d_k
    split = lambda t: t.reshape(b, -1, h, d).transpose(1, 2)
    q, k, v = split(m.q(x)), split(m.k(memory)), split(m.v(memory))
    p = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d), dim=-1)
    y = (p @ v).transpose(1, 2).reshape(b, n, c)
    return m.out(y), p.mean(dim=1)


@pytest.mark.parametrize("self_attention", [True, False])
@pytest.mark.parametrize("need_weights", [True, False])
def test_attention_matches_reference(self_attention, need_weights):
    m = MultiHeadAttention(32, 4)
    x = torch.randn(B, 40, 32, requires_grad=True)
    memory = x if self_attention else torch.randn(B, 56, 32, requires_grad=True)
    y, w = m(x, memory, need_weights=need_weights)
    y_ref, w_ref = reference_mha(m, x, memory)
    _close(y, y_ref, what="attention output")
    inputs = [x] + ([] if self_attention else [memory]) + list(m.parameters())
    gy = torch.randn_like(y)
    if need_weights:
        _close(w, w_ref, rtol=1e-5, atol=1e-7, what="weights")
        assert w.dtype == torch.float32
        _close(w.sum(-1), torch.ones(B, 40), what="weights rows sum to 1")
        gw = torch.randn_like(w)
        got = torch.autograd.grad((y * gy).sum() + (w * gw).sum(), inputs)
        exp = torch.autograd.grad((y_ref * gy).sum() + (w_ref * gw).sum(), inputs)
    else:
        assert w is None
        got, exp = torch.autograd.grad(y, inputs, gy), torch.autograd.grad(y_ref, inputs, gy)
    for i, (a, b) in enumerate(zip(got, exp)):
        _close(a, b, rtol=1e-3, atol=1e-5, what=f"grad {i}")


def test_attention_weights_gradient_alone():
    """Only the weights feed the loss (the correspondence path): gradients still match."""
    m = MultiHeadAttention(16, 2)
    x, mem = torch.randn(1, 12, 16, requires_grad=True), torch.randn(1, 20, 16, requires_grad=True)
    gw = torch.randn(1, 12, 20)
    got = torch.autograd.grad((m(x, mem, need_weights=True)[1] * gw).sum(), [x, mem, m.q.weight, m.k.bias])
    exp = torch.autograd.grad((reference_mha(m, x, mem)[1] * gw).sum(), [x, mem, m.q.weight, m.k.bias])
    for a, b in zip(got, exp):
        _close(a, b, rtol=1e-3, atol=1e-6, what="weights-only grad")


def test_attention_bf16_weights_close():
    m = MultiHeadAttention(64, 4)
    x, mem = torch.randn(B, 48, 64), torch.randn(B, 64, 64)
    _, w_ref = reference_mha(m, x, mem)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        _, w = m(x, mem, need_weights=True)
    assert w.dtype == torch.float32
    assert (w - w_ref).abs().max().item() < 0.02 * w_ref.max().item()


# ---------------------------------------------------------------------------------------------
# Pointwise MLPs, heads, eval paths


def reference_mlp(mlp, x):
    for i in range(0, len(mlp), 3):
        lin, bn = mlp[i], mlp[i + 1]
        h = x @ lin.weight.t()
        h = F.batch_norm(h.reshape(-1, h.shape[-1]), bn.running_mean, bn.running_var, bn.weight, bn.bias,
                         bn.training, bn.momentum, bn.eps).reshape(h.shape)
        x = F.relu(h)
    return x


@pytest.mark.parametrize("train", [True, False])
def test_pointwise_mlp_matches_reference(train):
    mlp = pointwise_mlp([16, 24, 8])
    with torch.no_grad():
        for i in (1, 4):
            mlp[i].eps = 0.05  # large enough to matter at the tolerance
            mlp[i].weight.copy_(torch.randn(mlp[i].weight.shape))
            mlp[i].running_mean.copy_(torch.randn(mlp[i].running_mean.shape) * 0.2)
            mlp[i].running_var.copy_(torch.rand(mlp[i].running_var.shape) + 0.5)
    ref = copy.deepcopy(mlp)
    mlp.train(train), ref.train(train)
    x = torch.randn(B, 30, 16, requires_grad=True)
    out, exp = mlp(x), reference_mlp(ref, x)
    _close(out, exp, what="mlp output")
    g = torch.randn_like(out)
    _close(torch.autograd.grad(out, x, g)[0], torch.autograd.grad(exp, x, g)[0], rtol=1e-3, what="mlp grad")
    if train:
        _close(mlp[1].running_var, ref[1].running_var, what="running_var")
    with torch.inference_mode():
        _close(mlp(x), reference_mlp(ref, x), what="inference output")


def test_state_dict_keys_unchanged():
    keys = set(TAXPose(ModelConfig()).state_dict())
    for k in ("action.embed.edge_convs.0.w_nbr.weight", "action.embed.edge_convs.3.bn.running_var",
              "action.embed.project.0.weight", "action.embed.project.1.running_mean",
              "anchor.cross.decoder.cross_attn.q.weight", "anchor.cross.encoder.attn.v.bias",
              "action.cross.encoder.ff.0.weight", "action.cross.encoder.ff.2.bias",
              "action.residual.mlp.6.weight", "action.residual.out.weight", "anchor.weight.mlp.13.running_var"):
        assert k in keys, k


def test_eval_paths_follow_parameter_updates():
    torch.manual_seed(1)
    cfg = ModelConfig(emb_dims=32, k=K, heads=4, ff_dims=64)
    model = TAXPose(cfg)
    P_a, P_b = _cloud(1, 64), _cloud(1, 80)
    model.train()
    model(P_a, P_b)  # set running stats
    model.eval()

    def fresh():  # the same eval forward with gradients enabled
        return model(P_a, P_b).T_ab.detach()

    with torch.inference_mode():
        first = model(P_a, P_b).T_ab
    _close(first, fresh(), what="inference vs grad-enabled eval")
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    model.train()
    pred = model(P_a, P_b)
    (pred.V_a.square().mean() + pred.w_a.square().sum()).backward()
    opt.step()
    model.eval()
    with torch.inference_mode():
        after = model(P_a, P_b).T_ab
    _close(after, fresh(), what="after optimizer step")
    other = TAXPose(cfg).state_dict()
    model.load_state_dict(other)
    with torch.no_grad():
        loaded = model(P_a, P_b).T_ab
    _close(loaded, fresh(), what="after load_state_dict")


def test_heads_and_transformer_bf16_smoke():
    psi = torch.randn(B, 40, 64)
    tr, rh, wh = CrossObjectTransformer(64, 4, 128), ResidualHead(64), WeightHead(64)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        t, w = tr(psi, torch.randn(B, 50, 64))
        d, logit = rh(psi), wh(psi)
    assert t.shape == (B, 40, 64) and w.shape == (B, 40, 50) and d.shape == (B, 40, 3) and logit.shape == (B, 40)
    assert all(torch.isfinite(z.float()).all() for z in (t, w, d, logit))


@pytest.mark.parametrize("n", [96, 256, 100])
@pytest.mark.parametrize("how", ["kdtree", "topk"])
def test_knn_is_exact(n, how):
    """The k-d tree and the two-stage top-k selection return k nearest neighbours (same distances as a
    full top-k)."""
    from taxpose_cli.model.dgcnn import knn, knn_topk
    P = _cloud(3, n)
    P[0, 5] = P[0, 7]  # a duplicate point: ties
    d = torch.cdist(P.double(), P.double())
    got = (knn if how == "kdtree" else knn_topk)(P, K)
    ref = d.topk(K, dim=-1, largest=False).indices
    assert got.shape == (3, n, K)
    assert torch.equal(d.gather(-1, got).sort(-1).values, d.gather(-1, ref).sort(-1).values)
    assert (got == torch.arange(n).view(1, n, 1)).any(-1).all()  # self included
    assert (got.sort(-1).values.diff(dim=-1) > 0).all()  # no index twice


@pytest.mark.parametrize("group", [1, 3, K])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_argmax_neighbour_grouping(group, dtype, monkeypatch):
    """The integer-key fallback (used when denormals are flushed) gives the same answer whatever the
    number of neighbours gathered per step."""
    import taxpose_cli.model.edgeconv_fast as dg
    monkeypatch.setattr(dg, "_denormals_kept", lambda: False)
    key_bytes = 4 if dtype == torch.bfloat16 else 8
    monkeypatch.setattr(dg, "_GROUP_BYTES", group * B * N * 16 * key_bytes)
    graph = build_graph(torch.randn(B, N, 3), K)
    v = torch.randn(B, N, 16).to(dtype)
    nbr = argmax_neighbour(v, graph)
    assert torch.equal(torch.gather(v, 1, nbr), gather_neighbours(v, graph).max(dim=2).values)


def reference_transformer(tr: CrossObjectTransformer, phi_a, phi_b):
    """DCP's pre-norm encoder/decoder written out: x + sublayer(LN(x)), FF = Linear-ReLU-Linear."""
    def ff(m, x):
        return m[2](F.relu(m[0](x)))

    enc, dec = tr.encoder, tr.decoder
    x = phi_b
    h = enc.norm1(x)
    x = x + reference_mha(enc.attn, h, h)[0]
    memory = tr.enc_norm(x + ff(enc.ff, enc.norm2(x)))
    x = phi_a
    h = dec.norm1(x)
    x = x + reference_mha(dec.self_attn, h, h)[0]
    y, w = reference_mha(dec.cross_attn, dec.norm2(x), memory)
    x = x + y
    return tr.dec_norm(x + ff(dec.ff, dec.norm3(x))), w


def test_transformer_matches_reference():
    tr = CrossObjectTransformer(32, 4, 48)
    phi_a, phi_b = torch.randn(B, 40, 32, requires_grad=True), torch.randn(B, 56, 32, requires_grad=True)
    t, w = tr(phi_a, phi_b)
    t_ref, w_ref = reference_transformer(tr, phi_a, phi_b)
    _close(t, t_ref, what="transformer output")
    _close(w, w_ref, rtol=1e-5, atol=1e-7, what="transformer weights")
    gt, gw = torch.randn_like(t), torch.randn_like(w)
    inputs = [phi_a, phi_b] + list(tr.parameters())
    got = torch.autograd.grad((t * gt).sum() + (w * gw).sum(), inputs)
    exp = torch.autograd.grad((t_ref * gt).sum() + (w_ref * gw).sum(), inputs)
    for i, (a, b) in enumerate(zip(got, exp)):
        _close(a, b, rtol=1e-3, atol=1e-5, what=f"transformer grad {i}")


@pytest.mark.parametrize("train", [True, False])
def test_dgcnn_matches_reference(train):
    net = DGCNN(emb_dims=32, k=K)
    ref = copy.deepcopy(net)
    net.train(train), ref.train(train)
    P = _cloud().requires_grad_()
    out = net(P)
    graph = build_graph(P.detach(), K)
    x, feats = P, []
    for conv in ref.edge_convs:
        x = conv.plain(x, graph)
        feats.append(x)
    exp = reference_mlp(ref.project, torch.cat(feats, dim=-1))
    _close(out, exp, what="dgcnn output")
    g = torch.randn_like(out)
    _close(torch.autograd.grad(out, P, g)[0], torch.autograd.grad(exp, P, g)[0], rtol=1e-3, atol=1e-4,
           what="dgcnn grad wrt points")


def _random_graph(b, n, k):
    from taxpose_cli.model.edgeconv_fast import NeighbourGraph, _csr
    idx = torch.randint(0, n, (b, n, k))
    idx[..., 0] = torch.arange(n)
    flat = (idx + (torch.arange(b) * n).view(b, 1, 1)).reshape(-1)
    adj = _csr(torch.arange(b * n + 1) * k, flat, b * n, "cpu")
    return NeighbourGraph(idx, flat, adj, torch.ones(b, n, 1) * k)


@pytest.mark.parametrize("n", [5000, 70000])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_argmax_neighbour_large_indices(n, dtype):
    """Point indices beyond 12/16 bits survive the key packing (bf16 beyond 2^16 points: fp64 keys)."""
    graph = _random_graph(1, n, 4)
    v = torch.randn(1, n, 3).to(dtype)
    nbr = argmax_neighbour(v, graph)
    assert torch.equal(torch.gather(v, 1, nbr), gather_neighbours(v, graph).max(dim=2).values)
    assert (nbr.unsqueeze(2) == graph.idx.unsqueeze(-1)).any(dim=2).all()


def test_float64_model_runs_and_gradchecks_edgeconv():
    """A float64 EdgeConv is computed in float64 throughout (torch.autograd.gradcheck passes)."""
    conv = EdgeConv(5, 6).double()
    with torch.no_grad():
        conv.bn.weight.copy_(torch.tensor([1.0, -0.5, 0.7, -1.2, 0.3, 2.0]))
    x = torch.randn(1, 24, 5, dtype=torch.float64, requires_grad=True)
    graph = build_graph(torch.randn(1, 24, 3, dtype=torch.float64), 4)
    assert conv(x, graph).dtype == torch.float64
    assert torch.autograd.gradcheck(lambda t: conv(t, graph), (x,), eps=1e-6, atol=1e-5)
    m = MultiHeadAttention(8, 2).double()
    y, w = m(torch.randn(1, 6, 8, dtype=torch.float64), torch.randn(1, 7, 8, dtype=torch.float64), need_weights=True)
    assert y.dtype == w.dtype == torch.float64


# ---------------------------------------------------------------------------------------------
# The DCP-form DGCNN (model.dgcnn = "dcp")


class ReferenceDCPDGCNN(torch.nn.Module):
    """The authors' (DCP's) DGCNN written out in its own layout: (B, C, N) clouds, a dense k-NN by full
    pairwise distances, edge features [x_j, x_i] as a (B, 6, N, k) tensor, Conv2d 1×1 + BatchNorm2d +
    ReLU applied in sequence on the edge features, a max over k after each, the four maxima concatenated
    (512) and Conv1d + BatchNorm1d + ReLU to emb_dims."""

    def __init__(self, emb_dims, k):
        super().__init__()
        self.k = k
        widths = (64, 64, 128, 256)
        self.convs = torch.nn.ModuleList(torch.nn.Conv2d(ci, co, 1, bias=False)
                                         for ci, co in zip((6, 64, 64, 128), widths))
        self.bns = torch.nn.ModuleList(torch.nn.BatchNorm2d(co) for co in widths)
        self.conv5 = torch.nn.Conv1d(sum(widths), emb_dims, 1, bias=False)
        self.bn5 = torch.nn.BatchNorm1d(emb_dims)

    def forward(self, x):  # x: (B, 3, N)
        b, _, n = x.shape
        pts = x.transpose(1, 2)  # (B, N, 3)
        d = ((pts.unsqueeze(2) - pts.unsqueeze(1)) ** 2).sum(-1)  # (B, N, N) squared distances
        idx = d.topk(self.k, dim=-1, largest=False).indices  # (B, N, k), self included
        xj = torch.gather(pts.unsqueeze(1).expand(b, n, n, 3), 2, idx.unsqueeze(-1).expand(b, n, self.k, 3))
        xi = pts.unsqueeze(2).expand(b, n, self.k, 3)
        h = torch.cat([xj, xi], dim=-1).permute(0, 3, 1, 2)  # (B, 6, N, k)
        maxima = []
        for conv, bn in zip(self.convs, self.bns):
            h = F.relu(bn(conv(h)))
            maxima.append(h.max(dim=-1).values)  # (B, C, N)
        return F.relu(self.bn5(self.conv5(torch.cat(maxima, dim=1))))  # (B, emb_dims, N)

    def copy_into(self, net: DGCNN):
        """Copy this reference's weights (and BN state) into ``net`` (a DGCNN of form "dcp")."""
        with torch.no_grad():
            for conv, bn, layer in zip(self.convs, self.bns, net.edge_convs):
                layer.lin.weight.copy_(conv.weight[:, :, 0, 0])
                layer.bn.load_state_dict(bn.state_dict())
            net.project[0].weight.copy_(self.conv5.weight[:, :, 0])
            net.project[1].load_state_dict(self.bn5.state_dict())


@pytest.mark.parametrize("kernels", ["auto", "portable"])
@pytest.mark.parametrize("train", [True, False])
def test_dcp_dgcnn_matches_a_direct_transcription(train, kernels):
    """model.dgcnn = "dcp" against ReferenceDCPDGCNN with the same weights: outputs, gradients wrt the points
    and the weights, and the BN running statistics, on both kernel paths."""
    ref = ReferenceDCPDGCNN(32, K)
    with torch.no_grad():  # non-trivial BN states, of both signs
        for bn in list(ref.bns) + [ref.bn5]:
            bn.weight.copy_(torch.randn(bn.weight.shape))
            bn.bias.copy_(torch.randn(bn.bias.shape) * 0.3)
            bn.running_mean.copy_(torch.randn(bn.running_mean.shape) * 0.1)
            bn.running_var.copy_(torch.rand(bn.running_var.shape) + 0.5)
    net = DGCNN(emb_dims=32, k=K, form="dcp", kernels=kernels)
    ref.copy_into(net)
    net.train(train), ref.train(train)
    P = _cloud().requires_grad_()
    out = net(P)
    exp = ref(P.transpose(1, 2)).transpose(1, 2)
    _close(out, exp, what="dcp output")
    g = torch.randn_like(out)
    got = torch.autograd.grad(out, [P, net.edge_convs[0].lin.weight, net.edge_convs[3].lin.weight,
                                    net.edge_convs[2].bn.weight, net.project[0].weight], g)
    want = torch.autograd.grad(exp, [P, ref.convs[0].weight, ref.convs[3].weight, ref.bns[2].weight,
                                     ref.conv5.weight], g)
    for name, a, b in zip(["points", "conv1", "conv4", "bn3", "conv5"], got, want):
        _close(a, b.reshape(a.shape), rtol=1e-3, atol=1e-4, what=f"dcp grad {name}")
    for layer, bn in zip(net.edge_convs, ref.bns):
        _close(layer.bn.running_mean, bn.running_mean, what="running_mean")
        _close(layer.bn.running_var, bn.running_var, what="running_var")
    # the structure: one gather on xyz, 6 input channels, widths 64, 64, 128, 256 -> 512 -> emb_dims
    assert [layer.lin.weight.shape[1] for layer in net.edge_convs] == [6, 64, 64, 128]
    assert net.project[0].weight.shape == (32, 512)


def test_dcp_dgcnn_differs_from_chained():
    """The two forms are different networks: other parameters (layers 2-4 half as wide at the input)."""
    chained, dcp = DGCNN(32, K), DGCNN(32, K, form="dcp")
    n = lambda m: sum(p.numel() for p in m.parameters())
    assert n(chained) - n(dcp) == 64 * 64 + 64 * 128 + 128 * 256  # the x_i halves of layers 2-4
    assert set(chained.state_dict()) != set(dcp.state_dict())
