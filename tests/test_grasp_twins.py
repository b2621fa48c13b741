"""Grasp choice with the arm in mind (taxpose_ndf.execute.choose_grasp_twin): of a hand pose and its twin turned
180° about the approach axis, the arm's reachable one, then the one with more joint-limit margin."""

from __future__ import annotations

import numpy as np
import pytest

from taxpose_ndf.execute import HAND_FLIP, TWIN_POSES, choose_grasp_twin, twin_poses


@pytest.fixture(scope="module")
def robot():
    import pybullet as p
    import pybullet_data

    from taxpose_ndf.robot import Robot

    cid = p.connect(p.DIRECT)
    yield Robot(p, cid, pybullet_data.getDataPath() + "/franka_panda/panda.urdf")
    p.disconnect(cid)


def _hand_at(robot, q7: float) -> np.ndarray:
    robot.set_joints(np.array([0.0, 0.3, 0.0, -2.0, 0.0, 2.3, q7]))
    H = robot.hand_pose()
    robot.park()
    return H


def test_the_twin_is_the_same_grasp_turned_about_the_approach():
    H = np.eye(4)
    H[:3, 3] = [0.5, 0.1, 1.1]
    T = H @ HAND_FLIP
    np.testing.assert_allclose(T[:3, 2], H[:3, 2])  # the same approach axis ...
    np.testing.assert_allclose(T[:3, 1], -H[:3, 1])  # ... the fingers' opening direction reversed
    np.testing.assert_allclose(T[:3, 3], H[:3, 3])
    assert list(twin_poses(H, np.eye(4), "rack")) == list(TWIN_POSES)


def test_an_unreachable_twin_is_not_chosen(robot):
    # wrist joint 7 at 0: the twin needs it at ±180°, beyond its ±170° limits
    H = _hand_at(robot, 0.0)
    q_before = robot.joints()
    chosen, rec = choose_grasp_twin(robot, H, None, "rack")
    assert rec["chosen"] == 0 and np.array_equal(chosen, H)
    assert all(rec["twins"][0]["reached"].values()) and not any(rec["twins"][1]["reached"].values())
    np.testing.assert_allclose(robot.joints(), q_before)  # kinematic: the arm is put back


@pytest.mark.parametrize("q7", [2.8, -2.8])
def test_the_twin_with_more_joint_margin_is_chosen(robot, q7):
    # wrist joint 7 near its limit: the twin has it ~180° away, in the middle of its range
    H = _hand_at(robot, q7)
    chosen, rec = choose_grasp_twin(robot, H, None, "rack")
    assert rec["chosen"] == 1 and np.allclose(chosen, H @ HAND_FLIP)
    assert rec["twins"][1]["margin_rad"] > rec["twins"][0]["margin_rad"] + 0.5


def test_a_place_out_of_reach_counts_against_a_twin(robot):
    H = _hand_at(robot, 1.5)  # both twins reach the grasp, with the same margin: a tie keeps the prediction
    _, tie = choose_grasp_twin(robot, H, None, "rack")
    assert tie["chosen"] == 0
    far = np.eye(4)
    far[:3, 3] = [3.0, 0.0, 0.0]  # the place 3 m away: neither twin reaches it
    _, rec = choose_grasp_twin(robot, H, far, "rack")
    assert all(not t["reached"]["place"] and not t["reached"]["pre_place"] for t in rec["twins"])


def test_with_the_arm_checked_a_pose_needs_a_collision_free_configuration(robot):
    from taxpose_cli.planning.joint_planner import ArmChecker
    from taxpose_ndf.execute import arm_geometry

    H = _hand_at(robot, 1.5)
    geo = arm_geometry()
    _, free = choose_grasp_twin(robot, H, None, "rack", checker=ArmChecker(geo, None, 0.9))  # below the base
    assert free["arm_checked"] and all(all(t["reached"].values()) for t in free["twins"])
    _, blocked = choose_grasp_twin(robot, H, None, "rack", checker=ArmChecker(geo, None, 1.2))  # a table above the hand
    assert not any(any(t["reached"].values()) for t in blocked["twins"]) and blocked["chosen"] == 0
