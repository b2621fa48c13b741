"""`taxpose predict`: the cross-pose of an (action, anchor) pair of point clouds, as pose.json."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from taxpose_cli.inference import CONVENTION, Predictor  # noqa: F401  (CONVENTION: pose.json's, re-exported)
from taxpose_cli.commands import segment as seg
from taxpose_cli.options import Device, Precision, device_option, precision_option


class Combine(str, Enum):  # inference.COMBINE_MODES
    mean = "mean"
    robust = "robust"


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
    device: Device = device_option(),
    precision: Precision = precision_option(),
    seed: int = typer.Option(0, "--seed", help="Seed of the farthest-point downsampling (ensemble member j: seed + j)."),
    ensemble: int = typer.Option(1, "--ensemble", help="Predict on K farthest-point subsets at once (one batch "
                                 "of K) and combine the K poses: chordal mean of the rotations, mean of the "
                                 "translations."),
    combine: Combine = typer.Option(Combine.mean, "--combine", help="How --ensemble combines: mean, or robust (the member "
                                "farthest from the mean dropped, then the mean of the rest)."),
    task: Optional[str] = typer.Option(None, "--task", help="Refuse a model trained for another task; without "
                                       "--model, use the task's shipped model (e.g. ndf.mug_place)."),
    scene: Optional[Path] = typer.Option(None, "--scene", help="One scene cloud instead of ACTION and ANCHOR: "
                                         "split by `taxpose segment` with the options below, then predicted."),
    action_near: Optional[str] = seg.action_near_option(),
    action_rule: Optional[seg.SizeRule] = seg.action_rule_option(),
    anchor_rule: seg.AnchorRule = seg.anchor_rule_option(),
    anchor_near: Optional[str] = seg.anchor_near_option(),
    anchor_clusters: Optional[str] = seg.anchor_clusters_option(),
    split_axis: Optional[seg.Axis] = seg.split_axis_option(),
    split_at: Optional[float] = seg.split_at_option(),
    gap: float = seg.gap_option(),
    crop: Optional[str] = seg.crop_option(),
    up: str = seg.up_option(),
    plane: bool = seg.plane_option(),
    plane_distance: float = seg.plane_distance_option(),
    eps: float = seg.eps_option(),
    voxel: float = seg.voxel_option(),
    min_cluster: int = seg.min_cluster_option(),
    outlier_std: float = seg.outlier_std_option(),
):
    """Predict the cross-pose T_AB that puts ACTION where the task wants it relative to ANCHOR.

    Examples:
      taxpose predict mug.ply rack.ply -m runs/mug_place/model.pt -o pose.json
      taxpose predict mug.ply rack.ply --task ndf.mug_place -o pose.json     (the shipped model)
      taxpose predict mug.ply rack.ply -m model.pt -o - | jq .transform
      taxpose predict --pairs test.h5 -m model.pt -o poses.json
      taxpose predict mug.ply rack.ply --task ndf.mug_place --ensemble 8 -o pose.json
      taxpose predict --scene scene.ply --action-near 0.5,-0.1,1.0 --task ndf.mug_place -o pose.json
    """
    from taxpose_cli.errors import TaxposeError

    given = (pairs is not None) + (scene is not None) + (action is not None or anchor is not None)
    if given != 1 or (scene is None and pairs is None and (action is None or anchor is None)):
        raise TaxposeError(None, "give either ACTION and ANCHOR clouds, --scene SCENE, or --pairs FILE.h5")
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
    predictor = Predictor(model, device.value, precision.value, seed, task, ensemble, combine.value)
    if pairs is not None:
        result = predictor.batch(pairs, goal)
    elif scene is not None:
        points, split = seg.scene_split(scene, action_near, action_rule, anchor_rule, anchor_near, anchor_clusters,
                                        split_axis, split_at, gap, crop, up, plane, plane_distance, eps, voxel,
                                        min_cluster, outlier_std, seed)
        result = predictor.single_points(points[split.action], points[split.anchor], f"{scene} (action)",
                                         f"{scene} (anchor)", goal, moved, render)
        result["inputs"].update(scene=str(scene), segmentation=split.report)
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
