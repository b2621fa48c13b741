"""The inference API: a checkpoint loaded once, predicting many poses.

:class:`Predictor` is what every caller predicts with: `taxpose predict` and `taxpose plan`, and the task
plugins' evaluators (NDF, PartNet-Mobility). It checks and prepares each cloud for its role (the action's and
the anchor's point counts), sets the model up for inference (``prepare_for_inference``: the two branches at
once on CPUs), resolves goals, centres the clouds in float64 (exact App. B equivariance in every precision),
combines ``--ensemble`` members, and writes the pose record of pose.json.
"""

from __future__ import annotations

from pathlib import Path

from taxpose_cli.geometry import apply_transform

CONVENTION = ("transform maps the action cloud's points, in the frame of the input files, to their predicted "
              "goal positions relative to the anchor, in the same frame: p' = R p + t for column vectors "
              "(for a row array P: P @ R.T + t). 4x4 homogeneous, nested lists, row-major.")


COMBINE_MODES = ("mean", "robust")


def check_ensemble(ensemble: int, combine: str, where: str = "--ensemble") -> None:
    from taxpose_cli.errors import TaxposeError

    if not isinstance(ensemble, int) or not 1 <= ensemble <= 64:
        raise TaxposeError(where, f"{ensemble!r}; expected an integer from 1 to 64")
    if combine not in COMBINE_MODES:
        raise TaxposeError("--combine", f"{combine!r}; expected one of {', '.join(COMBINE_MODES)}")


def mean_rotation(R):
    """Chordal L2 mean of rotations R (K, 3, 3): the proper rotation nearest (Frobenius) to their sum."""
    import numpy as np

    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64).sum(axis=0))
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt


def combine_poses(T, points, mode: str = "mean"):
    """One pose (4, 4) from K poses T (K, 4, 4) of the same cloud ``points`` (P, 3), all float64.

    "mean": the chordal mean of the rotations and the mean of the translations. Computed in the frame the
    poses are given in; :class:`Predictor` gives them with the action's centroid at the origin, so the mean
    translation is the mean of where the members put the action's centroid (frame-independent).
    "robust": the member whose placement of ``points`` is farthest (RMS point distance) from the mean's
    is dropped and the rest averaged (for K ≥ 3; otherwise the same as "mean").
    Also returns each member's RMS point distance from the combined pose (m), a spread a user can read.
    """
    import numpy as np

    T, points = np.asarray(T, dtype=np.float64), np.asarray(points, dtype=np.float64)

    def mean(sub):
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = mean_rotation(sub[:, :3, :3]), sub[:, :3, 3].mean(axis=0)
        return out

    def distance(M):  # RMS distance of the points placed by each member from where M puts them
        placed = points @ T[:, :3, :3].transpose(0, 2, 1) + T[:, None, :3, 3]  # (K, P, 3)
        return np.sqrt(((placed - apply_transform(M, points)) ** 2).sum(-1).mean(-1))

    out = mean(T)
    if mode == "robust" and len(T) >= 3:
        keep = np.ones(len(T), dtype=bool)
        keep[int(np.argmax(distance(out)))] = False
        out = mean(T[keep])
    elif mode not in COMBINE_MODES:
        raise ValueError(f"combine mode {mode!r}")
    return out, distance(out)


class Predictor:
    """A loaded model and what it needs to predict for clouds of any size.

    :meth:`pose` is the prediction: each cloud is centred on its float64 mean before any rounding (the
    float32 conversion and the farthest-point sampling see the centred cloud), the network predicts the
    pose T_c of the centred clouds, and T = Trans(c_B) · T_c · Trans(−c_A) is formed in float64. A cloud
    moved by a vector gives bit-identical network inputs, so translating the action by a and the anchor
    by b gives exactly Trans(b) · T · Trans(−a) in every precision (App. B). Goal Flow, which is invariant
    only to a common translation of both clouds, has both centred on the action's mean.
    """

    def __init__(self, path: Path, device: str, precision: str, seed: int, task: str | None = None,
                 ensemble: int = 1, combine: str = "mean"):
        import hashlib

        from taxpose_cli.checkpoint import build_model, load_checkpoint
        from taxpose_cli.runtime import resolve_device, resolve_precision

        check_ensemble(ensemble, combine)
        self.ensemble, self.combine = ensemble, combine
        data = load_checkpoint(path, task)
        self.net, self.cfg = build_model(data, path)
        self.device = resolve_device(device)
        self.precision = resolve_precision(precision, self.device)
        self.net.to(self.device)
        if self.cfg.model.method == "taxpose":
            from taxpose_cli.model.taxpose import prepare_for_inference

            prepare_for_inference(self.net, self.precision)
        self.goal_names = list(data.get("goal_names", []))
        self.seed = seed
        self.model_info = {"path": str(path), "task": data.get("task", ""), "step": int(data["step"]),
                           "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16],
                           "taxpose_version": data.get("taxpose_version")}

    def goal_index(self, goal: str | int | None, where: str = "--goal") -> int | None:
        from taxpose_cli.errors import TaxposeError
        from taxpose_cli.model import num_goals

        n_goals = num_goals(self.cfg)
        if not n_goals:
            if goal not in (None, -1):
                raise TaxposeError(where, "this model is not goal-conditioned")
            return None
        if goal is None or goal == -1:
            raise TaxposeError(where, f"this model is goal-conditioned: pass --goal ({', '.join(self.goal_names)})")
        if isinstance(goal, str) and goal in self.goal_names:
            return self.goal_names.index(goal)
        try:
            index = int(goal)
        except ValueError:
            raise TaxposeError(where, f"unknown goal {goal!r} (goals: {', '.join(self.goal_names)})") from None
        if not 0 <= index < n_goals:
            raise TaxposeError(where, f"goal {index} out of range (0..{n_goals - 1})")
        return index

    def prepare(self, points, where, role: str = "action") -> "torch.Tensor":  # noqa: F821
        """Check a (K, 3) cloud against the model's k and downsample it to the model's N for ``role``, in
        its own frame: (1, N, 3) float32 for :meth:`run`. (:meth:`pose` centres first: exact equivariance.)"""
        import numpy as np
        import torch

        from taxpose_cli.sampling import farthest_point_sample

        points = self.check(points, where)
        n = self.cfg.sample.points(role)
        if len(points) > n:
            points = farthest_point_sample([points], n, np.random.default_rng(self.seed))[0]
        return torch.as_tensor(points, dtype=torch.float32).unsqueeze(0)

    def check(self, points, where):
        """A (K, 3) float64 cloud checked against the model's k (one-line errors)."""
        import numpy as np

        from taxpose_cli.errors import TaxposeError

        points = np.asarray(points, dtype=np.float64)
        k = self.cfg.model.k if self.cfg.model.method == "taxpose" else 1
        if points.ndim != 2 or points.shape[1] != 3:
            raise TaxposeError(where, f"expected (K, 3) points, got shape {points.shape}")
        if len(points) < k:
            raise TaxposeError(where, f"{len(points)} points, fewer than the model's k = {k} neighbours")
        if not np.isfinite(points).all():
            raise TaxposeError(where, "contains NaN or infinite coordinates")
        return points

    def subsets(self, centred, role: str):
        """K = ``self.ensemble`` farthest-point subsets (K, n, 3) float32 of a centred float64 cloud; member j
        starts where ``--seed`` seed + j starts (member 0 is the single prediction's subset)."""
        import numpy as np
        import torch

        from taxpose_cli.sampling import farthest_point_sample

        n, K = self.cfg.sample.points(role), self.ensemble
        if len(centred) > n:
            starts = [np.random.default_rng(self.seed + j).integers(0, len(centred)) for j in range(K)]
            sub = farthest_point_sample([centred] * K, n, np.random.default_rng(self.seed), start=np.array(starts))
        else:
            sub = np.repeat(centred[None].astype(np.float32), K, axis=0)
        return torch.as_tensor(sub, dtype=torch.float32)

    def pose(self, points_a, points_b, goal: int | None, where_a="action", where_b="anchor", spread=None):
        """The cross-pose (4, 4) float64 of clouds (K_a, 3), (K_b, 3) in their own frame (class doc), from
        ``self.ensemble`` subsets in one batch. ``spread``, a list, receives the members' RMS point distances
        from the combined pose (:func:`combine_poses`). A step policy (``policy.max_steps`` > 0) is rolled out."""
        P_a, P_b = self.check(points_a, where_a), self.check(points_b, where_b)
        if self.cfg.policy.max_steps > 0:
            return self.rollout(P_a, P_b, goal)
        return self._one_shot(P_a, P_b, goal, spread)

    def rollout(self, P_a, P_b, goal: int | None, visited: list | None = None):
        """A step policy's pose (4, 4): its steps applied to the action cloud one after another, at most
        ``policy.max_steps``, ending early at a step under ``policy.stop_m`` and ``policy.stop_deg``. ``visited``,
        a list, receives the pose after each step (the states a DAgger round relabels)."""
        import math

        import numpy as np

        pol = self.cfg.policy
        T, X = np.eye(4), P_a
        anchor = self._anchor_subsets(P_b)  # the anchor does not move: its subsets are drawn once
        for _ in range(pol.max_steps):
            D = self._one_shot(X, P_b, goal, None, anchor)
            c_before = X.mean(axis=0)
            X = X @ D[:3, :3].T + D[:3, 3]
            T = D @ T
            if visited is not None:
                visited.append(T.copy())
            moved = float(np.linalg.norm(X.mean(axis=0) - c_before))
            turn = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(D[:3, :3]) - 1) / 2))))
            if moved < pol.stop_m and turn < pol.stop_deg:
                break
        return T

    def _anchor_subsets(self, P_b):
        """(centre, subsets) of the anchor about its own centroid for :meth:`_one_shot` (farthest-point
        sampling commutes with translation, so a rollout draws them once and moves them)."""
        c_b = P_b.mean(axis=0)
        return c_b, self.subsets(P_b - c_b, "anchor")

    def _one_shot(self, P_a, P_b, goal: int | None, spread, anchor=None):
        """The network's one pose (4, 4) of checked clouds, centred for exact equivariance (class doc): TAX-Pose
        centres each cloud on itself, Goal Flow and the step policies the scene on the action cloud.
        ``anchor``: :meth:`_anchor_subsets` of P_b, drawn already."""
        import numpy as np
        import torch

        c_a = P_a.mean(axis=0)
        c_b, B_sub = anchor if anchor is not None else self._anchor_subsets(P_b)
        if self.cfg.model.method != "taxpose":  # the anchor about the action's centre
            B_sub = B_sub + torch.as_tensor(c_b - c_a, dtype=torch.float32)
            c_b = c_a
        A = P_a - c_a
        T_c = self.run(self.subsets(A, "action"), B_sub, goal, batch=True)  # (K, 4, 4)
        if len(T_c) > 1:
            T_c, rms = combine_poses(T_c, A, self.combine)
        else:
            T_c, rms = T_c[0], np.zeros(1)
        if spread is not None:
            spread.append(rms)
        T = T_c.copy()
        T[:3, 3] = T_c[:3, 3] + c_b - T_c[:3, :3] @ c_a
        return T

    def run(self, P_a, P_b, goal: int | None, batch: bool = False):
        """T_AB of float32 tensors (K, N, 3), (K, M, 3) in one forward pass: (4, 4) of the first, or
        (K, 4, 4) with ``batch``."""
        import torch

        from taxpose_cli.model.taxpose import precision_context

        g = None if goal is None else torch.full((len(P_a),), goal, device=self.device)
        with torch.inference_mode(), precision_context(self.device, self.precision):
            pred = self.net(P_a.to(self.device), P_b.to(self.device), g)
        T = pred.T_ab.double().cpu().numpy()
        return T if batch else T[0]

    def single(self, action: Path, anchor: Path, goal, moved: Path | None, render: Path | None) -> dict:
        from taxpose_cli.cloud_io import read_cloud

        return self.single_points(read_cloud(action), read_cloud(anchor), action, anchor, goal, moved, render)

    def single_points(self, pts_a, pts_b, action, anchor, goal, moved: Path | None, render: Path | None) -> dict:
        """As :meth:`single`, from clouds (K, 3) already read; ``action`` and ``anchor`` name them."""
        from taxpose_cli.cloud_io import write_cloud

        action, anchor = Path(str(action)), Path(str(anchor))
        goal_i = self.goal_index(goal)
        spread: list = []
        T = self.pose(pts_a, pts_b, goal_i, action, anchor, spread)
        moved_pts = apply_transform(T, pts_a)
        if moved is not None:
            write_cloud(moved, moved_pts)
        if render is not None:
            from taxpose_cli.render import render_cross_pose

            render_cross_pose(render, pts_b, pts_a, moved_pts, title=f"{action.name} → {anchor.name}")
        inputs = {"action": str(action), "anchor": str(anchor), "action_points": len(pts_a),
                  "anchor_points": len(pts_b), "goal": None if goal_i is None else self.goal_names[goal_i]
                  if self.goal_names else goal_i}
        record = self.pose_record(T, inputs)
        if self.ensemble > 1:
            record["ensemble"] = {"members": self.ensemble, "combine": self.combine, "seeds": [
                self.seed + j for j in range(self.ensemble)], "member_rms_m": spread[0].tolist()}
        return record

    def pose_record(self, T, inputs: dict) -> dict:
        from taxpose_cli import __version__

        return {"transform": T.tolist(), "rotation": T[:3, :3].tolist(), "translation": T[:3, 3].tolist(),
                "convention": CONVENTION, "model": self.model_info, "inputs": inputs,
                "precision": self.precision, "taxpose_version": __version__}

    def batch(self, pairs: Path, goal) -> dict:
        import numpy as np
        import torch

        from taxpose_cli import se3
        from taxpose_cli.dataset import Dataset

        ds = Dataset(pairs)
        results, rot, trans = [], [], []
        for i, demo in enumerate(ds):
            where = f"{pairs} demo {i:06d}"
            g = self.goal_index(goal if goal is not None else demo.goal, where)
            T = self.pose(demo.action_points, demo.anchor_points, g, where, where)
            record = {"index": i, "action_id": demo.action_id, "anchor_id": demo.anchor_id,
                      "transform": T.tolist()}
            if demo.transform is not None:
                T_gt = torch.as_tensor(np.asarray(demo.transform))
                T_p = torch.as_tensor(T)
                record["rot_err_deg"] = float(se3.rotation_error_deg(T_p[:3, :3], T_gt[:3, :3]))
                record["trans_err_m"] = float(se3.translation_error(T_p[:3, 3], T_gt[:3, 3]))
                rot.append(record["rot_err_deg"])
                trans.append(record["trans_err_m"])
            results.append(record)
        summary = {"pairs": len(results)}
        if rot:
            summary.update(rot_err_deg_mean=float(np.mean(rot)), trans_err_m_mean=float(np.mean(trans)))
        if self.ensemble > 1:
            summary.update(ensemble=self.ensemble, combine=self.combine)
        return {"convention": CONVENTION, "model": self.model_info, "inputs": {"pairs": str(pairs)},
                "summary": summary, "results": results}
