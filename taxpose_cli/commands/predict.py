"""`taxpose predict`: the cross-pose of an (action, anchor) pair of point clouds, as pose.json."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

CONVENTION = ("transform maps the action cloud's points, in the frame of the input files, to their predicted "
              "goal positions relative to the anchor, in the same frame: p' = R p + t for column vectors "
              "(for a row array P: P @ R.T + t). 4x4 homogeneous, nested lists, row-major.")


def predict(
    action: Optional[Path] = typer.Argument(None, help="Action cloud (.ply .pcd .xyz .npy .npz)."),
    anchor: Optional[Path] = typer.Argument(None, help="Anchor cloud (.ply .pcd .xyz .npy .npz)."),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="Model checkpoint (model.pt of `taxpose "
                                         "train`) [the shipped data/models/<task>.pt of --task]."),
    out: str = typer.Option("-", "--out", "-o", help="pose.json path, or - for stdout."),
    moved: Optional[Path] = typer.Option(None, "--moved", help="Write the action cloud moved by the pose."),
    render: Optional[Path] = typer.Option(None, "--render", help="PNG: anchor red, action start blue, predicted green."),
    goal: Optional[str] = typer.Option(None, "--goal", help="Goal name or index (goal-conditioned models)."),
    pairs: Optional[Path] = typer.Option(None, "--pairs", help="Batch mode: an HDF5 dataset of pairs instead of two clouds."),
    device: str = typer.Option("auto", "--device", help="auto, cpu or cuda."),
    precision: str = typer.Option("auto", "--precision", help="auto, fp32 or bf16."),
    seed: int = typer.Option(0, "--seed", help="Seed of the farthest-point downsampling."),
    task: Optional[str] = typer.Option(None, "--task", help="Refuse a model trained for another task; without "
                                       "--model, use the task's shipped model (e.g. ndf.mug_place)."),
):
    """Predict the cross-pose T_AB that puts ACTION where the task wants it relative to ANCHOR.

    Examples:
      taxpose predict mug.ply rack.ply -m runs/mug_place/model.pt -o pose.json
      taxpose predict mug.ply rack.ply --task ndf.mug_place -o pose.json     (the shipped model)
      taxpose predict mug.ply rack.ply -m model.pt -o - | jq .transform
      taxpose predict --pairs test.h5 -m model.pt -o poses.json
    """
    from taxpose_cli.errors import TaxposeError

    if (pairs is None) == (action is None or anchor is None):
        raise TaxposeError(None, "give either ACTION and ANCHOR clouds, or --pairs FILE.h5")
    if pairs is not None and (moved or render):
        raise TaxposeError("--pairs", "--moved and --render apply to a single pair only")
    if model is None:
        if task is None:
            from taxpose_cli.commands.models import shipped_models

            tasks = ", ".join(m["task"] for m in shipped_models()) or "none installed"
            raise TaxposeError("--model", f"missing: give --model FILE, or --task T for the shipped model of T "
                                          f"(shipped: {tasks})")
        from taxpose_cli.checkpoint import shipped_model

        model = shipped_model(task)
    predictor = Predictor(model, device, precision, seed, task)
    if pairs is not None:
        result = predictor.batch(pairs, goal)
    else:
        result = predictor.single(action, anchor, goal, moved, render)
    _write_json(out, result)


def _write_json(out: str, result: dict) -> None:
    from taxpose_cli.errors import atomic_write

    text = json.dumps(result, indent=2) + "\n"
    if out == "-":
        typer.echo(text, nl=False)
        return
    with atomic_write(out) as tmp:
        tmp.write_text(text)


class Predictor:
    """A loaded model and what it needs to predict for clouds of any size."""

    def __init__(self, path: Path, device: str, precision: str, seed: int, task: str | None = None):
        import hashlib

        from taxpose_cli.checkpoint import build_model, load_checkpoint
        from taxpose_cli.training import resolve_device, resolve_precision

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
        """Check a (K, 3) cloud against the model's k and downsample it to the model's N for ``role``."""
        import numpy as np
        import torch

        from taxpose_cli.errors import TaxposeError
        from taxpose_cli.sampling import farthest_point_sample

        points = np.asarray(points, dtype=np.float64)
        k = self.cfg.model.k if self.cfg.model.method == "taxpose" else 1
        if len(points) < k:
            raise TaxposeError(where, f"{len(points)} points, fewer than the model's k = {k} neighbours")
        if not np.isfinite(points).all():
            raise TaxposeError(where, "contains NaN or infinite coordinates")
        n = self.cfg.sample.points(role)
        if len(points) > n:
            points = farthest_point_sample([points], n, np.random.default_rng(self.seed))[0]
        return torch.as_tensor(points, dtype=torch.float32).unsqueeze(0)

    def run(self, P_a, P_b, goal: int | None):
        import torch

        from taxpose_cli.model.taxpose import precision_context

        g = None if goal is None else torch.tensor([goal], device=self.device)
        with torch.inference_mode(), precision_context(self.device, self.precision):
            pred = self.net(P_a.to(self.device), P_b.to(self.device), g)
        return pred.T_ab[0].double().cpu().numpy()

    def single(self, action: Path, anchor: Path, goal, moved: Path | None, render: Path | None) -> dict:
        from taxpose_cli.cloud_io import read_cloud, write_cloud

        pts_a, pts_b = read_cloud(action), read_cloud(anchor)
        goal_i = self.goal_index(goal)
        T = self.run(self.prepare(pts_a, action, "action"), self.prepare(pts_b, anchor, "anchor"), goal_i)
        moved_pts = pts_a @ T[:3, :3].T + T[:3, 3]
        if moved is not None:
            write_cloud(moved, moved_pts)
        if render is not None:
            from taxpose_cli.render import render_cross_pose

            render_cross_pose(render, pts_b, pts_a, moved_pts, title=f"{action.name} → {anchor.name}")
        inputs = {"action": str(action), "anchor": str(anchor), "action_points": len(pts_a),
                  "anchor_points": len(pts_b), "goal": None if goal_i is None else self.goal_names[goal_i]
                  if self.goal_names else goal_i}
        return self.pose_record(T, inputs)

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
            T = self.run(self.prepare(demo.action_points, where, "action"),
                         self.prepare(demo.anchor_points, where, "anchor"), g)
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
        return {"convention": CONVENTION, "model": self.model_info, "inputs": {"pairs": str(pairs)},
                "summary": summary, "results": results}
