"""NDF plugin: the executed place (Overall_mp): oracle places carried along planned paths succeed, a goal
inside the table is refused by the planner, the results' keys and counts, the eval hook's --executed flag.

Oracle: the demos' own targets stand in for the models (``settings["oracle"]``); a demo's mug hangs with its
mouth toward the robot, so the hand holding its rim can reach the pose.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

import taxpose_ndf
import taxpose_ndf.evaluate as E
from taxpose_ndf.execute import EXECUTED_KINDS, PLAN_KINDS

SMALL = ["--image-size", "320x240"]
TELEPORT_KEYS = ("grasp", "lift", "place", "place_strict", "penetration", "place_kind", "outcome", "T_place")


pytestmark = pytest.mark.usefixtures("ndf_objects")


def _settings(category="mug", executed=True):
    return {"object": category, "pose": "upright", "trials": 0, "seed": 0, "grasp_model": None, "place_model": None,
            "workers": 1, "render": None, "objects": None, "width": 320, "height": 240, "device": "cpu",
            "precision": "fp32", "oracle": True, "executed": executed}


def _run(settings: dict, trials: list[int]) -> tuple[list[dict], dict]:
    E._init(settings)
    try:
        records = [E.run_trial(i) for i in trials]
    finally:
        E._state.pop("scene").close()
    settings = {**settings, "trials": len(records)}
    return records, E.summarize(records, settings)


def _oracle_goal(monkeypatch, change):
    """Replace the oracle's place goal (world object pose) with ``change(goal, rec)``."""
    oracle = E.oracle_poses

    def changed(rec, T_obj, H0):
        T_grasp, T_place = oracle(rec, T_obj, H0)
        return T_grasp, change(T_place @ T_obj, rec) @ np.linalg.inv(T_obj)

    monkeypatch.setattr(E, "oracle_poses", changed)


def _check_counts(r: dict) -> None:
    n = r["trials"]
    for key in ("place_mp", "overall_mp", "overall_mp_strict", "outcomes_mp", "failures_mp", "executed"):
        assert key in r, key
    assert set(r["outcomes_mp"]) == {"success", "no_grasp", *EXECUTED_KINDS}
    assert sum(r["outcomes_mp"].values()) == n
    assert sum(r["failures_mp"].values()) + r["outcomes_mp"]["success"] == n
    assert r["outcomes_mp"]["success"] == round(r["overall_mp"] * n)
    assert r["executed"]["attempted"] == n - r["outcomes_mp"]["no_grasp"]
    assert r["overall_mp"] <= r["grasp"] and r["overall_mp_strict"] <= r["overall_mp"]


def test_oracle_mug_places_are_carried_there_and_hang():
    """Two seeded upright mugs, grasped, carried along planned paths to the demo pose,
    released: they hang on the peg, where the frames put them; a trial run again gives the same record."""
    records, r = _run({**_settings(), "hold": "constraint"}, [0, 2, 0])  # no slip: the frames alone decide
    again = records.pop()
    r = E.summarize(records, {**_settings(), "trials": 2})
    drop = lambda rec: {**rec, "seconds": 0, "executed": {**rec["executed"], "seconds": 0,  # noqa: E731
                                                          "arm_plan": {**rec["executed"]["arm_plan"], "planning_seconds": 0}}}
    assert drop(again) == drop(records[0])  # seeded and step-based: the same trial replays exactly
    for rec in records:
        mp = rec["executed"]
        assert rec["grasp"] and rec["place"], rec  # the teleport is unchanged
        assert mp["plan"]["status"] == "success" and mp["plan"]["checks"] > 0
        assert mp["kind"] == "success" and mp["strict"] and rec["outcome_mp"] == "success", mp
        assert mp["goal_error"] < 0.01  # the object was let go where it was meant to be (m + 0.1 rad)
        assert mp["hold"] == "constraint" and mp["slip"] < 0.02 and mp["steps"] > 960
    assert r["place_mp"] == r["overall_mp"] == r["overall_mp_strict"] == 1.0
    _check_counts(r)


def test_the_planned_arm_carries_the_oracle_mug_with_every_link_checked():
    """arm="planned" (the CLI's default): the carry is a joint-space plan whose every configuration keeps the
    links off the reconstructed rack, the table and the shoulder; the mug still hangs."""
    records, r = _run({**_settings(), "arm": "planned", "hold": "constraint"}, [0])
    mp = records[0]["executed"]
    assert mp["kind"] == "success" and mp["carry"] == "planned", mp
    assert mp["arm_plan"]["status"] == "success" and mp["arm_plan"]["checks"] > 0 and mp["carry_checks"] > 0
    assert mp["plan"]["status"] == "success" and mp["goal_error"] < 0.01
    assert r["executed"]["arm"] == "planned"


def test_the_default_hold_is_the_fingers_alone_and_they_carry_the_oracle_mug_to_the_peg():
    """hold="friction" (the default): no constraint while carried, the gear-coupled fingers alone. The oracle's
    upright mug stays in them along the planned carry (it may turn in them a little) and hangs on the peg."""
    records, r = _run({**_settings(), "arm": "planned"}, [0])
    mp = records[0]["executed"]
    assert mp["hold"] == "friction" and r["executed"]["hold"] == "friction"
    assert mp["kind"] == "success" and mp["held"] and mp["strict"], mp
    # not welded to the hand: it moves a little. How much turns on rounding: 0.074 on a 2-core AMD EPYC, under
    # 0.05 on the Intel Xeon before (the README: the friction hold's carry differs from machine to machine)
    assert 0 < mp["slip"] < 0.1 and mp["goal_error"] < 0.1, mp


def test_the_franka_fingers_reach_the_scene_and_the_planner_and_carry_the_oracle_mug_to_the_peg():
    """fingers="franka": the scene's Panda grasps with franka_description's boxes, the arm planner checks the same
    model, the results say which, and the oracle's upright mug, held by the fingers alone, hangs on the peg."""
    import pybullet as p

    from taxpose_ndf.execute import arm_geometry
    from taxpose_ndf.robot import FINGERS

    settings = {**_settings(), "arm": "planned", "fingers": "franka"}
    E._init(settings)
    try:
        robot = E._state["scene"].robot
        assert robot.fingers == "franka"
        assert [s[2] for s in p.getCollisionShapeData(robot.body, FINGERS[0], physicsClientId=robot.cid)] == \
            [p.GEOM_BOX] * 4
        records = [E.run_trial(0)]
    finally:
        E._state.pop("scene").close()
    assert arm_geometry("franka").kin.fingers == "franka"
    r = E.summarize(records, {**settings, "trials": 1})
    mp = records[0]["executed"]
    assert r["fingers"] == "franka" and records[0]["grasp"]
    assert mp["kind"] == "success" and mp["held"] and mp["carry"] == "planned", mp


def test_the_carry_grip_is_the_fingers_squeeze_while_carried_and_must_be_a_force(monkeypatch):
    """carry_grip=5: through the carry each finger's motor pushes with 5 N (velocity control, stalled on the
    mug), not the grasp's 50; the grasp itself is unchanged (the teleport's outcome as with the default).
    carry_mass=0.3: the mug weighs 0.3 kg through the carry, not its own 10 g."""
    import taxpose_ndf.execute as X
    from taxpose_ndf.execute import ExecuteSettings
    from taxpose_ndf.robot import FINGERS

    pushed, masses = [], []
    drive = X._drive_joints

    def recording(scene, qs, speed):
        steps = drive(scene, qs, speed)
        pushed.append([scene.p.getJointState(scene.robot.body, f, physicsClientId=scene.cid)[3] for f in FINGERS])
        masses.append(scene.p.getDynamicsInfo(scene.object, -1, physicsClientId=scene.cid)[0])
        return steps

    monkeypatch.setattr(X, "_drive_joints", recording)
    records, r = _run({**_settings(), "arm": "planned", "carry_grip": 5.0, "carry_mass": 0.3}, [0])
    assert records[0]["grasp"] and r["executed"]["carry_grip"] == 5.0 and r["executed"]["carry_mass"] == 0.3
    assert pushed and np.allclose(np.abs(pushed[-1]), 5.0, rtol=0.02), pushed  # stalled on the mug: all of it
    assert masses and np.allclose(masses, 0.3), masses
    with pytest.raises(ValueError, match="carry_grip"):
        ExecuteSettings(carry_grip=0.0)
    with pytest.raises(ValueError, match="carry_mass"):
        ExecuteSettings(carry_mass=-1.0)


@pytest.mark.parametrize("release_table", ["off", "solid"])
def test_after_the_release_the_table_counts_only_under_the_stricter_check(monkeypatch, release_table):
    """As the original (ndf_robot's evaluate_ndf.py), the object's collisions with the table are off through the
    wait after the release, and a hanging mug that reaches into the table still counts ("off", the default);
    the earlier check ("solid") fails it. The table is made to be touched at the end, whatever the physics."""
    from taxpose_ndf.scene import Scene

    touching = Scene.touching
    monkeypatch.setattr(Scene, "touching", lambda self, body, link=-1, margin=0.0: True if (
        body == self.table and link == -1) else touching(self, body, link, margin))
    records, r = _run({**_settings(), "hold": "constraint", "release_table": release_table}, [0])
    mp = records[0]["executed"]
    assert mp["on_table"] and mp["touched"] and r["executed"]["release_table"] == release_table
    assert mp["kind"] == ("success" if release_table == "off" else "falls"), mp


def test_oracle_bowl_demo_target_is_executed_and_the_slabs_normal_is_fitted_under_it():
    """The bowl's own demo target (upright on the slab, the hand above the rim) is in reach as it is. With
    slab_turns, the axis its turns would take is fitted to the cameras' cloud of the slab: up, through the
    slab's top under the bowl; the prediction is carried, so no turn is tried."""
    from taxpose_ndf.scene import SLAB_TOP

    records, r = _run({**_settings("bowl"), "slab_turns": True, "place_turns": True}, [0])
    mp = records[0]["executed"]
    assert mp["kind"] == "success", mp
    assert r["overall_mp"] == 1.0
    axis = mp["place_turn"]["axis"]
    assert "refused" not in axis and axis["direction"][2] > np.cos(np.radians(2.0)), axis
    assert abs(axis["point"][2] - SLAB_TOP["ndf-original-v1"]) < 0.005
    assert mp["place_turn"]["tried"] == [{"turn_deg": 0.0, "kind": "success"}] and mp["place_turn"]["chosen_deg"] == 0
    assert r["executed"]["place_turns"]["turned"] == 0 and r["executed"]["place_turns"]["axis_refused"] == 0


def test_a_goal_inside_the_table_is_refused_and_the_teleport_is_unchanged(monkeypatch):
    """The goal 20 cm below the demo's (below the rack, inside the table): goal_in_collision, nothing moves;
    the teleported place's figures are the same with and without the executed place."""
    down = np.eye(4)
    down[2, 3] = -0.20
    _oracle_goal(monkeypatch, lambda goal, rec: down @ goal)
    (rec,), r = _run(_settings(), [0])
    mp = rec["executed"]
    assert mp["kind"] == "goal_in_collision" and mp["kind"] in PLAN_KINDS
    assert mp["plan"]["goal_depth"] > 0.02 and mp["steps"] == 0 and not mp["place"]
    assert rec["outcome_mp"] == "goal_in_collision" and r["failures_mp"]["goal_in_collision"] == 1
    assert r["place_mp"] == r["overall_mp"] == 0.0
    _check_counts(r)
    (plain,), r_off = _run(_settings(executed=False), [0])
    assert {k: plain[k] for k in TELEPORT_KEYS} == {k: rec[k] for k in TELEPORT_KEYS}
    assert "executed" not in plain and r_off["place_mp"] is None and r_off["overall_mp"] is None


@pytest.mark.parametrize("deep", [0.0, 0.005, 0.043, 0.12])
def test_the_guarded_approach_stops_at_the_last_pose_within_the_tolerance(deep):
    """A goal ``deep`` m under a slab's top: coming down from the farthest pre-place pose 5 mm at a time, the
    approach stops at the last pose no more than the tolerance (1 cm) inside, one step above the first deeper
    one; a goal within the tolerance is not moved, and one so deep that the approach starts inside is None."""
    from taxpose_ndf.execute import GUARD_STEP, PREPLACE, guarded_stop

    def depth(M):
        return max(0.0, deep - M[2, 3])

    stop = guarded_stop(depth, "slab", 0.01, GUARD_STEP)
    if deep <= 0.01:
        assert stop == 0.0
    else:
        assert deep - 0.01 <= stop < deep - 0.01 + GUARD_STEP + 1e-12
        up = np.eye(4)
        up[2, 3] = stop
        below = up.copy()
        below[2, 3] -= GUARD_STEP
        assert depth(up) <= 0.01 < depth(below)
    assert guarded_stop(lambda M: max(0.0, max(PREPLACE["slab"]) + 0.02 - M[2, 3]), "slab", 0.01, GUARD_STEP) is None


class _FloorChecker:
    """A stand-in for the place's CollisionChecker: the held points against a floor at z 0 (penetration: how far
    the lowest moved point is below it)."""

    def __init__(self, points):
        self.points, self.checks = points, 0

    def penetration_depth(self, T):
        self.checks += 1
        return max(0.0, -float((self.points @ T[:3, :3].T + T[:3, 3])[:, 2].min()))

    def in_collision(self, T):
        return self.penetration_depth(T) > 0


def test_a_goal_inside_the_support_is_refused_unless_the_approach_is_guarded():
    """A goal 4 cm into the floor: goal_in_collision as it is; with ``guarded`` the plan's goal (its last pose)
    is the prediction raised along the slab's retreat axis to 1 cm deep at most, and the approach comes down to
    it from a free pre-place pose without going deeper."""
    from taxpose_ndf.execute import ExecuteSettings, plan_place

    rng = np.random.default_rng(0)
    held = rng.uniform(-0.03, 0.03, (200, 3)) + [0.5, 0.0, 0.10]
    goal = np.eye(4)
    goal[2, 3] = -(held[:, 2].min() + 0.04)  # the lowest point 4 cm under the floor
    off = plan_place(held, held, goal, "slab", 0, ExecuteSettings(), search=False, checker=_FloorChecker(held))
    assert off.status == "goal_in_collision" and off.goal_depth == pytest.approx(0.04)
    on = plan_place(held, held, goal, "slab", 0, ExecuteSettings(guarded=True), search=False,
                    checker=_FloorChecker(held))
    assert on.status == "success", on.detail
    assert 0.03 <= on.guarded <= 0.035 + 1e-9 and on.goal_depth <= 0.01  # within a step (5 mm) of 1 cm deep
    np.testing.assert_allclose(on.poses[-1][2, 3] - goal[2, 3], on.guarded)
    np.testing.assert_allclose(on.poses[-1][:3, :3], np.eye(3))
    check = _FloorChecker(held)
    assert max(check.penetration_depth(T) for T in on.poses[on.approach_from:]) <= 0.01
    assert not check.in_collision(on.poses[on.approach_from])  # the pre-place pose is free


@pytest.fixture(scope="module")
def models(ndf_mug_models):
    return ndf_mug_models


def _invoke(models, out, *extra):
    """``taxpose eval ndf ...`` through the real CLI."""
    from taxpose_cli.cli import app
    from taxpose_cli.plugins import register, unregister

    register(taxpose_ndf.plugin)
    try:
        return CliRunner().invoke(app, ["eval", "ndf", "--object", "mug", "--trials", "1", "--seed", "3",
                                        "--grasp-model", str(models["ndf.mug_grasp"]), "--place-model",
                                        str(models["ndf.mug_place"]), "-o", str(out), "--device", "cpu",
                                        "--precision", "fp32", *SMALL, *extra])
    finally:
        unregister("ndf")


def test_the_eval_hook_reports_overall_mp_and_can_skip_it(models, tmp_path):
    out = tmp_path / "r.json"
    result = _invoke(models, out)  # --executed, --guarded-place, --slab-turns and --grasp-twins are the defaults
    assert result.exit_code == 0, result.output
    r = json.loads(out.read_text())
    _check_counts(r)
    assert r["settings"]["grasp_twins"] is True and "chosen" in r["per_trial"][0]["grasp_twin"]
    assert r["settings"]["executed"] is True and r["settings"]["hold"] == "friction"
    assert r["settings"]["guarded"] is True and r["executed"]["guarded"] is True and r["settings"]["slab_turns"]
    assert r["executed"]["guarded_trials"] == sum(bool(((t.get("executed") or {}).get("plan") or {}).get("guarded"))
                                                  for t in r["per_trial"])
    assert "overall_mp" in result.output
    result = _invoke(models, out, "--no-executed")
    assert result.exit_code == 0, result.output
    r = json.loads(out.read_text())
    assert r["place_mp"] is None and r["overall_mp"] is None and "executed" not in r["per_trial"][0]
    assert "guarded" not in r["settings"] and "slab_turns" not in r["settings"]  # off: absent
    assert "overall_mp: -" in result.output
    result = _invoke(models, tmp_path / "bad.json", "--hold", "glue")
    assert result.exit_code == 2 and "--hold" in result.output and not (tmp_path / "bad.json").exists()
