"""The Franka Panda of pybullet_data in the NDF scene, base fixed at (0, 0, 1): its kinematics (IK for one pose,
every configuration of a pose, a chain of poses followed continuously) are the core's
(``taxpose_cli.planning.panda``); here are its motions: approach, close, lift.

Hand poses are 4x4 world transforms of the ``panda_hand`` link frame (column vectors): its z axis is the
approach direction, its y axis the direction the fingers open along; the grasp frame is 0.105 m beyond the
hand along z. Motions are step-based: Cartesian waypoints, IK per waypoint, joint position control.
"""

from __future__ import annotations

import numpy as np

from taxpose_cli.planning.panda import (ARM, FINGER_OPEN, FINGERS, GRASP_OFFSET, HAND, LOWER, REST, SEEDS,  # noqa: F401
                                        UPPER, PandaKinematics, pose_error, urdf_path)

CLOSE_FORCE, CLOSE_STEPS = 50.0, 192  # velocity control, 0.8 s
FINGER_GEAR_FORCE = 1000.0  # the fingers' coupling: more than both motors (2 x 50 N) can break
# The parked hand: pointing down, fingers along world x, above the scene's back-left corner, in view of
# all four cameras (its cloud is the grasp task's action cloud at evaluation).
PARK_HAND = np.array([[0.0, 1.0, 0.0, 0.35], [1.0, 0.0, 0.0, 0.32], [0.0, 0.0, -1.0, 1.36], [0, 0, 0, 1]])


class Robot(PandaKinematics):
    """The Panda in the NDF scene: :class:`taxpose_cli.planning.panda.PandaKinematics` (IK, poses) with the
    simulation's motions: motor targets follow every kinematic move, park, Cartesian moves, close."""

    GRIPPER_LINKS = (HAND, *FINGERS)

    def __init__(self, p, cid: int, fingers: str = "ndf"):
        """The Panda loaded into client ``cid``, with the fingers' collision model ``fingers`` (``ndf``: the
        original benchmark's; ``franka``: the manufacturer's flat rubber tips; see taxpose_cli.planning.panda)."""
        urdf = urdf_path(fingers)
        super().__init__(p, cid, p.loadURDF(urdf, [0, 0, 1], useFixedBase=True, physicsClientId=cid), fingers)
        for f in FINGERS:
            # stiffer pads than the URDF's soft contact (30000 N/m), which lets the fingers sink into the object
            p.changeDynamics(self.body, f, lateralFriction=1.0, contactStiffness=1e6, contactDamping=1e3,
                             physicsClientId=cid)
        # The hand's two fingers move as one, mirrored, as the real hand's do. The original benchmark's gripper
        # couples them with a gear constraint too (airobot's FrankaGripperPybullet: ratio -1, erp 0.1, force
        # 50, one finger driven). Both fingers are driven here (force 50 each), so the coupling must be
        # stronger than both motors: at 50 one finger still ran to its closed limit while the other stood on
        # the object. Driven apart, the held object crept out of the pads as the hand turned.
        gear = p.createConstraint(self.body, FINGERS[0], self.body, FINGERS[1], jointType=p.JOINT_GEAR,
                                  jointAxis=[1, 0, 0], parentFramePosition=[0, 0, 0], childFramePosition=[0, 0, 0],
                                  physicsClientId=cid)
        p.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=FINGER_GEAR_FORCE, physicsClientId=cid)
        self.park()

    # -- state ------------------------------------------------------------------------------------
    def set_joints(self, q, fingers: float | None = FINGER_OPEN) -> None:
        """Put the arm (and fingers) at ``q`` kinematically, the motors' targets with them."""
        super().set_joints(q, fingers)
        p = self.p
        p.setJointMotorControlArray(self.body, ARM, p.POSITION_CONTROL, targetPositions=list(q),
                                    forces=[240.0] * 7, physicsClientId=self.cid)
        if fingers is not None:
            p.setJointMotorControlArray(self.body, FINGERS, p.POSITION_CONTROL, targetPositions=[fingers] * 2,
                                        forces=[CLOSE_FORCE] * 2, physicsClientId=self.cid)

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

