"""The Franka Panda of pybullet_data: joint limits, hand poses, IK, and its links' collision geometry.

Frames: world, metres; hand poses are 4x4 transforms of the ``panda_hand`` link frame (column vectors,
p' = R p + t): its z axis is the approach direction, its y axis the direction the fingers open along; the
grasp frame is ``GRASP_OFFSET`` beyond the hand along z. Joint vectors are the 7 arm joints, radians.

:class:`PandaKinematics` works on a Panda body in any PyBullet client (the NDF plugin's simulation, or
the private one of :func:`panda_client` that ``taxpose plan --robot panda`` uses). Its IK errors are
position metres + 0.1 x rotation radians (:func:`pose_error`). Everything here is kinematic: it moves
joints with ``resetJointState`` and never steps a simulation.

:class:`PandaGeometry` holds each link's collision shape as PyBullet's physics sees it: the convex hull
of the URDF's collision mesh (PyBullet gives a URDF mesh without ``concave="yes"`` its convex hull), as
an FCL mesh, posed by the body's forward kinematics.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from taxpose_cli.geometry import matrix_of, pose, quat_of, rotation_angle
from taxpose_cli.native import import_native

ARM = tuple(range(7))
HAND, FINGERS = 8, (9, 10)
GRASP_OFFSET = 0.105  # grasp frame, along the hand's z axis
FINGER_OPEN = 0.04
LOWER = [-2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -0.0873, -2.9671]
UPPER = [2.9671, 1.8326, 2.9671, 0.0, 2.9671, 3.8223, 2.9671]
REST = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
SEEDS = [[0.0, 0.2, 0.0, -2.6, 0.0, 2.9, q7] for q7 in (-2.2, -0.8, 0.8, 2.2)] + [
    [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, q7] for q7 in (-2.2, 2.2)]
URDF = "franka_panda/panda.urdf"  # in pybullet_data
BASE_LINK = -1  # panda_link0, fixed to the base: never checked (it stands where the user put the robot)


def pose_error(A: np.ndarray, B: np.ndarray) -> float:
    """Position error (m) + 0.1 × rotation error (rad) between two poses."""
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3]) + 0.1 * rotation_angle(A[:3, :3], B[:3, :3]))


def urdf_path() -> str:
    import pybullet_data

    return str(Path(pybullet_data.getDataPath()) / URDF)


class PandaKinematics:
    """IK and forward kinematics of the Panda body ``body`` in PyBullet client ``cid``."""

    def __init__(self, p, cid: int, body: int):
        self.p, self.cid, self.body = p, cid, body

    def joints(self) -> np.ndarray:
        return np.array([s[0] for s in self.p.getJointStates(self.body, ARM, physicsClientId=self.cid)])

    def set_joints(self, q, fingers: float | None = FINGER_OPEN) -> None:
        """Put the arm (and, unless None, both fingers) at ``q`` kinematically."""
        for j, v in zip(ARM, q):
            self.p.resetJointState(self.body, j, float(v), 0.0, physicsClientId=self.cid)
        if fingers is not None:
            for f in FINGERS:
                self.p.resetJointState(self.body, f, fingers, 0.0, physicsClientId=self.cid)

    def hand_pose(self) -> np.ndarray:
        s = self.p.getLinkState(self.body, HAND, computeForwardKinematics=True, physicsClientId=self.cid)
        return pose(matrix_of(s[5]), s[4])

    def link_poses(self, links) -> list[np.ndarray]:
        """The URDF frames (4, 4) of ``links`` (PyBullet link indices, -1 = base) at the current joints."""
        out = []
        for link in links:
            if link == -1:  # PyBullet gives the base's inertial frame: back to its URDF frame
                pos, quat = self.p.getBasePositionAndOrientation(self.body, physicsClientId=self.cid)
                local = self.p.getDynamicsInfo(self.body, -1, physicsClientId=self.cid)[3:5]
                pos, quat = self.p.multiplyTransforms(pos, quat, *self.p.invertTransform(*local))
            else:
                s = self.p.getLinkState(self.body, link, computeForwardKinematics=True, physicsClientId=self.cid)
                pos, quat = s[4], s[5]
            out.append(pose(matrix_of(quat), pos))
        return out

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


def panda_client(base: np.ndarray | None = None) -> PandaKinematics:
    """A Panda in a private PyBullet DIRECT client, its base at ``base`` (4, 4; default the identity), fixed,
    the fingers open. Close it with ``p.disconnect(kin.cid)``."""
    p = import_native("pybullet", "the arm's kinematics")
    base = np.eye(4) if base is None else np.asarray(base, dtype=np.float64)
    cid = p.connect(p.DIRECT)
    body = p.loadURDF(urdf_path(), base[:3, 3].tolist(), quat_of(base[:3, :3]), useFixedBase=True, physicsClientId=cid)
    kin = PandaKinematics(p, cid, body)
    kin.set_joints(REST)
    return kin


def _planes(hull) -> tuple[np.ndarray, np.ndarray]:
    """The face planes of a convex hull in its frame: outward normals (F, 3) and offsets (F,); a point x
    is inside when every ``normals @ x - offsets`` is <= 0."""
    normals = np.asarray(hull.face_normals, dtype=np.float64)
    offsets = np.einsum("ij,ij->i", normals, np.asarray(hull.vertices, dtype=np.float64)[hull.faces[:, 0]])
    return normals, offsets


def inside_hull(planes: tuple[np.ndarray, np.ndarray], T: np.ndarray, points: np.ndarray) -> bool:
    """Whether any of ``points`` (K, 3, world) lies inside the convex hull whose face planes (its frame) are
    ``planes`` and whose frame is at ``T`` (4, 4)."""
    normals, offsets = planes
    local = (points - T[:3, 3]) @ T[:3, :3]  # (K, 3) in the hull's frame
    return bool(((local @ normals.T - offsets) <= 0.0).all(axis=1).any())


class PandaGeometry:
    """The collision hull of every checked link (all but the base's), as an FCL object to be posed, and
    the base's (``base_object``, fixed where the robot stands).

    ``links``: PyBullet link indices with a collision mesh; ``objects[i]`` the FCL CollisionObject of
    ``links[i]``; ``hulls[i]`` its hull vertices (H, 3) in the link frame (for the table test)."""

    def __init__(self, kin: PandaKinematics):
        import trimesh

        fcl = import_native("fcl", "the arm's collision checks")
        from taxpose_cli.planning.collision import _bvh

        urdf = Path(urdf_path())
        meshes = {}
        for link in ET.parse(urdf).getroot().findall("link"):
            col = link.find("collision")
            mesh = None if col is None else col.find("geometry/mesh")
            if mesh is None:
                continue
            origin = col.find("origin")
            T = np.eye(4)
            if origin is not None:
                from scipy.spatial.transform import Rotation

                T[:3, :3] = Rotation.from_euler("xyz", [float(v) for v in origin.get("rpy", "0 0 0").split()]).as_matrix()
                T[:3, 3] = [float(v) for v in origin.get("xyz", "0 0 0").split()]
            hull = trimesh.load(urdf.parent / mesh.get("filename").replace("package://", ""), force="mesh").convex_hull
            hull.apply_transform(T)
            meshes[link.get("name")] = hull
        p = kin.p
        names = {p.getJointInfo(kin.body, j, physicsClientId=kin.cid)[12].decode(): j
                 for j in range(p.getNumJoints(kin.body, physicsClientId=kin.cid))}
        self.links, self.objects, self.hulls, self.radii, self.planes = [], [], [], [], []
        self.base_object = None  # the base's hull, posed where the robot stands: only a carried object is
        # checked against it (the arm's links never reach it; the table test would find its foot)
        for name, hull in meshes.items():
            link = names.get(name, BASE_LINK)
            if link == BASE_LINK:
                T = kin.link_poses([BASE_LINK])[0]
                self.base_object = fcl.CollisionObject(_bvh(hull), fcl.Transform(
                    np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])))
                self.base_radius = float(np.linalg.norm(hull.vertices, axis=1).max())
                self.base_origin, self.base_frame, self.base_planes = T[:3, 3].copy(), T, _planes(hull)
                continue
            self.links.append(link)
            self.objects.append(fcl.CollisionObject(_bvh(hull), fcl.Transform()))
            self.hulls.append(np.asarray(hull.vertices, dtype=np.float64))
            self.radii.append(float(np.linalg.norm(hull.vertices, axis=1).max()))
            self.planes.append(_planes(hull))
        self.kin = kin

    def place(self, q: np.ndarray | None = None) -> list[np.ndarray]:
        """Pose every link's FCL object at the joints ``q`` (7,; None: as they are); the link frames."""
        import fcl

        if q is not None:
            self.kin.set_joints(q, fingers=None)
        frames = self.kin.link_poses(self.links)
        for obj, T in zip(self.objects, frames):
            obj.setTransform(fcl.Transform(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])))
        return frames
