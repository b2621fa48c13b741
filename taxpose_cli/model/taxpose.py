"""The TAX-Pose network: (P_A, P_B) -> cross-pose T_AB, with its correspondences and weights.

Data flow for one pair (shapes per batch element; A = action, N points; B = anchor, M points)::

    P_A (N,3) ─ centre ─ DGCNN_A ─ φ_A ─┐                      ┌─ g_R,A ─ δ_A ─┐
                                        ├─ g_T,A ─ ψ_A, W_AB ──┤               ├─ Ṽ_A = W_AB P_B + δ_A
    P_B (M,3) ─ centre ─ DGCNN_B ─ φ_B ─┤                      └─ α-head ─ α_A │
                                        └─ g_T,B ─ ψ_B, W_BA ── (same) ────────┴─ Ṽ_B = W_BA P_A + δ_B
    T_AB = weighted_svd(P_A → Ṽ_A, α_A ; Ṽ_B → P_B, α_B)              (App. D, Eq. 13–15)

Clouds are mean-centred only as the DGCNN's input (App. B); soft correspondences, residuals and
the SVD use the original coordinates, which makes the whole model translation-equivariant.
Action and anchor have their own weights throughout. Run the features under
``precision_context`` for bf16; the geometric part always runs in float32.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import asdict, dataclass
from typing import NamedTuple

import torch
from torch import nn

from taxpose_cli.model.dgcnn import DGCNN, DGCNN_FORMS, KERNELS
from taxpose_cli.model.heads import ResidualHead, WeightHead, normalise_weights
from taxpose_cli.model.transformer import CrossObjectTransformer, MLPCross
from taxpose_cli.svd import full_fp32_matmul, weighted_svd

CROSS_MODES = ("transformer", "mlp")
CORRESPONDENCE_MODES = ("attention", "dot")
WEIGHT_MODES = ("l1_sigmoid", "softmax", "uniform")


METHODS = ("taxpose", "goal_flow", "e2e")


@dataclass
class ModelConfig:
    """Architecture of a TAX-Pose model (defaults: the paper's NDF configuration)."""

    method: str = "taxpose"  # "taxpose"; "goal_flow": Goal Flow (settings in [goal_flow]); "e2e": a step policy
    emb_dims: int = 512  # embedding width φ, ψ (App. F.1.1 item 6 ablates 16)
    k: int = 20  # DGCNN neighbours, self included
    heads: int = 4  # attention heads of g_T
    ff_dims: int = 1024  # g_T feed-forward width
    cross: str = "transformer"  # "transformer" or "mlp" (the 3-layer MLP ablation, item 5)
    correspondence: str = "attention"  # "attention" (Eq. 11) or "dot" (embedding dot-product, Eq. 12)
    residuals: bool = True  # correspondence residuals g_R (Eq. 10); False = item 2's ablation
    weights: str = "l1_sigmoid"  # α normalisation: "l1_sigmoid", "softmax", or "uniform" (item 3)
    weight_temperature: float = 0.1  # τ of the "softmax" normalisation
    translation_only: bool = False  # fix R = I in the SVD (Eq. 14a's special case)
    num_goals: int = 0  # > 0: goal-conditioned (TAX-Pose GC, App. E.3) with this many goals
    goal_dims: int = 64  # width of the projected goal code
    dgcnn: str = "chained"  # DGCNN form: "chained" (EdgeConvs re-gathering pooled features) or "dcp" (the authors')
    kernels: str = "auto"  # "auto": CPU fast path on CPU tensors, portable elsewhere; "portable": always portable

    def __post_init__(self):
        for name, value, allowed in (("method", self.method, METHODS), ("cross", self.cross, CROSS_MODES),
                                     ("correspondence", self.correspondence, CORRESPONDENCE_MODES),
                                     ("weights", self.weights, WEIGHT_MODES), ("dgcnn", self.dgcnn, DGCNN_FORMS),
                                     ("kernels", self.kernels, KERNELS)):
            if value not in allowed:
                raise ValueError(f"model.{name} = {value!r}; expected one of {', '.join(allowed)}")
        for name in ("emb_dims", "k", "heads", "ff_dims", "goal_dims"):
            if getattr(self, name) < 1:
                raise ValueError(f"model.{name} = {getattr(self, name)}; expected a positive integer")
        if self.cross == "transformer" and self.emb_dims % self.heads:
            raise ValueError(f"model.emb_dims = {self.emb_dims} is not divisible by model.heads = {self.heads}")
        if self.cross == "mlp" and self.correspondence == "attention":
            self.correspondence = "dot"  # an MLP has no cross-attention to take weights from
        if self.num_goals < 0:
            raise ValueError(f"model.num_goals = {self.num_goals}; expected ≥ 0")
        if self.weight_temperature <= 0:
            raise ValueError(f"model.weight_temperature = {self.weight_temperature}; expected > 0")

    def to_dict(self) -> dict:
        return asdict(self)


class Prediction(NamedTuple):
    T_ab: torch.Tensor  # (B, 4, 4) cross-pose: moves A's points to their goal relative to B
    V_a: torch.Tensor  # (B, N, 3) corrected virtual correspondences of A's points (Eq. 10)
    V_b: torch.Tensor  # (B, M, 3) corrected virtual correspondences of B's points
    w_a: torch.Tensor  # (B, N) importance weights α_A, summing to 1
    w_b: torch.Tensor  # (B, M) importance weights α_B
    attn_ab: torch.Tensor | None  # (B, N, M) soft-correspondence weights W_AB (rows sum to 1); None unless
    attn_ba: torch.Tensor | None  # (B, M, N)     asked for (need_weights) or taken from the dot product


def precision_context(device: torch.device | str, precision: str):
    """Autocast for the network's features: "bf16" (AMX on CPUs, tensor cores on GPUs) or "fp32"."""
    device_type = torch.device(device).type
    if precision == "bf16":
        return torch.autocast(device_type=device_type, dtype=torch.bfloat16)
    if precision == "fp32":
        return contextlib.nullcontext()
    raise ValueError(f"precision {precision!r}; expected fp32 or bf16")


_BRANCH_POOL: list = []  # one worker thread, made on first use


def run_concurrently(f_a, f_b):
    """(f_a(), f_b()) with f_b on a second thread, each on one intra-op thread (CPU inference only: autograd,
    inference and CPU autocast modes are per thread, so the worker re-enters the caller's).

    Two independent branches on one core each beat both on two cores op by op: a pair's ops are too
    small for two threads to share well (1 thread: 98 ms a prediction, 2 threads: 67 ms; measured)."""
    from concurrent.futures import ThreadPoolExecutor

    if not _BRANCH_POOL:
        _BRANCH_POOL.append(ThreadPoolExecutor(1, thread_name_prefix="taxpose-branch"))
    device = "cpu"
    autocast = (torch.is_autocast_enabled(device), torch.get_autocast_dtype(device))
    inference = torch.is_inference_mode_enabled()
    threads = torch.get_num_threads()

    def other():
        torch.set_num_threads(1)
        with torch.inference_mode(inference), torch.no_grad(), \
                torch.autocast(device, dtype=autocast[1], enabled=autocast[0]):
            return f_b()

    torch.set_num_threads(1)
    try:
        future = _BRANCH_POOL[0].submit(other)
        a = f_a()
        return a, future.result()
    finally:
        torch.set_num_threads(threads)


def prepare_for_inference(model: nn.Module, precision: str) -> nn.Module:
    """Ready a model for inference: the two objects' branches run at once on CPUs with ≥ 2 threads
    (:func:`run_concurrently`), and under bf16 the cross-object attention's Linear weights are stored in
    bf16. Autocast would cast those weights (94 % of the parameters) to bf16 again on every forward pass;
    stored in bf16 they are used as they are (the same results). Only for a model that will not be
    trained again."""
    if isinstance(model, TAXPose):
        model.concurrent_branches = True
    if precision == "bf16":
        for module in model.modules():
            if isinstance(module, (CrossObjectTransformer, MLPCross)):
                for lin in module.modules():
                    if isinstance(lin, nn.Linear):
                        lin.to(torch.bfloat16)
    return model


def soft_correspondence(weights: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Virtual points v_i = Σ_j w_ij y_j (Eq. 5 with Eq. 11/12 weights): (B, N, M) × (B, M, 3) -> (B, N, 3).

    Computed as ``c + Σ_j w_ij (y_j − c)`` with c the target's mean, equal to Eq. 5 when rows sum to
    1 and exactly translation-equivariant even when low-precision weights sum to 1 only roughly.
    """
    target = target.to(torch.promote_types(target.dtype, torch.float32))
    c = target.mean(dim=1, keepdim=True)  # (B, 1, 3)
    return c + weights.to(target.dtype) @ (target - c)


def dot_product_weights(psi_a: torch.Tensor, psi_b: torch.Tensor) -> torch.Tensor:
    """Embedding dot-product weights (Eq. 12, as DCP computes it, scaled by 1/√d): (B, N, M)."""
    scores = psi_a.float() @ psi_b.float().transpose(1, 2) / math.sqrt(psi_a.shape[-1])
    return scores.softmax(dim=-1)


class ObjectBranch(nn.Module):
    """Everything one object owns: its DGCNN, its g_T (or MLP), its residual and weight heads."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.embed = DGCNN(cfg.emb_dims, cfg.k, cfg.num_goals, cfg.goal_dims, form=cfg.dgcnn, kernels=cfg.kernels)
        if cfg.cross == "transformer":
            self.cross = CrossObjectTransformer(cfg.emb_dims, cfg.heads, cfg.ff_dims)
        else:
            self.cross = MLPCross(cfg.emb_dims)
        self.residual = ResidualHead(cfg.emb_dims) if cfg.residuals else None
        self.weight = WeightHead(cfg.emb_dims) if cfg.weights != "uniform" else None


class TAXPose(nn.Module):
    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        self.cfg = cfg or ModelConfig()
        self.action = ObjectBranch(self.cfg)
        self.anchor = ObjectBranch(self.cfg)

    def _goal_code(self, goal: torch.Tensor | None, batch: int, device) -> torch.Tensor | None:
        if self.cfg.num_goals == 0:
            return None
        if goal is None:
            raise ValueError("this model is goal-conditioned: pass a goal index per pair")
        goal = torch.as_tensor(goal, device=device).long().reshape(-1).expand(batch)
        if (goal < 0).any() or (goal >= self.cfg.num_goals).any():
            raise ValueError(f"goal index out of range for {self.cfg.num_goals} goals")
        return torch.nn.functional.one_hot(goal, self.cfg.num_goals).float()  # (B, G)

    concurrent_branches = False  # set by prepare_for_inference: run the two objects' branches at once

    def _pair(self, f_a, f_b, device: torch.device):
        """(f_a(), f_b()): the action's and the anchor's computation, one after the other or, for inference
        on a CPU with ≥ 2 threads when ``concurrent_branches`` is set, at once on two threads."""
        if (self.concurrent_branches and device.type == "cpu" and not torch.is_grad_enabled()
                and torch.get_num_threads() >= 2):
            return run_concurrently(f_a, f_b)
        return f_a(), f_b()

    def embed(self, P_a: torch.Tensor, P_b: torch.Tensor, goal: torch.Tensor | None = None):
        """Translation-invariant embeddings φ_A (B, N, C), φ_B (B, M, C) of the centred clouds."""
        code = self._goal_code(goal, P_a.shape[0], P_a.device)
        return self._pair(lambda: self.action.embed(P_a - P_a.mean(dim=1, keepdim=True), code),
                          lambda: self.anchor.embed(P_b - P_b.mean(dim=1, keepdim=True), code), P_a.device)

    def forward(self, P_a: torch.Tensor, P_b: torch.Tensor, goal: torch.Tensor | None = None,
                need_weights: bool = False) -> Prediction:
        """P_a (B, N, 3) action points, P_b (B, M, 3) anchor points, goal (B,) indices if GC.

        With cross-attention correspondences (Eq. 11) the (B, N, M) weights are not formed unless
        ``need_weights``: each decoder's cross-attention carries the other cloud's centred points as extra
        value channels and returns Σ_j w_ij (y_j − c) directly (``attention_carrying``), the same
        soft correspondence (Eq. 5) for less time and memory."""
        phi_a, phi_b = self.embed(P_a, P_b, goal)
        fast = self.cfg.correspondence == "attention" and self.cfg.cross == "transformer" and not need_weights
        carried = (None, None)
        if fast:
            with torch.autocast(device_type=P_a.device.type, enabled=False):
                P_af, P_bf = (P.to(torch.promote_types(P.dtype, torch.float32)) for P in (P_a, P_b))
                c_a, c_b = P_af.mean(dim=1, keepdim=True), P_bf.mean(dim=1, keepdim=True)
            (t_a, carried_a), (t_b, carried_b) = self._pair(  # (B, N, C), (B, N, 3); (B, M, C), (B, M, 3)
                lambda: self.action.cross(phi_a, phi_b, carry=P_bf - c_b),
                lambda: self.anchor.cross(phi_b, phi_a, carry=P_af - c_a), P_a.device)
            carried, attn_ab, attn_ba = (c_b + carried_a, c_a + carried_b), None, None
        else:
            t_a, attn_ab = self.action.cross(phi_a, phi_b)  # (B, N, C), (B, N, M) | None
            t_b, attn_ba = self.anchor.cross(phi_b, phi_a)
        psi_a, psi_b = phi_a + t_a, phi_b + t_b
        if self.cfg.correspondence == "dot" or (attn_ab is None and not fast):
            attn_ab, attn_ba = dot_product_weights(psi_a, psi_b), dot_product_weights(psi_b, psi_a)

        def heads(branch: ObjectBranch, psi: torch.Tensor):  # δ (B, N, 3) of Eq. 10, α logits (B, N)
            return (branch.residual(psi) if self.cfg.residuals else None,
                    branch.weight(psi) if branch.weight is not None else psi[..., 0])

        (delta_a, logit_a), (delta_b, logit_b) = self._pair(lambda: heads(self.action, psi_a),
                                                            lambda: heads(self.anchor, psi_b), P_a.device)
        with torch.autocast(device_type=P_a.device.type, enabled=False), full_fp32_matmul():
            if fast:  # (B, N, 3), (B, M, 3): Eq. 5 with Eq. 11's weights, carried through the attention
                V_a, V_b = carried
            else:
                V_a = soft_correspondence(attn_ab, P_b)  # (B, N, 3), equivariant to P_b's translation
                V_b = soft_correspondence(attn_ba, P_a)  # (B, M, 3)
            if delta_a is not None:  # residuals are translation-invariant
                V_a, V_b = V_a + delta_a.to(V_a.dtype), V_b + delta_b.to(V_b.dtype)
            w_a = normalise_weights(logit_a, self.cfg.weights, self.cfg.weight_temperature)
            w_b = normalise_weights(logit_b, self.cfg.weights, self.cfg.weight_temperature)
            T_ab = weighted_svd(P_a, V_a, w_a, P_b, V_b, w_b, self.cfg.translation_only)
        return Prediction(T_ab, V_a, V_b, w_a, w_b, None if attn_ab is None else attn_ab.float(),
                          None if attn_ba is None else attn_ba.float())
