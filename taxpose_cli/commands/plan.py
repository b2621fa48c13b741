"""`taxpose plan`: a collision-free path of the action object to its predicted goal pose, as path.json.

Frames: all clouds and poses are in the frame of the input files (metres). Each pose is a 4×4
transform of the action cloud as observed (``p' = R p + t`` on column vectors, ``P @ R.T + t``
on row arrays); the first pose is the identity and the last the goal (pose.json's
``transform``, or the model's prediction with ``--model``).

Outcomes: 0 success; 3 goal_in_collision; 4 start_in_collision; 5 no_path (path.json is
written in every outcome, with its status); 2 bad input (TaxposeError, nothing written).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Optional

import typer

from taxpose_cli.options import Device, Precision, device_option, precision_option

CONVENTION = ("each pose maps the action cloud's points, as observed, in the frame of the input files, to "
              "their place along the path in the same frame: p' = R p + t for column vectors (for a row "
              "array P: P @ R.T + t). 4x4 homogeneous, nested lists, row-major; poses[0] is the identity "
              "and poses[-1] the goal; consecutive poses differ by at most step_m of centroid travel and "
              "step_deg of rotation, and every pose was collision-checked.")
RIGID_ATOL = 1e-3  # float32 predictions are orthonormal to ~1e-6


def plan(
    action: Path = typer.Argument(..., help="Action cloud (.ply .pcd .xyz .npy .npz), at its observed pose."),
    anchor: Path = typer.Argument(..., help="Anchor cloud (.ply .pcd .xyz .npy .npz)."),
    pose: Optional[Path] = typer.Option(None, "--pose", "-p", help="pose.json of `taxpose predict`: the goal."),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="Predict the goal with this checkpoint instead."),
    goal: Optional[str] = typer.Option(None, "--goal", help="Goal name or index (goal-conditioned models)."),
    out: str = typer.Option("-", "--out", "-o", help="path.json path, or - for stdout."),
    planner: str = typer.Option("RRTConnect", "--planner", help="OMPL geometric planner (RRTConnect, RRT, RRTstar, PRM, KPIECE1, BITstar, ...)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the planner and of the path shortcutting."),
    max_checks: int = typer.Option(50_000, "--max-checks", help="Collision checks the search may spend."),
    voxel: float = typer.Option(0.005, "--voxel", help="Voxel size (m) of the meshes built from the clouds."),
    support_z: Optional[float] = typer.Option(None, "--support-z", help="Height of the table plane (default: lowest z of both clouds)."),
    no_support: bool = typer.Option(False, "--no-support", help="No table plane."),
    render: Optional[Path] = typer.Option(None, "--render", help="PNG: anchor red, start blue, goal green, path grey."),
    device: Device = device_option("With --model or --task: where the model runs (auto: cuda if available)."),
    precision: Precision = precision_option("With --model or --task: auto (bf16 where fast), fp32 or bf16."),
    task: Optional[str] = typer.Option(None, "--task", help="With --model, refuse a model trained for another task; "
                                       "without --pose or --model, predict with the task's shipped model."),
    robot: Optional[str] = typer.Option(None, "--robot", help="Plan the arm that holds ACTION in its joint space: "
                                        "panda (pybullet_data's Franka Panda), every link collision-checked."),
    robot_base: str = typer.Option("0,0,0", "--robot-base", help="With --robot: X,Y,Z[,YAW_DEG] of the robot's base "
                                   "in the clouds' frame (z up)."),
    start_joints: Optional[str] = typer.Option(None, "--start-joints", help="With --robot: the 7 joint angles "
                                               "(rad, comma-separated) at which the hand holds ACTION as observed."),
    joint_step: float = typer.Option(0.02, "--joint-step", help="With --robot: the most any joint moves (rad) "
                                     "between checked configurations."),
    fingers: str = typer.Option("ndf", "--fingers", help="With --robot panda: the fingers' collision model, ndf "
                                "(pybullet_data's finger.obj) or franka (franka_description's boxes, flat tips)."),
):
    """Plan a collision-free SE(3) path that moves ACTION from where it is to its goal relative to ANCHOR.

    With --robot panda the hand holds ACTION rigidly at --start-joints, and the plan is the arm's: a joint
    path (OMPL in the 7-D joint space) whose every configuration, and every one between them at
    --joint-step, keeps every link off the anchor's mesh and the table, the hand off the shoulder, and the held
    object off the anchor and the table. Exit 6: no IK solution puts the hand at the goal.

    Examples:
      taxpose plan mug.ply rack.ply --pose pose.json -o path.json
      taxpose plan mug.ply rack.ply -m runs/mug_place/model.pt -o - --render path.png
      taxpose plan mug.ply rack.ply --pose pose.json --robot panda --robot-base 0,0,1 \\
          --start-joints 0,-0.3,0,-2.2,0,2.0,0.785 -o path.json
    """
    import numpy as np

    from taxpose_cli.cloud_io import read_cloud
    from taxpose_cli.errors import TaxposeError

    if pose is None and model is None and task is not None:
        from taxpose_cli.checkpoint import shipped_model

        model = shipped_model(task)
    if (pose is None) == (model is None):
        raise TaxposeError(None, "give the goal as either --pose pose.json, --model CKPT or --task T (its shipped model)")
    for name, value, ok in (("--voxel", voxel, math.isfinite(voxel) and voxel > 0),
                            ("--max-checks", max_checks, max_checks >= 1),
                            ("--seed", seed, 0 <= seed < 2**32 - 1),
                            ("--support-z", support_z, support_z is None or math.isfinite(support_z))):
        if not ok:
            raise TaxposeError(name, f"invalid value {value!r}")
    arm = parse_robot(robot, robot_base, start_joints, joint_step, fingers) if robot is not None else None
    if robot is None and start_joints is not None:
        raise TaxposeError("--start-joints", "needs --robot")
    if robot is None and fingers != "ndf":
        raise TaxposeError("--fingers", "needs --robot")
    pts_a, pts_b = read_cloud(action), read_cloud(anchor)
    if pose is not None:
        T_goal, source = load_pose(pose), {"pose": str(pose)}
    else:
        from taxpose_cli.inference import Predictor

        predictor = Predictor(model, device.value, precision.value, seed, task)
        T_goal = _orthonormal(np.asarray(predictor.single(action, anchor, goal, None, None)["transform"], dtype=np.float64))
        source = {"model": predictor.model_info, "device": str(predictor.device), "precision": predictor.precision}
    if arm is not None:
        record, result = run_arm_plan(pts_a, pts_b, T_goal, arm, planner=planner, seed=seed, max_checks=max_checks,
                                      voxel=voxel, support_z=support_z, support=not no_support)
    else:
        record, result, _ = run_plan(pts_a, pts_b, T_goal, planner=planner, seed=seed, max_checks=max_checks,
                                     voxel=voxel, support_z=support_z, support=not no_support)
    record["inputs"] = {"action": str(action), "anchor": str(anchor), "action_points": len(pts_a),
                        "anchor_points": len(pts_b), **source}
    write_json(out, record)
    if render is not None:
        render_path(render, pts_b, pts_a, T_goal, [np.asarray(T) for T in record["poses"]], title=f"{action.name} → {anchor.name}: {result.status}")
    where = "" if out == "-" else f" ({out} written)"
    typer.echo(f"plan: {result.status}: {result.message}{where}", err=True)
    if record["exit_code"]:
        raise typer.Exit(record["exit_code"])


ROBOTS = ("panda",)
ARM_CONVENTION = ("each pose maps the action cloud's points, as observed, in the frame of the input files, to "
                  "their place at a waypoint in the same frame (p' = R p + t; 4x4, row-major; poses[0] the "
                  "identity, poses[-1] the goal reached by the hand, within IK's 1 mm); joints: the arm's waypoints (7 joint angles, rad, pybullet_data's franka_panda/panda.urdf "
                  "joint order), each segment between them straight in joint space and collision-checked every "
                  "joint_step_rad; hand_poses: the panda_hand link's 4x4 pose at each waypoint.")


def parse_robot(robot: str, base: str, start: Optional[str], step: float, fingers: str = "ndf") -> dict:
    """The --robot options as {name, base (4, 4), start (7,), step, fingers}; TaxposeError naming the option."""
    import numpy as np

    from taxpose_cli.errors import TaxposeError
    from taxpose_cli.planning.panda import FINGER_MODELS, LOWER, UPPER

    if robot not in ROBOTS:
        raise TaxposeError("--robot", f"unknown robot {robot!r}; available: {', '.join(ROBOTS)}")

    def numbers(option: str, text: str, counts: tuple[int, ...]) -> list[float]:
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            values = []
        if len(values) not in counts or not all(math.isfinite(v) for v in values):
            raise TaxposeError(option, f"expected {' or '.join(map(str, counts))} comma-separated numbers, got {text!r}")
        return values

    b = numbers("--robot-base", base, (3, 4))
    T = np.eye(4)
    yaw = math.radians(b[3]) if len(b) == 4 else 0.0
    T[:3, :3] = [[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = b[:3]
    if start is None:
        raise TaxposeError("--start-joints", "--robot needs the arm's joints at which the hand holds the action")
    q = np.array(numbers("--start-joints", start, (7,)))
    outside = [i + 1 for i in range(7) if not LOWER[i] - 1e-6 <= q[i] <= UPPER[i] + 1e-6]
    if outside:
        raise TaxposeError("--start-joints", f"joint(s) {outside} outside the Panda's limits")
    if not (math.isfinite(step) and 0 < step <= 0.5):
        raise TaxposeError("--joint-step", f"expected 0 < step <= 0.5 rad, got {step!r}")
    if fingers not in FINGER_MODELS:
        raise TaxposeError("--fingers", f"unknown finger model {fingers!r}; available: {', '.join(FINGER_MODELS)}")
    return {"name": robot, "base": T, "start": q, "step": step, "fingers": fingers}


def run_arm_plan(pts_a, pts_b, T_goal, arm: dict, *, planner: str = "RRTConnect", seed: int = 0,
                 max_checks: int = 50_000, voxel: float = 0.005, support_z: float | None = None,
                 support: bool = True, simplify_checks: int = 2_000):
    """The arm's plan (``--robot``): the meshes and table of :func:`run_plan`, the robot at ``arm["base"]``
    holding the action at ``arm["start"]``, its hand's goal the start hand moved by ``T_goal``:
    (path.json record, JointPath)."""
    import numpy as np

    from taxpose_cli import __version__
    from taxpose_cli.planning.collision import CollisionChecker
    from taxpose_cli.planning.joint_planner import ARM_EXIT_CODES, ArmChecker, JointPlanSettings, plan_carry
    from taxpose_cli.planning.panda import PandaGeometry, panda_client
    from taxpose_cli.planning.planner import resolve_planner

    planner = resolve_planner(planner)[0]
    from taxpose_cli.planning.collision import scene_meshes

    rec_a, rec_b, table_z, support_z = scene_meshes(pts_a, pts_b, voxel, support_z, support)
    kin = panda_client(arm["base"], arm.get("fingers", "ndf"))
    try:
        geo = PandaGeometry(kin)
        kin.set_joints(arm["start"], fingers=None)
        H_start = kin.hand_pose()
        held = CollisionChecker(rec_b, rec_a, table_z)
        checker = ArmChecker(geo, rec_b, table_z, held, H_start)
        grazed = checker.hold_at(arm["start"])  # what the held action already touches is not checked
        settings = JointPlanSettings(planner, seed, max_checks, simplify_checks, arm["step"])
        H_goal = np.asarray(T_goal) @ H_start
        path, least = plan_carry(checker, arm["start"], H_goal, settings)
        hands = []
        for q in path.qs:
            kin.set_joints(q, fingers=None)
            hands.append(kin.hand_pose())
    finally:
        kin.p.disconnect(kin.cid)
    poses = [H @ np.linalg.inv(H_start) for H in hands]
    if poses:
        poses[0] = np.eye(4)
    record = {
        "status": path.status, "exit_code": ARM_EXIT_CODES[path.status], "message": path.message,
        "planner": planner, "seed": seed, "checks": path.checks, "search_checks": path.search_checks,
        "max_checks": max_checks, "simplify_checks": simplify_checks,
        "robot": {"name": arm["name"], "urdf": "pybullet_data/franka_panda/panda.urdf",
                  "fingers": kin.fingers,
                  "base": arm["base"].tolist(), "start_joints": arm["start"].tolist(),
                  "goal_hand_pose": H_goal.tolist(), "least_ik_error": least,
                  "checked_links": list(geo.links), "self_collision_pairs": len(checker.self_pairs),
                  "action_unchecked_links": grazed},
        "joint_step_rad": arm["step"], "joint_travel_rad": path.joint_travel, "num_waypoints": len(path.qs),
        "joints": [np.asarray(q).tolist() for q in path.qs], "hand_poses": [H.tolist() for H in hands],
        "poses": [T.tolist() for T in poses], "goal_transform": np.asarray(T_goal).tolist(),
        "convention": ARM_CONVENTION,
        "settings": {"voxel": voxel, "support_z": support_z if support else None, "table_z": table_z,
                     "action_mesh_faces": len(rec_a.mesh.faces), "anchor_mesh_faces": len(rec_b.mesh.faces)},
        "taxpose_version": __version__,
    }
    return record, path


def load_pose(path: Path):
    """The 4×4 rigid ``transform`` of a pose.json (rotation re-orthonormalised); TaxposeError otherwise."""
    import numpy as np

    from taxpose_cli.errors import TaxposeError

    path = Path(path)
    if not path.exists():
        raise TaxposeError(path, "no such file")
    if path.is_dir():
        raise TaxposeError(path, "is a directory, not a pose.json")
    try:
        data = json.loads(path.read_text())
    except UnicodeDecodeError:
        raise TaxposeError(path, "not a JSON file (not UTF-8 text)") from None
    except json.JSONDecodeError as err:
        raise TaxposeError(path, f"not valid JSON ({err.msg} at line {err.lineno})") from None
    except OSError as err:
        raise TaxposeError(path, f"cannot read: {err.strerror or err}") from None
    if not isinstance(data, dict) or "transform" not in data:
        hint = " (a batch file of `predict --pairs`: give one pair's pose.json)" if isinstance(data, dict) and "results" in data else ""
        raise TaxposeError(path, f"no 'transform' key: expected the pose.json of `taxpose predict`{hint}")
    try:
        T = np.asarray(data["transform"], dtype=np.float64)
    except (TypeError, ValueError):
        raise TaxposeError(path, "'transform' is not a 4x4 array of numbers") from None
    if T.shape != (4, 4):
        raise TaxposeError(path, f"'transform' has shape {T.shape}, expected (4, 4)")
    if not np.isfinite(T).all():
        raise TaxposeError(path, "'transform' contains NaN or infinite values")
    R = T[:3, :3]
    if (not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9) or not np.allclose(R.T @ R, np.eye(3), atol=RIGID_ATOL)
            or np.linalg.det(R) <= 0):
        raise TaxposeError(path, "'transform' is not a rigid transform (needs an orthonormal rotation with "
                                 "determinant +1 and a last row of 0 0 0 1)")
    return _orthonormal(T)


def _orthonormal(T):
    """T (4, 4) with its rotation replaced by the nearest rotation matrix (float32 predictions)."""
    import numpy as np

    U, _, Vt = np.linalg.svd(T[:3, :3])
    T = np.array(T, dtype=np.float64)
    T[:3, :3] = U @ Vt
    return T


def run_plan(pts_a, pts_b, T_goal, *, planner: str = "RRTConnect", seed: int = 0, max_checks: int = 50_000,
             voxel: float = 0.005, support_z: float | None = None, support: bool = True, simplify_checks: int = 2_000):
    """Mesh, check and plan: (path.json record, PlanResult, (checker, reconstructions)).

    The table plane sits at ``support_z`` (default: the lowest point of both clouds), lowered by
    how far the reconstructed meshes reach below their clouds (:func:`table_height`).
    """
    import importlib

    import numpy as np

    from taxpose_cli import __version__
    from taxpose_cli.errors import TaxposeError

    for module, package in (("ompl", "ompl"), ("fcl", "python-fcl"), ("skimage", "scikit-image"), ("trimesh", "trimesh")):
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise TaxposeError(None, f"`taxpose plan` needs {package} ({err}): pip install {package}") from None
    from taxpose_cli.planning.collision import CollisionChecker
    from taxpose_cli.planning.planner import PlanSettings, plan_path, resolve_planner

    planner = resolve_planner(planner)[0]  # an unknown name fails before the meshing
    settings = PlanSettings(planner=planner, seed=seed, max_checks=max_checks, simplify_checks=simplify_checks)
    from taxpose_cli.planning.collision import scene_meshes

    rec_a, rec_b, table_z, support_z = scene_meshes(pts_a, pts_b, voxel, support_z, support)
    checker = CollisionChecker(rec_b, rec_a, table_z)
    result = plan_path(checker, pts_a, pts_b, T_goal, settings)
    record = {
        "status": result.status, "exit_code": result.exit_code, "message": result.message,
        "planner": result.planner, "seed": result.seed, "checks": result.checks,
        "search_checks": result.search_checks, "max_checks": max_checks, "simplify_checks": simplify_checks,
        "path_length": result.path_length, "rotation_deg": result.rotation_deg,
        "penetration_depth": result.penetration_depth, "num_poses": len(result.poses),
        "poses": [T.tolist() for T in result.poses], "goal_transform": np.asarray(T_goal).tolist(),
        "convention": CONVENTION,
        "settings": {"voxel": voxel, "support_z": support_z if support else None, "table_z": table_z,
                     "step_m": settings.step_m, "step_deg": settings.step_deg,
                     "centroid_bounds": {"low": result.bounds[0], "high": result.bounds[1]},
                     "action_mesh_faces": len(rec_a.mesh.faces), "anchor_mesh_faces": len(rec_b.mesh.faces)},
        "taxpose_version": __version__,
    }
    return record, result, (checker, rec_a, rec_b)


def write_json(out: str, record: dict) -> None:
    """Write ``record`` as JSON to the file ``out`` atomically, or to stdout for ``-``."""
    from taxpose_cli.errors import TaxposeError, atomic_write

    text = json.dumps(record, indent=1) + "\n"
    if out == "-":
        typer.echo(text, nl=False)
        return
    if os.path.isdir(out):
        raise TaxposeError(out, "is a directory")
    try:
        with atomic_write(out) as tmp:
            tmp.write_text(text)
    except OSError as err:
        raise TaxposeError(out, f"cannot write: {err.strerror or err}") from None


def render_path(path: Path, anchor, action, T_goal, poses: list, *, title: str | None = None, between: int = 4) -> None:
    """Two-view PNG: anchor red, action at start blue, at goal green, ``between`` poses grey, and
    the centroid's track; with no path (a failed plan), start and goal only."""
    import numpy as np

    from taxpose_cli.geometry import apply_transform
    from taxpose_cli.render import COLORS, finish_figure, subsample, views_figure

    act = subsample(np.asarray(action, dtype=np.float64), 1024)  # (<=1024, 3)
    move = lambda T: apply_transform(np.asarray(T), act)  # noqa: E731
    layers = [(subsample(np.asarray(anchor, dtype=np.float64)), "anchor", dict(s=4, color=COLORS["anchor"]))]
    picks = np.linspace(0, len(poses) - 1, between + 2).round().astype(int)[1:-1] if len(poses) > 2 else []
    for n, k in enumerate(dict.fromkeys(int(i) for i in picks)):
        layers.append((move(poses[k]), "action (along the path)" if n == 0 else None,
                       dict(s=2, color=COLORS["gt"], alpha=0.5)))
    layers += [(act, "action (start)", dict(s=4, color=COLORS["start"])),
               (move(T_goal), "action (goal)", dict(s=4, color=COLORS["pred"]))]
    track = np.array([move(T).mean(axis=0) for T in poses]) if poses else None  # (P, 3)
    fig = views_figure(layers, track)
    finish_figure(fig, path, title)
