"""Tests for taxpose_cli.render: a real PNG with the right colours in the right places."""

from __future__ import annotations

import os

import numpy as np
import pytest

from taxpose_cli.errors import TaxposeError
from taxpose_cli.render import render_cross_pose

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _blob(centre, n: int, seed: int, scale: float = 0.15) -> np.ndarray:
    """A Gaussian blob (n, 3) around ``centre``."""
    return np.random.default_rng(seed).normal(scale=scale, size=(n, 3)) + np.asarray(centre)


def _masks(img: np.ndarray) -> dict[str, np.ndarray]:
    """Boolean (H, W) masks of strongly red, blue and green pixels."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return {
        "red": (r > 0.6) & (g < 0.35) & (b < 0.35),
        "blue": (b > 0.6) & (r < 0.35) & (g < 0.5),
        "green": (g > 0.45) & (r < 0.3) & (b < 0.3),
    }


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """Anchor at the origin, start at x=-2, prediction at x=+2 (with ground truth)."""
    import matplotlib.image as mpimg

    path = tmp_path_factory.mktemp("render") / "pose.png"
    anchor = _blob([0, 0, 0], 3000, 0, scale=[0.6, 0.6, 0.1])  # > 2048: subsampled
    start = _blob([-2, 0, 1], 400, 1)
    pred = _blob([2, 0, 1], 400, 2)
    render_cross_pose(path, anchor, start, pred, action_gt=pred + 0.02, title="mug on rack")
    return path, mpimg.imread(path)


def test_png_written(rendered):
    path, img = rendered
    assert path.read_bytes()[:8] == PNG_MAGIC
    assert os.listdir(path.parent) == [path.name]  # no temp file left
    h, w = img.shape[:2]
    assert 300 <= h <= 2000 and 600 <= w <= 3000 and w > h  # two views side by side


def test_all_three_colours_present(rendered):
    _, img = rendered
    m = _masks(img)
    for name in ("red", "blue", "green"):
        assert m[name].sum() > 200, name


def test_green_is_right_of_blue_in_top_view(rendered):
    """The top view has +x to the right: prediction (x=+2) right of start (x=-2)."""
    _, img = rendered
    half = img[: int(img.shape[0] * 0.9), img.shape[1] // 2 :]  # right panel, no legend
    m = _masks(half)
    cols = np.arange(half.shape[1])
    x_blue = (m["blue"].sum(axis=0) * cols).sum() / m["blue"].sum()
    x_green = (m["green"].sum(axis=0) * cols).sum() / m["green"].sum()
    x_red = (m["red"].sum(axis=0) * cols).sum() / m["red"].sum()
    assert x_blue + 60 < x_red < x_green - 60  # 2 units apart is ~95 px


def test_pred_on_start_hides_blue(tmp_path):
    """When the prediction coincides with the start, green covers the blue points."""
    import matplotlib.image as mpimg

    start = _blob([-2, 0, 1], 400, 1)
    path = tmp_path / "same.png"
    render_cross_pose(path, _blob([0, 0, 0], 500, 0), start, start)
    m = _masks(mpimg.imread(path))
    assert m["green"].sum() > 200
    assert m["blue"].sum() < 0.2 * m["green"].sum()  # only the legend marker remains


def test_bad_shape_raises_and_writes_nothing(tmp_path):
    path = tmp_path / "bad.png"
    with pytest.raises(TaxposeError, match="bad.png.*anchor.*\\(K, 3\\)"):
        render_cross_pose(path, np.zeros((5, 2)), np.zeros((5, 3)), np.zeros((5, 3)))
    assert os.listdir(tmp_path) == []


def test_accepts_lists(tmp_path):
    path = tmp_path / "list.png"
    pts = [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]
    render_cross_pose(path, pts, pts, pts)
    assert path.read_bytes()[:8] == PNG_MAGIC
