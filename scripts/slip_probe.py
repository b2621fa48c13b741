"""A diagnostic, not a benchmark: the executed place of chosen mug upright trials (the recorded predictions, the
pipeline of results/executed/ndf_mug_upright_turns.json, one process) with one change to the carry's physics or
settings, to see what the fingers' slip depends on. Per trial it prints how deep the rim sits between the pads,
what a still hold does, and the executed outcome with its slip (object against hand at the end, m + 0.1 rad).

    python scripts/slip_probe.py 0 8 12                               # as recorded
    python scripts/slip_probe.py --set '{"object": {"mass": 0.3}}' 0 8   # results/executed/slip_diagnosis.txt, 5
    python scripts/slip_probe.py --set '{"fingers": {"frictionAnchor": 0}}' 0 8
    python scripts/slip_probe.py --set '{"engine": {"frictionERP": 0.8}}' 0 8
    python scripts/slip_probe.py --execute '{"joint_speed": 0.15}' 0 8
    python scripts/slip_probe.py --still 2000 --still-only 80          # hold still, no carry
    python scripts/slip_probe.py --deeper 0.008 12                     # grasp 8 mm deeper along the approach

``--set`` takes {"object": changeDynamics of the mug, "fingers": changeDynamics of both fingers, "engine":
setPhysicsEngineParameter}, applied after the grasp, for the carry only. Run from the repository's root.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json

import numpy as np

# the fingertips' ends in the hand frame: panda.urdf's finger joints at z 0.0584, collision finger.obj to z 0.0538
FINGERTIP_Z = 0.0584 + 0.0538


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
    return float(FINGERTIP_Z - inside[:, 2].min()) if len(inside) else None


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


def main(args) -> None:
    ev = importlib.import_module("taxpose_ndf.evaluate")
    import taxpose_ndf.execute as execute

    executed_place, run_grasp, seen = execute.run_executed_place, ev.run_grasp, {}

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
        return executed_place(scene, category, T_goal, obj, T_obs, anchor, seed, settings, axis)

    execute.run_executed_place = probed  # run_trial imports it from the module at each call
    ev.run_grasp = deeper
    with open("results/executed/ndf_mug_upright_turns.json") as f:
        settings = {**json.load(f)["settings"], "workers": 1, "trials": 100}
    ev._init(settings)
    for i in args.trials:
        seen.clear()
        e = ev.run_trial(i)["executed"]
        overlap = seen.get("overlap")
        print(i, "overlap_mm", None if overlap is None else round(1000 * overlap, 1),
              *(("still_slip", round(seen["still"], 3)) if "still" in seen else ()),
              e["kind"], "slip", round(e.get("slip", -1), 3),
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
    main(ap.parse_args())
