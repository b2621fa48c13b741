"""The NDF scene in PyBullet (DIRECT): table with the rack or the slab as its link 0, the Panda, the 4 cameras.

Constants are those of ``../shared/notes/ndf-protocol.md``. World frame: z up, metres; PyBullet's default step
of 1/240 s; everything is step-based (no wall-clock bounds), so a scene rebuilt with the same seed replays
exactly. Object poses are 4x4 transforms of the object's *upright* frame (see :mod:`taxpose_ndf.objects`)
acting on column vectors, p_world = R p_upright + t.

Protocols (``PROTOCOLS``): ``ndf-original-v1`` (the default) is the original NDF benchmark as its code has it
(``evaluate_ndf.py``, ``eval_gen_utils.py``, ``table_shelf.urdf``); ``taxpose-v0-easy`` is this project's earlier,
easier version (a 0.30 x 0.15 m slab seen whole, friction 0.5; the arbitrary tilt applied to the upright frame;
the grasp checked while the hold still carries the object), kept only to compare with old figures.
The slab of ``ndf-original-v1`` is ``table_shelf.urdf``'s shelf link: the inverted-L mesh ``shelf_back.stl``
(x +-0.15, a 0.01 m wall at y in [-0.01, 0] from z = 0 to 0.225, a 0.01 m plate over y in [0, 0.14]) with
collision scale (1.0, 0.75, 0.5) and visual scale (0.75, 0.75, 0.5), both times the table's ``globalScaling``
0.9, on the table at (0.5, 0, 0.4) yawed +90 deg, the shelf joint at (-0.5, 0.125, 0.625) yawed -1.57 rad.
PyBullet gives a URDF mesh without ``concave="yes"`` its convex hull as collision shape, so the physics holds
a 0.27 x 0.10 m plate on a solid wedge under it, while the cameras see the L at 0.2025 x 0.10 m.
"""

from __future__ import annotations

import numpy as np

from taxpose_cli.geometry import matrix_of, pose, quat_of  # noqa: F401  (the scene's frames; re-exported)
from taxpose_cli.native import import_native
from taxpose_cli.planning.panda import FINGER_MODELS
from taxpose_ndf.robot import Robot

TABLE_TOP = 0.9625
TABLE_X, TABLE_Y = (0.05, 0.95), (-0.675, 0.675)
PLATE_HALF, PLATE_TOP = 0.103 / 2, 0.9715
POST_XY, POST_RADIUS, POST_TOP = (0.59, 0.27), 0.0229, 1.314
PEG_RADIUS, PEG_BASE_Z, PEG_DIR = 0.0086, 1.086, np.array([0.0, -np.sin(np.radians(40)), np.cos(np.radians(40))])
PEG_LENGTH = (1.226 - PEG_BASE_Z) / PEG_DIR[2]  # from the post's axis to the tip at z = 1.226
PEG_BASE = np.array([POST_XY[0], POST_XY[1], PEG_BASE_Z])
PEG_TIP = PEG_BASE + PEG_LENGTH * PEG_DIR
RACK_FRICTION = 0.2
PROTOCOLS = ("ndf-original-v1", "taxpose-v0-easy")
DEFAULT_PROTOCOL = PROTOCOLS[0]
TABLE_FRICTION = {"ndf-original-v1": 1.0, "taxpose-v0-easy": 0.5}  # table_{rack,shelf}.urdf: 1.0
SLAB_FRICTION = {"ndf-original-v1": 0.2, "taxpose-v0-easy": 0.5}  # table_shelf.urdf's shelf link: 0.2
# ndf-original-v1: the shelf mesh (raw, metres) and where table_shelf.urdf puts it
SHELF_X, SHELF_WALL_Y, SHELF_PLATE_Y, SHELF_PLATE_Z = 0.15, (-0.01, 0.0), (0.0, 0.14), (0.215, 0.225)
TABLE_SCALING = 0.9
SHELF_COLLISION_SCALE = tuple(TABLE_SCALING * k for k in (1.0, 0.75, 0.5))
SHELF_VISUAL_SCALE = tuple(TABLE_SCALING * k for k in (0.75, 0.75, 0.5))
SHELF_ORIGIN = (0.5 - TABLE_SCALING * 0.125, 0.0 - TABLE_SCALING * 0.5, 0.4 + TABLE_SCALING * 0.625)
SHELF_YAW = np.pi / 2 - 1.57
HULL_MARGIN = 0.001  # PyBullet's collision margin of a convex mesh: its surface is 1 mm outside the vertices
SLAB_TOP_V1 = SHELF_ORIGIN[2] + SHELF_PLATE_Z[1] * SHELF_COLLISION_SCALE[2] + HULL_MARGIN  # 1.06475, for the physics
SLAB_CENTRE_V1 = (SHELF_ORIGIN[0],  # the middle of the plate's top (wall included), as seen and as held
                  SHELF_ORIGIN[1] + (SHELF_WALL_Y[0] + SHELF_PLATE_Y[1]) / 2 * SHELF_COLLISION_SCALE[1])
# taxpose-v0-easy: a 0.30 x 0.15 box plate on a thin back wall, the same for the cameras and the physics
SLAB_CENTRE_V0, SLAB_SIZE_V0, SLAB_TOP_V0, SLAB_T_V0 = (0.3875, -0.41), (0.30, 0.15), TABLE_TOP + 0.10, 0.01
SLAB_CENTRE = {"ndf-original-v1": SLAB_CENTRE_V1, "taxpose-v0-easy": SLAB_CENTRE_V0}
SLAB_TOP = {"ndf-original-v1": SLAB_TOP_V1, "taxpose-v0-easy": SLAB_TOP_V0}
OBJECT_MASS, OBJECT_FRICTION, OBJECT_DAMPING, DROP_Z = 0.01, 0.5, 5.0, 1.15
CAM_TARGET, CAM_DISTANCE, CAM_PITCH, CAM_YAWS, CAM_FOV = (0.5, 0.0, 1.1), 0.9, -25.0, (20, 160, 210, 330), 60.0
NEAR, FAR = 0.01, 10.0
SOLVER_ITERATIONS = 200
CLOUD_POINTS = 1024
SCENE_LABELS = {"other": 0, "object": 1, "anchor": 2}  # capture(full=True)'s truth per point


class Scene:
    """One PyBullet client holding one NDF scene; :meth:`reset` rebuilds it from nothing."""

    def __init__(self, anchor: str, width: int = 640, height: int = 480, protocol: str = DEFAULT_PROTOCOL,
                 fingers: str = "ndf"):
        p = import_native("pybullet", "the NDF simulation")
        import pybullet_data

        if anchor not in ("rack", "slab"):
            raise ValueError(f"anchor must be rack or slab, got {anchor!r}")
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
        if fingers not in FINGER_MODELS:
            raise ValueError(f"fingers must be one of {', '.join(FINGER_MODELS)}, got {fingers!r}")
        self.p, self.anchor, self.width, self.height = p, anchor, width, height
        self.protocol, self.fingers = protocol, fingers  # fingers: the Panda's finger collision model
        self.cid = p.connect(p.DIRECT)
        self.data = pybullet_data.getDataPath()
        self.views = [p.computeViewMatrixFromYawPitchRoll(CAM_TARGET, CAM_DISTANCE, yaw, CAM_PITCH, 0, 2)
                      for yaw in CAM_YAWS]
        self.proj = p.computeProjectionMatrixFOV(CAM_FOV, width / height, NEAR, FAR)
        self.reset()

    def close(self) -> None:
        if self.cid is not None:
            self.p.disconnect(self.cid)
            self.cid = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass

    # -- building ---------------------------------------------------------------------------------
    def reset(self) -> None:
        """A fresh simulation: plane, table (+ rack or slab as link 0), the Panda parked; no object."""

        p, c = self.p, self.cid
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        # PyBullet's default 50 iterations let the 50 N fingers sink through a 10 g object's wall
        p.setPhysicsEngineParameter(numSolverIterations=SOLVER_ITERATIONS, physicsClientId=c)
        self.plane = p.loadURDF(f"{self.data}/plane.urdf", physicsClientId=c)
        self.table = self._table()
        self.robot = Robot(p, c, self.fingers)
        self.object = None

    def _shapes(self, parts, visual: bool):
        p, c = self.p, self.cid
        kw = dict(shapeTypes=[s[0] for s in parts], halfExtents=[s[1] for s in parts],
                  radii=[s[2] for s in parts], lengths=[s[3] for s in parts],
                  physicsClientId=c)
        if visual:
            return p.createVisualShapeArray(**kw, visualFramePositions=[s[4] for s in parts],
                                            visualFrameOrientations=[s[5] for s in parts],
                                            rgbaColors=[[0.55, 0.4, 0.25, 1]] * len(parts))
        return p.createCollisionShapeArray(**kw, collisionFramePositions=[s[4] for s in parts],
                                           collisionFrameOrientations=[s[5] for s in parts])

    def anchor_parts(self) -> tuple[tuple, list]:
        """The anchor's primitives relative to its link frame (whose origin is ``origin``, world axes)."""
        p, I = self.p, [0, 0, 0, 1]
        if self.anchor == "rack":
            origin = (POST_XY[0], POST_XY[1], TABLE_TOP)
            plate_h = PLATE_TOP - TABLE_TOP
            post_len = POST_TOP - PLATE_TOP
            peg_centre = PEG_BASE + PEG_DIR * PEG_LENGTH / 2 - np.array(origin)
            parts = [(p.GEOM_BOX, [PLATE_HALF, PLATE_HALF, plate_h / 2], 0, 0, [0, 0, plate_h / 2], I),
                     (p.GEOM_CYLINDER, [0, 0, 0], POST_RADIUS, post_len, [0, 0, plate_h + post_len / 2], I),
                     (p.GEOM_CYLINDER, [0, 0, 0], PEG_RADIUS, PEG_LENGTH, peg_centre.tolist(),
                      quat_of(_rot_x(np.radians(40))))]
        else:  # taxpose-v0-easy's slab: an inverted L of two boxes, a plate on a thin back wall
            origin = (SLAB_CENTRE_V0[0], SLAB_CENTRE_V0[1], TABLE_TOP)
            wall_h = SLAB_TOP_V0 - SLAB_T_V0 - TABLE_TOP
            parts = [(p.GEOM_BOX, [SLAB_SIZE_V0[0] / 2, SLAB_SIZE_V0[1] / 2, SLAB_T_V0 / 2], 0, 0,
                      [0, 0, SLAB_TOP_V0 - SLAB_T_V0 / 2 - TABLE_TOP], I),
                     (p.GEOM_BOX, [SLAB_SIZE_V0[0] / 2, SLAB_T_V0 / 2, wall_h / 2], 0, 0,
                      [0, -SLAB_SIZE_V0[1] / 2 + SLAB_T_V0 / 2, wall_h / 2], I)]
        return origin, parts

    def _shelf_shapes(self) -> tuple[int, int]:
        """ndf-original-v1's slab link: (collision, visual) shapes of the shelf mesh, in the link's frame.
        Collision: the convex hull of its vertices at the collision scale (what PyBullet makes of the URDF's
        convex mesh); visual: the L's triangles at the visual scale."""
        p, c = self.p, self.cid
        verts, tris = shelf_mesh()
        col = p.createCollisionShape(p.GEOM_MESH, vertices=verts.tolist(), meshScale=SHELF_COLLISION_SCALE,
                                     physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_MESH, vertices=verts.tolist(), indices=tris.reshape(-1).tolist(),
                                  meshScale=SHELF_VISUAL_SCALE, rgbaColor=[1.0, 1.0, 0.94, 1],
                                  physicsClientId=c)
        return col, vis

    def _table(self) -> int:
        p, c = self.p, self.cid
        half = [(TABLE_X[1] - TABLE_X[0]) / 2, (TABLE_Y[1] - TABLE_Y[0]) / 2, 0.025]
        centre = [(TABLE_X[0] + TABLE_X[1]) / 2, 0.0, TABLE_TOP - half[2]]
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.8, 0.8, 0.75, 1], physicsClientId=c)
        if self.anchor == "slab" and self.protocol == "ndf-original-v1":
            link_col, link_vis = self._shelf_shapes()
            origin, orientation = SHELF_ORIGIN, quat_of(_rot_z(SHELF_YAW))
        else:
            origin, parts = self.anchor_parts()
            link_col, link_vis, orientation = self._shapes(parts, False), self._shapes(parts, True), [0, 0, 0, 1]
        body = p.createMultiBody(0, col, vis, centre, linkMasses=[0],
                                 linkCollisionShapeIndices=[link_col], linkVisualShapeIndices=[link_vis],
                                 linkPositions=[(np.array(origin) - centre).tolist()],
                                 linkOrientations=[orientation], linkInertialFramePositions=[[0, 0, 0]],
                                 linkInertialFrameOrientations=[[0, 0, 0, 1]], linkParentIndices=[0],
                                 linkJointTypes=[p.JOINT_FIXED], linkJointAxis=[[0, 0, 0]], physicsClientId=c)
        p.changeDynamics(body, -1, lateralFriction=TABLE_FRICTION[self.protocol], physicsClientId=c)
        p.changeDynamics(body, 0, lateralFriction=RACK_FRICTION if self.anchor == "rack"
                         else SLAB_FRICTION[self.protocol], physicsClientId=c)
        return body

    @property
    def slab_top(self) -> float:
        return SLAB_TOP[self.protocol]

    @property
    def slab_centre(self) -> tuple[float, float]:
        return SLAB_CENTRE[self.protocol]

    def add_object(self, asset, scale: float, T_world: np.ndarray) -> int:
        """Add ``asset`` at ``scale`` with its upright frame at ``T_world`` (4x4); returns the body id."""
        from taxpose_ndf.objects import UPRIGHT_R

        p, c = self.p, self.cid
        col = p.createCollisionShape(p.GEOM_MESH, fileName=str(asset.collision), meshScale=[scale] * 3,
                                     physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_MESH, fileName=str(asset.visual), meshScale=[scale] * 3,
                                  rgbaColor=[0.2, 0.45, 0.8, 1], physicsClientId=c)
        body = p.createMultiBody(OBJECT_MASS, col, vis, T_world[:3, 3].tolist(),
                                 quat_of(T_world[:3, :3] @ UPRIGHT_R), physicsClientId=c)
        p.changeDynamics(body, -1, lateralFriction=OBJECT_FRICTION, linearDamping=OBJECT_DAMPING,
                         angularDamping=OBJECT_DAMPING, physicsClientId=c)
        self.object = body
        return body

    def object_pose(self) -> np.ndarray:
        from taxpose_ndf.objects import UPRIGHT_R

        pos, quat = self.p.getBasePositionAndOrientation(self.object, physicsClientId=self.cid)
        return pose(matrix_of(quat) @ UPRIGHT_R.T, pos)

    def set_object_pose(self, T_world: np.ndarray) -> None:
        from taxpose_ndf.objects import UPRIGHT_R

        self.p.resetBasePositionAndOrientation(self.object, T_world[:3, 3].tolist(),
                                               quat_of(T_world[:3, :3] @ UPRIGHT_R), physicsClientId=self.cid)
        self.p.resetBaseVelocity(self.object, [0, 0, 0], [0, 0, 0], physicsClientId=self.cid)

    def step(self, n: int) -> None:
        for _ in range(n):
            self.p.stepSimulation(physicsClientId=self.cid)

    # -- contacts ---------------------------------------------------------------------------------
    def touching_anchor(self, margin: float = 0.0) -> list:
        """Closest points between the object and the anchor link within ``margin`` (contacts)."""
        return self.p.getClosestPoints(self.object, self.table, margin, linkIndexA=-1, linkIndexB=0,
                                       physicsClientId=self.cid)

    def penetration(self) -> float:
        """The deepest penetration of the object into the anchor, now (metres, >= 0)."""
        pts = self.touching_anchor(0.0)
        return max([0.0] + [-q[8] for q in pts])

    def touching(self, body: int, link: int = -1, margin: float = 0.0) -> bool:
        return bool(self.p.getClosestPoints(self.object, body, margin, linkIndexA=-1, linkIndexB=link,
                                            physicsClientId=self.cid))

    # -- cameras ----------------------------------------------------------------------------------
    def capture(self, noise=None, rng: np.random.Generator | None = None,
                full: bool = False) -> dict[str, np.ndarray]:
        """World-frame points of the 4 cameras, segmented by the simulator's masks: {"object", "anchor",
        "gripper"} -> (K, 3).

        ``noise`` (a :class:`taxpose_cli.sensor.DepthNoise`) corrupts each camera's depth image first, drawing
        from ``rng``; a pixel keeps its mask label wherever its noisy depth puts it (a flying pixel of the
        object's edge is an object point in the air). ``full`` adds the unsegmented scene as the cameras see
        it, less the robot (masked by its known body, as a real system masks its arm from its kinematics):
        "scene" (K, 3) and "scene_labels" (K,) int8, the simulator's truth per point (SCENE_LABELS).
        """
        p = self.p
        inv = [np.linalg.inv(np.array(self.proj).reshape(4, 4).T @ np.array(v).reshape(4, 4).T)
               for v in self.views]
        W, H = self.width, self.height
        u, v = np.meshgrid(np.arange(W), np.arange(H))
        ndc_xy = np.stack([(2 * u + 1) / W - 1, 1 - (2 * v + 1) / H], -1).reshape(-1, 2)
        out = {"object": [], "anchor": [], "gripper": []}
        if full:
            out.update(scene=[], scene_labels=[])
        noisy = noise is not None and noise.active
        if noisy and rng is None:
            raise ValueError("depth noise needs a random generator")
        for view, M in zip(self.views, inv):
            _, _, _, depth, seg = p.getCameraImage(W, H, view, self.proj, renderer=p.ER_TINY_RENDERER,
                                                   flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
                                                   physicsClientId=self.cid)
            depth, seg = np.asarray(depth, dtype=np.float64).reshape(-1), np.asarray(seg).reshape(-1)
            ok = (seg >= 0) & (depth < 1.0)
            if noisy:
                from taxpose_cli.sensor import depth_buffer, linear_depth

                z, ok2 = noise.apply(linear_depth(depth, NEAR, FAR).reshape(H, W), ok.reshape(H, W), rng)
                z = np.clip(z.reshape(-1), NEAR * 1.001, FAR * 0.999)
                depth = np.where(ok, depth_buffer(z, NEAR, FAR), depth)
                ok = ok & ok2.reshape(-1)
            body, link = seg & ((1 << 24) - 1), (seg >> 24) - 1
            clip = np.c_[ndc_xy, 2 * depth - 1, np.ones_like(depth)]
            world = clip @ M.T
            world = world[:, :3] / world[:, 3:]
            masks = {"object": ok & (body == (self.object if self.object is not None else -2)),
                     "anchor": ok & (body == self.table) & (link == 0),
                     "gripper": ok & (body == self.robot.body) & np.isin(link, self.robot.GRIPPER_LINKS)}
            for k, m in masks.items():
                out[k].append(world[m])
            if full:
                seen = ok & (body != self.robot.body)
                lab = np.zeros(len(seg), dtype=np.int8)
                lab[masks["object"]], lab[masks["anchor"]] = SCENE_LABELS["object"], SCENE_LABELS["anchor"]
                out["scene"].append(world[seen])
                out["scene_labels"].append(lab[seen])
        return {k: np.concatenate(v) for k, v in out.items()}


def sample_cloud(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Farthest-point sample ``n`` points (float32); large clouds are first thinned at random to 8 n."""
    from taxpose_cli.sampling import farthest_point_sample

    if len(points) > 8 * n:
        points = points[np.sort(rng.choice(len(points), 8 * n, replace=False))]
    return farthest_point_sample([points], n, rng)[0]


def shelf_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The shelf's inverted L (raw metres, its link frame): 12 vertices, 20 outward triangles. Its profile in
    (y, z), extruded over x in +-SHELF_X: the wall's outer face at y = -0.01, the plate's front at y = 0.14."""
    (w0, w1), (_, y1), (z0, z1) = SHELF_WALL_Y, SHELF_PLATE_Y, SHELF_PLATE_Z
    profile = [(w0, 0.0), (w1, 0.0), (w1, z0), (y1, z0), (y1, z1), (w0, z1)]  # counter-clockwise in (y, z)
    n = len(profile)
    verts = np.array([(x, y, z) for x in (-SHELF_X, SHELF_X) for y, z in profile])
    # the two L-shaped ends (x = -0.15 faces -x, x = +0.15 faces +x), fanned from the wall's top outer corner
    fan = [(5, 0, 1), (5, 1, 2), (5, 2, 3), (5, 3, 4)]
    tris = [(a, c, b) for a, b, c in fan] + [(n + a, n + b, n + c) for a, b, c in fan]
    for k in range(n):  # the six side faces, from edge k -> k+1 of the profile
        a, b = k, (k + 1) % n
        tris += [(a, b, n + b), (a, n + b, n + a)]
    return verts, np.array(tris, dtype=np.int64)


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
