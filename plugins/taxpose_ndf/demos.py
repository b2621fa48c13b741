"""Demonstrations: the gripper around a rim (or a bottle's side), a mug on the peg, a bowl or bottle on the slab.

Targets are computed from each instance's known geometry (``geometry.json``; estimated from the mesh for a
real one) and a demo is kept only if it passes the evaluation's own physics check (:mod:`taxpose_ndf.checks`).
Clouds are recorded in world frame in the task pose, so each demo's cross-pose is the identity.
Demo ``i`` of a dataset tries the seeds ``demo_seed(seed, i, attempt)`` for attempt = 0, 1, ... and stores
the one that passed: ``make_demo(..., seed=demo.seed)`` remakes it alone.
"""

from __future__ import annotations

import numpy as np

from taxpose_cli.geometry import apply_transform

from taxpose_ndf.checks import rot_z, run_grasp, run_place, sample_start, start_object
from taxpose_ndf.robot import GRASP_OFFSET
from taxpose_ndf.scene import (CLOUD_POINTS, DEFAULT_PROTOCOL, PEG_DIR, PEG_RADIUS, PEG_TIP, SLAB_CENTRE, SLAB_TOP, pose,
                               sample_cloud)

ANCHOR = {"mug": "rack", "bowl": "slab", "bottle": "slab"}
MAX_ATTEMPTS = 25
BOTTLE_APPROACH = (0.0, -1.0, 0.0)  # world: the hand on the +y side (an approach from the robot is out of reach)
BOWL_RADIAL = (-1.0, 0.0, 0.0)  # world: the rim point facing the robot


def demo_seed(seed: int, index: int, attempt: int) -> int:
    return int(np.random.SeedSequence([seed, index, attempt]).generate_state(1)[0] & 0x7FFFFFFF)


def estimate_geometry(asset) -> dict:
    """Rough features of a real mesh (upright frame, normalised units): axis, rim, handle, body."""
    import trimesh

    from taxpose_ndf.objects import UPRIGHT_R

    v = np.asarray(trimesh.load(asset.visual, force="mesh", process=False).vertices) @ UPRIGHT_R.T
    lo, hi = v.min(0), v.max(0)
    height = hi[2] - lo[2]
    base = v[v[:, 2] < lo[2] + 0.04 * height]
    axis = (base[:, :2].min(0) + base[:, :2].max(0)) / 2
    radial = np.linalg.norm(v[:, :2] - axis, axis=1)
    top = radial[v[:, 2] > hi[2] - 0.03 * height]
    g = {"category": asset.category, "axis_xy": axis.tolist(), "bottom_z": float(lo[2]), "top_z": float(hi[2]),
         "rim_outer_radius": float(np.percentile(top, 90)), "height": float(height)}
    g["rim_inner_radius"] = float(max(np.percentile(top, 5), 0.8 * g["rim_outer_radius"]))
    if asset.category == "mug":
        body_r = np.percentile(radial[v[:, 2] < lo[2] + 0.5 * height], 60)
        handle = v[radial > 1.15 * body_r]
        if len(handle):
            d = handle[:, :2].mean(0) - axis
            d = np.r_[d / max(np.linalg.norm(d), 1e-9), 0.0]
            n = np.cross([0, 0, 1.0], d)
            rt = max(np.ptp(handle @ n) / 2, 0.005)  # the tube's radius
            far = (handle[:, :2] - axis) @ d[:2]
            r_far = far.max() - 2 * rt
            z = float(np.median(handle[:, 2]))
            g.update(handle_normal=n.tolist(),
                     handle_centre=[*(axis + d[:2] * (body_r + r_far) / 2), z],
                     handle_far=[*(axis + d[:2] * r_far), z])
    if asset.category == "bottle":
        g["body_radius"] = rb = float(np.percentile(radial[v[:, 2] < lo[2] + 0.5 * height], 95))
        g["body_height"] = float(v[radial > 0.9 * rb, 2].max() - lo[2])
    return g


def place_target(asset, geometry: dict, scale: float, rng: np.random.Generator,
                 protocol: str = DEFAULT_PROTOCOL) -> np.ndarray:
    """The object's upright-frame pose (world) in its place demo (a bowl or bottle on ``protocol``'s slab)."""
    s = scale
    if asset.category == "mug":
        axis = np.r_[geometry["axis_xy"], 0.0]
        hd = np.array(geometry["handle_centre"]) - axis
        hd[2] = 0.0
        hd /= np.linalg.norm(hd)
        n = np.cross([0, 0, 1.0], hd)
        # hanging: the opening's axis along the peg, the body below it (its handle direction the most upward
        # direction perpendicular to the peg), the mug's mouth toward −x, facing the robot, so that the hand
        # holding the rim can reach the pose (mouth toward +x puts the hand ~15 cm out of the Panda's reach)
        up = np.array([0, 0, 1.0]) - PEG_DIR[2] * PEG_DIR
        up /= np.linalg.norm(up)
        R = np.stack([up, -PEG_DIR, np.cross(up, -PEG_DIR)], 1) @ np.stack([hd, n, [0, 0, 1.0]], 1).T
        on_axis = PEG_TIP - rng.uniform(0.05, 0.08) * PEG_DIR
        # the opening's far inner edge rests on the peg (1 mm above it)
        t = on_axis + up * (PEG_RADIUS + 0.001) - R @ (s * np.array(geometry["handle_far"]))
        return pose(R, t)
    R = rot_z(rng.uniform(-np.pi, np.pi))  # upright on the slab, any yaw
    xy = np.array(SLAB_CENTRE[protocol]) + rng.uniform(-0.03, 0.03, 2) * [1.0, 0.3]
    t = np.r_[xy, SLAB_TOP[protocol] + 0.001 - s * asset.lo[2]] - R @ (s * np.r_[geometry["axis_xy"], 0.0])
    return pose(R, t)


def grasp_target(asset, geometry: dict, scale: float, T_obj: np.ndarray) -> np.ndarray:
    """The open hand's pose (world) in a grasp demo: across the rim opposite the handle (mug), across the
    rim on the robot's side (bowl), or around the body, approaching along -y (bottle)."""
    s, R_o, t_o = scale, T_obj[:3, :3], T_obj[:3, 3]
    axis = np.r_[geometry["axis_xy"], 0.0]
    if asset.category == "bottle":
        centre = R_o @ (s * np.r_[geometry["axis_xy"], geometry["bottom_z"] + 0.6 * geometry["body_height"]]) + t_o
        # the fingers close (the hand's y) across the body, perpendicular to its axis and to the approach.
        # Upright (every demo) the approach is BOTTLE_APPROACH, horizontal, the same in every demo (the body is
        # symmetric); a bottle lying along it (an arbitrary start) is approached from above: whichever of the
        # two is more across its axis
        axis = R_o[:, 2]
        a = max((np.array(BOTTLE_APPROACH), np.array([0.0, 0.0, -1.0])),
                key=lambda d: np.linalg.norm(np.cross(axis, d)) + 1e-6 * (d[2] == 0))
        y = np.cross(axis, a)
        y /= np.linalg.norm(y)
        grasp = centre - a * 0.2 * s * geometry["body_radius"]
        R = np.stack([np.cross(y, a), y, a], 1)
    else:
        if asset.category == "mug":
            radial = -(np.array(geometry["handle_centre"]) - axis)
            radial[2] = 0.0
        else:  # the rim point on the robot's side (the bowl is symmetric), in the object's frame
            radial = R_o.T @ np.array(BOWL_RADIAL)
            radial[2] = 0.0
        radial /= np.linalg.norm(radial)
        r_mid = (geometry["rim_outer_radius"] + geometry["rim_inner_radius"]) / 2
        depth = 0.012 if asset.category == "mug" else 0.010
        if "inner_depth" in geometry:  # a shallow plate: the fingertips (~1 cm below) stay above its floor
            depth = min(depth, s * geometry["inner_depth"] - 0.011)
        p_obj = s * (axis + r_mid * radial + [0, 0, geometry["top_z"]]) - [0, 0, depth]
        z = -np.array([0, 0, 1.0])
        R = R_o @ np.stack([np.cross(radial, z), radial, z], 1)
        grasp = R_o @ p_obj + t_o
    return pose(R, grasp - GRASP_OFFSET * R[:, 2])


GRIPPER_VIEWS = ("parked", "grasp")


def make_demo(scene, library, phase: str, seed: int, split: str = "train", gripper_view: str = "parked"):
    """One demo from ``seed``, or (None, why) if it fails its check. ``scene`` matches the category.

    ``gripper_view`` (grasp demos): where the cameras see the gripper. "parked": both clouds are captured
    with the hand at its parked pose, as the evaluation sees them before it predicts, and the gripper's cloud
    is moved rigidly with the hand to the grasp pose; "grasp": captured with the open hand at the grasp pose
    (the cameras then see other sides of the hand than the evaluation does: a side grasp, as of a bottle, is
    seen from a view the evaluation never shows, and the object is partly hidden behind the fingers).
    """
    from taxpose_cli.dataset import Demo

    rng = np.random.default_rng(seed)
    category = library.category
    instance = library.ids(split)[rng.integers(len(library.ids(split)))]
    asset = library.get(instance)
    geometry = asset.geometry or estimate_geometry(asset)
    start = sample_start(category, "upright", rng)
    scene.reset()
    p = scene.p
    if phase == "place":
        if category == "mug" and "handle_far" not in geometry:
            return None, "no handle found"
        T = place_target(asset, geometry, start.scale, rng, scene.protocol)
        scene.add_object(asset, start.scale, T)
        clouds = scene.capture()
        if min(len(clouds["object"]), len(clouds["anchor"])) < CLOUD_POINTS:
            return None, "too few points"
        result = run_place(scene, T, category)
        if not (result.strict and result.penetration < 1e-3):
            return None, f"place check failed ({result.kind()}, strict {result.strict})"
        action, anchor = clouds["object"], clouds["anchor"]
        ids = (instance, ANCHOR[category])
        scales = (start.scale, 1.0)
    else:
        if gripper_view not in GRIPPER_VIEWS:
            raise ValueError(f"gripper view {gripper_view!r}; expected one of {', '.join(GRIPPER_VIEWS)}")
        start_object(scene, asset, start)
        parked = scene.capture() if gripper_view == "parked" else None
        H0 = scene.robot.hand_pose()
        T_hand = grasp_target(asset, geometry, start.scale, scene.object_pose())
        state = p.saveState(physicsClientId=scene.cid)
        if scene.robot.teleport(T_hand) > 2e-3:
            return None, "grasp pose out of reach"
        if scene.robot.collides(scene.object) or scene.robot.collides(scene.table):
            return None, "open gripper collides at the grasp pose"
        if parked is None:
            clouds = scene.capture()
        else:  # the parked views, the gripper's moved with the hand from H0 to T_hand
            M = T_hand @ np.linalg.inv(H0)
            clouds = {**parked, "gripper": apply_transform(M, parked["gripper"])}
        if len(clouds["object"]) < CLOUD_POINTS or len(clouds["gripper"]) < 64:
            return None, "too few points"
        p.restoreState(state, physicsClientId=scene.cid)
        scene.robot.park()
        result = run_grasp(scene, T_hand)
        if not (result.grasp and result.lift):
            return None, f"grasp check failed (grasp {result.grasp}, lift {result.lift})"
        action, anchor = clouds["gripper"], clouds["object"]
        ids = ("panda_gripper", instance)
        scales = (1.0, start.scale)
    demo = Demo(sample_cloud(action, CLOUD_POINTS, rng), sample_cloud(anchor, CLOUD_POINTS, rng),
                action_id=ids[0], anchor_id=ids[1], action_scale=scales[0], anchor_scale=scales[1],
                seed=int(seed))
    return demo, "ok"
