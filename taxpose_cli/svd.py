"""The bidirectional weighted SVD of App. D (Eq. 13–15): correspondences -> one rigid cross-pose.

Given, for object A, its points ``P_A`` and their corrected virtual correspondences ``V_A``
(where each point of A should go, in B's frame) with weights ``w_A``, and for object B its points
``P_B``, their correspondences ``V_B`` (where each point of B sits relative to A, i.e. where
``T_AB⁻¹`` should take it) with weights ``w_B``, find the T_AB minimising (App. D)::

    J(T) = Σ_i w_A,i ‖T p_i^A − ṽ_i^A‖² + Σ_i w_B,i ‖T⁻¹ p_i^B − ṽ_i^B‖²

The B half is rewritten as correspondences ṽ^B -> p^B of the same T. Each half is centred on its
own weighted centroid, the halves are stacked into one cross-covariance (Eq. 13a), the rotation is
the determinant-corrected ``U diag(1, 1, det) Vᵀ`` (Eq. 13b) and the translation is the
point-count-weighted average of the halves' translations (Eq. 14a). Everything runs in float32 or
better whatever the surrounding autocast, since an SVD in bf16 is too coarse, and with TF32 off
(:func:`full_fp32_matmul`): TF32 keeps 10 mantissa bits, as coarse as fp16 for the covariance.
"""

from __future__ import annotations

import contextlib

import torch

from taxpose_cli.se3 import make_transform


@contextlib.contextmanager
def full_fp32_matmul():
    """Float32 matmuls in full float32, not TF32, inside the block (the previous setting after it).

    TF32 is off by default, but a user or a library may turn it on for the network's speed
    (``torch.backends.cuda.matmul.allow_tf32`` or ``torch.set_float32_matmul_precision``, which set the
    same state); the geometric part (soft correspondences, covariance, rotation) must not lose precision
    to it. Saved and restored as the matmul precision, which covers both spellings. cuDNN's own settings
    (convolutions, none here) are left alone. Harmless on CPUs, where "highest" is the default."""
    previous = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision("highest")
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(previous)


def _weighted_centroid(X: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """X (B, N, 3), w (B, N) -> (B, 1, 3)."""
    w = w / w.sum(dim=1, keepdim=True).clamp_min(1e-12)
    return (w.unsqueeze(-1) * X).sum(dim=1, keepdim=True)


def _uniform(X: torch.Tensor) -> torch.Tensor:
    return torch.full(X.shape[:2], 1.0 / X.shape[1], dtype=X.dtype, device=X.device)


def _half(src: torch.Tensor, tgt: torch.Tensor, w: torch.Tensor):
    """Centred pieces of one half: src -> tgt correspondences with weights w (all (B, N, ...))."""
    src_c, tgt_c = _weighted_centroid(src, w), _weighted_centroid(tgt, w)
    H = (src - src_c).transpose(1, 2) @ (w.unsqueeze(-1) * (tgt - tgt_c))  # (B, 3, 3)
    return H, src_c.squeeze(1), tgt_c.squeeze(1)


def rotation_from_covariance(H: torch.Tensor) -> torch.Tensor:
    """The proper rotation R maximising tr(R H) for H = Σ w s tᵀ (B, 3, 3) (Eq. 13a–b).

    With ``H = U Σ Vᵀ``, ``R = V diag(1, 1, det(V Uᵀ)) Uᵀ``: det R = +1 even for reflected inputs.
    """
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.transpose(-1, -2)
    d = torch.det(V @ U.transpose(-1, -2))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    return V @ D @ U.transpose(-1, -2)


def weighted_svd(
    P_A: torch.Tensor,
    V_A: torch.Tensor,
    w_A: torch.Tensor | None = None,
    P_B: torch.Tensor | None = None,
    V_B: torch.Tensor | None = None,
    w_B: torch.Tensor | None = None,
    translation_only: bool = False,
) -> torch.Tensor:
    """T_AB (B, 4, 4) from A's correspondences P_A -> V_A and, if given, B's V_B -> P_B.

    P_A, V_A: (B, N_A, 3); P_B, V_B: (B, N_B, 3); w_A (B, N_A), w_B (B, N_B) non-negative weights
    (None = uniform, the "unweighted SVD" ablation). Only the relative weights inside each half
    matter for its centroid; across halves the weights are used as given (normalise each to sum 1
    to let both objects count equally). ``translation_only`` fixes R = I (Eq. 14a with R = I).
    Differentiable (torch.linalg.svd); computed in at least float32.
    """
    dtype = torch.promote_types(P_A.dtype, torch.float32)
    with torch.autocast(device_type=P_A.device.type, enabled=False), full_fp32_matmul():
        P_A, V_A = P_A.to(dtype), V_A.to(dtype)
        w_A = _uniform(P_A) if w_A is None else w_A.to(dtype)
        H, src_a, tgt_a = _half(P_A, V_A, w_A)
        halves = [(src_a, tgt_a, P_A.shape[1])]
        if P_B is not None:
            P_B, V_B = P_B.to(dtype), V_B.to(dtype)
            w_B = _uniform(P_B) if w_B is None else w_B.to(dtype)
            H_b, src_b, tgt_b = _half(V_B, P_B, w_B)
            H = H + H_b
            halves.append((src_b, tgt_b, P_B.shape[1]))
        B = P_A.shape[0]
        if translation_only:
            R = torch.eye(3, dtype=dtype, device=P_A.device).expand(B, 3, 3)
        else:
            R = rotation_from_covariance(H)
        n_total = sum(n for _, _, n in halves)
        t = sum((n / n_total) * (tgt - (R @ src.unsqueeze(-1)).squeeze(-1)) for src, tgt, n in halves)
        return make_transform(R, t)
