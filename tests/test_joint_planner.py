"""Joint-space planning for the Panda (taxpose_cli.planning.joint_planner, `taxpose plan --robot panda`): every
link is checked against the anchor, the table and the other links, a carried object against the arm's own
links and base, a path around a wall keeps every link off it (checked independently by PyBullet's own collision
queries), a start a hair past a joint limit still plans, and a seed gives the same path in any process."""

from __future__ import annotations

import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from taxpose_cli.planning.joint_planner import ArmChecker, JointPlanSettings, densify, plan_carry, plan_joints
from taxpose_cli.planning.panda import REST, PandaGeometry, panda_client

WALL_SIZE, WALL_CENTRE = (0.3, 0.02, 0.6), (0.45, 0.0, 0.3)


def _down(x, y, z) -> np.ndarray:
    H = np.eye(4)
    H[:3, :3] = np.diag([1.0, -1.0, -1.0])  # the hand pointing down
    H[:3, 3] = [x, y, z]
    return H


@pytest.fixture(scope="module")
def arm():
    import trimesh

    kin = panda_client()
    geo = PandaGeometry(kin)
    wall = trimesh.creation.box(WALL_SIZE)
    wall.apply_translation(WALL_CENTRE)
    checker = ArmChecker(geo, SimpleNamespace(mesh=wall), table_z=-0.001)
    qs = {}
    for name, y in (("left", -0.25), ("right", 0.25)):
        kin.set_joints(REST)
        qs[name], err = kin.ik(_down(0.45, y, 0.3))
        assert err < 1e-3
    p = kin.p
    box = p.createCollisionShape(p.GEOM_BOX, halfExtents=[s / 2 for s in WALL_SIZE], physicsClientId=kin.cid)
    body = p.createMultiBody(0, box, basePosition=WALL_CENTRE, physicsClientId=kin.cid)
    yield SimpleNamespace(kin=kin, geo=geo, checker=checker, body=body, **qs)
    p.disconnect(kin.cid)


def _bullet_touches(arm, q) -> bool:
    """PyBullet's own answer: does any link of the Panda at q touch the wall body?"""
    arm.kin.set_joints(q, fingers=None)
    arm.kin.p.performCollisionDetection(physicsClientId=arm.kin.cid)
    return bool(arm.kin.p.getClosestPoints(arm.kin.body, arm.body, 0.0, physicsClientId=arm.kin.cid))


def test_the_straight_joint_line_hits_the_wall_and_the_checker_sees_it(arm):
    line = densify([arm.left, arm.right], 0.02)
    hits = [q for q in line if _bullet_touches(arm, q)]
    assert hits, "the scene must need a detour"
    assert all(arm.checker.in_collision(q) for q in hits)
    assert any("anchor" in c for c in arm.checker.collisions(hits[len(hits) // 2]))


def test_a_path_around_the_wall_keeps_every_link_off_it(arm):
    path = plan_joints(arm.checker, arm.left, [arm.right], JointPlanSettings(seed=0, max_checks=20_000))
    assert path.status == "success" and len(path.qs) >= 3  # not the straight line
    np.testing.assert_allclose(path.qs[0], arm.left)
    np.testing.assert_allclose(path.qs[-1], arm.right)
    dense = densify(path.qs, 0.02)
    assert all(float(np.abs(b - a).max()) <= 0.02 + 1e-9 for a, b in zip(dense[:-1], dense[1:]))
    assert not any(_bullet_touches(arm, q) for q in dense)


def test_links_below_the_table_and_folded_onto_each_other_are_collisions(arm):
    low = ArmChecker(arm.geo, None, table_z=0.35)  # the table top above the hand's goal
    assert any("table" in c for c in low.collisions(arm.right))
    assert not ArmChecker(arm.geo, None, table_z=-0.001).collisions(arm.right)
    folded = np.array([0.81, -0.84, -2.72, -3.09, 1.86, 3.48, 0.63])  # the hand turned back into the shoulder
    arm.kin.set_joints(folded, fingers=None)
    p = arm.kin.p
    real = [(a, b) for a in range(-1, 11) for b in range(a + 2, 11)
            if p.getClosestPoints(arm.kin.body, arm.kin.body, 0.0, linkIndexA=a, linkIndexB=b, physicsClientId=arm.kin.cid)]
    assert (0, 8) in real, "PyBullet agrees: the hand (8) touches link 1 (0)"
    assert "links 0-8" in low.collisions(folded)


@pytest.fixture(scope="module")
def held_cube(arm):
    """A 4 cm cube carried with the hand at the left configuration, 0.3 m behind and 0.15 m above the hand's
    end (a long object's far end), its reconstruction, and PyBullet's box of it in the arm's client."""
    from taxpose_cli.planning.collision import CollisionChecker
    from taxpose_cli.planning.meshing import reconstruct

    g = np.linspace(-0.02, 0.02, 9)
    cube = np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3)
    cube = cube[np.abs(cube).max(axis=1) > 0.019]
    far = reconstruct(cube + [2.0, 2.0, 2.0], 0.005)  # an anchor nowhere near
    offset = np.array([-0.3, 0.0, 0.15, 1.0])  # in the hand's frame
    arm.kin.set_joints(arm.left, fingers=None)
    H_held = arm.kin.hand_pose()
    centre = (H_held @ offset)[:3]
    checker = ArmChecker(arm.geo, None, None, CollisionChecker(far, reconstruct(cube + centre, 0.005), None), H_held)
    p = arm.kin.p
    box = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.02] * 3, physicsClientId=arm.kin.cid)
    body = p.createMultiBody(0, box, basePosition=[2.0, 2.0, 2.0], physicsClientId=arm.kin.cid)
    qs = {}
    for name, xyz in (("base", (0.3, 0.0, 0.25)), ("shoulder", (0.35, 0.0, 0.3))):
        arm.kin.set_joints(REST)
        qs[name], err = arm.kin.ik(_down(*xyz))
        assert err < 1e-3
    return SimpleNamespace(checker=checker, offset=offset, body=body, **qs)


def _bullet_object_touches(arm, cube, q) -> set[str]:
    """PyBullet's answer: which of the Panda's links (at q) touch the cube carried with the hand."""
    arm.kin.set_joints(q, fingers=None)
    c = (arm.kin.hand_pose() @ cube.offset)[:3]
    p = arm.kin.p
    p.resetBasePositionAndOrientation(cube.body, c.tolist(), [0, 0, 0, 1], physicsClientId=arm.kin.cid)
    p.performCollisionDetection(physicsClientId=arm.kin.cid)
    hits = {pt[3] for pt in p.getClosestPoints(arm.kin.body, cube.body, 0.0, physicsClientId=arm.kin.cid)}
    p.resetBasePositionAndOrientation(cube.body, [2.0, 2.0, 2.0], [0, 0, 0, 1], physicsClientId=arm.kin.cid)
    return {"base" if link == -1 else f"link {link}" for link in hits}


def test_a_carried_object_swung_into_the_robots_base_or_shoulder_is_a_collision(arm, held_cube):
    ch = held_cube.checker
    assert not ch.collisions(arm.left) and not _bullet_object_touches(arm, held_cube, arm.left)
    for name, expected in (("base", {"base"}), ("shoulder", {"base", "link 0"})):
        q = getattr(held_cube, name)
        assert _bullet_object_touches(arm, held_cube, q) == expected  # PyBullet agrees the scene is what we meant
        found = {c.removeprefix("object: ") for c in ch.collisions(q) if c.startswith("object: ")}
        assert expected <= found, (name, found)
        assert ch.in_collision(q)
        assert ch.without_object().in_collision(q)  # the approach's checker keeps the object off the arm too


def test_links_the_object_touches_where_it_is_held_are_left_out_of_its_checks(arm, held_cube):
    import copy

    ch = copy.copy(held_cube.checker)  # hold_at changes what it checks
    touching = ch.hold_at(held_cube.shoulder)
    assert {"base", "link 0"} <= set(touching)
    assert not [c for c in ch.collisions(held_cube.shoulder) if c.startswith("object: ")]
    assert ch.hold_at(arm.left) == []  # nothing touches at the left configuration


def test_a_start_a_hair_past_a_joint_limit_still_plans_around_the_wall(arm):
    """The simulation's joints can rest just past a URDF limit; OMPL refuses such a start, so the search
    starts on the limit and the path begins where the arm is."""
    from taxpose_cli.planning.panda import UPPER

    start = np.array(arm.left, dtype=np.float64)
    start[6] = UPPER[6] + 0.003
    assert not arm.checker.in_collision(start)
    path = plan_joints(arm.checker, start, [arm.right], JointPlanSettings(seed=0, max_checks=20_000))
    assert path.status == "success" and len(path.qs) >= 3, path.message
    np.testing.assert_array_equal(path.qs[0], start)
    np.testing.assert_allclose(path.qs[-1], arm.right)
    assert not any(_bullet_touches(arm, q) for q in densify(path.qs, 0.02))


def test_no_ik_solution_is_unreachable(arm):
    path, least = plan_carry(arm.checker, arm.left, _down(2.0, 0.0, 0.3))
    assert path.status == "unreachable" and least > 1e-3


def test_a_goal_inside_the_wall_is_goal_in_collision(arm):
    path, _ = plan_carry(arm.checker, arm.left, _down(0.45, 0.0, 0.45))
    assert path.status == "goal_in_collision"


SCRIPT = """
import json, sys, numpy as np, trimesh
from types import SimpleNamespace
from taxpose_cli.planning.joint_planner import ArmChecker, JointPlanSettings, plan_joints
from taxpose_cli.planning.panda import REST, PandaGeometry, panda_client
kin = panda_client(); geo = PandaGeometry(kin)
wall = trimesh.creation.box({size}); wall.apply_translation({centre})
qs = []
for y in (-0.25, 0.25):
    H = np.eye(4); H[:3, :3] = np.diag([1.0, -1.0, -1.0]); H[:3, 3] = [0.45, y, 0.3]
    kin.set_joints(REST); qs.append(kin.ik(H)[0])
path = plan_joints(ArmChecker(geo, SimpleNamespace(mesh=wall), -0.001), qs[0], [qs[1]], JointPlanSettings(seed=int(sys.argv[1])))
print(json.dumps([q.tolist() for q in path.qs]))
"""


def test_a_seed_gives_the_same_path_in_another_process():
    code = SCRIPT.format(size=list(WALL_SIZE), centre=list(WALL_CENTRE))
    run = lambda seed: json.loads(subprocess.run([sys.executable, "-c", code, str(seed)], capture_output=True,  # noqa: E731
                                                 text=True, check=True).stdout.splitlines()[-1])
    a, b, other = run(3), run(3), run(4)
    assert a == b  # bit for bit
    assert len(a) >= 3 and a != other


@pytest.fixture(scope="module")
def cli_files(tmp_path_factory, arm):
    """A 4 cm cube held 10 cm below the hand at the left configuration, the wall's cloud, and a goal that
    moves the cube (and the hand) to the right of the wall."""
    root = tmp_path_factory.mktemp("armplan")
    g = np.linspace(-0.02, 0.02, 9)
    cube = np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3)
    cube = cube[np.abs(cube).max(axis=1) > 0.019] + [0.45, -0.25, 0.3 - 0.14]  # the surface, below the fingers
    wx, wy, wz = (np.linspace(c - s / 2, c + s / 2, max(2, int(s / 0.005))) for s, c in zip(WALL_SIZE, WALL_CENTRE))
    wall = np.stack(np.meshgrid(wx, wy, wz), -1).reshape(-1, 3)
    np.save(root / "cube.npy", cube)
    np.save(root / "wall.npy", wall)
    T = np.eye(4)
    T[1, 3] = 0.5
    (root / "pose.json").write_text(json.dumps({"transform": T.tolist()}))
    far = np.eye(4)
    far[0, 3] = 2.0
    (root / "far.json").write_text(json.dumps({"transform": far.tolist()}))
    return root, ",".join(f"{v:.6f}" for v in arm.left)


def _plan(root, *args):
    from typer.testing import CliRunner

    from taxpose_cli.cli import app

    return CliRunner().invoke(app, ["plan", str(root / "cube.npy"), str(root / "wall.npy"), "--voxel", "0.01",
                                    "--support-z", "0.0", *map(str, args)])


def test_cli_robot_plan_writes_a_joint_trajectory_that_carries_the_object(cli_files, arm, tmp_path):
    root, start = cli_files
    out = tmp_path / "path.json"
    res = _plan(root, "--pose", root / "pose.json", "--robot", "panda", "--start-joints", start, "-o", out)
    assert res.exit_code == 0, res.output
    rec = json.loads(out.read_text())
    assert rec["status"] == "success" and rec["robot"]["name"] == "panda" and rec["robot"]["fingers"] == "ndf"
    joints = [np.array(q) for q in rec["joints"]]
    assert len(joints) == len(rec["poses"]) == len(rec["hand_poses"]) >= 3
    np.testing.assert_allclose(joints[0], arm.left, atol=1e-6)
    goal = np.array(rec["goal_transform"])
    np.testing.assert_allclose(np.array(rec["poses"][-1])[:3, 3], goal[:3, 3], atol=2e-3)  # IK within 1 mm (+ rotation)
    assert not any(_bullet_touches(arm, q) for q in densify(joints, rec["joint_step_rad"]))


def test_cli_robot_plan_outcomes_and_bad_options(cli_files, tmp_path):
    root, start = cli_files
    out = tmp_path / "far.json"
    res = _plan(root, "--pose", root / "far.json", "--robot", "panda", "--start-joints", start, "-o", out)
    assert res.exit_code == 6 and json.loads(out.read_text())["status"] == "unreachable"
    for args, option in ((("--robot", "ur5", "--start-joints", start), "--robot"),
                         (("--robot", "panda"), "--start-joints"),
                         (("--robot", "panda", "--start-joints", "0,0,0"), "--start-joints"),
                         (("--robot", "panda", "--start-joints", "0,0,0,1,0,0,0"), "--start-joints"),  # joint 4 > 0
                         (("--robot", "panda", "--start-joints", start, "--robot-base", "1,2"), "--robot-base"),
                         (("--robot", "panda", "--start-joints", start, "--fingers", "robotiq"), "--fingers"),
                         (("--fingers", "franka"), "--fingers"),
                         (("--start-joints", start), "--start-joints")):
        res = _plan(root, "--pose", root / "pose.json", *args, "-o", tmp_path / "bad.json")
        assert res.exit_code == 2 and option in res.output, (args, res.output)
        assert not (tmp_path / "bad.json").exists()
