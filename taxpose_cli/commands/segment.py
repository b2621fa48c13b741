"""`taxpose segment`: split a depth camera's scene cloud into the action's and the anchor's clouds.

The pipeline is :mod:`taxpose_cli.segmentation`'s (crop, support plane, outliers, clusters, a rule for each
role). The options are declared here once, as functions (``*_option()``), and `taxpose predict --scene` takes
the same ones; :func:`scene_split` turns their values into the settings and runs the split.
"""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Optional

import typer


class SizeRule(str, Enum):
    smallest = "smallest"
    largest = "largest"


class AnchorRule(str, Enum):
    rest = "rest"
    largest = "largest"


class Axis(str, Enum):
    x = "x"
    y = "y"
    z = "z"


def action_near_option():
    return typer.Option(None, "--action-near", metavar="X,Y,Z", help="The action is the cluster nearest this "
                        "point (e.g. the gripper's position), in the scene's frame (m).")


def action_rule_option():
    return typer.Option(None, "--action", help="The action is the smallest or the largest cluster (by points).")


def anchor_rule_option():
    return typer.Option(AnchorRule.rest, "--anchor", help="The anchor: rest (every other cluster) or the largest "
                        "other cluster.")


def anchor_near_option():
    return typer.Option(None, "--anchor-near", metavar="X,Y,Z", help="The anchor is the other cluster nearest "
                        "this point.")


def anchor_clusters_option():
    return typer.Option(None, "--anchor-clusters", metavar="I,J,...", help="The anchor is these clusters, "
                        "numbered as in the report (0 the largest).")


def split_axis_option():
    return typer.Option(None, "--split-axis", help="Instead of clustering, cut the points in two at the widest "
                        "empty gap along this axis (as the paper's real-world setup); --action picks the side.")


def split_at_option():
    return typer.Option(None, "--split-at", help="With --split-axis: cut at this coordinate (m) instead.")


def gap_option():
    return typer.Option(0.01, "--gap", help="With --split-axis: the narrowest gap (m) accepted as the cut.")


def crop_option():
    return typer.Option(None, "--crop", metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
                        help="Keep only the points inside this box (m) [everything].")


def up_option():
    return typer.Option("0,0,1", "--up", metavar="X,Y,Z", help="The support plane's up direction in the "
                        "scene's frame (a camera's frame, y down: 0,-1,0).")


def plane_option():
    return typer.Option(True, "--plane/--no-plane", help="Remove the support plane (RANSAC) and what is below it.")


def plane_distance_option():
    return typer.Option(0.005, "--plane-distance", help="Points within this distance (m) of the plane are the plane.")


def eps_option():
    return typer.Option(0.02, "--eps", help="DBSCAN's neighbourhood radius (m): points closer join one cluster.")


def voxel_option():
    return typer.Option(0.004, "--voxel", help="Clustering runs on a voxel grid of this size (m).")


def min_cluster_option():
    return typer.Option(50, "--min-cluster", help="Clusters with fewer points are dropped as noise.")


def outlier_std_option():
    return typer.Option(3.0, "--outlier-std", help="Statistical outlier removal: drop points whose mean "
                        "distance to 20 neighbours is more than this many standard deviations above the mean "
                        "(0: off).")


def _vector(text: str | None, n: int, option: str):
    from taxpose_cli.errors import TaxposeError

    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != n or not all(abs(v) < float("inf") for v in values):
        raise TaxposeError(option, f"{text!r} is not {n} comma-separated numbers")
    return values


def scene_split(scene: Path, action_near, action_rule, anchor_rule, anchor_near, anchor_clusters, split_axis,
                split_at, gap, crop, up, plane, plane_distance, eps, voxel, min_cluster, outlier_std, seed):
    """Read ``scene`` and split it with the options' settings: (points, Segmentation)."""
    from taxpose_cli.cloud_io import read_cloud
    from taxpose_cli.errors import TaxposeError
    from taxpose_cli.segmentation import Selection, SegmentSettings, segment_scene

    point = _vector(action_near, 3, "--action-near")
    if (point is None) == (action_rule is None):
        raise TaxposeError("--action", "name the action's rule: --action-near X,Y,Z, or --action smallest|largest"
                           if point is None else "give --action-near or --action, not both")
    box = _vector(crop, 6, "--crop")
    if box is not None and not all(a < b for a, b in zip(box[:3], box[3:])):
        raise TaxposeError("--crop", f"{crop!r}: each minimum must be below its maximum")
    up_v = _vector(up, 3, "--up")
    if not any(up_v):
        raise TaxposeError("--up", "the up direction cannot be zero")
    a_point = _vector(anchor_near, 3, "--anchor-near")
    a_clusters = ()
    if anchor_clusters is not None:
        try:
            a_clusters = tuple(int(v) for v in anchor_clusters.split(","))
        except ValueError:
            raise TaxposeError("--anchor-clusters", f"{anchor_clusters!r} is not comma-separated integers") from None
    if (a_point is not None) + bool(a_clusters) + (anchor_rule.value != "rest") > 1:
        raise TaxposeError("--anchor", "give one of --anchor largest, --anchor-near, --anchor-clusters")
    anchor = "near" if a_point is not None else "clusters" if a_clusters else anchor_rule.value
    try:
        settings = SegmentSettings(
            crop=None if box is None else (box[:3], box[3:]), up=up_v, plane=plane, plane_distance=plane_distance,
            outlier_std=outlier_std, voxel=voxel, eps=eps, min_cluster=min_cluster,
            split_axis=None if split_axis is None else "xyz".index(split_axis.value), split_at=split_at, gap=gap,
            seed=seed)
        selection = Selection(action="near" if point is not None else action_rule.value, action_point=point,
                              anchor=anchor, anchor_point=a_point, anchor_clusters=a_clusters)
    except ValueError as err:
        raise TaxposeError(None, str(err)) from None
    points = read_cloud(scene)
    return points, segment_scene(points, settings, selection, scene)


def segment(
    scene: Path = typer.Argument(..., help="Scene cloud (.ply .pcd .xyz .npy .npz)."),
    out: Path = typer.Option(..., "-o", "--out", help="The action's cloud (any format predict reads)."),
    anchor_out: Path = typer.Option(..., "--anchor-out", help="The anchor's cloud."),
    report: str = typer.Option("-", "--report", help="The JSON report (clusters, sizes, the plane, what was "
                               "dropped), or - for stdout."),
    action_near: Optional[str] = action_near_option(),
    action_rule: Optional[SizeRule] = action_rule_option(),
    anchor_rule: AnchorRule = anchor_rule_option(),
    anchor_near: Optional[str] = anchor_near_option(),
    anchor_clusters: Optional[str] = anchor_clusters_option(),
    split_axis: Optional[Axis] = split_axis_option(),
    split_at: Optional[float] = split_at_option(),
    gap: float = gap_option(),
    crop: Optional[str] = crop_option(),
    up: str = up_option(),
    plane: bool = plane_option(),
    plane_distance: float = plane_distance_option(),
    eps: float = eps_option(),
    voxel: float = voxel_option(),
    min_cluster: int = min_cluster_option(),
    outlier_std: float = outlier_std_option(),
    seed: int = typer.Option(0, "--seed", help="Seed of the plane's RANSAC."),
    render: Optional[Path] = typer.Option(None, "--render", help="PNG: the action green, the anchor red, the plane "
                                          "grey, other clusters blue, outliers black."),
):
    """Split SCENE into the action's and the anchor's clouds: crop, remove the support plane, drop outliers,
    cluster, then pick the action by the rule you name and the anchor (by default everything else).

    Ambiguous scenes (two clusters equally near the point, or equally small) are refused, not guessed.
    Examples:
      taxpose segment scene.ply -o mug.ply --anchor-out rack.ply --action-near 0.5,-0.1,1.0
      taxpose segment scene.ply -o mug.ply --anchor-out rack.ply --action smallest --crop 0,-0.7,0.9,1,0.7,2
      taxpose segment scene.pcd -o a.ply --anchor-out b.ply --split-axis y --action smallest --report seg.json
    """
    from taxpose_cli.cloud_io import write_cloud
    from taxpose_cli.errors import atomic_write, check_writable

    for target in (out, anchor_out) + ((Path(report),) if report != "-" else ()) + ((render,) if render else ()):
        check_writable(target)
    points, seg = scene_split(scene, action_near, action_rule, anchor_rule, anchor_near, anchor_clusters,
                              split_axis, split_at, gap, crop, up, plane, plane_distance, eps, voxel, min_cluster,
                              outlier_std, seed)
    write_cloud(out, points[seg.action])
    write_cloud(anchor_out, points[seg.anchor])
    if render is not None:
        from taxpose_cli.render import render_segmentation

        render_segmentation(render, points, seg.labels, seg.action, seg.anchor, title=f"{scene.name}: segmented")
    text = json.dumps({"scene": str(scene), "action_out": str(out), "anchor_out": str(anchor_out), **seg.report},
                      indent=1) + "\n"
    if report == "-":
        typer.echo(text, nl=False)
        return
    with atomic_write(report) as tmp:
        tmp.write_text(text)
