"""Scene segmentation (taxpose_cli.segmentation, `taxpose segment`, `predict --scene`) and the depth noise model
(taxpose_cli.sensor): synthetic scenes with known parts, refusals, and the noise's statistics."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from taxpose_cli.cli import app
from taxpose_cli.cloud_io import read_cloud, write_cloud
from taxpose_cli.errors import TaxposeError
from taxpose_cli.segmentation import (NOISE, PLANE, Selection, SegmentSettings, precision_recall,
                                      segment_scene)
from taxpose_cli.sensor import DepthNoise, depth_buffer, linear_depth

from conftest import box_surface, untrained_checkpoint

runner = CliRunner()


def _table(rng, n=20000, half=0.5, z=0.0, noise=0.001):
    return np.c_[rng.uniform(-half, half, (n, 2)), rng.normal(z, noise, n)]


def _box_on_table(rng, n, size, xy):
    """A box's surface standing on z = 0 at ``xy`` (its bottom face lies in the table)."""
    return box_surface(n, size, rng) + [xy[0], xy[1], size[2] / 2]


def two_boxes(rng):
    """A table, a small box (the action) and a large one; labels 0 table, 1 small, 2 large."""
    parts = [_table(rng), _box_on_table(rng, 3000, [0.05, 0.05, 0.08], (0.0, 0.0)),
             _box_on_table(rng, 8000, [0.15, 0.1, 0.3], (0.25, 0.15))]
    labels = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])
    return np.concatenate(parts), labels


@pytest.mark.parametrize("selection", [Selection(action="near", action_point=(0.0, 0.0, 0.05)),
                                       Selection(action="smallest"),
                                       Selection(action="near", action_point=(0.0, -0.02, 0.2))])
def test_two_boxes_on_a_table_are_recovered(selection):
    P, truth = two_boxes(np.random.default_rng(0))
    seg = segment_scene(P, SegmentSettings(), selection)
    assert len(seg.report["clusters"]) == 2
    a, b = precision_recall(seg.action, truth == 1), precision_recall(seg.anchor, truth == 2)
    assert a["precision"] == 1.0 and b["precision"] == 1.0
    # the bottom faces lie in the table plane and go with it; the rest of each box is kept
    assert a["recall"] > 0.75 and b["recall"] > 0.75
    assert (seg.labels[truth == 0] == PLANE).mean() > 0.99
    n = np.asarray(seg.report["plane"]["normal"])
    assert n[2] > 0.999 and abs(seg.report["plane"]["offset"]) < 0.002


def test_largest_and_named_anchor_rules():
    rng = np.random.default_rng(1)
    P, truth = two_boxes(rng)
    third = _box_on_table(rng, 1500, [0.04, 0.04, 0.04], (-0.3, 0.3))
    P, truth = np.r_[P, third], np.r_[truth, np.full(len(third), 3)]
    seg = segment_scene(P, SegmentSettings(), Selection(action="near", action_point=(0, 0, 0.05), anchor="largest"))
    assert precision_recall(seg.anchor, truth == 2)["precision"] == 1.0
    assert not seg.anchor[truth == 3].any() and not seg.action[truth == 3].any()
    roles = sorted(c["role"] for c in seg.report["clusters"])
    assert roles == ["action", "anchor", "dropped"]
    rest = segment_scene(P, SegmentSettings(), Selection(action="largest"))
    assert precision_recall(rest.action, truth == 2)["precision"] == 1.0
    assert rest.anchor[truth == 1].mean() > 0.75 and rest.anchor[truth == 3].mean() > 0.75
    named = segment_scene(P, SegmentSettings(), Selection(action="largest", anchor="clusters", anchor_clusters=(2,)))
    assert named.anchor.sum() == sum(1 for lab in named.labels if lab == 2)


def test_split_axis_cuts_at_the_widest_gap():
    rng = np.random.default_rng(2)
    P, truth = two_boxes(rng)
    seg = segment_scene(P, SegmentSettings(split_axis=0), Selection(action="smallest"))
    assert precision_recall(seg.action, truth == 1)["precision"] == 1.0
    assert precision_recall(seg.anchor, truth == 2)["precision"] == 1.0
    fixed = segment_scene(P, SegmentSettings(split_axis=0, split_at=0.1), Selection(action="smallest"))
    assert np.array_equal(fixed.action, seg.action)
    touching = np.r_[_table(rng), _box_on_table(rng, 2000, [0.1, 0.1, 0.1], (0, 0)),
                     _box_on_table(rng, 2000, [0.1, 0.1, 0.2], (0.1, 0))]
    with pytest.raises(TaxposeError, match="widest empty gap along x"):
        segment_scene(touching, SegmentSettings(split_axis=0, gap=0.02), Selection(action="smallest"))


def test_ambiguous_scenes_are_refused():
    rng = np.random.default_rng(3)
    twins = np.r_[_table(rng), _box_on_table(rng, 3000, [0.06, 0.06, 0.1], (-0.2, 0)),
                  _box_on_table(rng, 3000, [0.06, 0.06, 0.1], (0.2, 0))]
    with pytest.raises(TaxposeError, match="equally near the point"):
        segment_scene(twins, SegmentSettings(), Selection(action="near", action_point=(0, 0, 0.05)), "twins.ply")
    with pytest.raises(TaxposeError, match="about the same size"):
        segment_scene(twins, SegmentSettings(), Selection(action="smallest"), "twins.ply")
    # off centre, the same scene is not ambiguous
    seg = segment_scene(twins, SegmentSettings(), Selection(action="near", action_point=(0.15, 0, 0.05)))
    assert P_mean_x(twins, seg.action) > 0.15


def P_mean_x(P, mask):
    return float(P[mask, 0].mean())


def test_empty_and_degenerate_scenes_give_one_line_errors():
    rng = np.random.default_rng(4)
    only_table = _table(rng)
    cases = [(only_table, SegmentSettings(), "nothing above the support plane"),
             (only_table, SegmentSettings(crop=((2, 2, 2), (3, 3, 3))), "no points inside the crop box"),
             (np.r_[only_table, _box_on_table(rng, 3000, [0.1, 0.1, 0.1], (0, 0))], SegmentSettings(),
              "found 1 cluster above"),
             (np.c_[rng.normal(0, 0.001, 20000), rng.uniform(-0.5, 0.5, (20000, 2))], SegmentSettings(),
              "from the up direction")]
    for P, settings, message in cases:
        with pytest.raises(TaxposeError, match=message) as err:
            segment_scene(P, settings, Selection(action="smallest"), "scene.ply")
        assert "\n" not in str(err.value) and str(err.value).startswith("scene.ply: ")


def test_isolated_specks_are_noise_not_clusters():
    rng = np.random.default_rng(5)
    P, truth = two_boxes(rng)
    specks = rng.uniform([-0.4, -0.4, 0.2], [0.4, 0.4, 0.5], (30, 3))  # far apart, 30 points
    seg = segment_scene(np.r_[P, specks], SegmentSettings(), Selection(action="smallest"))
    assert len(seg.report["clusters"]) == 2
    dropped = seg.labels[len(P):]
    assert np.all(dropped < 0) and (dropped == NOISE).sum() + (dropped == -3).sum() == len(specks)


# -- the CLI --------------------------------------------------------------------------------------------


def test_segment_cli_writes_both_clouds_and_the_report(tmp_path):
    P, truth = two_boxes(np.random.default_rng(6))
    scene = tmp_path / "scene.ply"
    write_cloud(scene, P)
    a, b, rep = tmp_path / "a.ply", tmp_path / "b.npy", tmp_path / "seg.json"
    res = runner.invoke(app, ["segment", str(scene), "-o", str(a), "--anchor-out", str(b), "--report", str(rep),
                              "--action-near", "0,0,0.05", "--render", str(tmp_path / "seg.png")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "seg.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = json.loads(rep.read_text())
    assert report["action"]["points"] == len(read_cloud(a)) and report["anchor"]["points"] == len(read_cloud(b))
    got_a = read_cloud(a)
    assert np.all(np.abs(got_a[:, :2]) < 0.03 + 1e-6)  # only the small box's points
    assert report["plane"]["removed"] > 19000 and [c["role"] for c in report["clusters"]] == ["anchor", "action"]
    # to stdout
    res = runner.invoke(app, ["segment", str(scene), "-o", str(a), "--anchor-out", str(b), "--action", "smallest"])
    assert res.exit_code == 0 and json.loads(res.stdout)["action"]["cluster"] == 1


def test_segment_cli_refusals_write_nothing(tmp_path):
    rng = np.random.default_rng(7)
    twins = np.r_[_table(rng), _box_on_table(rng, 3000, [0.06, 0.06, 0.1], (-0.2, 0)),
                  _box_on_table(rng, 3000, [0.06, 0.06, 0.1], (0.2, 0))]
    scene = tmp_path / "twins.ply"
    write_cloud(scene, twins)
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    for extra, message in ((["--action-near", "0,0,0.05"], "equally near"),
                           ([], "name the action's rule"),
                           (["--action-near", "0,0"], "not 3 comma-separated numbers"),
                           (["--action", "smallest", "--crop", "1,1,1,0,0,0"], "each minimum must be below"),
                           (["--action", "largest", "--anchor", "largest", "--anchor-near", "0,0,0"], "give one of")):
        res = runner.invoke(app, ["segment", str(scene), "-o", str(a), "--anchor-out", str(b), *extra])
        assert res.exit_code == 2, (extra, res.output)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], (extra, res.stderr)
        assert not a.exists() and not b.exists()


def test_predict_scene_equals_predict_on_the_segmented_clouds(tmp_path):
    P, _ = two_boxes(np.random.default_rng(8))
    scene = tmp_path / "scene.ply"
    write_cloud(scene, P)
    model = untrained_checkpoint(tmp_path / "m.pt", "test.place")
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    assert runner.invoke(app, ["segment", str(scene), "-o", str(a), "--anchor-out", str(b), "--action",
                               "smallest"]).exit_code == 0
    two = runner.invoke(app, ["predict", str(a), str(b), "-m", str(model), "--precision", "fp32"])
    one = runner.invoke(app, ["predict", "--scene", str(scene), "--action", "smallest", "-m", str(model),
                              "--precision", "fp32"])
    assert two.exit_code == 0 and one.exit_code == 0, (two.output, one.output)
    T1, T2 = json.loads(one.stdout), json.loads(two.stdout)
    np.testing.assert_allclose(T1["transform"], T2["transform"], atol=1e-5)
    assert T1["inputs"]["segmentation"]["action"]["cluster"] == 1 and T1["inputs"]["scene"] == str(scene)
    both = runner.invoke(app, ["predict", str(a), str(b), "--scene", str(scene), "-m", str(model)])
    assert both.exit_code == 2 and "--scene SCENE" in both.stderr


# -- the depth noise model ------------------------------------------------------------------------------


def test_depth_noise_grows_with_depth_squared():
    rng = np.random.default_rng(0)
    for z0 in (0.5, 1.0, 2.0):
        z = np.full((200, 200), z0)
        noisy, ok = DepthNoise(sigma=0.002).apply(z, np.ones_like(z, bool), rng)
        assert ok.all()
        assert abs((noisy - z0).std() / (0.002 * z0 ** 2) - 1) < 0.03
        assert abs((noisy - z0).mean()) < 0.002 * z0 ** 2 * 0.03


def test_dropout_drops_its_fraction_and_only_valid_pixels_count():
    rng = np.random.default_rng(1)
    z = np.ones((300, 300))
    valid = np.ones_like(z, bool)
    valid[:, :100] = False
    _, ok = DepthNoise(dropout=0.1).apply(z, valid, rng)
    assert not ok[:, :100].any()
    assert abs(1 - ok[:, 100:].mean() - 0.1) < 0.01


def test_flying_pixels_lie_between_the_two_sides_of_an_edge():
    rng = np.random.default_rng(2)
    z = np.ones((100, 100))
    z[:, 50:] = 2.0  # a step from 1 m to 2 m between columns 49 and 50
    valid = np.ones_like(z, bool)
    valid[:, 90:] = False  # no return: a pixel beside it is not an edge
    noisy, ok = DepthNoise(flying=0.5).apply(z, valid, rng)
    moved = noisy != z
    assert not moved[:, :49].any() and not moved[:, 51:].any()  # only the two edge columns fly
    assert abs(moved[:, 49:51].mean() - 0.5) < 0.08
    assert np.all((noisy[:, 49:51] >= 1.0) & (noisy[:, 49:51] <= 2.0))
    assert ok.sum() == valid.sum()


def test_depth_buffer_round_trip_and_settings_checks():
    z = np.array([0.02, 0.5, 1.0, 3.0, 9.0])
    np.testing.assert_allclose(linear_depth(depth_buffer(z, 0.01, 10.0), 0.01, 10.0), z, rtol=1e-9)
    for bad in ({"sigma": -1}, {"dropout": 1.5}, {"flying": -0.1}, {"edge": 0}):
        with pytest.raises(ValueError):
            DepthNoise(**bad)
    assert not DepthNoise().active and DepthNoise(dropout=0.01).active


@pytest.mark.parametrize("seed", range(3))
def test_ransac_recovers_a_random_plane_among_outliers_and_repeats_exactly(seed):
    from taxpose_cli.segmentation import ransac_plane

    rng = np.random.default_rng(seed)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    u = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    d = rng.uniform(-1, 1)
    on = -d * n + rng.uniform(-0.5, 0.5, (3000, 1)) * u + rng.uniform(-0.5, 0.5, (3000, 1)) * v
    on += rng.normal(0, 0.001, (3000, 1)) * n  # 1 mm of noise across the plane
    off = rng.uniform(-1, 1, (2000, 3))  # 40 % outliers
    P = np.r_[on, off]
    n_fit, d_fit, inliers = ransac_plane(P, 0.005, 200, np.random.default_rng(0))
    sign = np.sign(n_fit @ n)
    assert abs(n_fit @ n) > np.cos(np.radians(0.5)) and abs(sign * d_fit - d) < 0.002
    assert inliers[:3000].mean() > 0.99 and inliers[3000:].mean() < 0.02
    again = ransac_plane(P, 0.005, 200, np.random.default_rng(0))
    assert np.array_equal(again[0], n_fit) and again[1] == d_fit and np.array_equal(again[2], inliers)


def test_ransac_facing_takes_the_largest_plane_that_faces_the_direction():
    """A wall of 4000 points beside a floor of 1500: the largest plane is the wall; facing up within 30°, the
    floor; facing a direction no plane has, a ValueError."""
    from taxpose_cli.segmentation import ransac_plane

    rng = np.random.default_rng(4)
    wall = np.c_[rng.uniform(-0.2, 0.2, 4000), np.zeros(4000), rng.uniform(0.0, 0.4, 4000)]
    floor = np.c_[rng.uniform(-0.2, 0.2, 1500), rng.uniform(-0.3, -0.02, 1500), np.full(1500, -0.05)]
    P = np.r_[wall, floor]
    n, _, inliers = ransac_plane(P, 0.004, 100, np.random.default_rng(0))
    assert abs(n[1]) > 0.999 and inliers[:4000].all() and not inliers[4000:].any()
    up = (np.array([0.0, 0.0, 1.0]), np.cos(np.radians(30)))
    n, d, inliers = ransac_plane(P, 0.004, 100, np.random.default_rng(0), facing=up)
    assert abs(n[2]) > 0.999 and abs(abs(d) - 0.05) < 1e-9 and inliers[4000:].all() and not inliers[:4000].any()
    with pytest.raises(ValueError, match="faces"):
        ransac_plane(floor, 0.004, 100, np.random.default_rng(0), facing=(np.array([1.0, 0.0, 0.0]), 0.9))
