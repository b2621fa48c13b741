"""A diagnostic, not a benchmark: the executed place of chosen mug upright trials (the recorded predictions, the
pipeline of results/executed/ndf_mug_upright_turns.json, one process; --results another file's) with one change
to the carry's physics or settings, to see what the fingers' slip depends on. Per trial it prints how deep the rim
sits between the pads, what a still hold does, the executed outcome with its slip (object against hand at the end,
m + 0.1 rad), and where the slip went: the object's turn in the hand over the carry (degrees, about which axis of
the hand frame: y is the closing axis, z the approach) and how far the point between the pads moved on the object
(mm).

    python scripts/slip_probe.py 0 8 12                               # as recorded
    python scripts/slip_probe.py --set '{"object": {"mass": 0.3}}' 0 8   # results/executed/slip_diagnosis.txt, 5
    python scripts/slip_probe.py --set '{"fingers": {"frictionAnchor": 0}}' 0 8
    python scripts/slip_probe.py --set '{"engine": {"frictionERP": 0.8}}' 0 8
    python scripts/slip_probe.py --execute '{"joint_speed": 0.15}' 0 8
    python scripts/slip_probe.py --still 2000 --still-only 80          # hold still, no carry
    python scripts/slip_probe.py --deeper 0.008 12                     # grasp 8 mm deeper along the approach
    python scripts/slip_probe.py --fingers franka 29 33                # franka_description's finger model

``--set`` takes {"object": changeDynamics of the mug, "fingers": changeDynamics of both fingers, "engine":
setPhysicsEngineParameter}, applied after the grasp, for the carry only; an "engine" change may outlive the
trial (resetSimulation keeps numSubSteps, though it resets numSolverIterations), so probe one trial a run with
it. Run from the repository's root.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json

import numpy as np

from taxpose_cli.planning.panda import FRANKA_FINGER_BOXES

# the fingertips' ends in the hand frame: panda.urdf's finger joints at z 0.0584; collision finger.obj to z 0.0538,
# franka_description's rubber tip (the last of its boxes) to z 0.0545
_TIP = FRANKA_FINGER_BOXES[-1]
FINGERTIP_Z = {"ndf": 0.0584 + 0.0538, "franka": 0.0584 + _TIP[0][2] + _TIP[2][2] / 2}


def rim_overlap(scene) -> float | None:
    """How far (m) the object reaches between the pads from the fingertips' ends toward the palm: the nearest
    vertex of its collision mesh inside the pads' footprint (|x| < 8 mm, |y| < 12 mm in the hand frame). Coarse:
    a collision mesh has few vertices there. None if none is."""
    p, c = scene.p, scene.cid
    _, v = p.getMeshData(scene.object, -1, physicsClientId=c)
    pos, quat = p.getBasePositionAndOrientation(scene.object, physicsClientId=c)
    R = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
    H = np.linalg.inv(scene.robot.hand_pose())
    vh = (np.asarray(v) @ R.T + pos) @ H[:3, :3].T + H[:3, 3]
    inside = vh[(np.abs(vh[:, 0]) < 0.008) & (np.abs(vh[:, 1]) < 0.012)]
    return float(FINGERTIP_Z[scene.robot.fingers] - inside[:, 2].min()) if len(inside) else None


def apply_set(scene, changes: dict) -> None:
    from taxpose_ndf.robot import FINGERS

    p, c = scene.p, scene.cid
    if changes.get("object"):
        p.changeDynamics(scene.object, -1, **changes["object"], physicsClientId=c)
    for f in FINGERS if changes.get("fingers") else ():
        p.changeDynamics(scene.robot.body, f, **changes["fingers"], physicsClientId=c)
    if changes.get("engine"):
        p.setPhysicsEngineParameter(**changes["engine"], physicsClientId=c)


def still_slip(scene, steps: int) -> float:
    """The object's move in the hand (m + 0.1 rad) over ``steps`` simulation steps with the arm held still."""
    from taxpose_ndf.robot import pose_error

    before = np.linalg.inv(scene.robot.hand_pose()) @ scene.object_pose()
    scene.step(steps)
    return float(pose_error(np.linalg.inv(scene.robot.hand_pose()) @ scene.object_pose(), before))


def turn_in_hand(before: np.ndarray, after: np.ndarray) -> tuple[float, np.ndarray, float]:
    """The object's motion in the hand between two hand-frame object poses (4, 4): its turn (deg), the turn's
    axis in the hand frame, and how far (m) the object's point between the pads (grasp frame) moved."""
    from scipy.spatial.transform import Rotation

    from taxpose_ndf.robot import GRASP_OFFSET

    rv = Rotation.from_matrix(after[:3, :3] @ before[:3, :3].T).as_rotvec()
    angle = float(np.linalg.norm(rv))
    g = np.array([0.0, 0.0, GRASP_OFFSET, 1.0])
    moved = (after @ np.linalg.inv(before) @ g)[:3] - g[:3]
    return float(np.degrees(angle)), rv / max(angle, 1e-12), float(np.linalg.norm(moved))


def main(args) -> None:
    ev = importlib.import_module("taxpose_ndf.evaluate")
    import taxpose_ndf.execute as execute
    from taxpose_ndf.robot import Robot

    executed_place, run_grasp, seen = execute.run_executed_place, ev.run_grasp, {}
    pads_near = Robot.pads_near

    def in_hand(scene) -> np.ndarray:
        return np.linalg.inv(scene.robot.hand_pose()) @ scene.object_pose()

    def pads_seen(robot, body, distance=0.002):  # the carry's end: run_executed_place asks if the pads still hold
        if "carrying" in seen:
            seen["end"] = in_hand(seen.pop("carrying"))
        return pads_near(robot, body, distance)

    def deeper(scene, T_hand, *rest):
        T_hand = T_hand.copy()
        T_hand[:3, 3] += args.deeper * T_hand[:3, 2]
        return run_grasp(scene, T_hand, *rest)

    def probed(scene, category, T_goal, obj, T_obs, anchor, seed, settings, axis=None):
        seen["overlap"] = rim_overlap(scene)
        apply_set(scene, args.set)
        if args.still:
            seen["still"] = still_slip(scene, args.still)
        if args.still_only:
            return execute.ExecutedPlace(False, "not_carried", hold=settings.hold, plan={}, strict=False,
                                         touched=False, held=True, slip=0.0, ik_error=None, goal_ik_error=None,
                                         goal_error=None, steps=0, carry=None, carry_checks=0, arm_plan={})
        settings = dataclasses.replace(settings, **args.execute)
        seen["start"], seen["carrying"] = in_hand(scene), scene
        return executed_place(scene, category, T_goal, obj, T_obs, anchor, seed, settings, axis)

    execute.run_executed_place = probed  # run_trial imports it from the module at each call
    ev.run_grasp = deeper
    Robot.pads_near = pads_seen
    with open(args.results) as f:
        settings = {**json.load(f)["settings"], "workers": 1, "trials": 100, "fingers": args.fingers}
    ev._init(settings)
    for i in args.trials:
        seen.clear()
        e = ev.run_trial(i)["executed"]
        overlap = seen.get("overlap")
        where = ()
        if "end" in seen:
            deg, axis, moved = turn_in_hand(seen["start"], seen["end"])
            where = ("turned_deg", round(deg, 1), "about_hand", np.round(axis, 2).tolist(),
                     "grip_moved_mm", round(1000 * moved, 1))
        print(i, "overlap_mm", None if overlap is None else round(1000 * overlap, 1),
              *(("still_slip", round(seen["still"], 3)) if "still" in seen else ()),
              e["kind"], "slip", round(e.get("slip", -1), 3), *where,
              "turn", (e.get("place_turn") or {}).get("chosen_deg"), flush=True)
    ev._state.pop("scene").close()


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trials", type=int, nargs="+")
    ap.add_argument("--set", type=json.loads, default={}, help="physics changes for the carry (module doc)")
    ap.add_argument("--execute", type=json.loads, default={}, help="ExecuteSettings fields for the carry")
    ap.add_argument("--still", type=int, default=0, help="hold still this many steps before the carry")
    ap.add_argument("--still-only", action="store_true", help="hold still only, no carry")
    ap.add_argument("--deeper", type=float, default=0.0, help="grasp this far (m) deeper along the approach")
    ap.add_argument("--fingers", choices=("ndf", "franka"), default="ndf", help="the fingers' collision model")
    ap.add_argument("--results", default="results/executed/ndf_mug_upright_turns.json",
                    help="the results.json whose settings and recorded predictions are probed")
    main(ap.parse_args())
