"""Grasp choice with the arm in mind (taxpose_ndf.execute.choose_grasp_twin): of a hand pose and its twins (turned
180° about the approach axis; for a body of revolution, spun about the axis fitted to its cloud), the arm's
reachable one, then the one with more joint-limit margin; a prediction reachable with margin to spare is kept."""

from __future__ import annotations

import numpy as np
import pytest

from taxpose_ndf.execute import (AXIS_RESIDUAL, HAND_FLIP, SAFE_MARGIN, SPINS, TWIN_POSES, axis_of_revolution,
                                 choose_grasp_twin, grasp_twins, spin_about, twin_poses)
from taxpose_cli.geometry import apply_transform


@pytest.fixture(scope="module")
def robot():
    import pybullet as p

    from taxpose_ndf.robot import Robot

    cid = p.connect(p.DIRECT)
    yield Robot(p, cid)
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
    chosen, rec = choose_grasp_twin(robot, H, None, "rack", safe_margin=np.inf)  # both tried
    assert rec["chosen"] == 0 and np.array_equal(chosen, H)
    assert all(rec["twins"][0]["reached"].values()) and not any(rec["twins"][1]["reached"].values())
    np.testing.assert_allclose(robot.joints(), q_before)  # kinematic: the arm is put back


@pytest.mark.parametrize("q7", [2.85, -2.85])
def test_the_twin_with_more_joint_margin_is_chosen(robot, q7):
    # wrist joint 7 near its limit: the twin has it ~180° away, in the middle of its range
    H = _hand_at(robot, q7)
    chosen, rec = choose_grasp_twin(robot, H, None, "rack")
    assert rec["twins"][0]["margin_rad"] < SAFE_MARGIN  # near the limit: the twin is tried, and wins
    assert rec["chosen"] == 1 and np.allclose(chosen, H @ HAND_FLIP)
    assert rec["twins"][1]["margin_rad"] > rec["twins"][0]["margin_rad"] + 0.5


def test_a_place_out_of_reach_counts_against_a_twin(robot):
    H = _hand_at(robot, 1.5)  # both twins reach the grasp, with the same margin: a tie keeps the prediction
    _, tie = choose_grasp_twin(robot, H, None, "rack", safe_margin=np.inf)
    assert tie["chosen"] == 0 and len(tie["twins"]) == 2
    far = np.eye(4)
    far[:3, 3] = [3.0, 0.0, 0.0]  # the place 3 m away: neither twin reaches it
    _, rec = choose_grasp_twin(robot, H, far, "rack")
    assert all(not t["reached"]["place"] and not t["reached"]["pre_place"] for t in rec["twins"])


def test_with_the_arm_checked_a_pose_needs_a_collision_free_configuration(robot):
    from taxpose_cli.planning.joint_planner import ArmChecker
    from taxpose_ndf.execute import arm_geometry

    H = _hand_at(robot, 1.5)
    geo = arm_geometry()
    _, free = choose_grasp_twin(robot, H, None, "rack", checker=ArmChecker(geo, None, 0.9),  # below the base
                                safe_margin=np.inf)
    assert free["arm_checked"] and all(all(t["reached"].values()) for t in free["twins"])
    _, blocked = choose_grasp_twin(robot, H, None, "rack", checker=ArmChecker(geo, None, 1.2),  # a table above the hand
                                   safe_margin=np.inf)
    assert not any(any(t["reached"].values()) for t in blocked["twins"]) and blocked["chosen"] == 0


def test_a_prediction_reachable_with_margin_to_spare_is_kept_untried_twins_and_all(robot):
    H = _hand_at(robot, 0.0)
    chosen, rec = choose_grasp_twin(robot, H, None, "rack", axis={"point": H[:3, 3] + [0.3, 0, 0],
                                                                   "direction": np.array([0, 0, 1.0])})
    assert rec["chosen"] == 0 and np.array_equal(chosen, H)
    assert len(rec["twins"]) == 1 and rec["twins"][0]["margin_rad"] >= SAFE_MARGIN


def _random_rotation(rng) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.random(random_state=rng).as_matrix()


def _bottle_surface(rng, n=6000, seen_from=None) -> np.ndarray:
    """Points on a bottle-like surface of revolution about z (body radius 3.5 cm, a shoulder, a neck of 1.3 cm,
    28 cm tall), optionally only the half facing the unit direction ``seen_from`` (x, y)."""
    h = rng.uniform(0, 0.28, n)
    r = np.where(h < 0.18, 0.035, np.where(h < 0.23, 0.035 - (h - 0.18) / 0.05 * 0.022, 0.013))
    a = rng.uniform(-np.pi, np.pi, n)
    P = np.stack([r * np.cos(a), r * np.sin(a), h], 1)
    if seen_from is not None:
        P = P[P[:, :2] @ np.asarray(seen_from) > -0.005]
    return P


@pytest.mark.parametrize("seed", range(4))
def test_the_axis_of_a_tilted_bottle_seen_from_one_side_is_recovered(seed):
    rng = np.random.default_rng(seed)
    R, t = _random_rotation(rng), rng.uniform(-0.5, 0.5, 3) + [0.5, 0, 1.1]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    P = apply_transform(T, _bottle_surface(rng, seen_from=[np.cos(seed), np.sin(seed)]))
    P += rng.normal(0, 0.0005, P.shape)  # half a millimetre of depth noise
    axis = axis_of_revolution(P, "most")
    assert abs(float(axis["direction"] @ R[:, 2])) > np.cos(np.radians(1.0))
    off = axis["point"] - t
    assert np.linalg.norm(off - (off @ R[:, 2]) * R[:, 2]) < 0.002  # on the true axis within 2 mm
    assert axis["residual"] < AXIS_RESIDUAL


def test_a_box_is_not_taken_for_a_body_of_revolution():
    rng = np.random.default_rng(0)
    P = rng.uniform([-0.03, -0.02, 0.0], [0.03, 0.02, 0.25], (6000, 3))
    face = rng.integers(0, 4, len(P))  # the four side faces of a 6 x 4 x 25 cm box
    P[face == 0, 0], P[face == 1, 0], P[face == 2, 1], P[face == 3, 1] = 0.03, -0.03, 0.02, -0.02
    assert axis_of_revolution(P, "most")["residual"] > AXIS_RESIDUAL


def test_spun_twins_are_the_same_grasp_turned_about_the_axis():
    rng = np.random.default_rng(1)
    axis = {"point": np.array([0.5, 0.1, 1.0]), "direction": np.array([0.0, 0.6, 0.8])}
    H = np.eye(4)
    H[:3, :3], H[:3, 3] = _random_rotation(rng), [0.55, 0.05, 1.2]
    twins = grasp_twins(H, axis)
    assert len(twins) == 2 * SPINS and twins[0][:2] == (0.0, False) and twins[1][:2] == (0.0, True)
    assert [abs(d) for d, _, _ in twins[::2]] == sorted(abs(d) for d, _, _ in twins[::2])  # smaller spins first
    k = axis["direction"]

    def height_and_radius(p):
        d = p - axis["point"]
        return d @ k, np.linalg.norm(d - (d @ k) * k)

    for deg, flipped, T in twins:
        np.testing.assert_allclose(height_and_radius(T[:3, 3]), height_and_radius(H[:3, 3]), atol=1e-9)
        # the approach turned by the spin about the axis, the opening reversed where flipped
        S = spin_about(axis, np.radians(deg))
        np.testing.assert_allclose(T[:3, 2], S[:3, :3] @ H[:3, 2], atol=1e-9)
        np.testing.assert_allclose(T[:3, 1], (-1 if flipped else 1) * S[:3, :3] @ H[:3, 1], atol=1e-9)
    assert np.allclose(spin_about(axis, 2 * np.pi), np.eye(4))
    assert len(grasp_twins(H, None)) == 2 and len(grasp_twins(H, axis, spins=1)) == 2  # no axis or no spins: the flip


def test_a_spin_is_chosen_when_the_prediction_is_out_of_reach(robot):
    H0 = _hand_at(robot, 1.5)  # reachable
    axis = {"point": H0[:3, 3] + [0.5, 0.0, 0.0], "direction": np.array([0.0, 0.0, 1.0])}
    H = spin_about(axis, np.pi) @ H0  # the same grasp on the far side of a "bottle" 1 m across: out of reach
    chosen, rec = choose_grasp_twin(robot, H, None, "rack", axis=axis)
    assert not any(rec["twins"][0]["reached"].values())
    assert rec["chosen_spin_deg"] != 0.0 and all(rec["twins"][rec["chosen"]]["reached"].values())
    assert np.allclose(chosen, grasp_twins(H, axis)[rec["chosen"]][2])


def _one_bottle_trial(monkeypatch, **extra) -> tuple[dict, dict]:
    """Trial 0 of the arbitrary bottle through the evaluation hook, the oracle's poses as the prediction, no
    executed place: (the trial's record, {the oracle's grasp motion, the object's and the hand's start poses})."""
    import taxpose_ndf.evaluate as E

    settings = {"object": "bottle", "pose": "arbitrary", "trials": 1, "seed": 0, "grasp_model": None,
                "place_model": None, "workers": 1, "render": None, "objects": None, "width": 320, "height": 240,
                "device": "cpu", "precision": "fp32", "oracle": True, "executed": False, "grasp_twins": True,
                **extra}
    seen = {}
    oracle = E.oracle_poses

    def recorded(rec, T_obj, H0):
        poses = oracle(rec, T_obj, H0)
        seen.update(T_grasp=poses[0], T_obj=T_obj, H0=H0)
        return poses

    monkeypatch.setattr(E, "oracle_poses", recorded)
    E._init(settings)
    try:
        rec = E.run_trial(0)
    finally:
        E._state.pop("scene").close()
    return rec, seen


@pytest.mark.usefixtures("ndf_objects")
def test_the_evaluation_fits_the_bottles_axis_to_its_cloud_and_grasps_the_chosen_twin(monkeypatch):
    import taxpose_ndf.evaluate as E

    rec, seen = _one_bottle_trial(monkeypatch)
    twin = rec["grasp_twin"]
    assert "grasp_axis_refused" not in rec and twin["axis"]["residual"] < AXIS_RESIDUAL
    up = seen["T_obj"][:3, 2]  # the bottle's own up axis, which the fit never sees
    assert abs(float(np.dot(twin["axis"]["direction"], up))) > np.cos(np.radians(2.0))
    axis = {k: np.array(v) for k, v in twin["axis"].items() if k != "residual"}
    H_pred = seen["T_grasp"] @ seen["H0"]
    chosen = grasp_twins(H_pred, axis)[twin["chosen"]]
    assert (chosen[0], chosen[1]) == (twin["chosen_spin_deg"], twin["chosen_flipped"])
    np.testing.assert_allclose(np.array(rec["T_grasp"]) @ seen["H0"], chosen[2], atol=1e-9)  # what was grasped
    # this trial grasps a twin: the model's own grasp is kept beside it, and a replay of the record starts from that
    assert twin["chosen"]
    np.testing.assert_array_equal(np.array(twin["predicted"]), seen["T_grasp"])
    monkeypatch.setitem(E._state, "replay", {0: rec})
    monkeypatch.setitem(E._state, "settings", {"replay": "r.json"})
    np.testing.assert_array_equal(E.replay_poses(rec)[0], seen["T_grasp"])


@pytest.mark.usefixtures("ndf_objects")
def test_a_kept_prediction_is_grasped_to_the_bit(monkeypatch):
    # the chooser keeps the prediction; the evaluation must grasp the prediction's own motion, not one recomputed
    # from the hand pose (H·H0⁻¹ is ~1e-16 off, and the grasp's physics tells that apart)
    import taxpose_ndf.execute as X

    monkeypatch.setattr(X, "choose_grasp_twin", lambda arm, H, *a, **k: (H @ HAND_FLIP @ HAND_FLIP, {"chosen": 0}))
    rec, seen = _one_bottle_trial(monkeypatch, grasp_spins=0)
    assert np.array(rec["T_grasp"]).tobytes() == seen["T_grasp"].tobytes()
