"""The end-to-end baselines (App. G.2.4): expert step demos, the step policy, rollouts and DAgger relabels."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from taxpose_cli.dataset import Dataset, Demo, write_dataset
from taxpose_cli.imitation import ExpertSettings, _apart, _between, cut_into_steps, straight_line, trajectory_demos
from taxpose_cli.plugins import register, unregister

TINY_PN = ["goal_flow.sa1_npoint=64", "goal_flow.sa1_radius=0.2", "goal_flow.sa1_nsample=32", "goal_flow.sa1_width=16",
           "goal_flow.sa2_npoint=16", "goal_flow.sa2_radius=0.4", "goal_flow.sa2_nsample=16", "goal_flow.sa2_width=16",
           "goal_flow.global_width=32", "goal_flow.fp_width=16", "goal_flow.head_width=16"]


@pytest.fixture(autouse=True)
def _partnet(tmp_path_factory, monkeypatch):
    import taxpose_partnet

    monkeypatch.setenv("TAXPOSE_PARTNET_OBJECTS", str(tmp_path_factory.getbasetemp() / "pm-objects"))
    register(taxpose_partnet.plugin)
    yield
    unregister("partnet")


def _random_pose(rng, angle=1.5, dist=0.6):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) / np.sqrt(3) * rng.uniform(0, angle)).as_matrix()
    T[:3, 3] = rng.uniform(-dist, dist, 3)
    return T


def test_steps_stay_within_their_limits_and_end_at_the_goal():
    rng = np.random.default_rng(0)
    s = ExpertSettings(step_m=0.05, step_deg=10.0)
    for _ in range(20):
        c = rng.normal(size=3)
        A, B = _random_pose(rng), _random_pose(rng)
        for poses in (straight_line(A, B, c, s),
                      cut_into_steps(straight_line(A, B, c, ExpertSettings(step_m=0.007, step_deg=1.3)), c, s)):
            assert np.allclose(poses[0], A) and np.allclose(poses[-1], B)
            gaps = np.array([_apart(a, b, c) for a, b in zip(poses[:-1], poses[1:])])
            assert (gaps[:, 0] <= s.step_m + 1e-9).all() and (gaps[:, 1] <= s.step_deg + 1e-9).all()
            dist, turn = _apart(A, B, c)
            assert len(poses) - 1 <= np.ceil(max(dist / s.step_m, turn / s.step_deg)) + 2  # not needlessly many


def _box_cloud(lo, hi, n, rng):
    """Points on the surface of an axis-aligned box."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts = rng.uniform(lo, hi, size=(n, 3))
    axis = rng.integers(0, 3, n)
    side = rng.integers(0, 2, n)
    pts[np.arange(n), axis] = np.where(side == 1, hi[axis], lo[axis])
    return pts


def _wall_demo(rng):
    """A 10 cm cube on a floor at z = 0 that must get past a wall (x = 0.2–0.3) to its goal behind it."""
    cube = _box_cloud([0.0, -0.05, 0.0], [0.1, 0.05, 0.1], 400, rng) + [-0.05, 0, 0.02]
    floor = np.column_stack([rng.uniform(-0.6, 0.9, 600), rng.uniform(-0.6, 0.6, 600), np.zeros(600)])
    wall = _box_cloud([0.2, -0.4, 0.0], [0.3, 0.4, 0.35], 1200, rng)
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.0, 0.0]
    return Demo(cube.astype(np.float32), np.concatenate([wall, floor]).astype(np.float32), action_id="cube",
                anchor_id="wall", goal=-1, seed=7, transform=T)


def test_expert_steps_go_around_the_wall_and_reach_the_goal():
    from taxpose_cli.imitation import Expert

    rng = np.random.default_rng(1)
    demo = _wall_demo(rng)
    s = ExpertSettings(step_m=0.05, step_deg=10.0, voxel=0.02)
    steps, how = trajectory_demos(demo, s)
    assert how == "success"
    expert = Expert(demo.action_points, demo.anchor_points, s)
    T = np.eye(4)
    P = demo.action_points.astype(np.float64)
    c = P.mean(axis=0)
    for k, d in enumerate(steps):
        # each state is the start cloud moved by the steps so far, and it is collision-free
        assert np.allclose(d.action_points, P @ T[:3, :3].T + T[:3, 3], atol=1e-5), k
        assert not expert.checker.in_collision(T), f"state {k} is in the wall"
        dist, turn = _apart(np.eye(4), d.transform, T[:3, :3] @ c + T[:3, 3])
        assert dist <= s.step_m + 1e-6 and turn <= s.step_deg + 1e-6
        T = d.transform @ T
    assert np.allclose(T, demo.transform, atol=1e-6)  # the steps compose into the goal
    assert np.allclose(steps[-1].transform, np.eye(4))  # the last state: stop
    line = straight_line(np.eye(4), demo.transform, c, s)
    assert expert.checker.in_collision(line[len(line) // 2])  # the straight way is through the wall


def _turned_wall_demo(rng, deg):
    """The wall demo with its goal also turned ``deg`` about z (about the cube's centroid)."""
    demo = _wall_demo(rng)
    c = demo.action_points.astype(np.float64).mean(axis=0)
    R = Rotation.from_euler("z", deg, degrees=True).as_matrix()
    T = np.array(demo.transform, float)
    T[:3, :3], T[:3, 3] = R, T[:3, 3] + c - R @ c
    demo.transform = T
    return demo


def _path_turns(steps):
    """The steps' turns added up, and the turn of the steps composed (degrees)."""
    total, net = 0.0, np.eye(3)
    for d in steps:
        R = np.asarray(d.transform)[:3, :3]
        total += np.degrees(Rotation.from_matrix(R).magnitude())
        net = R @ net
    return total, float(np.degrees(Rotation.from_matrix(net).magnitude()))


def test_an_even_turn_spreads_the_net_turn_over_the_way_around_the_wall():
    """--turn even: the planner's way around the wall, its turn re-timed: the steps turn no more in all than
    from start to goal, every state is free, and the steps still compose into the goal."""
    from taxpose_cli.imitation import Expert

    demo = _turned_wall_demo(np.random.default_rng(1), 40.0)
    s = ExpertSettings(step_m=0.05, step_deg=10.0, voxel=0.02, turn="even")
    steps, how = trajectory_demos(demo, s)
    assert how == "success"
    total, net = _path_turns(steps)
    assert net == pytest.approx(40.0, abs=1e-3) and total == pytest.approx(40.0, abs=0.1)
    planned, _ = _path_turns(trajectory_demos(demo, ExpertSettings(step_m=0.05, step_deg=10.0, voxel=0.02))[0])
    assert planned > total + 1.0  # the planner's own path turns more than it must
    expert = Expert(demo.action_points, demo.anchor_points, s)
    T = np.eye(4)
    for k, d in enumerate(steps):
        assert not expert.checker.in_collision(T), f"state {k} is in the wall"
        T = d.transform @ T
    assert np.allclose(T, demo.transform, atol=1e-6)


def test_an_even_turn_that_would_collide_keeps_the_planned_turns():
    """A path whose turn wanders is re-timed to the straight line's turns where nothing is in the way, and kept
    as it is where a re-timed pose would collide."""
    from taxpose_cli.imitation import Expert

    demo = _turned_wall_demo(np.random.default_rng(1), 40.0)
    expert = Expert(demo.action_points, demo.anchor_points, ExpertSettings(turn="even"))
    c = expert.c
    poses = straight_line(np.eye(4), demo.transform, c, expert.s)  # turns evenly already
    wander = [T.copy() for T in poses]
    for k, T in enumerate(wander[1:-1], 1):  # the same positions, turned 15 deg further on the way
        R = Rotation.from_euler("z", 15.0, degrees=True).as_matrix() @ T[:3, :3]
        T[:3, 3] = T[:3, :3] @ c + T[:3, 3] - R @ c
        T[:3, :3] = R
    expert.checker.in_collision = lambda T: False  # (this straight line is through the wall: no wall)
    retimed = expert.even_turn(wander)
    assert len(retimed) == len(poses)  # nothing in the way: re-timed to the even turn
    for A, B in zip(retimed, poses):
        assert np.allclose(A, B, atol=1e-9)
    expert.checker.in_collision = lambda T: True  # a re-timed pose that collides: the path is kept as planned
    assert expert.even_turn(wander) is wander


def test_an_even_turn_keeps_the_planned_turns_only_where_the_re_timed_ones_collide():
    """Where only the planned rotation is free (a narrow stretch in the middle of the path), those poses keep it
    and the stretches before and after are re-timed between their planned ends: less turn in all than planned,
    every pose and re-timed step's midpoint free, the ends unchanged."""
    from taxpose_cli.imitation import Expert

    demo = _turned_wall_demo(np.random.default_rng(1), 40.0)
    expert = Expert(demo.action_points, demo.anchor_points, ExpertSettings(turn="even"))
    c = expert.c
    poses = straight_line(np.eye(4), demo.transform, c, expert.s)
    n = len(poses)
    assert n >= 9
    rng = np.random.default_rng(3)
    wander = [T.copy() for T in poses]
    for T in wander[1:-1]:  # the same positions, each turned 2-8 deg about z, either way
        R = Rotation.from_euler("z", rng.choice([-1, 1]) * rng.uniform(2.0, 8.0), degrees=True).as_matrix() @ T[:3, :3]
        T[:3, 3] = T[:3, :3] @ c + T[:3, 3] - R @ c
        T[:3, :3] = R
    centres = np.array([T[:3, :3] @ c + T[:3, 3] for T in wander])
    narrow = set(range(n // 2 - 1, n // 2 + 2))

    def in_collision(T):  # in the narrow stretch, anything but the planned rotation (within 0.5 deg) collides
        j = int(np.argmin(np.linalg.norm(centres - (T[:3, :3] @ c + T[:3, 3]), axis=1)))
        return j in narrow and _apart(T, wander[j], np.zeros(3))[1] > 0.5

    expert.checker.in_collision = in_collision
    retimed = expert.even_turn(wander)
    assert retimed is not wander and len(retimed) == n
    assert np.allclose(retimed[0], wander[0]) and np.allclose(retimed[-1], wander[-1])
    for j in narrow:
        assert np.allclose(retimed[j], wander[j], atol=1e-9)
    assert not any(in_collision(T) for T in retimed)
    for j in range(n - 1):  # the re-timed steps' midpoints (a step between two planned poses is the planned one)
        if not (j in narrow and j + 1 in narrow):
            assert not in_collision(_between(retimed[j], retimed[j + 1], c, [0.5])[0]), f"step {j}"

    def turns(path):
        return sum(_apart(A, B, c)[1] for A, B in zip(path[:-1], path[1:]))

    assert turns(retimed) < turns(wander) - 10.0
    changed = [j for j in range(1, n - 1) if not np.allclose(retimed[j], wander[j], atol=1e-6)]
    assert changed and min(changed) < min(narrow) and max(changed) > max(narrow)  # re-timed on both sides


def test_overfit_a_step_policy_and_roll_it_out_to_the_goal(tmp_path):
    """Train the E2E step network through the CLI on one straight trajectory; its rollout reaches the goal."""
    from taxpose_cli.cli import app

    rng = np.random.default_rng(2)
    cube = _box_cloud([-0.05, -0.05, -0.05], [0.05, 0.05, 0.05], 96, rng) + [0.0, 0.0, 0.3]
    anchor = _box_cloud([0.4, -0.2, 0.0], [0.6, 0.2, 0.2], 256, rng)
    T_goal = np.eye(4)
    T_goal[:3, 3] = [0.2, 0.1, 0.0]
    demo = Demo(cube.astype(np.float32), anchor.astype(np.float32), goal=-1, transform=T_goal)
    s = ExpertSettings(step_m=0.05, step_deg=10.0)
    poses = straight_line(np.eye(4), T_goal, cube.mean(axis=0), s)
    from taxpose_cli.imitation import step_demo

    states = [step_demo(demo, A, B @ np.linalg.inv(A)) for A, B in zip(poses[:-1], poses[1:])]
    states.append(step_demo(demo, poses[-1], np.eye(4)))
    write_dataset(tmp_path / "steps.h5", states, task="partnet.in", phase="train")
    write_dataset(tmp_path / "pairs.h5", [demo], task="partnet.in", phase="test", generator={"goal": "in"})
    run = CliRunner()
    sets = [x for kv in [*TINY_PN, "train.steps=500", "train.batch_size=6", "train.lr=3e-3", "train.val_every=500",
                         "train.checkpoint_every=500", "sample.num_points=96", "sample.action_points=96",
                         "sample.anchor_points=256",
                         "policy.max_steps=12"] for x in ("--set", kv)]
    r = run.invoke(app, ["train", str(tmp_path / "steps.h5"), "-o", str(tmp_path / "run"), "--method", "e2e-bc",
                         "--device", "cpu", "--precision", "fp32", *sets])
    assert r.exit_code == 0, r.output
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    fit = [x for x in lines if "fit_trans_err_m" in x][-1]
    assert fit["fit_trans_err_m"] < 0.01 and fit["fit_rot_err_deg"] < 1.0  # its steps are 4.5 cm: learned
    r = run.invoke(app, ["eval", "partnet", "-m", str(tmp_path / "run" / "model.pt"), "--data",
                         str(tmp_path / "pairs.h5"), "-o", str(tmp_path / "r.json"), "--method", "e2e-bc",
                         "--device", "cpu", "--precision", "fp32"])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["method"] == "e2e-bc" and res["pairs"] == 1
    assert res["results"][0]["trans_err_m"] < 0.03  # 22 cm travelled in ~5 steps, ending within 3 cm


def _untrained_step_policy(path, seed):
    """A tiny E2E step policy, untrained (its first step is the identity), saved as `taxpose train` would."""
    from taxpose_cli.checkpoint import save_checkpoint
    from taxpose_cli.config import Config, apply_overrides
    from taxpose_cli.model import build_network

    overrides = {"model.method": "e2e", "policy.max_steps": 5, "policy.label": "e2e-dagger",
                 "sample.num_points": 96, "sample.action_points": 96, "sample.anchor_points": 256,
                 **dict(kv.split("=") for kv in TINY_PN)}
    cfg = apply_overrides(Config(), overrides)
    torch.manual_seed(seed)
    save_checkpoint(path, {"task": "partnet.in", "goal_names": [], "config": cfg.to_dict(),
                           "model": build_network(cfg).state_dict(), "step": 0})


def test_dagger_relabels_the_states_a_policy_visits(tmp_path):
    """An untrained step policy stops at once (its first step is the identity): DAgger labels its start with
    the expert's first step, the same one `data trajectories` gives; --steps aggregates the earlier data."""
    from taxpose_cli.cli import app

    rng = np.random.default_rng(3)
    demo = _wall_demo(rng)
    write_dataset(tmp_path / "demos.h5", [demo], task="partnet.in", phase="train")
    run = CliRunner()
    r = run.invoke(app, ["data", "trajectories", str(tmp_path / "demos.h5"), "-o", str(tmp_path / "steps.h5")])
    assert r.exit_code == 0, r.output
    steps = list(Dataset(tmp_path / "steps.h5"))
    assert len(steps) >= 8 and all(d.seed == 0 for d in steps)
    _untrained_step_policy(tmp_path / "policy.pt", seed=0)
    r = run.invoke(app, ["data", "dagger", str(tmp_path / "demos.h5"), "-m", str(tmp_path / "policy.pt"),
                         "--steps", str(tmp_path / "steps.h5"), "-o", str(tmp_path / "agg.h5"), "--device", "cpu"])
    assert r.exit_code == 0, r.output
    agg = list(Dataset(tmp_path / "agg.h5"))
    assert len(agg) == len(steps) + 2  # the earlier steps, then the start and the one (identity) step's state
    for a, b in zip(agg, steps):
        assert np.array_equal(a.action_points, b.action_points) and np.array_equal(a.transform, b.transform)
    relabelled = agg[len(steps):]
    for d in relabelled:
        assert np.allclose(d.action_points, demo.action_points, atol=1e-6)  # the policy never moved it
        assert np.allclose(d.transform, steps[0].transform, atol=1e-9)  # the expert's first step from the start
    r = run.invoke(app, ["data", "dagger", str(tmp_path / "demos.h5"), "-m", str(tmp_path / "policy.pt"),
                         "-o", str(tmp_path / "agg.h5")])
    assert r.exit_code != 0 and "exists" in r.output


def test_dagger_shards_merged_in_order_are_the_unsharded_round(tmp_path):
    """`data dagger --shard I/N` rolls out a contiguous block of the starts, the first shard after the earlier
    steps: the shards merged in order are the unsharded round's aggregate, step for step."""
    from taxpose_cli.cli import app

    rng = np.random.default_rng(7)
    write_dataset(tmp_path / "demos.h5", [_wall_demo(rng) for _ in range(3)], task="partnet.in", phase="train")
    run = CliRunner()
    r = run.invoke(app, ["data", "trajectories", str(tmp_path / "demos.h5"), "-o", str(tmp_path / "steps.h5")])
    assert r.exit_code == 0, r.output
    n_steps = len(Dataset(tmp_path / "steps.h5"))
    _untrained_step_policy(tmp_path / "policy.pt", seed=1)
    args = ["data", "dagger", str(tmp_path / "demos.h5"), "-m", str(tmp_path / "policy.pt"), "--steps",
            str(tmp_path / "steps.h5"), "--device", "cpu", "-o"]
    assert run.invoke(app, [*args, str(tmp_path / "full.h5")]).exit_code == 0
    for i in range(2):
        r = run.invoke(app, [*args, str(tmp_path / f"s{i}.h5"), "--shard", f"{i}/2"])
        assert r.exit_code == 0, r.output
    s0, s1 = list(Dataset(tmp_path / "s0.h5")), list(Dataset(tmp_path / "s1.h5"))
    assert len(s0) > n_steps and {d.seed for d in s0[n_steps:]} == {0}  # the steps, then start 0's states
    assert {d.seed for d in s1} == {1, 2}  # starts [1, 3), no earlier steps
    r = run.invoke(app, ["data", "merge", str(tmp_path / "s0.h5"), str(tmp_path / "s1.h5"), "-o",
                         str(tmp_path / "merged.h5")])
    assert r.exit_code == 0, r.output
    full, merged = list(Dataset(tmp_path / "full.h5")), list(Dataset(tmp_path / "merged.h5"))
    assert len(merged) == len(full) > n_steps
    for a, b in zip(merged, full):
        assert a.seed == b.seed and np.array_equal(a.action_points, b.action_points)
        assert np.array_equal(a.transform, b.transform)
    # fewer starts than shards: shard 0's block is empty, and only it still copies the earlier steps
    assert run.invoke(app, [*args, str(tmp_path / "one.h5"), "--demos", "1"]).exit_code == 0
    for i in range(2):
        r = run.invoke(app, [*args, str(tmp_path / f"one{i}.h5"), "--demos", "1", "--shard", f"{i}/2"])
        assert r.exit_code == 0, r.output
    assert len(Dataset(tmp_path / "one0.h5")) == n_steps
    assert len(Dataset(tmp_path / "one0.h5")) + len(Dataset(tmp_path / "one1.h5")) == len(Dataset(tmp_path / "one.h5"))
    r = run.invoke(app, [*args, str(tmp_path / "bad.h5"), "--shard", "1/1"])
    assert r.exit_code != 0 and "--shard" in r.output and not (tmp_path / "bad.h5").exists()
    # a shard that does not copy the earlier steps still refuses steps of another task
    write_dataset(tmp_path / "other.h5", list(Dataset(tmp_path / "steps.h5"))[:2], task="partnet.on", phase="train")
    r = run.invoke(app, [*args[:-4], str(tmp_path / "other.h5"), "--device", "cpu", "-o", str(tmp_path / "bad.h5"),
                         "--shard", "1/2"])
    assert r.exit_code != 0 and "is of task partnet.on, not partnet.in" in r.output
    assert not (tmp_path / "bad.h5").exists()


def test_a_goal_resting_on_a_surface_is_reached_from_straight_above():
    from taxpose_cli.imitation import Expert

    rng = np.random.default_rng(4)
    demo = _wall_demo(rng)
    T = demo.transform.copy()
    T[2, 3] = -0.02 - 0.005  # the cube's bottom 5 mm into the floor: the goal is in collision as reconstructed
    demo.transform = T
    s = ExpertSettings()
    expert = Expert(demo.action_points, demo.anchor_points, s)
    assert expert.checker.in_collision(T)
    steps, how = trajectory_demos(demo, s)
    assert how == "success_lifted"
    poses = [np.eye(4)]
    for d in steps[:-1]:
        poses.append(d.transform @ poses[-1])
    assert np.allclose(poses[-1], T, atol=1e-6)  # it ends exactly at the goal
    assert not expert.checker.in_collision(poses[-2])  # the last state before it is free ...
    drop = poses[-1][:3, 3] - poses[-2][:3, 3]
    assert drop[2] < 0 and np.linalg.norm(drop[:2]) < 1e-6  # ... and straight above it


def test_a_killed_trajectories_run_resumes_to_the_same_file(tmp_path, monkeypatch):
    """Killed part-way through a demo's steps, `data trajectories` resumes: the same steps, none twice."""
    from taxpose_cli.cli import app
    from taxpose_cli.dataset import DatasetWriter

    rng = np.random.default_rng(5)
    write_dataset(tmp_path / "demos.h5", [_wall_demo(rng), _wall_demo(rng)], task="partnet.in", phase="train")
    run = CliRunner()
    args = ["data", "trajectories", str(tmp_path / "demos.h5"), "-o"]
    assert run.invoke(app, [*args, str(tmp_path / "full.h5")]).exit_code == 0
    full = list(Dataset(tmp_path / "full.h5"))
    n0 = sum(d.seed == 0 for d in full)
    assert 0 < n0 < len(full) - 3

    append = DatasetWriter.append

    def dying(self, demo):  # the run dies with 3 of demo 1's steps on disk
        if len(self) == n0 + 3:
            raise KeyboardInterrupt
        append(self, demo)

    monkeypatch.setattr(DatasetWriter, "append", dying)
    assert run.invoke(app, [*args, str(tmp_path / "out.h5")]).exit_code != 0
    assert not (tmp_path / "out.h5").exists()
    monkeypatch.setattr(DatasetWriter, "append", append)
    r = run.invoke(app, [*args, str(tmp_path / "out.h5")])
    assert r.exit_code == 0, r.output
    again = list(Dataset(tmp_path / "out.h5"))
    assert len(again) == len(full)
    for a, b in zip(again, full):
        assert np.array_equal(a.action_points, b.action_points) and np.array_equal(a.transform, b.transform)


def test_trajectories_shards_merged_in_order_are_the_unsharded_file(tmp_path):
    """`data trajectories --shard I/N` plans a contiguous block of the demos: the N shards, merged in order, hold
    the unsharded run's steps in its order, each naming its input demo."""
    from taxpose_cli.cli import app

    rng = np.random.default_rng(6)
    write_dataset(tmp_path / "demos.h5", [_wall_demo(rng) for _ in range(3)], task="partnet.in", phase="train")
    run = CliRunner()
    args = ["data", "trajectories", str(tmp_path / "demos.h5"), "-o"]
    assert run.invoke(app, [*args, str(tmp_path / "full.h5")]).exit_code == 0
    for i in range(2):
        r = run.invoke(app, [*args, str(tmp_path / f"s{i}.h5"), "--shard", f"{i}/2"])
        assert r.exit_code == 0, r.output
    assert {d.seed for d in Dataset(tmp_path / "s0.h5")} == {0}  # demos [0, 1) and [1, 3)
    assert {d.seed for d in Dataset(tmp_path / "s1.h5")} == {1, 2}
    r = run.invoke(app, ["data", "merge", str(tmp_path / "s0.h5"), str(tmp_path / "s1.h5"), "-o",
                         str(tmp_path / "merged.h5")])
    assert r.exit_code == 0, r.output
    full, merged = list(Dataset(tmp_path / "full.h5")), list(Dataset(tmp_path / "merged.h5"))
    assert len(merged) == len(full)
    for a, b in zip(merged, full):
        assert a.seed == b.seed and np.array_equal(a.action_points, b.action_points)
        assert np.array_equal(a.transform, b.transform)
    r = run.invoke(app, [*args, str(tmp_path / "bad.h5"), "--shard", "2/2"])
    assert r.exit_code != 0 and "--shard" in r.output and not (tmp_path / "bad.h5").exists()


def test_a_rollout_step_is_the_policy_on_the_moved_scene_subsampled_afresh(tmp_path):
    """A rollout draws the anchor's farthest-point subsets once and moves them with the scene's centre: each of
    its steps equals the network's step on that state's scene centred and subsampled from scratch."""
    from taxpose_cli.checkpoint import save_checkpoint
    from taxpose_cli.config import Config, apply_overrides
    from taxpose_cli.inference import Predictor
    from taxpose_cli.model import build_network

    overrides = {"model.method": "e2e", "policy.max_steps": 4, "policy.label": "e2e-bc", "sample.num_points": 64,
                 "sample.action_points": 64, "sample.anchor_points": 128, **dict(kv.split("=") for kv in TINY_PN)}
    cfg = apply_overrides(Config(), overrides)
    torch.manual_seed(0)
    net = build_network(cfg)
    with torch.no_grad():  # a policy that moves (a fresh head's last layer is zero: the identity step)
        net.head[-1].weight.normal_(0.0, 0.5)
        net.head[-1].bias.copy_(torch.tensor([0.05, -0.03, 0.02, 0.1, -0.05, 0.08, 0.0]))
    save_checkpoint(tmp_path / "policy.pt", {"task": "partnet.in", "goal_names": [], "config": cfg.to_dict(),
                                             "model": net.state_dict(), "step": 0})
    rng = np.random.default_rng(5)
    P_a = _box_cloud([-0.05, -0.05, -0.05], [0.05, 0.05, 0.05], 100, rng) + [0.0, 0.0, 0.3]  # FPS to 64
    P_b = _box_cloud([0.4, -0.2, 0.0], [0.6, 0.2, 0.2], 400, rng)  # FPS to 128
    pr = Predictor(tmp_path / "policy.pt", "cpu", "fp32", 0)
    visited = [np.eye(4)]
    pr.rollout(P_a, P_b, None, visited)
    assert len(visited) == 5  # four steps, none small enough to stop on
    for before, after in zip(visited[:-1], visited[1:]):
        X = P_a @ before[:3, :3].T + before[:3, 3]
        c = X.mean(axis=0)
        T = pr.run(pr.subsets(X - c, "action"), pr.subsets(P_b - c, "anchor"), None)  # about the scene's centre
        T[:3, 3] += c - T[:3, :3] @ c
        step = after @ np.linalg.inv(before)
        assert np.linalg.norm(step[:3, 3]) > 0.01  # it moves
        assert np.allclose(step, T, atol=1e-4)


def test_data_trajectories_turn_is_recorded_and_checked(tmp_path):
    from taxpose_cli.cli import app

    write_dataset(tmp_path / "demos.h5", [_turned_wall_demo(np.random.default_rng(1), 40.0)], task="partnet.in",
                  phase="train")
    run = CliRunner()
    args = ["data", "trajectories", str(tmp_path / "demos.h5"), "-o", str(tmp_path / "even.h5"), "--turn"]
    r = run.invoke(app, [*args, "sideways"])
    assert r.exit_code != 0 and "--turn" in r.output and not (tmp_path / "even.h5").exists()
    r = run.invoke(app, [*args, "even"])
    assert r.exit_code == 0, r.output
    assert Dataset(tmp_path / "even.h5").info.generator["turn"] == "even"
    assert _path_turns(list(Dataset(tmp_path / "even.h5")))[0] == pytest.approx(40.0, abs=0.1)
