"""Render a cross-pose prediction as a PNG, in the style of TAX-Pose's Figure 9.

Anchor red, action object at its start pose blue, at the predicted pose green,
optionally at the ground-truth pose in small dark-grey markers; two views
side by side (an oblique view and a top view) with equal axis scales.
Uses matplotlib's Agg canvas directly (no pyplot, no global backend state).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from taxpose_cli.errors import TaxposeError, atomic_write

MAX_POINTS = 2048  # per cloud, for drawing speed
# (elevation, azimuth, label): the top view has +x to the right, +y up.
VIEWS = ((20.0, -60.0, "oblique view"), (90.0, -90.0, "top view"))
COLORS = {
    "anchor": (0.86, 0.08, 0.08),
    "start": (0.10, 0.25, 0.90),
    "pred": (0.05, 0.65, 0.10),
    "gt": (0.25, 0.25, 0.25),
}


def _as_cloud(where: Path, name: str, cloud: Any) -> np.ndarray:
    """np.asarray + check: a (K, 3) finite array with K >= 1."""
    try:
        arr = np.asarray(cloud, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise TaxposeError(where, f"{name} cloud is not numeric: {err}") from None
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] == 0:
        raise TaxposeError(where, f"{name} cloud must have shape (K, 3) with K >= 1, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise TaxposeError(where, f"{name} cloud contains NaN or infinite coordinates")
    return arr


def subsample(points: np.ndarray, limit: int = MAX_POINTS) -> np.ndarray:
    """At most ``limit`` evenly spaced rows (deterministic). (K, 3) -> (<=limit, 3)."""
    if points.shape[0] <= limit:
        return points
    idx = np.linspace(0, points.shape[0] - 1, limit).round().astype(int)
    return points[idx]


def _cube_limits(clouds: list[np.ndarray]) -> tuple[np.ndarray, float]:
    """Centre (3,) and half-width of a cube holding the union bounding box."""
    allpts = np.concatenate(clouds, axis=0)  # (sum K, 3)
    lo, hi = allpts.min(axis=0), allpts.max(axis=0)
    half = max(float((hi - lo).max()) / 2.0, 1e-6) * 1.05
    return (lo + hi) / 2.0, half


def _layers(anchor, start, pred, gt) -> list[tuple[np.ndarray, str, dict]]:
    """(points, legend label, scatter style) in drawing order."""
    layers = [
        (anchor, "anchor", dict(s=4, color=COLORS["anchor"])),
        (start, "action (start)", dict(s=4, color=COLORS["start"])),
    ]
    layers.append((pred, "action (predicted)", dict(s=4, color=COLORS["pred"])))
    if gt is not None:  # drawn last, small, so it shows on top of the prediction
        layers.append((gt, "action (ground truth)", dict(s=1, color=COLORS["gt"], alpha=0.6)))
    return layers


def _draw_view(ax, layers, centre: np.ndarray, half: float, elev: float, azim: float, label: str):
    """One 3D scatter panel with cube limits and equal box aspect."""
    for pts, name, style in layers:
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], label=name, depthshade=False,
                   linewidths=0, **style)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0))
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x", fontsize=7)
    ax.set_ylabel("y", fontsize=7)
    ax.tick_params(labelsize=6)
    if elev >= 80.0:  # looking down z: its ticks would pile up on one edge
        ax.set_zticks([])
    else:
        ax.set_zlabel("z", fontsize=7)
    ax.set_title(label, fontsize=9)


def render_cross_pose(
    path: str | os.PathLike,
    anchor: Any,
    action_start: Any,
    action_pred: Any,
    *,
    action_gt: Any | None = None,
    title: str | None = None,
) -> None:
    """Write a two-view PNG of anchor (red), start (blue), predicted (green), gt (grey).

    Each cloud is (K, 3); clouds over MAX_POINTS rows are evenly subsampled.
    """
    path = Path(path)
    anchor = subsample(_as_cloud(path, "anchor", anchor))
    start = subsample(_as_cloud(path, "action start", action_start))
    pred = subsample(_as_cloud(path, "predicted action", action_pred))
    gt = None if action_gt is None else subsample(_as_cloud(path, "ground-truth action", action_gt))

    finish_figure(views_figure(_layers(anchor, start, pred, gt)), path, title)


def views_figure(layers, track: np.ndarray | None = None):
    """A Figure with one 3D axes per entry of VIEWS, each drawing ``layers`` ((points, label, style) triples)
    at a common equal-aspect scale, and optionally a polyline ``track`` (T, 3)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    centre, half = _cube_limits([pts for pts, _, _ in layers])
    fig = Figure(figsize=(10.0, 5.2), dpi=100)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.08, top=0.9, wspace=0.05)
    for i, (elev, azim, label) in enumerate(VIEWS):
        ax = fig.add_subplot(1, len(VIEWS), i + 1, projection="3d")
        _draw_view(ax, layers, centre, half, elev, azim, label)
        if track is not None:
            ax.plot(track[:, 0], track[:, 1], track[:, 2], color=COLORS["gt"], linewidth=1.0, label="centroid path")
    return fig


def finish_figure(fig, path, title: str | None = None) -> None:
    """Legend (from the first axes' labelled artists), title, and an atomic PNG write of ``fig``."""
    handles, labels = fig.axes[0].get_legend_handles_labels()
    keep = [(h, lab) for h, lab in zip(handles, labels) if lab and not lab.startswith("_")]
    fig.legend([h for h, _ in keep], [lab for _, lab in keep], loc="lower center", ncol=max(len(keep), 1),
               fontsize=8, markerscale=3, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    try:
        with atomic_write(path) as tmp:
            fig.savefig(tmp, format="png")
    except OSError as err:
        raise TaxposeError(path, f"cannot write image: {err.strerror or err}") from None


def render_segmentation(path: str | os.PathLike, points: np.ndarray, labels: np.ndarray, action: np.ndarray,
                        anchor: np.ndarray, title: str | None = None) -> None:
    """Two views of a split scene (:func:`taxpose_cli.segmentation.segment_scene`): the action green, the anchor
    red, the support plane light grey, other clusters blue, the points dropped as outliers or noise black.
    Each layer is evenly subsampled to MAX_POINTS."""
    P = np.asarray(points, dtype=np.float64)
    keep = labels != -1  # cropped points are far away: they would shrink the picture to nothing
    layers = []
    for mask, name, style in (
            ((labels == -2) & keep, "support plane", dict(s=1, color="#d0d0d0")),
            ((labels >= 0) & ~action & ~anchor, "other clusters", dict(s=2, color="#4a7bd0")),
            (np.isin(labels, (-3, -4)), "outliers / noise", dict(s=3, color="black")),
            (anchor, "anchor", dict(s=3, color=COLORS["anchor"])),
            (action, "action", dict(s=3, color=COLORS["pred"]))):
        if mask.any():
            layers.append((subsample(P[mask]), f"{name} ({int(mask.sum())})", style))
    finish_figure(views_figure(layers), Path(path), title)
