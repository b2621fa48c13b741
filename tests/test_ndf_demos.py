"""NDF plugin: the scene, demos that pass (and perturbed ones that fail) the physics checks, the generate hook."""

from __future__ import annotations

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

import taxpose_ndf
from taxpose_cli.cli import _Group
from taxpose_cli.dataset import Dataset, partial_path
from taxpose_ndf.checks import run_place
from taxpose_ndf.demos import demo_seed, make_demo, place_target
from taxpose_ndf.objects import ObjectLibrary
from taxpose_ndf.scene import CLOUD_POINTS, Scene

W, H = 320, 240  # small cameras: fast tests


pytestmark = pytest.mark.usefixtures("ndf_objects")


@pytest.fixture(scope="module")
def rack_scene():
    scene = Scene("rack", W, H)
    yield scene
    scene.close()


def _app() -> typer.Typer:
    app = typer.Typer(cls=_Group)  # the CLI's group: a TaxposeError becomes one line and exit code 2
    app.command("generate")(taxpose_ndf.plugin.hooks["generate"])
    app.command("eval")(taxpose_ndf.plugin.hooks["eval"])
    app.callback()(lambda: None)
    return app


def test_the_clouds_are_segmented_in_world_frame(rack_scene):
    from taxpose_ndf.checks import sample_start, start_object

    lib = ObjectLibrary("mug")
    start = sample_start("mug", "upright", np.random.default_rng(0))
    rack_scene.reset()
    start_object(rack_scene, lib.get(lib.ids("test")[0]), start)
    clouds = rack_scene.capture()
    assert min(len(c) for c in clouds.values()) > CLOUD_POINTS
    x, y = start.T[:2, 3]
    assert np.linalg.norm(clouds["object"][:, :2].mean(0) - [x, y]) < 0.08  # the mug where it was put
    assert clouds["object"][:, 2].min() > 0.955  # on the table, not in it
    assert np.linalg.norm(clouds["anchor"][:, :2].mean(0) - [0.59, 0.27]) < 0.08  # the rack
    H0 = rack_scene.robot.hand_pose()
    assert np.linalg.norm(clouds["gripper"].mean(0) - (H0[:3, 3] + 0.05 * H0[:3, 2])) < 0.06


def test_a_place_demo_passes_the_physics_check_and_a_perturbed_one_fails(rack_scene):
    lib = ObjectLibrary("mug")
    asset = lib.get(lib.ids("train")[5])
    T = place_target(asset, asset.geometry, 0.28, np.random.default_rng(0))
    rack_scene.reset()
    rack_scene.add_object(asset, 0.28, T)
    good = run_place(rack_scene, T, "mug")
    assert good.place and good.strict and good.penetration < 1e-3
    up = T[:3, :3] @ np.array([1.0, 0, 0])  # the handle's direction: perpendicular to the peg, upward
    moved = T.copy()
    moved[:3, 3] -= 0.05 * up  # 5 cm off the peg: the peg is no longer through the handle
    rack_scene.reset()
    rack_scene.add_object(asset, 0.28, moved)
    bad = run_place(rack_scene, moved, "mug")
    assert not bad.place and not bad.strict and bad.kind() == "misses"


def test_a_demo_is_remade_alone_from_its_seed(rack_scene):
    lib = ObjectLibrary("mug")
    seed = demo_seed(0, 0, 0)
    first, why = make_demo(rack_scene, lib, "place", seed)
    again, _ = make_demo(rack_scene, lib, "place", seed)
    assert first is not None, why
    np.testing.assert_array_equal(first.action_points, again.action_points)
    np.testing.assert_array_equal(first.anchor_points, again.anchor_points)
    assert first.seed == seed and first.anchor_id == "rack" and first.action_points.shape == (CLOUD_POINTS, 3)


def _first_demo(scene, lib, phase: str, dataset_seed: int):
    """The first demo of a dataset seed that passes its check (generation retries the same way)."""
    for attempt in range(5):
        demo, why = make_demo(scene, lib, phase, demo_seed(dataset_seed, 0, attempt))
        if demo is not None:
            return demo
    pytest.fail(why)


def test_a_grasp_demo_has_the_open_gripper_around_the_rim(rack_scene):
    demo = _first_demo(rack_scene, ObjectLibrary("mug"), "grasp", 1)
    assert demo.action_id == "panda_gripper" and demo.anchor_id.startswith("mug_")
    # the fingers reach below the rim: the gripper's lowest points are below the mug's highest
    assert demo.action_points[:, 2].min() < demo.anchor_points[:, 2].max()


def test_generate_writes_resumes_and_keeps_finished_demos(tmp_path, monkeypatch):
    import taxpose_ndf.generate as gen

    out = tmp_path / "mug_place.h5"
    args = ["generate", "--object", "mug", "--phase", "place", "-n", "3", "-o", str(out),
            "--image-size", f"{W}x{H}", "--seed", "3"]
    calls = {"n": 0}
    real = gen.make_demo

    def dies_on_the_third(*a, **k):
        calls["n"] += 1
        demo, why = real(*a, **k)
        if demo is not None and calls["n"] >= 3 and "killed" not in calls:
            calls["killed"] = True
            raise KeyboardInterrupt  # as if the run were killed during the third demo
        return demo, why

    monkeypatch.setattr(gen, "make_demo", dies_on_the_third)
    result = CliRunner().invoke(_app(), args)
    assert result.exit_code != 0 and partial_path(out).exists() and not out.exists()
    monkeypatch.setattr(gen, "make_demo", real)
    result = CliRunner().invoke(_app(), args)
    assert result.exit_code == 0, result.output
    assert "1 made" in result.output
    ds = Dataset(out)
    assert ds.info.task == "ndf.mug_place" and len(ds) == 3 and ds.info.generator["n"] == 3
    assert all(d.transform is None for d in ds)  # stored in the task pose: the cross-pose is the identity
    # each demo is remade alone from its stored seed
    scene = Scene("rack", W, H)
    try:
        again, _ = make_demo(scene, ObjectLibrary("mug"), "place", ds[2].seed)
    finally:
        scene.close()
    np.testing.assert_allclose(again.action_points, ds[2].action_points)


def test_generate_refuses_bad_input(tmp_path):
    runner = CliRunner()
    empty = tmp_path / "empty"
    empty.mkdir()
    base = ["generate", "--object", "mug", "--phase", "place", "-n", "1", "-o", str(tmp_path / "x.h5")]
    for extra, message in ((["--objects", str(empty)], "no objects"), (["--shard", "2/2"], "--shard"),
                           (["--phase", "hang"], "--phase"), (["--gripper-view", "side"], "--gripper-view")):
        result = runner.invoke(_app(), base + extra)
        assert result.exit_code == 2, (extra, result.output)
        assert message in result.output
    result = runner.invoke(_app(), ["generate", "--object", "teapot", "--phase", "place", "-o", str(tmp_path / "y.h5")])
    assert result.exit_code == 2 and "'--object'" in result.output and "'teapot' is not one of" in result.output


def test_a_symmetric_object_keeps_its_grasp_side_under_the_training_augmentation(monkeypatch):
    """A bowl's grasp side is set by the world (the rim facing the robot), not by the bowl's symmetric
    cloud: the bowl_grasp defaults may lean the bowl (and the hand with it) but never spin it, so seen from
    the bowl set upright again (its lean undone by the least rotation) the hand is always on the robot's side
    (world −x); the mug's yawed and tilted anchor (the same sampler, its own defaults) carries it round the rim."""
    import torch

    import taxpose_cli.samples as samples
    from taxpose_cli import se3
    from taxpose_cli.config import resolve

    scene = Scene("slab", W, H)
    try:
        demo = _first_demo(scene, ObjectLibrary("bowl"), "grasp", 0)
    finally:
        scene.close()
    tasks = {t.name: t for t in taxpose_ndf.plugin.tasks}
    drawn = []
    real = samples.random_transforms
    monkeypatch.setattr(samples, "random_transforms", lambda *a: drawn.append(real(*a)) or drawn[-1])

    def sides(task: str) -> tuple[np.ndarray, np.ndarray]:
        # without the occlusion augmentation, whose cuts move the anchor's centroid
        cfg = resolve(tasks[task].train_defaults, None, ["sample.num_points=128", "sample.occlude_anchor=false"])
        drawn.clear()
        b = samples.PairSampler([demo], cfg.sample, seed=0).batch(32)
        R_beta = drawn[1][:, :3, :3]  # T_α is drawn first, then T_β
        n = R_beta[:, :, 2]  # the bowl's axis in each sample
        z = torch.tensor([0.0, 0.0, 1.0], dtype=n.dtype).expand_as(n)
        axis = torch.linalg.cross(n, z)
        angle = torch.atan2(axis.norm(dim=1), (n * z).sum(1))
        upright = se3.axis_angle_to_matrix(axis / axis.norm(dim=1, keepdim=True).clamp_min(1e-12), angle)
        goal = se3.transform_points(b.T_gt.double(), b.P_a.double()).mean(1) - b.P_b.double().mean(1)
        goal = (upright @ goal.unsqueeze(-1)).squeeze(-1)
        d = goal[:, :2] / goal[:, :2].norm(dim=1, keepdim=True)  # horizontal direction hand ← bowl centre
        lean = np.degrees(angle.numpy())
        return np.degrees(np.arccos(np.clip(d.numpy() @ np.array([-1.0, 0.0]), -1, 1))), lean  # from world −x

    side, lean = sides("ndf.bowl_grasp")
    assert side.max() < 10.0
    assert lean.max() > 45.0  # and the bowls were leaning
    mug_side, mug_lean = sides("ndf.mug_grasp")
    assert mug_side.max() > 90.0 and mug_lean.max() > 45.0  # carried round the rim, and leaning too


def test_a_grasp_demo_sees_the_gripper_parked_as_the_evaluation_does():
    """The default grasp demo's gripper cloud is the parked hand's, as the evaluation captures it, moved
    rigidly with the hand to the grasp; the "grasp" view sees the hand there instead (other sides of it)."""
    from scipy.spatial import cKDTree

    from taxpose_ndf.checks import sample_start, start_object
    from taxpose_ndf.demos import grasp_target

    scene = Scene("slab", W, H)
    try:
        lib = ObjectLibrary("bottle")
        parked = _first_demo(scene, lib, "grasp", 0)
        there, why = make_demo(scene, lib, "grasp", parked.seed, gripper_view="grasp")
        assert there is not None, why
        # the demo's scene again, from its seed: the parked hand's capture and the grasp it moves to
        rng = np.random.default_rng(parked.seed)
        asset = lib.get(lib.ids("train")[rng.integers(len(lib.ids("train")))])
        start = sample_start("bottle", "upright", rng)
        scene.reset()
        start_object(scene, asset, start)
        seen, H0 = scene.capture()["gripper"], scene.robot.hand_pose()
        T_hand = grasp_target(asset, asset.geometry, start.scale, scene.object_pose())
    finally:
        scene.close()
    assert parked.anchor_id == there.anchor_id == asset.id
    M = np.linalg.inv(T_hand @ np.linalg.inv(H0))  # grasp -> parked

    def gap(demo) -> float:  # median distance of the demo's gripper points, moved back, to the parked capture
        return float(np.median(cKDTree(seen).query(demo.action_points @ M[:3, :3].T + M[:3, 3])[0]))

    assert gap(parked) < 1e-4  # the very points the cameras saw on the parked hand
    assert gap(there) > 1e-3  # seen at the grasp pose: other points of the hand
