"""`taxpose data generate partnet`: rendered placement demos in the core's HDF5 schema (plugin taxpose_partnet)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from typer.testing import CliRunner

from taxpose_cli.dataset import Dataset, DatasetWriter
from taxpose_cli.plugins import register, unregister

SMALL = dict(cameras=2, width=120, height=90, categories=("microwave", "drawer"))


@pytest.fixture(autouse=True)
def _env(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("TAXPOSE_PARTNET_OBJECTS", str(tmp_path_factory.getbasetemp() / "pm-objects"))


@pytest.fixture
def cli():
    import taxpose_partnet
    from taxpose_cli.cli import app

    register(taxpose_partnet.plugin)
    runner = CliRunner()
    yield lambda *args: runner.invoke(app, [str(a) for a in args])
    unregister("partnet")


def test_plugin_tasks_and_defaults():
    import taxpose_partnet
    from taxpose_cli.config import Config, apply_overrides

    p = taxpose_partnet.plugin
    assert [t.name for t in p.tasks] == ["partnet.in", "partnet.on", "partnet.left", "partnet.right", "partnet.gc"]
    assert p.tasks[-1].goals == ("in", "on", "left", "right") and set(p.hooks) == {"generate", "eval"}
    cfg = apply_overrides(Config(), p.tasks[0].train_defaults)
    assert (cfg.train.batch_size, cfg.train.lr, cfg.train.weight_decay) == (16, 1e-4, 1e-4)
    assert cfg.sample.action_rotation == "none"
    ravens = {c.name: c for c in p.categories}["partnet.ravens"]
    assert ravens.sample_cloud("block", np.random.default_rng(0)).shape[1] == 3


def test_tiny_generate_writes_a_valid_dataset(cli, tmp_path):
    out = tmp_path / "pm.h5"
    r = cli("data", "generate", "partnet", "-n", 2, "-o", out, "--goal", "all", "--split", "test", "--categories",
            "microwave,drawer", "--cameras", 1, "--image-size", "120x90", "--workers", 2)
    assert r.exit_code == 0, r.output
    ds = Dataset(out)
    assert ds.info.task == "partnet.gc" and ds.info.phase == "test" and ds.info.goal_names == ["in", "on", "left", "right"]
    assert len(ds) == 2
    for d in ds:
        assert d.action_points.shape == (200, 3) and d.anchor_points.shape == (1800, 3)
        assert d.anchor_id.split("/")[0] in ("microwave", "drawer") and 0 <= d.goal < 4 and d.seed >= 0
        R = d.transform[:3, :3]
        assert abs(math.degrees(math.atan2(R[1, 0], R[0, 0]))) <= 22.5 + 1e-6 and R[2, 2] == pytest.approx(1.0)
        assert 2.0 <= d.action_scale <= 4.0
    r = cli("data", "generate", "partnet", "-n", 2, "-o", out, "--categories", "microwave")
    assert r.exit_code == 2 and "exists" in r.output


def test_ground_truth_puts_the_action_at_its_goal():
    from taxpose_partnet.demos import DemoMaker, Settings
    from taxpose_partnet.goals import place

    maker = DemoMaker(Settings(goal="in", split="train", n=4, seed=3, site="nominal", **SMALL))
    try:
        for i in (0, 3):
            demo = maker.make(i)
            inst, goal = maker.pair(i)
            T = demo.transform
            theta = math.atan2(T[1, 0], T[0, 0])
            scene = maker.scene
            scene.load_anchor(maker.library.get(inst))
            goal_pos = place(scene, maker.sites(inst)[goal], demo.action_id, demo.action_scale)
            scene.set_yaw(theta)
            # the goal turns with the anchor: T applied to the start cloud = the goal cloud, turned
            from taxpose_partnet.action_objects import cloud

            goal_cloud = (cloud(demo.action_id) * demo.action_scale + goal_pos) @ T[:3, :3].T
            moved = demo.action_points @ T[:3, :3].T + T[:3, 3]
            d = np.linalg.norm(moved[:, None] - goal_cloud[None], axis=-1).min(axis=1)
            assert d.max() < 1e-4, f"demo {i}: moved start cloud is off the goal by {d.max():.4f} m"
            body = scene.add_action(demo.action_id, demo.action_scale, T[:3, :3] @ goal_pos)
            scene.move(body, T[:3, :3] @ goal_pos, theta)
            assert not scene.collides(body, scene.anchor.body), f"demo {i}: goal pose collides"
            scene.remove(body)
    finally:
        maker.close()


def _goal_base(demo):
    """The action's base position at its goal, world frame (R g), found from the demo alone: every action point
    is a point of the object's full cloud moved to the start, so T maps it onto one moved to the goal."""
    from taxpose_partnet.action_objects import cloud

    T = demo.transform
    rc = (cloud(demo.action_id) * demo.action_scale) @ T[:3, :3].T
    moved = demo.action_points @ T[:3, :3].T + T[:3, 3]
    cands = moved[0] - rc  # one per cloud point that action point 0 may be
    err = [np.linalg.norm(moved[1:8, None] - (rc[None] + b), axis=-1).min(axis=1).max() for b in cands]
    assert min(err) < 1e-4
    return cands[int(np.argmin(err))]


@pytest.mark.parametrize("site", ["random", "labelled"])
def test_goal_sites_vary_within_their_region(site):
    """random: demos of one instance put the action at different places of the cavity; labelled (the default):
    every demo of an instance puts it on that instance's one labelled site, off the middle one."""
    from taxpose_partnet.demos import DemoMaker, Settings

    maker = DemoMaker(Settings(goal="in", split="train", n=14, seed=3, categories=("microwave",), cameras=1,
                               width=120, height=90, anchor_yaw_deg=0.0, site=site))
    try:
        by_pair: dict = {}
        for i in range(4):  # two demos of each of two instances (14 demos are dealt two per instance)
            demo = maker.make(i)
            inst, _ = maker.pair(i)
            b = _goal_base(demo)  # no yaw: the anchor frame
            scene = maker.scene
            anchor = scene.load_anchor(maker.library.get(inst))
            body = scene.add_action(demo.action_id, demo.action_scale, b)
            try:
                assert not scene.collides(body, anchor.body), f"demo {i}: goal pose collides"
                lo, hi = (np.asarray(v) for v in maker.library.get(inst).procedural["cavity"])
                blo, bhi = (np.asarray(v) for v in scene.p.getAABB(body, physicsClientId=scene.client))
                centre = (blo + bhi) / 2
                assert np.all(centre[:2] > lo[:2]) and np.all(centre[:2] < hi[:2]), f"demo {i}: not in the cavity"
            finally:
                scene.remove(body)
            by_pair.setdefault(inst, []).append(centre[:2])
            if site == "labelled":
                nominal = maker.sites(inst)["in"]
                label = nominal.label(maker.library.get(inst).key)
                assert np.allclose(centre[:2], label.support[:2], atol=2e-3), f"demo {i}: not on its label"
                assert np.linalg.norm(label.support[:2] - nominal.support[:2]) > 1e-3
        spread = [np.ptp(np.array(v), axis=0).max() for v in by_pair.values() if len(v) > 1]
        assert spread
        if site == "random":
            assert max(spread) > 0.02  # demos of one instance put the action at different places
        else:
            assert max(spread) < 2e-3  # one label per instance
    finally:
        maker.close()


def test_demos_are_a_function_of_seed_and_index():
    from taxpose_partnet.demos import DemoMaker, Settings

    s = Settings(goal="left", split="test", n=3, seed=5, **SMALL)
    a, b = DemoMaker(s), DemoMaker(s)
    try:
        d1, d2 = a.make(2), b.make(2)
        assert np.array_equal(d1.anchor_points, d2.anchor_points) and np.array_equal(d1.transform, d2.transform)
        assert d1.seed == d2.seed and a.make(1).seed != d1.seed
    finally:
        a.close()
        b.close()


def test_generation_resumes_a_partial_file(tmp_path):
    from taxpose_partnet.demos import DemoMaker, Settings
    from taxpose_partnet.generate import generator_attrs, write

    s = Settings(goal="on", split="test", n=2, seed=0, **SMALL)
    out = tmp_path / "on.h5"
    maker = DemoMaker(s)
    first = maker.make(0)
    maker.close()
    w = DatasetWriter(out, task=s.task, phase=s.split, generator=generator_attrs(s), seed=s.seed, goal_names=[])
    w.append(first)
    w.abort()  # as if the run was killed after one demo
    write(out, s, [0, 1], progress=False)
    ds = Dataset(out)
    assert len(ds) == 2 and ds.info.task == "partnet.on" and ds.info.generator["goal"] == "on"
    assert np.array_equal(ds[0].anchor_points, first.anchor_points) and ds[1].seed != first.seed
    assert ds[0].goal == -1 and ds.info.goal_names == []


def test_rendered_action_clouds():
    from taxpose_partnet.demos import DemoMaker, Settings

    maker = DemoMaker(Settings(goal="right", split="train", n=2, seed=1, action_cloud="rendered", **SMALL))
    try:
        d = maker.make(0)
        start_centre = d.action_points.mean(axis=0)
        assert d.action_points.shape == (200, 3)
        assert np.linalg.norm(d.action_points - start_centre, axis=1).max() < 0.5  # one small object
    finally:
        maker.close()
