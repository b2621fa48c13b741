"""Training samples (App. E.1): a demo, fresh random transforms T_α, T_β, downsampling.

Each sample draws a demo (objects in their task pose, or with a stored ground-truth cross-pose
T_demo), centres the pair on the action's mean, optionally occludes each cloud, downsamples each to
N points, then moves the action by T_α and the anchor by T_β. The ground truth is
``T_AB = T_β · T_demo · T_α⁻¹`` (App. E.1 with T_demo = I). The whole stream is seeded, and its
state is saved in checkpoints so that a resumed run draws exactly the samples it would have drawn.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import numpy as np
import torch

from taxpose_cli import se3
from taxpose_cli.sampling import downsample, occlude


class Batch(NamedTuple):
    P_a: torch.Tensor  # (B, N, 3) action points, moved by T_α
    P_b: torch.Tensor  # (B, N, 3) anchor points, moved by T_β
    T_gt: torch.Tensor  # (B, 4, 4) ground-truth cross-pose T_AB
    goal: torch.Tensor  # (B,) goal index (-1 when not goal-conditioned)
    T_alpha: torch.Tensor | None = None  # (B, 4, 4) the action's random transform T_α (float64)


def random_transforms(n: int, mode: str, max_angle_deg: float, max_translation: float,
                      gen: torch.Generator) -> torch.Tensor:
    """(n, 4, 4) random rigid transforms: rotation "so3" | "yaw" | "tilt" | "yaw_tilt" | "none", then a translation."""
    angle = math.radians(max_angle_deg)
    if mode == "so3":
        R = se3.random_rotation(n, angle, gen)
    elif mode == "yaw":
        R = se3.random_yaw(n, angle, gen)
    elif mode == "tilt":
        R = se3.random_tilt(n, angle, gen)
    elif mode == "yaw_tilt":  # any heading (a full yaw), then a lean up to the max angle
        R = se3.random_tilt(n, angle, gen) @ se3.random_yaw(n, math.pi, gen)
    else:
        R = torch.eye(3, dtype=torch.float64).expand(n, 3, 3)
    return se3.make_transform(R, se3.random_translation(n, max_translation, gen))


def least_rotation_about_axis(T_gt: torch.Tensor, T_alpha: torch.Tensor) -> torch.Tensor:
    """The ground truth of a symmetric action: (B, 4, 4) T_gt · T_α · S_θ · T_α⁻¹ at the θ of least rotation.

    If the demo's action (centred on its mean) is a body of revolution about z, every
    S_θ = rotation by θ about z leaves it unchanged, so T_β T_demo S_θ T_α⁻¹ = T_gt T_α S_θ T_α⁻¹ is as right
    as T_gt for every θ, and the action's cloud cannot tell them apart: a sampled θ would be noise the network
    has to average. The member whose rotation angle is least is a function of what the clouds show (it is
    the same for T_α and T_α S_φ), so it is the one to learn. Its rotation R_gt R_α R_z(θ) R_αᵀ has the trace
    tr(R_z(θ) M) with M = R_αᵀ R_gt R_α, = cos θ (M₀₀ + M₁₁) + sin θ (M₀₁ − M₁₀) + M₂₂, greatest at
    θ = atan2(M₀₁ − M₁₀, M₀₀ + M₁₁).
    """
    R_a = T_alpha[:, :3, :3]
    M = R_a.transpose(1, 2) @ T_gt[:, :3, :3] @ R_a
    theta = torch.atan2(M[:, 0, 1] - M[:, 1, 0], M[:, 0, 0] + M[:, 1, 1])
    S = se3.make_transform(se3.axis_angle_to_matrix(T_gt.new_tensor([0.0, 0.0, 1.0]).expand(len(theta), 3),
                                                     theta), T_gt.new_zeros(len(theta), 3))
    return T_gt @ T_alpha @ S @ se3.invert(T_alpha)


FLIP_AXIS = {"flip_x": (1.0, 0.0, 0.0), "flip_y": (0.0, 1.0, 0.0), "flip_z": (0.0, 0.0, 1.0)}


def flipped_ground_truth(T_gt: torch.Tensor, T_alpha: torch.Tensor, symmetry: str) -> torch.Tensor:
    """The twin of each ground truth of an action that looks the same turned 180° about an axis.

    If the demo's action (centred on its mean) is unchanged by F = the half turn about ``symmetry``'s axis of
    the demo frame ("flip_x", "flip_y", "flip_z"), then T_β T_demo F T_α⁻¹ = T_gt · T_α F T_α⁻¹ puts it in
    the same place as T_gt: (B, 4, 4), in T_gt's dtype.
    """
    T_alpha = T_alpha.to(T_gt.dtype)
    axis = T_gt.new_tensor(FLIP_AXIS[symmetry]).expand(len(T_gt), 3)
    F = se3.make_transform(se3.axis_angle_to_matrix(axis, T_gt.new_full((len(T_gt),), math.pi)),
                           T_gt.new_zeros(len(T_gt), 3))
    return T_gt @ T_alpha @ F @ se3.invert(T_alpha)


class PairSampler:
    """Draws batches of augmented (action, anchor) pairs from a list of demos."""

    def __init__(self, demos: Sequence, cfg, seed: int, min_points: int = 20):
        if not demos:
            raise ValueError("no demos to sample from")
        self.demos, self.cfg, self.min_points = list(demos), cfg, min_points
        self.rng = np.random.default_rng(seed)
        self.gen = torch.Generator().manual_seed(seed)
        self._centred = [self._centre(d) for d in self.demos]
        self._fps_cache: dict[tuple[int, str], np.ndarray] = {}

    @staticmethod
    def _centre(demo):
        """Shift the pair so the action's mean is the origin; T_demo is conjugated accordingly."""
        c = demo.action_points.astype(np.float64).mean(axis=0)
        T = np.eye(4) if demo.transform is None else np.asarray(demo.transform, dtype=np.float64)
        S = np.eye(4)
        S[:3, 3] = -c
        S_inv = np.eye(4)
        S_inv[:3, 3] = c
        return (demo.action_points - c).astype(np.float32), (demo.anchor_points - c).astype(np.float32), S @ T @ S_inv

    def _downsample_all(self, items: list[tuple[int, str, np.ndarray, bool]]) -> list[np.ndarray]:
        """Downsample (demo, role, points, occluded) items to their role's point count.

        Un-occluded clouds reuse one of ``fps_variants`` FPS results per demo (each seeded by its
        variant, so the cache is not state a resumed run needs); occluded clouds of a role are
        farthest-point sampled afresh in one batched call.
        """
        cfg = self.cfg
        out: list[np.ndarray | None] = [None] * len(items)
        for role in ("action", "anchor"):
            n = cfg.points(role)
            mine = [j for j, item in enumerate(items) if item[1] == role]
            if cfg.sampling != "fps":
                for j, cloud in zip(mine, downsample([items[j][2] for j in mine], n, cfg.sampling, self.rng)):
                    out[j] = cloud
                continue
            occluded_js = []
            for j in mine:
                i, _, points, occluded = items[j]
                if occluded:
                    occluded_js.append(j)
                    continue
                key = (i, role, int(self.rng.integers(cfg.fps_variants)))
                if key not in self._fps_cache:  # deterministic per key, so a resumed run refills it alike
                    self._fps_cache[key] = downsample([points], n, "fps", np.random.default_rng(key[2]))[0]
                out[j] = self._fps_cache[key]
            if occluded_js:
                for j, cloud in zip(occluded_js, downsample([items[j][2] for j in occluded_js], n, "fps", self.rng)):
                    out[j] = cloud
        return out  # type: ignore[return-value]

    def batch(self, size: int) -> Batch:
        cfg = self.cfg
        items, T_demo, goals = [], [], []
        for _ in range(size):
            i = int(self.rng.integers(len(self.demos)))
            a, b, T = self._centred[i]
            for role, pts, flag in (("action", a, cfg.occlude_action), ("anchor", b, cfg.occlude_anchor)):
                cut = occlude(pts, cfg, max(cfg.points(role), self.min_points), self.rng) if flag else pts
                items.append((i, role, cut, cut is not pts))
            T_demo.append(T)
            goals.append(self.demos[i].goal)
        clouds = self._downsample_all(items)
        P_a, P_b = np.stack(clouds[0::2]), np.stack(clouds[1::2])  # (B, N, 3) each
        T_alpha = random_transforms(size, cfg.action_rotation, cfg.action_max_angle_deg,
                                    cfg.action_max_translation, self.gen)
        T_beta = random_transforms(size, cfg.anchor_rotation, cfg.anchor_max_angle_deg,
                                   cfg.anchor_max_translation, self.gen)
        P_a = se3.transform_points(T_alpha, torch.from_numpy(P_a).double())
        P_b = se3.transform_points(T_beta, torch.from_numpy(P_b).double())
        T_gt = T_beta @ torch.from_numpy(np.stack(T_demo)) @ se3.invert(T_alpha)  # T_β T_demo T_α⁻¹
        if cfg.action_symmetry == "z":
            T_gt = least_rotation_about_axis(T_gt, T_alpha)
        return Batch(P_a.float(), P_b.float(), T_gt.float(), torch.tensor(goals, dtype=torch.long), T_alpha)

    def state_dict(self) -> dict:
        return {"numpy": self.rng.bit_generator.state, "torch": self.gen.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.rng.bit_generator.state = state["numpy"]
        self.gen.set_state(state["torch"])


class Prefetcher:
    """The batches of ``sampler.batch(size)``, the next one built in a background thread while the caller
    trains on the current one (``enabled``; else built on demand).

    Only the thread draws from the sampler, in order, so the batches are the same, in the same order, as
    without it. :meth:`state_dict` is the sampler's state right after the last batch handed out (the
    thread's own draw is ahead of it), so a checkpoint resumes the stream exactly where training stood.
    """

    def __init__(self, sampler: PairSampler, size: int, enabled: bool = True):
        from concurrent.futures import ThreadPoolExecutor

        self.sampler, self.size = sampler, size
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="taxpose-prefetch") if enabled else None
        self.pending = None
        self.state = sampler.state_dict()

    def _draw(self) -> tuple[Batch, dict]:
        batch = self.sampler.batch(self.size)
        return batch, self.sampler.state_dict()

    def next(self) -> Batch:
        if self.pool is None:
            return self.sampler.batch(self.size)
        batch, self.state = (self.pending or self.pool.submit(self._draw)).result()
        self.pending = self.pool.submit(self._draw)
        return batch

    def state_dict(self) -> dict:
        return self.sampler.state_dict() if self.pool is None else self.state

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True)
            self.pool = None
