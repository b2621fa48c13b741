"""The Franka Panda of pybullet_data: joint limits, hand poses, IK, and its links' collision geometry.

Frames: world, metres; hand poses are 4x4 transforms of the ``panda_hand`` link frame (column vectors,
p' = R p + t): its z axis is the approach direction, its y axis the direction the fingers open along; the
grasp frame is ``GRASP_OFFSET`` beyond the hand along z. Joint vectors are the 7 arm joints, radians.

:class:`PandaKinematics` works on a Panda body in any PyBullet client (the NDF plugin's simulation, or
the private one of :func:`panda_client` that ``taxpose plan --robot panda`` uses). Its IK errors are
position metres + 0.1 x rotation radians (:func:`pose_error`). Everything here is kinematic: it moves
joints with ``resetJointState`` and never steps a simulation.

The fingers' collision model is a choice (``fingers``, one of ``FINGER_MODELS``): ``ndf``, pybullet_data's
``finger.obj`` (the original NDF benchmark's, the same file), one convex hull of the whole finger whose pad
narrows and rounds off over its last 2 mm; or ``franka``, the manufacturer's collision model
(franka_description's ``franka_hand.xacro``): four boxes, the last the flat rubber tip the hand grasps with,
square to its end (``FRANKA_FINGER_BOXES``). :func:`urdf_path` gives the URDF of either.

:class:`PandaGeometry` holds each link's collision shape as PyBullet's physics sees it: the convex hull
of the URDF's collision mesh (PyBullet gives a URDF mesh without ``concave="yes"`` its convex hull), as
an FCL mesh, posed by the body's forward kinematics. A link of several collision elements (the ``franka``
fingers' boxes) gets the hull of all of them: a little more than the physics' union, never less.
"""

from __future__ import annotations

import functools
import os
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
FINGER_MODELS = ("ndf", "franka")
# franka_description's collision model of the left finger (franka_ros, robots/common/franka_hand.xacro), in the
# finger's frame (the same as pybullet_data's: the joint 0.0584 along the hand's z, the pad's face at y = 0, the
# finger on its +y side); the right finger's is mirrored in y. (xyz, rpy, box size), metres and radians.
FRANKA_FINGER_BOXES = (
    ((0.0, 0.0185, 0.011), (0.0, 0.0, 0.0), (0.022, 0.015, 0.020)),  # the screw mount
    ((0.0, 0.0068, 0.0022), (0.0, 0.0, 0.0), (0.022, 0.0088, 0.0038)),  # the carriage sledge
    ((0.0, 0.0159, 0.02835), (np.pi / 6, 0.0, 0.0), (0.0175, 0.007, 0.0235)),  # the diagonal finger
    ((0.0, 0.00758, 0.04525), (0.0, 0.0, 0.0), (0.0175, 0.0152, 0.0185)),  # the rubber tip, to z 0.0545
)
FINGER_LINKS = {"panda_leftfinger": 1.0, "panda_rightfinger": -1.0}  # the side of each finger's boxes in y
BASE_LINK = -1  # panda_link0, fixed to the base: never checked (it stands where the user put the robot)


def pose_error(A: np.ndarray, B: np.ndarray) -> float:
    """Position error (m) + 0.1 × rotation error (rad) between two poses."""
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3]) + 0.1 * rotation_angle(A[:3, :3], B[:3, :3]))


def urdf_path(fingers: str = "ndf") -> str:
    """The Panda's URDF with the fingers' collision model ``fingers`` (``FINGER_MODELS``): pybullet_data's own
    file for ``ndf``; for ``franka``, a copy in :func:`finger_cache`, its meshes pybullet_data's by absolute path
    and each finger's collision the boxes of ``FRANKA_FINGER_BOXES``."""
    import pybullet_data

    if fingers not in FINGER_MODELS:
        raise ValueError(f"fingers must be one of {', '.join(FINGER_MODELS)}, got {fingers!r}")
    path = Path(pybullet_data.getDataPath()) / URDF
    return str(path) if fingers == "ndf" else _franka_fingers_urdf(str(path))


def _box_collision(xyz, rpy, size, side: float) -> ET.Element:
    col = ET.Element("collision")
    ET.SubElement(col, "origin", xyz=f"{xyz[0]:.6g} {side * xyz[1]:.6g} {xyz[2]:.6g}",
                  rpy=f"{side * rpy[0]:.10g} {rpy[1]:.10g} {rpy[2]:.10g}")
    ET.SubElement(ET.SubElement(col, "geometry"), "box", size=" ".join(f"{v:.6g}" for v in size))
    return col


def finger_cache() -> Path:
    """Where the ``franka`` fingers' URDF is written: $TAXPOSE_PANDA_CACHE or ~/.cache/taxpose/panda."""
    return Path(os.environ.get("TAXPOSE_PANDA_CACHE") or Path.home() / ".cache" / "taxpose" / "panda")


@functools.lru_cache(maxsize=None)
def _franka_fingers_urdf(source: str) -> str:
    """The URDF of ``source`` with franka_description's fingers, in :func:`finger_cache`, named by a hash of its
    text (which holds pybullet_data's folder): written once (atomically), read by every process after."""
    import hashlib

    from taxpose_cli.errors import atomic_path

    root = ET.parse(source).getroot()
    folder = Path(source).parent
    for mesh in root.iter("mesh"):  # the copy lives elsewhere: every mesh by absolute path
        mesh.set("filename", str(folder / mesh.get("filename").replace("package://", "")))
    for link in root.findall("link"):
        side = FINGER_LINKS.get(link.get("name"))
        if side is None:
            continue
        for col in link.findall("collision"):
            link.remove(col)
        for xyz, rpy, size in FRANKA_FINGER_BOXES:
            link.append(_box_collision(xyz, rpy, size, side))
    text = ET.tostring(root, encoding="unicode")
    out = finger_cache() / f"panda_franka_fingers_{hashlib.sha256(text.encode()).hexdigest()[:16]}.urdf"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = atomic_path(out)
        tmp.write_text(text)
        os.replace(tmp, out)
    return str(out)


class PandaKinematics:
    """IK and forward kinematics of the Panda body ``body`` in PyBullet client ``cid``, loaded with the fingers'
    collision model ``fingers``."""

    def __init__(self, p, cid: int, body: int, fingers: str = "ndf"):
        self.p, self.cid, self.body, self.fingers = p, cid, body, fingers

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


def panda_client(base: np.ndarray | None = None, fingers: str = "ndf") -> PandaKinematics:
    """A Panda in a private PyBullet DIRECT client, its base at ``base`` (4, 4; default the identity), fixed,
    the fingers open, their collision model ``fingers``. Close it with ``p.disconnect(kin.cid)``."""
    p = import_native("pybullet", "the arm's kinematics")
    base = np.eye(4) if base is None else np.asarray(base, dtype=np.float64)
    urdf = urdf_path(fingers)
    cid = p.connect(p.DIRECT)
    body = p.loadURDF(urdf, base[:3, 3].tolist(), quat_of(base[:3, :3]), useFixedBase=True, physicsClientId=cid)
    kin = PandaKinematics(p, cid, body, fingers)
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
        from scipy.spatial.transform import Rotation

        fcl = import_native("fcl", "the arm's collision checks")
        from taxpose_cli.planning.collision import _bvh

        urdf = Path(urdf_path(kin.fingers))
        meshes = {}
        for link in ET.parse(urdf).getroot().findall("link"):
            hulls = []  # each collision element's convex hull in the link frame
            for col in link.findall("collision"):
                mesh, box = col.find("geometry/mesh"), col.find("geometry/box")
                if mesh is not None:
                    hull = trimesh.load(urdf.parent / mesh.get("filename").replace("package://", ""),
                                        force="mesh").convex_hull
                elif box is not None:
                    hull = trimesh.creation.box([float(x) for x in box.get("size").split()])
                else:
                    continue
                origin = col.find("origin")
                if origin is not None:
                    T = np.eye(4)
                    T[:3, :3] = Rotation.from_euler("xyz", [float(x) for x in origin.get("rpy", "0 0 0").split()]
                                                    ).as_matrix()
                    T[:3, 3] = [float(x) for x in origin.get("xyz", "0 0 0").split()]
                    hull.apply_transform(T)
                hulls.append(hull)
            if hulls:
                meshes[link.get("name")] = hulls[0] if len(hulls) == 1 else trimesh.convex.convex_hull(
                    np.concatenate([h.vertices for h in hulls]))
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
