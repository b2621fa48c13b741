"""The PyBullet scene of the placement task: one anchor (its part opened), action objects, cameras, clouds.

The anchor is loaded with a fixed base, its chosen part opened to 90% of the joint range (as the reference
does) and set on the floor (lowest point at z = 0). An optional yaw turns it about the world z axis through
the origin. Cameras (PyBullet's tiny renderer, DIRECT mode) stand in front of the object (−x): by default the
reference's one camera, drawn at random per sample (``reference_camera``); each pixel with a body in it becomes
a world point labelled with the body's id.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from taxpose_cli.native import import_native

OPEN_FRACTION = 0.9


@dataclass
class Anchor:
    body: int
    instance: object  # mobility.Instance
    joint: int  # PyBullet index of the opened joint (its child link has the same index)
    static_links: list[int]  # links that do not move with the opened part
    base_z: float  # base height that puts the lowest point on the floor


@dataclass
class Camera:
    view: list
    proj: list
    width: int
    height: int


def quiet():
    """Silence what PyBullet's C++ side prints on stdout (URDF importer warnings) while loading."""
    from taxpose_cli.quiet import silenced

    return silenced(1)


def yaw_matrix(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Scene:
    """One PyBullet DIRECT client with at most one anchor loaded (kept while the same instance is asked for)."""

    def __init__(self):
        with quiet():
            p = import_native("pybullet", "rendering PartNet-Mobility scenes")

            self.p = p
            self.client = p.connect(p.DIRECT)
        self.anchor: Anchor | None = None

    def close(self) -> None:
        if self.client is not None:
            self.p.disconnect(self.client)
            self.client = None

    # -- the anchor ----------------------------------------------------------------------------------------
    def load_anchor(self, inst) -> Anchor:
        p, c = self.p, self.client
        if self.anchor is not None and self.anchor.instance.folder == inst.folder:
            self.set_yaw(0.0)
            return self.anchor
        if self.anchor is not None:
            p.removeBody(self.anchor.body, physicsClientId=c)
            self.anchor = None
        from taxpose_cli.errors import TaxposeError

        try:
            with quiet():
                body = p.loadURDF(str(inst.urdf), useFixedBase=True, physicsClientId=c)
        except p.error as err:
            raise TaxposeError(inst.urdf, f"PyBullet cannot load it ({err})") from None
        names = {p.getJointInfo(body, j, physicsClientId=c)[1].decode(): j
                 for j in range(p.getNumJoints(body, physicsClientId=c))}
        joint = choose_part(self, body, inst, names)
        info = p.getJointInfo(body, joint, physicsClientId=c)
        lower, upper = info[8], info[9]
        p.resetJointState(body, joint, lower + OPEN_FRACTION * (upper - lower), physicsClientId=c)
        moving = set(_descendants(p, c, body, joint))
        static = [j for j in range(p.getNumJoints(body, physicsClientId=c)) if j not in moving]
        lo, _ = self.link_aabb(body, list(range(p.getNumJoints(body, physicsClientId=c))))
        self.anchor = Anchor(body, inst, joint, static, -float(lo[2]))
        self.set_yaw(0.0)
        return self.anchor

    def set_yaw(self, theta: float) -> None:
        a = self.anchor
        self.p.resetBasePositionAndOrientation(a.body, [0.0, 0.0, a.base_z], [0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2)],
                                               physicsClientId=self.client)

    def link_aabb(self, body: int, links) -> tuple[np.ndarray, np.ndarray]:
        los, his = [], []
        for link in links:
            lo, hi = self.p.getAABB(body, link, physicsClientId=self.client)
            if np.all(np.asarray(hi) >= np.asarray(lo)):
                los.append(lo)
                his.append(hi)
        return np.min(los, axis=0), np.max(his, axis=0)

    def anchor_aabb(self, which: str = "all") -> tuple[np.ndarray, np.ndarray]:
        """World AABB of the anchor: "all" links, the "static" body, or the opened "part"."""
        a = self.anchor
        n = self.p.getNumJoints(a.body, physicsClientId=self.client)
        links = {"all": list(range(n)), "static": a.static_links,
                 "part": [j for j in range(n) if j not in a.static_links]}[which]
        return self.link_aabb(a.body, links)

    # -- action objects --------------------------------------------------------------------------------------
    def add_action(self, name: str, scale: float, position) -> int:
        from taxpose_partnet.action_objects import urdf_path

        with quiet():
            return self.p.loadURDF(str(urdf_path(name)), basePosition=list(map(float, position)),
                                   globalScaling=float(scale), physicsClientId=self.client)

    def move(self, body: int, position, yaw: float = 0.0) -> None:
        self.p.resetBasePositionAndOrientation(body, list(map(float, position)),
                                               [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)], physicsClientId=self.client)

    def remove(self, body: int) -> None:
        self.p.removeBody(body, physicsClientId=self.client)

    def collides(self, a: int, b: int, margin: float = 0.0) -> bool:
        """Whether bodies a and b are closer than ``margin`` (or touch / overlap)."""
        self.p.performCollisionDetection(physicsClientId=self.client)
        return len(self.p.getClosestPoints(a, b, distance=margin, physicsClientId=self.client)) > 0

    def rays(self, starts: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batched ray casts: (body id (R,), link (R,), hit point (R, 3)); body −1 where nothing was hit."""
        body, link, pos = [], [], []
        for k in range(0, len(starts), 8000):
            for hit in self.p.rayTestBatch(starts[k:k + 8000].tolist(), ends[k:k + 8000].tolist(), physicsClientId=self.client):
                body.append(hit[0])
                link.append(hit[1])
                pos.append(hit[3])
        return np.array(body), np.array(link), np.array(pos, dtype=float).reshape(-1, 3)

    # -- cameras ---------------------------------------------------------------------------------------------
    def render(self, cameras: list[Camera]) -> tuple[np.ndarray, np.ndarray]:
        """World points (K, 3) of every camera's pixels that see a body, and the body id of each (K,)."""
        p = self.p
        pts, ids = [], []
        for cam in cameras:
            _, _, _, depth, seg = p.getCameraImage(cam.width, cam.height, cam.view, cam.proj, renderer=p.ER_TINY_RENDERER,
                                                   shadow=0, physicsClientId=self.client)
            depth = np.asarray(depth, dtype=np.float64).reshape(cam.height, cam.width)
            seg = np.asarray(seg).reshape(cam.height, cam.width)
            v, u = np.nonzero(seg >= 0)
            if len(u) == 0:
                continue
            ndc = np.stack([(2 * u + 1) / cam.width - 1, 1 - (2 * v + 1) / cam.height, 2 * depth[v, u] - 1,
                            np.ones(len(u))], axis=1)  # (K, 4)
            inv = np.linalg.inv(np.asarray(cam.proj).reshape(4, 4, order="F") @ np.asarray(cam.view).reshape(4, 4, order="F"))
            world = ndc @ inv.T
            pts.append(world[:, :3] / world[:, 3:])
            ids.append(seg[v, u] & ((1 << 24) - 1))
        if not pts:
            return np.zeros((0, 3)), np.zeros(0, dtype=int)
        return np.concatenate(pts), np.concatenate(ids)


# The reference's camera: rpad.partnet_mobility_utils' PMRenderEnv with rpad.pybullet_libs' Camera. 640 × 480 px,
# focal length 450 px (a vertical field of view of 2·atan(240/450) = 56.1°), near 0.01 m, far 10 m, looking at the
# world point (0, 0, 0.5) with +z up. pm_placement.py stands it at (−3, 0, 1.2); with randomize_camera each sample
# draws it anew (``set_camera("random")``): radius √8, azimuth 30°–150°, elevation 30°–60°, placed by the
# reference's own formula (``sample_az_ele``), redrawn until the action object is in view.
REF_WIDTH, REF_HEIGHT, REF_FOCAL_PX = 640, 480, 450.0
REF_TARGET = (0.0, 0.0, 0.5)
REF_FIXED_EYE = (-3.0, 0.0, 1.2)
REF_RADIUS = math.sqrt(8.0)
REF_AZIMUTH_DEG = (30.0, 150.0)
REF_ELEVATION_DEG = (30.0, 60.0)
CAMERA_MODELS = ("random", "fixed", "arc")  # the reference's random one per sample, its fixed one, the earlier arc


def reference_fov_deg(height: int = REF_HEIGHT) -> float:
    """Vertical field of view of the reference's 450 px focal length at ``height`` pixels."""
    return math.degrees(2 * math.atan((height / 2) / REF_FOCAL_PX))


def reference_eye(azimuth: float, elevation: float, radius: float = REF_RADIUS) -> tuple[float, float, float]:
    """The reference's camera position for an azimuth and elevation in radians (``sample_az_ele``, whose formula
    this keeps: x = −r cos(el) sin(az), y = r cos(az), z = r sin(el) sin(az); always in front, −x)."""
    return (-radius * math.cos(elevation) * math.sin(azimuth), radius * math.cos(azimuth),
            radius * math.sin(elevation) * math.sin(azimuth))


def reference_camera(rng: np.random.Generator | None = None, width: int = REF_WIDTH,
                     height: int = REF_HEIGHT) -> Camera:
    """The reference's camera: with ``rng`` one random placement (``set_camera("random")``), else its fixed one.
    The focal length stays 450 px at 640 × 480 and scales with ``width`` × ``height``."""
    import pybullet as p

    if rng is None:
        eye = REF_FIXED_EYE
    else:
        az = math.radians(float(rng.uniform(*REF_AZIMUTH_DEG)))
        el = math.radians(float(rng.uniform(*REF_ELEVATION_DEG)))
        eye = reference_eye(az, el)
    view = p.computeViewMatrix(list(eye), list(REF_TARGET), [0, 0, 1])
    proj = p.computeProjectionMatrixFOV(reference_fov_deg(REF_HEIGHT), width / height, 0.01, 10.0)
    return Camera(view, proj, width, height)


def camera_rig(model: str, target, rng: np.random.Generator | None, n: int = 4, width: int = REF_WIDTH,
               height: int = REF_HEIGHT) -> list[Camera]:
    """The cameras of one rendering under a generator's camera model: ``random`` (one reference camera, drawn
    from ``rng``), ``fixed`` (the reference's fixed one) or ``arc`` (``n`` jittered cameras around ``target``)."""
    if model == "random":
        return [reference_camera(rng, width, height)]
    if model == "fixed":
        return [reference_camera(None, width, height)]
    if model == "arc":
        return cameras(target, n, rng, width, height)
    raise ValueError(f"unknown camera model {model!r} (known: {', '.join(CAMERA_MODELS)})")


def cameras(target, n: int = 4, rng: np.random.Generator | None = None, width: int = 320, height: int = 240,
            spread_deg: float = 70.0, distance: float = 3.0, height_m: float = 1.5) -> list[Camera]:
    """``n`` cameras on an arc in front of ``target`` (world −x side), spanning ±``spread_deg`` of azimuth
    (the ``arc`` camera model: this project's earlier one, far more complete than the reference's).

    With ``rng`` each camera is jittered: azimuth ±10°, distance ±0.4 m, height 1.0 – 2.0 m.
    """
    import pybullet as p

    out = []
    azimuths = np.linspace(-spread_deg, spread_deg, n) if n > 1 else np.zeros(1)
    for az in azimuths:
        d, h = distance, height_m
        if rng is not None:
            az, d, h = az + rng.uniform(-10, 10), d + rng.uniform(-0.4, 0.4), rng.uniform(1.0, 2.0)
        a = math.radians(180.0 + az)
        eye = [target[0] + d * math.cos(a), target[1] + d * math.sin(a), h]
        view = p.computeViewMatrix(eye, list(map(float, target)), [0, 0, 1])
        proj = p.computeProjectionMatrixFOV(60.0, width / height, 0.1, 10.0)
        out.append(Camera(view, proj, width, height))
    return out


def choose_part(scene: Scene, body: int, inst, names: dict[str, int]) -> int:  # names: joint name -> index
    """The joint to open: the door with the largest front (y–z) area, or the drawer the generator documents
    (``furniture.choose_drawer_index``: the highest below 1.1 m). Decided on the model's own geometry."""
    from taxpose_partnet.furniture import choose_drawer_index
    from taxpose_partnet.mobility import DRAWER_CATEGORIES

    cands = [names[j.name] if j.name in names else _by_child(scene, body, j.child) for j in inst.candidates()]
    boxes = [scene.link_aabb(body, [j]) for j in cands]
    lo_all, _ = scene.link_aabb(body, list(range(scene.p.getNumJoints(body, physicsClientId=scene.client))))
    if inst.category in DRAWER_CATEGORIES:
        return cands[choose_drawer_index([(lo[2] + hi[2]) / 2 - lo_all[2] for lo, hi in boxes])]
    areas = [round(float((hi[1] - lo[1]) * (hi[2] - lo[2])), 3) for lo, hi in boxes]
    return cands[max(range(len(cands)), key=lambda i: (areas[i], -i))]


def _by_child(scene: Scene, body: int, child: str) -> int:
    p = scene.p
    for j in range(p.getNumJoints(body, physicsClientId=scene.client)):
        if p.getJointInfo(body, j, physicsClientId=scene.client)[12].decode() == child:
            return j
    raise KeyError(child)


def _descendants(p, client, body: int, joint: int) -> list[int]:
    out, frontier = [joint], [joint]
    n = p.getNumJoints(body, physicsClientId=client)
    while frontier:
        parent = frontier.pop()
        for j in range(n):
            if p.getJointInfo(body, j, physicsClientId=client)[16] == parent:
                out.append(j)
                frontier.append(j)
    return out
