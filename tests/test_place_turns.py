"""The place's turns about the peg (issue 19): the peg's axis fitted to the rack's cloud, the turned places,
and the choice among them (``taxpose_ndf.execute``: contact_cylinder, place_turns, choose_place_turn); and the
slab's normal that a bowl or bottle turns about (contact_plane)."""

from __future__ import annotations

import numpy as np
import pytest

from taxpose_ndf.execute import (PLACE_RETRY, PLACE_TURNS_DEG, choose_place_turn, contact_cylinder, contact_plane,
                                 place_turns, spin_about)

PEG_R, POST_R = 0.0086, 0.0229


def _cylinder(rng, n, radius, base, direction, length, seen_from=None):
    """Points on a cylinder's side: ``n`` of them, from ``base`` along the unit ``direction`` for ``length``;
    with ``seen_from`` (a unit direction), only the side facing it."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    u = np.cross(d, [1.0, 0, 0] if abs(d[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    a, h = rng.uniform(-np.pi, np.pi, n), rng.uniform(0, length, n)
    normal = np.outer(np.cos(a), u) + np.outer(np.sin(a), v)
    P = base + np.outer(h, d) + radius * normal
    return P if seen_from is None else P[normal @ seen_from > -0.1]


def _rack(rng, yaw: float, seen_from: np.ndarray):
    """A rack as the cameras see it from one side: a plate, a post and a peg leaving the post 40° from
    vertical, the whole turned by ``yaw`` about the vertical; (points, the peg's base, the peg's direction)."""
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    post = _cylinder(rng, 20000, POST_R, np.array([0, 0, 0.97]), [0, 0, 1.0], 0.34, seen_from)
    d = np.array([0.0, -np.sin(np.radians(40)), np.cos(np.radians(40))])
    base = np.array([0, 0, 1.086])
    peg = _cylinder(rng, 6000, PEG_R, base, d, 0.183, seen_from)
    peg = peg[(peg - base) @ d > POST_R]  # the part outside the post
    post = post[~(np.linalg.norm((post - base) - np.outer((post - base) @ d, d), axis=1) < PEG_R)]
    plate = rng.uniform([-0.05, -0.05, 0.9715], [0.05, 0.05, 0.9715], (4000, 3))
    P = np.concatenate([post, peg, plate])
    P = P @ Rz.T + rng.normal(0, 0.0005, P.shape)  # half a millimetre of depth noise
    return P, Rz @ base, Rz @ d


def _handle_on(rng, base, d, along: float, near_post: bool = False):
    """A mug's handle hanging on the peg ``along`` metres from its base: a ring of 1.1 cm radius around the
    peg resting on its top; with ``near_post``, a body beside it that touches the post as well."""
    ring = _cylinder(rng, 800, 0.011, base + along * d, d, 0.008) + np.array([0, 0, 0.0024])
    if not near_post:
        return ring
    body = rng.uniform(-0.03, 0.03, (3000, 3)) + base + 0.04 * d + [0.0, 0.0, -0.06]  # ending 3 mm off the post
    body = body[np.linalg.norm((body - base)[:, :2], axis=1) > POST_R + 0.003]
    return np.concatenate([ring, body])


@pytest.mark.parametrize("seed", range(3))
def test_the_pegs_axis_is_fitted_to_the_racks_cloud(seed):
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-np.pi, np.pi)
    seen = np.r_[rng.normal(0, 1, 2), 0.3]
    A, base, d = _rack(rng, yaw, seen / np.linalg.norm(seen))
    axis = contact_cylinder(A, _handle_on(rng, base, d, 0.12, near_post=seed == 2))
    assert "refused" not in axis, axis
    assert abs(float(axis["direction"] @ d)) > np.cos(np.radians(1.0))
    off = axis["point"] - base
    assert np.linalg.norm(off - (off @ d) * d) < 0.0015  # on the peg's axis within 1.5 mm
    assert abs(axis["radius"] - PEG_R) < 0.0015 and axis["cover"] == 1.0  # the handle all around the peg


def test_an_object_resting_on_a_flat_plate_has_no_axis():
    rng = np.random.default_rng(0)
    plate = rng.uniform([-0.1, -0.1, 1.0], [0.1, 0.1, 1.0], (8000, 3))
    box = rng.uniform([-0.03, -0.03, 1.002], [0.03, 0.03, 1.06], (2000, 3))
    assert "refused" in contact_cylinder(plate, box)
    assert "refused" in contact_cylinder(plate, box + [1.0, 0, 0])  # nothing near the anchor at all


def _slab(rng, tilt_deg: float, wall: bool):
    """A slab's top as the cameras see it, tilted ``tilt_deg`` about x, with a wall rising from its back edge;
    (points, its unit normal)."""
    top = np.c_[rng.uniform(-0.15, 0.15, (8000, 2)), np.zeros(8000)]
    P = np.concatenate([top, np.c_[rng.uniform(-0.15, 0.15, 3000), np.full(3000, 0.075),
                                   rng.uniform(0, 0.3, 3000)]]) if wall else top
    c, s = np.cos(np.radians(tilt_deg)), np.sin(np.radians(tilt_deg))
    R = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return P @ R.T + [0.5, -0.4, 1.06] + rng.normal(0, 0.0005, P.shape), R[:, 2]


@pytest.mark.parametrize("tilt, wall", [(0.0, False), (0.0, True), (12.0, True)])
def test_the_slabs_normal_is_fitted_under_the_placed_object(tilt, wall):
    rng = np.random.default_rng(int(tilt))
    A, n = _slab(rng, tilt, wall)
    foot = np.array([0.03, 0.05, 0.0])  # a bottle 4 cm across 5 mm above the slab, 5 mm from the wall
    R = np.array([[1, 0, 0], [0, np.cos(np.radians(tilt)), -np.sin(np.radians(tilt))],
                  [0, np.sin(np.radians(tilt)), np.cos(np.radians(tilt))]])
    bottle = _cylinder(rng, 3000, 0.02, R @ foot + [0.5, -0.4, 1.06] + 0.005 * n, n, 0.2)
    axis = contact_plane(A, bottle)
    assert "refused" not in axis, axis
    assert axis["direction"] @ n > np.cos(np.radians(1.0))  # the slab's normal, pointing to the bottle
    off = axis["point"] - (R @ foot + [0.5, -0.4, 1.06])
    assert np.linalg.norm(off - (off @ n) * n) < 0.005  # through the middle of where it stands
    assert axis["residual"] < 0.001
    # a turn about it keeps every point's height over the true slab within a millimetre
    G = spin_about(axis, np.radians(60))
    moved = bottle @ G[:3, :3].T + G[:3, 3]
    assert np.abs((moved - bottle) @ n).max() < 0.001


def test_a_foot_at_the_slabs_edge_finds_its_top_not_a_plane_through_the_corner():
    """A bottle standing at the slab's front edge: the cameras see a strip of the top 1.5 cm deep and the slab's
    front face below it, 10 cm of it, four times as many points. The fit is the top within 1°, at its height,
    not a plane tilted through the edge that holds strips of both."""
    rng = np.random.default_rng(11)
    n_top, n_front = 400, 1600
    top = np.c_[rng.uniform(0.47, 0.53, n_top), rng.uniform(-0.44, -0.425, n_top), np.full(n_top, 1.06)]
    front = np.c_[rng.uniform(0.47, 0.53, n_front), np.full(n_front, -0.44), rng.uniform(0.96, 1.06, n_front)]
    A = np.concatenate([top, front]) + rng.normal(0, 0.0005, (n_top + n_front, 3))
    bottle = _cylinder(rng, 3000, 0.02, np.array([0.5, -0.43, 1.062]), [0, 0, 1.0], 0.2)
    axis = contact_plane(A, bottle)
    assert "refused" not in axis, axis
    assert axis["direction"][2] > np.cos(np.radians(1.0)) and abs(axis["point"][2] - 1.06) < 0.002


def test_a_wall_or_nothing_is_no_rest_surface():
    rng = np.random.default_rng(5)
    wall = np.c_[rng.uniform(-0.1, 0.1, 6000), np.zeros(6000), rng.uniform(0.0, 0.3, 6000)] + [0.5, 0.0, 1.0]
    beside = _cylinder(rng, 2000, 0.02, np.array([0.5, 0.012, 1.1]), [0, 0, 1.0], 0.1)  # its foot over the wall
    assert "faces up" in contact_plane(wall, beside)["refused"]
    assert "refused" in contact_plane(wall, beside + [0, 1.0, 0])  # nothing under it at all


@pytest.mark.parametrize("height", [-0.03, 0.03])
def test_a_place_inside_the_slab_or_above_it_finds_its_top(height):
    """A place predicted 3 cm into the slab (its foot among the slab's front and the wall) or 3 cm above it."""
    rng = np.random.default_rng(7)
    A, n = _slab(rng, 0.0, True)
    front = np.c_[rng.uniform(-0.15, 0.15, 2000), np.full(2000, -0.075), rng.uniform(-0.04, 0.0, 2000)]
    A = np.concatenate([A, front + [0.5, -0.4, 1.06]])
    bottle = _cylinder(rng, 3000, 0.02, np.array([0.5, -0.45, 1.06 + height]), [0, 0, 1.0], 0.2)  # by the edge
    axis = contact_plane(A, bottle)
    assert "refused" not in axis, axis
    assert axis["direction"] @ n > np.cos(np.radians(2.0)) and abs(axis["point"][2] - 1.06) < 0.002


def test_turns_keep_the_object_on_the_peg_and_come_smaller_first():
    rng = np.random.default_rng(3)
    axis = {"point": np.array([0.6, 0.2, 1.1]), "direction": np.array([0.0, -0.64, 0.77])}
    axis["direction"] /= np.linalg.norm(axis["direction"])
    T = np.eye(4)
    T[:3, 3] = [0.55, 0.1, 1.2]
    turns = place_turns(T, axis)
    assert turns[0][0] == 0.0 and turns[0][1] is T  # the prediction first, as it is
    degs = [deg for deg, _ in turns[1:]]
    assert len(degs) == 2 * len(PLACE_TURNS_DEG) - (180 in PLACE_TURNS_DEG)  # 180 once: +180 is -180
    assert sorted(set(np.abs(degs))) == sorted(PLACE_TURNS_DEG) and len(set(degs)) == len(degs)
    assert [abs(d) for d in degs] == sorted(abs(d) for d in degs)
    k, X = axis["direction"], rng.normal(0, 0.05, (50, 3)) + axis["point"]

    def along_and_off(P):
        rel = P - axis["point"]
        return rel @ k, np.linalg.norm(rel - np.outer(rel @ k, k), axis=1)

    for deg, G in turns:
        moved = X @ (G @ np.linalg.inv(T))[:3, :3].T + (G @ np.linalg.inv(T))[:3, 3]
        for a, b in zip(along_and_off(moved), along_and_off(X)):  # every point keeps its place along the peg
            np.testing.assert_allclose(a, b, atol=1e-12)
        np.testing.assert_allclose(G, spin_about(axis, np.radians(deg)) @ T, atol=1e-12)
    assert len(place_turns(T, None)) == 1 and len(place_turns(T, {**axis, "refused": "why"})) == 1


def _attempts(kinds: dict):
    """An attempt whose outcome is ``kinds[turn]`` (the turn read back from the goal), default the first's."""
    seen = []

    def attempt(goal):
        seen.append(goal)
        turn = next(deg for deg, G in place_turns(np.eye(4), AXIS) if np.allclose(G, goal))
        return kinds.get(turn, kinds[0.0]), f"plan {turn}"
    return attempt, seen


AXIS = {"point": np.array([0.6, 0.2, 1.1]), "direction": np.array([0.0, 0.0, 1.0]), "radius": 0.009}


def test_the_first_turn_the_arm_can_carry_to_is_chosen():
    attempt, seen = _attempts({0.0: "arm_collision", 15.0: "unreachable", -15.0: "success"})
    goal, planned, rec = choose_place_turn(np.eye(4), AXIS, attempt)
    assert rec["chosen_deg"] == -15.0 and planned == "plan -15.0" and len(seen) == 3
    np.testing.assert_allclose(goal, spin_about(AXIS, np.radians(-15)))
    assert [t["kind"] for t in rec["tried"]] == ["arm_collision", "unreachable", "success"]


def test_a_carry_the_prediction_can_make_is_made_and_no_turn_is_tried():
    attempt, seen = _attempts({0.0: "success"})
    goal, planned, rec = choose_place_turn(np.eye(4), AXIS, attempt)
    assert goal is not None and np.array_equal(goal, np.eye(4)) and len(seen) == 1 and rec["chosen_deg"] == 0.0


@pytest.mark.parametrize("kind", ["start_in_collision", "arm_no_path"])
def test_a_failure_no_turn_can_mend_stops_the_tries(kind):
    assert kind not in PLACE_RETRY
    attempt, seen = _attempts({0.0: kind})
    goal, planned, rec = choose_place_turn(np.eye(4), AXIS, attempt)
    assert len(seen) == 1 and planned == "plan 0.0" and rec["chosen_deg"] is None


def test_when_no_turn_succeeds_the_predictions_own_failure_is_kept():
    attempt, seen = _attempts({0.0: "unreachable", 90.0: "arm_no_path"})  # every other turn: unreachable
    goal, planned, rec = choose_place_turn(np.eye(4), AXIS, attempt)
    assert np.array_equal(goal, np.eye(4)) and planned == "plan 0.0" and rec["chosen_deg"] is None
    assert [t["turn_deg"] for t in rec["tried"]][-1] == 90.0 and len(seen) == len(rec["tried"])
    _, _, no_axis = choose_place_turn(np.eye(4), None, _attempts({0.0: "unreachable"})[0])
    assert len(no_axis["tried"]) == 1  # without an axis only the prediction is tried
