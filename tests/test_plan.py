"""Tests of the motion planning (`taxpose plan`): meshing, collision checks, OMPL paths, the CLI.

Scene (metres, z up, table at z = 0): a wall (8 cm thick, 40 cm wide, 25 cm tall) at x = 0 and
a 5 cm cube at x = -0.2; its goal is x = +0.2, so the straight line runs through the wall.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import typer
from scipy.spatial.transform import Rotation, Slerp
from typer.core import TyperGroup
from typer.testing import CliRunner

from taxpose_cli.commands.plan import load_pose, plan
from taxpose_cli.errors import TaxposeError
from taxpose_cli.planning.collision import CollisionChecker, table_height
from taxpose_cli.planning.meshing import reconstruct
from taxpose_cli.planning.planner import EXIT_CODES, PlanSettings, plan_path

VOXEL = 0.005
WALL = np.array([0.08, 0.40, 0.25])  # size; centred at (0, 0, 0.125)
WALL_C = np.array([0.0, 0.0, 0.125])
CUBE = np.array([0.05, 0.05, 0.05])  # size; centred at (-0.2, 0, 0.025)
CUBE_C = np.array([-0.2, 0.0, 0.025])


def box_points(n: int, size, centre, rng) -> np.ndarray:
    """n points (n, 3) on a box surface, faces sampled by area."""
    size = np.asarray(size, dtype=np.float64)
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    face = rng.choice(3, n, p=areas / areas.sum())
    p = rng.uniform(-0.5, 0.5, (n, 3))
    p[np.arange(n), face] = rng.choice([-0.5, 0.5], n)
    return p * size + centre


def translation(x, y=0.0, z=0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    wall, cube = box_points(8000, WALL, WALL_C, rng), box_points(2000, CUBE, CUBE_C, rng)
    rec_wall, rec_cube = reconstruct(wall, VOXEL), reconstruct(cube, VOXEL)
    table_z = table_height([cube, wall], [rec_cube, rec_wall])
    return dict(wall=wall, cube=cube, rec_wall=rec_wall, rec_cube=rec_cube, table_z=table_z)


def checker(scene) -> CollisionChecker:
    return CollisionChecker(scene["rec_wall"], scene["rec_cube"], scene["table_z"])


# ----------------------------------------------------------------------------- meshing


def test_sphere_mesh_is_watertight_with_the_sphere_volume():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(5000, 3))
    pts = 0.1 * v / np.linalg.norm(v, axis=1, keepdims=True)
    mesh = reconstruct(pts, 0.005).mesh
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * 0.1**3, rel=0.10)


def test_partial_and_thin_clouds_give_closed_slabs():
    rng = np.random.default_rng(2)
    v = rng.normal(size=(3000, 3))
    hemi = 0.1 * v / np.linalg.norm(v, axis=1, keepdims=True)
    hemi = hemi[hemi[:, 2] > 0]  # one view of a ball: not closed
    plate = np.c_[rng.uniform(-0.1, 0.1, (2000, 2)), np.zeros(2000)]
    for pts in (hemi, plate):
        rec = reconstruct(pts, 0.01)
        assert rec.mesh.is_watertight and rec.mesh.volume > 0
        assert rec.mesh.bounds[1, 2] - rec.mesh.bounds[0, 2] < 0.15  # a shell, not a filled ball


def test_box_reconstruction_and_signed_distance(scene):
    mesh = scene["rec_wall"].mesh
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(np.prod(WALL), rel=0.1)
    sd = scene["rec_wall"].signed_distance(np.array([WALL_C, WALL_C + [0.2, 0, 0]]))
    assert sd[0] < -0.03 and sd[1] > 0.1


# ----------------------------------------------------------------------------- collision


def test_collision_checks_and_counts(scene):
    ch = checker(scene)
    assert not ch.in_collision(np.eye(4))  # resting on the table is not a collision
    assert ch.in_collision(translation(0.2))  # through the wall
    assert ch.in_collision(translation(0.2, 0, 0.1))  # wholly inside the wall: containment
    assert ch.in_collision(translation(0.0, 0, -0.02))  # into the table
    assert not ch.in_collision(translation(0.4))
    assert ch.checks == 5
    assert ch.penetration_depth(translation(0.2, 0, 0.1)) > 0.01
    assert ch.penetration_depth(translation(0.4)) == 0.0


# ----------------------------------------------------------------------------- planner


def _inside(points: np.ndarray, size, centre, tol: float) -> np.ndarray:
    """Which points (N, 3) lie inside the axis-aligned box shrunk by tol on every side."""
    return (np.abs(points - centre) < np.asarray(size) / 2 - tol).all(axis=1)


def _refine(poses: list[np.ndarray], centre: np.ndarray, sub: int = 4) -> list[np.ndarray]:
    """Poses re-interpolated ``sub`` times finer (centroid linear, rotation slerp), independently."""
    out = [poses[0]]
    for A, B in zip(poses[:-1], poses[1:]):
        slerp = Slerp([0, 1], Rotation.from_matrix(np.stack([A[:3, :3], B[:3, :3]])))
        ca, cb = A[:3, :3] @ centre + A[:3, 3], B[:3, :3] @ centre + B[:3, 3]
        for f in np.arange(1, sub + 1) / sub:
            R = slerp([f]).as_matrix()[0]
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, ca + f * (cb - ca) - R @ centre
            out.append(T)
    return out


def test_path_around_the_wall_never_intersects_it(scene):
    goal = translation(0.4)
    result = plan_path(checker(scene), scene["cube"], scene["wall"], goal, PlanSettings(seed=0))
    assert result.status == "success" and result.exit_code == 0
    poses = result.poses
    assert np.array_equal(poses[0], np.eye(4)) and np.array_equal(poses[-1], goal)
    centre = scene["cube"].mean(axis=0)
    for A, B in zip(poses[:-1], poses[1:]):  # the promised interpolation bounds
        step = np.linalg.norm((B[:3, :3] @ centre + B[:3, 3]) - (A[:3, :3] @ centre + A[:3, 3]))
        turn = np.degrees(np.arccos(np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2, -1, 1)))
        assert step <= 0.01 + 1e-9 and turn <= 5.0 + 1e-6
    # independent check on the true boxes (shrunk by a voxel, the meshes' accuracy)
    rng = np.random.default_rng(5)
    cube_s, wall_s = box_points(4000, CUBE, CUBE_C, rng), box_points(12000, WALL, WALL_C, rng)
    assert _inside(box_points(4000, CUBE, CUBE_C + [0.2, 0, 0], rng), WALL, WALL_C, VOXEL).any()  # the line is blocked
    for T in _refine(poses, centre):
        moved = cube_s @ T[:3, :3].T + T[:3, 3]
        assert not _inside(moved, WALL, WALL_C, VOXEL).any()
        back = (wall_s - T[:3, 3]) @ T[:3, :3]  # the wall in the cube's observed frame
        assert not _inside(back, CUBE, CUBE_C, VOXEL).any()
        assert moved[:, 2].min() > -VOXEL  # and never through the table
    assert result.path_length > 0.4


def test_same_seed_same_path_bit_for_bit(scene):
    goal = translation(0.4)
    runs = [plan_path(checker(scene), scene["cube"], scene["wall"], goal, PlanSettings(seed=s)) for s in (3, 3, 4)]
    a, b, c = (np.stack(r.poses) for r in runs)
    assert a.shape == b.shape and np.array_equal(a, b) and runs[0].checks == runs[1].checks
    assert a.shape != c.shape or not np.array_equal(a, c)


def test_goal_inside_the_wall_is_goal_in_collision(scene):
    result = plan_path(checker(scene), scene["cube"], scene["wall"], translation(0.2, 0, 0.1))
    assert result.status == "goal_in_collision" and result.exit_code == EXIT_CODES["goal_in_collision"] == 3
    assert result.penetration_depth > 0 and result.poses == []


def test_start_in_collision(scene):
    rng = np.random.default_rng(3)
    cube = box_points(2000, CUBE, [0.0, 0.0, 0.1], rng)  # observed inside the wall
    ch = CollisionChecker(scene["rec_wall"], reconstruct(cube, VOXEL), scene["table_z"])
    result = plan_path(ch, cube, scene["wall"], translation(-0.2, 0, -0.075))
    assert result.status == "start_in_collision" and result.exit_code == 4
    assert result.penetration_depth > 0


def test_tiny_budget_gives_no_path(scene):
    result = plan_path(checker(scene), scene["cube"], scene["wall"], translation(0.4), PlanSettings(max_checks=5))
    assert result.status == "no_path" and result.exit_code == 5 and result.poses == []
    assert result.search_checks < 50


def test_other_planner_and_unknown_planner(scene):
    result = plan_path(checker(scene), scene["cube"], scene["wall"], translation(0.4), PlanSettings(planner="rrt"))
    assert result.status == "success" and result.planner == "RRT"
    with pytest.raises(TaxposeError, match="--planner"):
        plan_path(checker(scene), scene["cube"], scene["wall"], translation(0.4), PlanSettings(planner="Nope"))


# ----------------------------------------------------------------------------- CLI


class _Group(TyperGroup):
    """As the main app's group: a TaxposeError becomes one line and its exit code."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except TaxposeError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(err.exit_code) from None


app = typer.Typer(cls=_Group)
app.command("plan")(plan)


@app.command("other")
def _other():  # a second command keeps Typer in subcommand mode
    pass


runner = CliRunner()


@pytest.fixture(scope="module")
def files(tmp_path_factory, scene):
    root = tmp_path_factory.mktemp("plan")
    np.save(root / "cube.npy", scene["cube"])
    np.save(root / "wall.npy", scene["wall"])
    for name, T in (("pose.json", translation(0.4)), ("inside.json", translation(0.2, 0, 0.1))):
        (root / name).write_text(json.dumps({"transform": T.tolist()}))
    return root


def invoke(files, *args):
    return runner.invoke(app, ["plan", str(files / "cube.npy"), str(files / "wall.npy"), "--voxel", "0.01",
                               *[str(a) for a in args]])


def test_cli_writes_the_path_and_the_render(files):
    out = files / "path.json"
    result = invoke(files, "--pose", files / "pose.json", "-o", out, "--render", files / "path.png", "--seed", 2)
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert data["status"] == "success" and data["planner"] == "RRTConnect" and data["seed"] == 2
    assert data["checks"] > 0 and data["path_length"] > 0.4 and data["num_poses"] == len(data["poses"])
    assert np.allclose(data["poses"][0], np.eye(4)) and np.allclose(data["poses"][-1], translation(0.4))
    assert (files / "path.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stdout = invoke(files, "--pose", files / "pose.json", "-o", "-", "--seed", 2)
    assert stdout.exit_code == 0 and json.loads(stdout.stdout)["poses"] == data["poses"]


@pytest.mark.parametrize("pose, args, status", [("inside.json", [], "goal_in_collision"),
                                                 ("pose.json", ["--max-checks", "5"], "no_path")])
def test_cli_outcomes_write_path_json_and_exit_with_their_code(files, pose, args, status):
    out = files / f"{status}.json"
    result = invoke(files, "--pose", files / pose, "-o", out, *args)
    assert result.exit_code == EXIT_CODES[status], result.output
    assert isinstance(result.exception, SystemExit) and status in result.output
    data = json.loads(out.read_text())
    assert data["status"] == status and data["poses"] == []
    if status == "goal_in_collision":
        assert data["penetration_depth"] > 0


@pytest.mark.parametrize("text, problem", [
    ("{not json", "not valid JSON"),
    ('{"rotation": []}', "no 'transform'"),
    ('{"transform": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}', "shape"),
    ('{"transform": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}', "not a rigid"),
    ('{"transform": [["a", 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}', "not a 4x4"),
    (None, "no such file"),
])
def test_cli_bad_pose_json_exits_2_naming_the_file(files, text, problem):
    bad = files / "bad_pose.json"
    bad.unlink(missing_ok=True)
    if text is not None:
        bad.write_text(text)
    result = invoke(files, "--pose", bad, "-o", files / "never.json")
    assert result.exit_code == 2, result.output
    assert str(bad) in result.output and problem in result.output
    assert "Traceback" not in result.output and not (files / "never.json").exists()


def test_cli_bad_options_exit_2(files):
    assert "--pose" in invoke(files, "-o", files / "never.json").output  # neither --pose nor --model
    result = invoke(files, "--pose", files / "pose.json", "--planner", "Nope")
    assert result.exit_code == 2 and "--planner" in result.output and "RRTConnect" in result.output
    assert invoke(files, "--pose", files / "pose.json", "--voxel", "-1").exit_code == 2


def test_load_pose_reorthonormalises(tmp_path):
    R = Rotation.from_euler("z", 30, degrees=True).as_matrix().astype(np.float32).astype(np.float64)
    T = np.eye(4)
    T[:3, :3] = R
    (tmp_path / "p.json").write_text(json.dumps({"transform": T.tolist()}))
    out = load_pose(tmp_path / "p.json")
    assert np.allclose(out[:3, :3].T @ out[:3, :3], np.eye(3), atol=1e-12)
