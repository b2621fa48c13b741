"""The Franka Panda of pybullet_data, base fixed at (0, 0, 1): hand poses, IK (one pose, every configuration
of a pose, a chain of poses followed continuously), approach, close, lift.

Hand poses are 4x4 world transforms of the ``panda_hand`` link frame (column vectors): its z axis is the
approach direction, its y axis the direction the fingers open along; the grasp frame is 0.105 m beyond the
hand along z. Motions are step-based: Cartesian waypoints, IK per waypoint, joint position control.
"""

from __future__ import annotations

import numpy as np

from taxpose_cli.geometry import matrix_of, pose, quat_of, rotation_angle

ARM = tuple(range(7))
HAND, FINGERS = 8, (9, 10)
GRASP_OFFSET = 0.105  # grasp frame, along the hand's z axis
FINGER_OPEN = 0.04
CLOSE_FORCE, CLOSE_STEPS = 50.0, 192  # velocity control, 0.8 s
LOWER = [-2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -0.0873, -2.9671]
UPPER = [2.9671, 1.8326, 2.9671, 0.0, 2.9671, 3.8223, 2.9671]
REST = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
SEEDS = [[0.0, 0.2, 0.0, -2.6, 0.0, 2.9, q7] for q7 in (-2.2, -0.8, 0.8, 2.2)] + [
    [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, q7] for q7 in (-2.2, 2.2)]
# The parked hand: pointing down, fingers along world x, above the scene's back-left corner, in view of
# all four cameras (its cloud is the grasp task's action cloud at evaluation).
PARK_HAND = np.array([[0.0, 1.0, 0.0, 0.35], [1.0, 0.0, 0.0, 0.32], [0.0, 0.0, -1.0, 1.36], [0, 0, 0, 1]])


class Robot:
    GRIPPER_LINKS = (HAND, *FINGERS)

    def __init__(self, p, cid: int, urdf: str):
        self.p, self.cid = p, cid
        self.body = p.loadURDF(urdf, [0, 0, 1], useFixedBase=True, physicsClientId=cid)
        for f in FINGERS:
            # stiffer pads than the URDF's soft contact (30000 N/m), which lets the fingers sink into the object
            p.changeDynamics(self.body, f, lateralFriction=1.0, contactStiffness=1e6, contactDamping=1e3,
                             physicsClientId=cid)
        self.park()

    # -- state ------------------------------------------------------------------------------------
    def joints(self) -> np.ndarray:
        return np.array([s[0] for s in self.p.getJointStates(self.body, ARM, physicsClientId=self.cid)])

    def set_joints(self, q, fingers: float | None = FINGER_OPEN) -> None:
        p = self.p
        for j, v in zip(ARM, q):
            p.resetJointState(self.body, j, v, 0.0, physicsClientId=self.cid)
        p.setJointMotorControlArray(self.body, ARM, p.POSITION_CONTROL, targetPositions=list(q),
                                    forces=[240.0] * 7, physicsClientId=self.cid)
        if fingers is not None:
            for f in FINGERS:
                p.resetJointState(self.body, f, fingers, 0.0, physicsClientId=self.cid)
            p.setJointMotorControlArray(self.body, FINGERS, p.POSITION_CONTROL, targetPositions=[fingers] * 2,
                                        forces=[CLOSE_FORCE] * 2, physicsClientId=self.cid)

    def hand_pose(self) -> np.ndarray:
        s = self.p.getLinkState(self.body, HAND, computeForwardKinematics=True, physicsClientId=self.cid)
        return pose(matrix_of(s[5]), s[4])

    # -- kinematics -------------------------------------------------------------------------------
    def ik(self, T_hand: np.ndarray, iterations: int = 12, restarts: bool = True) -> tuple[np.ndarray, float]:
        """Joint angles putting the hand at ``T_hand``, from the current state and, if that does not converge,
        from a few fixed seeds; error = position metres + 0.1 × rotation radians. The state is left at the
        best solution."""
        best_q, best = self.ik_from(self.joints(), T_hand, iterations)
        for seed in (SEEDS if restarts and best > 1e-3 else ()):
            q, err = self.ik_from(np.array(seed), T_hand, iterations)
            if err < best:
                best_q, best = q, err
            if best < 1e-4:
                break
        self.set_joints(best_q, fingers=None)
        return best_q, best

    def ik_from(self, q0: np.ndarray, T_hand: np.ndarray, iterations: int) -> tuple[np.ndarray, float]:
        """Up to ``iterations`` rounds of PyBullet's IK (null space drawn to REST) from ``q0``: (q, error in
        m + 0.1 rad). Kinematic: the arm is left at q."""
        p, target, quat = self.p, T_hand[:3, 3].tolist(), quat_of(T_hand[:3, :3])
        self.set_joints(q0, fingers=None)
        q, err = q0, np.inf
        for _ in range(iterations):
            sol = p.calculateInverseKinematics(self.body, HAND, target, quat, LOWER, UPPER,
                                               [u - l for l, u in zip(LOWER, UPPER)], REST,
                                               maxNumIterations=100, residualThreshold=1e-6,
                                               physicsClientId=self.cid)
            q = np.clip(np.array(sol[:7]), LOWER, UPPER)
            self.set_joints(q, fingers=None)
            err = pose_error(self.hand_pose(), T_hand)
            if err < 1e-4:
                break
        return q, err

    def solve(self, T_hand: np.ndarray, q0: np.ndarray, rest: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """IK for the hand at ``T_hand`` from ``q0`` (7,): a few iterations with the null space drawn to ``rest``
        (7,), then plain ones (PyBullet's null-space solution is only a few mm accurate): (q, error in
        m + 0.1 rad). Kinematic: the arm is left at q."""
        p = self.p
        q = np.asarray(q0, dtype=float)
        if rest is not None:
            # the null space needs lists over all 9 movable joints (arm + fingers), or PyBullet ignores them
            lower, upper = [*LOWER, 0.0, 0.0], [*UPPER, FINGER_OPEN, FINGER_OPEN]
            ranges = [u - lo for lo, u in zip(lower, upper)]
            self.set_joints(q, fingers=None)
            for _ in range(4):
                sol = p.calculateInverseKinematics(self.body, HAND, T_hand[:3, 3].tolist(), quat_of(T_hand[:3, :3]),
                                                   lower, upper, ranges, [*map(float, rest), 0.0, 0.0],
                                                   maxNumIterations=100, residualThreshold=1e-6,
                                                   physicsClientId=self.cid)
                q = np.clip(np.array(sol[:7]), LOWER, UPPER)
                self.set_joints(q, fingers=None)
        q, err = self.ik_from(q, T_hand, 8)
        return q, float(err)

    def configurations(self, T_hand: np.ndarray, q_now: np.ndarray, extra_seeds: int = 12
                       ) -> tuple[list[np.ndarray], float]:
        """The distinct configurations (7,) found for the hand at ``T_hand`` from ``q_now``, the robot's
        IK seeds and ``extra_seeds`` fixed random ones, nearest to ``q_now`` first (max joint difference); and
        the least IK error found (m + 0.1 rad: over 1 mm, the pose is out of reach). Kinematic."""
        extra = np.random.default_rng(0).uniform(LOWER, UPPER, (extra_seeds, 7))  # the same every call
        ends, least = [], np.inf
        for seed in [q_now, *map(np.array, SEEDS), *extra]:
            q, err = self.solve(T_hand, seed)
            least = min(least, err)
            if err < 1e-3 and not any(np.abs(q - e).max() < 1e-2 for e in ends):
                ends.append(q)
        return sorted(ends, key=lambda e: float(np.abs(e - q_now).max())), float(least)

    def follow(self, hands: list[np.ndarray], q_start: np.ndarray, end: np.ndarray | None, jump: float):
        """Solve the hand poses one after the other from ``q_start``: each from the straight joint-space line
        toward ``end`` (drawn to it) or, where that lands more than ``jump`` rad from the previous solution (or
        with no ``end``), from the previous solution. (qs, errors); a jump counts as an error of 1. Kinematic."""
        qs, errors, prev = [], [], q_start
        for k, H in enumerate(hands):
            q, err = None, np.inf
            if end is not None:
                line = q_start + (k + 1) / len(hands) * (end - q_start)
                q, err = self.solve(H, line, line)
            if q is None or np.abs(q - prev).max() > jump or err > 1e-3:
                q2, err2 = self.solve(H, prev)
                if q is None or err2 < err or np.abs(q - prev).max() > jump:
                    q, err = q2, err2
            if np.abs(q - prev).max() > jump:
                err = max(err, 1.0)  # the arm would swing through the scene
            qs.append(q)
            errors.append(err)
            prev = q
        return qs, errors

    def teleport(self, T_hand: np.ndarray, fingers: float = FINGER_OPEN) -> float:
        """Put the arm (no physics) so the hand is at ``T_hand``; returns the IK error."""
        q, err = self.ik(T_hand)
        self.set_joints(q, fingers)
        return err

    def park(self) -> None:
        if not hasattr(Robot, "_park_q"):
            self.set_joints(REST)
            Robot._park_q, _ = self.ik(PARK_HAND, 30)
        self.set_joints(Robot._park_q)

    # -- motions ----------------------------------------------------------------------------------
    def move_to(self, T_hand: np.ndarray, steps: int, scene, waypoints: int = 20) -> float:
        """Move the hand along a straight line (and slerp) to ``T_hand`` in ``steps`` simulation steps."""
        from scipy.spatial.transform import Rotation, Slerp

        p = self.p
        start = self.hand_pose()
        slerp = Slerp([0, 1], Rotation.from_matrix([start[:3, :3], T_hand[:3, :3]]))
        per = max(1, steps // waypoints)
        for k in range(1, waypoints + 1):
            s = k / waypoints
            T = np.eye(4)
            T[:3, :3] = slerp([s]).as_matrix()[0]
            T[:3, 3] = (1 - s) * start[:3, 3] + s * T_hand[:3, 3]
            saved = self.save_state()
            q_k, _ = self.ik(T, 4, restarts=False)
            self.restore_state(saved)  # IK moved the joints kinematically: put them back, then drive there
            p.setJointMotorControlArray(self.body, ARM, p.POSITION_CONTROL, targetPositions=list(q_k),
                                        forces=[240.0] * 7, positionGains=[0.3] * 7, physicsClientId=self.cid)
            scene.step(per)
        scene.step(max(0, steps - per * waypoints))
        return pose_error(self.hand_pose(), T_hand)

    def save_state(self):
        return [s[:2] for s in self.p.getJointStates(self.body, ARM, physicsClientId=self.cid)]

    def restore_state(self, saved) -> None:
        for j, (q, dq) in zip(ARM, saved):
            self.p.resetJointState(self.body, j, q, dq, physicsClientId=self.cid)

    def hold_still(self, gain: float | None = None) -> None:
        """Hold the arm where it is (position control; ``gain``: the motors' position gain, default PyBullet's).
        Also what to do after IK, which leaves motor targets of its own."""
        p = self.p
        kw = {} if gain is None else {"positionGains": [gain] * 7}
        p.setJointMotorControlArray(self.body, ARM, p.POSITION_CONTROL, targetPositions=list(self.joints()),
                                    forces=[240.0] * 7, physicsClientId=self.cid, **kw)

    def close(self, scene, steps: int = CLOSE_STEPS, speed: float = 0.1) -> None:
        """Close both fingers with velocity control (``speed`` m/s each) and force 50 for ``steps`` steps, the
        arm holding still; the motors keep closing afterwards."""
        p = self.p
        self.hold_still()
        p.setJointMotorControlArray(self.body, FINGERS, p.VELOCITY_CONTROL, targetVelocities=[-speed] * 2,
                                    forces=[CLOSE_FORCE] * 2, physicsClientId=self.cid)
        scene.step(steps)

    def pads_near(self, body: int, distance: float = 0.002) -> bool:
        """Whether either finger is within ``distance`` of ``body`` (the grasp check)."""
        return any(self.p.getClosestPoints(self.body, body, distance, linkIndexA=f, physicsClientId=self.cid)
                   for f in FINGERS)

    def collides(self, body: int, link: int | None = None, margin: float = 0.0) -> bool:
        kw = {} if link is None else {"linkIndexB": link}
        return bool(self.p.getClosestPoints(self.body, body, margin, physicsClientId=self.cid, **kw))


def pose_error(A: np.ndarray, B: np.ndarray) -> float:
    """Position error (m) + 0.1 × rotation error (rad) between two poses."""
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3]) + 0.1 * rotation_angle(A[:3, :3], B[:3, :3]))
