"""What a trial and a demo share: the start-pose sampling and the physics checks of grasp and place.

Protocol ``ndf-original-v1`` (the original's ``evaluate_ndf.py`` and ``eval_gen_utils.py``):
- arbitrary start: roll, pitch, yaw ~ U(-60°, 60°) (bowl, bottle: yaw 0) as extrinsic xyz Euler angles give
  the orientation of the MESH FILE's frame (y up, as ShapeNet), with no upright rotation first; then a world
  yaw ~ U(-180°, 180°) about the object's position; held there (z = 1.15) by a fixed world constraint. The
  object's up axis starts 30°–150° from vertical (cos tilt = sin(roll) cos(pitch)), 90° on average.
- grasp: pre-grasp 0.10 m back along the approach axis, move in with the robot-object and robot-table
  collisions off, turn robot-object collisions on, wait 0.8 s, close the fingers (velocity control, force 50,
  0.2 s), remove the mid-air hold, wait 0.8 s, turn the object-table collisions off, wait 0.8 s: success if a
  finger pad is within 2 mm of the object (``object_is_still_grasped``): the fingers alone hold it.
  Then (not part of Grasp) the lift: 0.15 m up, still within 2 mm and raised > 0.075 m.
Protocol ``taxpose-v0-easy`` (the earlier one): the arbitrary angles applied to the upright frame (tilt
0°–75°); the fingers close with collisions on, and a pad within 2 mm right after closing counts, while the
hold or the table still carries the object.
Place (both) = teleport (object-table collisions off), 480 steps, success if the object touches the rack or
slab; the penetration at the moment of teleport is recorded; the strict figure asks that a mug still hangs on
the peg, a bowl or bottle stands upright on the slab.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from taxpose_ndf.scene import (DEFAULT_PROTOCOL, DROP_Z, PEG_BASE, PEG_DIR, PEG_LENGTH, PEG_RADIUS, POST_RADIUS,
                               PROTOCOLS, pose)

START = {  # x range, y range, scale range
    "mug": ((0.475, 0.5), (-0.275, 0.0), (0.175, 0.35)),
    "bowl": ((0.35, 0.475), (-0.05, 0.15), (0.15, 0.325)),
    "bottle": ((0.225, 0.325), (-0.05, 0.15), (0.2, 0.35)),
}
SETTLE_STEPS, PLACE_STEPS, PRE_GRASP, LIFT = 360, 480, 0.10, 0.15
APPROACH_STEPS, LIFT_STEPS = 120, 240
WAIT_STEPS, CLOSE_STEPS_V1 = 192, 48  # ndf-original-v1: each of its three 0.8 s waits; the 0.2 s close
# The original closes at -1 m/s with force 50; at 240 Hz that is 4 mm a step, past a 3 mm bowl wall, so here
# each finger closes at 0.25 m/s: the 8 cm opening is closed within the same 0.2 s, 1 mm a step.
CLOSE_SPEED_V1 = 0.25
TILT_BINS = tuple(range(0, 181, 30))  # start-tilt bins (degrees): 0-30, 30-60, ..., 150-180
PENETRATES = 0.01  # a failed place that started this deep in the anchor is counted as "penetrates"


def euler_xyz(roll: float, pitch: float, yaw: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix()


def rot_z(a: float) -> np.ndarray:
    return euler_xyz(0.0, 0.0, a)


@dataclass
class Start:
    """A sampled start: scale and the object's upright-frame pose (held in mid-air when ``held``)."""

    scale: float
    T: np.ndarray
    held: bool


def sample_start(category: str, mode: str, rng: np.random.Generator, protocol: str = DEFAULT_PROTOCOL) -> Start:
    """Upright: a random yaw, dropped from z = 1.15 (then settled). Arbitrary: roll, pitch, yaw in
    ±60° (bowl, bottle: yaw 0) then a random world yaw, held at z = 1.15; ndf-original-v1 applies the angles
    to the mesh file's frame (y up), taxpose-v0-easy to the upright frame (module doc)."""
    from taxpose_ndf.objects import UPRIGHT_R

    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    (x0, x1), (y0, y1), (s0, s1) = START[category]
    x, y, s = rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(s0, s1)
    if mode == "upright":
        R = rot_z(rng.uniform(-np.pi, np.pi))
    else:
        roll, pitch, yaw = rng.uniform(-np.pi / 3, np.pi / 3, 3)
        if category != "mug":
            yaw = 0.0
        R = rot_z(rng.uniform(-np.pi, np.pi)) @ euler_xyz(roll, pitch, yaw)
        if protocol == "ndf-original-v1":  # R is the file frame's orientation: the upright frame's is R Rx(90°)^T
            R = R @ UPRIGHT_R.T
    return Start(float(s), pose(R, [x, y, DROP_Z]), mode != "upright")


def start_tilt_deg(T: np.ndarray) -> float:
    """The angle (degrees) between the object's own up axis (its upright frame's z, the file's y) and world +z."""
    return float(np.degrees(np.arccos(np.clip(np.asarray(T)[2, 2], -1.0, 1.0))))


def tilt_bin(tilt_deg: float) -> str:
    """The name of the 30° start-tilt bin holding ``tilt_deg`` ("0-30", ..., "150-180")."""
    k = min(int(tilt_deg // 30), len(TILT_BINS) - 2)
    return f"{TILT_BINS[k]}-{TILT_BINS[k + 1]}"


def start_object(scene, asset, start: Start) -> int | None:
    """Add the object at ``start``; settle it (upright) or hold it with a fixed constraint (returned)."""
    p = scene.p
    scene.add_object(asset, start.scale, start.T)
    if not start.held:
        scene.step(SETTLE_STEPS)
        return None
    pos, quat = p.getBasePositionAndOrientation(scene.object, physicsClientId=scene.cid)
    cid = p.createConstraint(scene.object, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos,
                             childFrameOrientation=quat, physicsClientId=scene.cid)
    p.changeConstraint(cid, maxForce=1000.0, physicsClientId=scene.cid)
    return cid


@dataclass
class GraspResult:
    grasp: bool  # the protocol's check (ndf-original-v1: a pad within 2 mm once the fingers alone hold it)
    lift: bool  # grasp, then still held and raised after a 0.15 m lift
    ik_error: float  # hand pose error at the pre-grasp (m + 0.1 rad)

    def to_dict(self) -> dict:
        return asdict(self)


def pre_grasp_pose(T_hand: np.ndarray) -> np.ndarray:
    """The hand PRE_GRASP back along its approach axis from ``T_hand``, where the approach starts."""
    T_pre = T_hand.copy()
    T_pre[:3, 3] -= PRE_GRASP * T_hand[:3, 2]
    return T_pre


def run_grasp(scene, T_hand: np.ndarray, constraint: int | None = None) -> GraspResult:
    """Pre-grasp, approach, close, check (the sequence of ``scene.protocol``, module doc); then lift."""
    robot, p = scene.robot, scene.p
    err = robot.teleport(pre_grasp_pose(T_hand))
    if scene.protocol == "taxpose-v0-easy":
        robot.move_to(T_hand, APPROACH_STEPS, scene)
        robot.close(scene)
        grasp = robot.pads_near(scene.object, 0.002)
        if constraint is not None:
            p.removeConstraint(constraint, physicsClientId=scene.cid)
    else:
        _robot_collisions(scene, False)
        robot.move_to(T_hand, APPROACH_STEPS, scene)
        _robot_collisions(scene, True, table=False)
        robot.hold_still()
        scene.step(WAIT_STEPS)
        robot.close(scene, CLOSE_STEPS_V1, CLOSE_SPEED_V1)
        if constraint is not None:
            p.removeConstraint(constraint, physicsClientId=scene.cid)
        scene.step(WAIT_STEPS)
        p.setCollisionFilterPair(scene.object, scene.table, -1, -1, 0, physicsClientId=scene.cid)
        scene.step(WAIT_STEPS)
        grasp = robot.pads_near(scene.object, 0.002)
    z0 = scene.object_pose()[2, 3]
    T_up = robot.hand_pose()
    T_up[2, 3] += LIFT
    robot.move_to(T_up, LIFT_STEPS, scene)
    lifted = scene.object_pose()[2, 3] - z0 > 0.5 * LIFT
    lift = bool(grasp and lifted and robot.pads_near(scene.object, 0.002))
    if scene.protocol != "taxpose-v0-easy":  # back to the scene's normal collisions for what follows
        p.setCollisionFilterPair(scene.object, scene.table, -1, -1, 1, physicsClientId=scene.cid)
        _robot_collisions(scene, True)
    return GraspResult(bool(grasp), lift, float(err))


def _robot_collisions(scene, on: bool, table: bool = True) -> None:
    """Turn the collisions between every robot link and the object (and, with ``table``, the table's base
    and its rack/slab link) on or off, as the original does around its approach."""
    p, c = scene.p, scene.cid
    for link in range(-1, p.getNumJoints(scene.robot.body, physicsClientId=c)):
        p.setCollisionFilterPair(scene.robot.body, scene.object, link, -1, int(on), physicsClientId=c)
        if table:
            for table_link in (-1, 0):
                p.setCollisionFilterPair(scene.robot.body, scene.table, link, table_link, int(on), physicsClientId=c)


@dataclass
class PlaceResult:
    place: bool  # touches the rack or slab after 480 steps (the protocol's figure)
    strict: bool  # mug: hangs on the peg; bowl, bottle: upright on the slab, off the table and floor
    penetration: float  # deepest penetration into the anchor at the teleport (m)
    touched: bool  # touched the anchor at some moment

    def to_dict(self) -> dict:
        return asdict(self)

    def kind(self) -> str:
        """success, penetrates (a failure starting inside the anchor), falls (touched, then fell off),
        misses (never touched it: for a mug, the handle missed the peg)."""
        if self.place:
            return "success"
        if self.penetration >= PENETRATES:
            return "penetrates"
        return "falls" if self.touched else "misses"


def run_place(scene, T_world: np.ndarray, category: str) -> PlaceResult:
    """Teleport the (free) object to ``T_world`` with the robot parked, simulate, check."""
    p = scene.p
    scene.robot.park()
    p.setCollisionFilterPair(scene.object, scene.table, -1, -1, 0, physicsClientId=scene.cid)
    for link in range(p.getNumJoints(scene.robot.body, physicsClientId=scene.cid)):
        p.setCollisionFilterPair(scene.object, scene.robot.body, -1, link, 0, physicsClientId=scene.cid)
    scene.set_object_pose(T_world)
    p.performCollisionDetection(physicsClientId=scene.cid)
    depth = scene.penetration()
    touched = False
    for k in range(PLACE_STEPS // 20):
        scene.step(20)
        touched = touched or bool(scene.touching_anchor(0.001))
    place = bool(scene.touching_anchor(0.001))
    return PlaceResult(place, place and strict_place(scene, category), float(depth), touched or place)


def on_peg(q: np.ndarray, tol: float = 0.002) -> bool:
    """Whether a world point lies on the exposed peg's surface."""
    v = np.asarray(q) - PEG_BASE
    along = v @ PEG_DIR
    radial = np.linalg.norm(v - along * PEG_DIR)
    return POST_RADIUS < along <= PEG_LENGTH + tol and abs(radial - PEG_RADIUS) < tol


def strict_place(scene, category: str) -> bool:
    contacts = scene.touching_anchor(0.002)
    if category == "mug":
        return any(on_peg(c[6]) for c in contacts)
    T = scene.object_pose()
    upright = T[2, 2] > np.cos(np.radians(20))
    on_top = any(c[6][2] > scene.slab_top - 0.003 for c in contacts)
    off_table = not scene.touching(scene.table, -1, 0.002) and not scene.touching(scene.plane, -1, 0.002)
    return bool(upright and on_top and off_table)
