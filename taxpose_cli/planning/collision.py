"""Collision checks of the moving action object against the anchor and the support surface.

Frames: everything is in the frame of the input clouds (metres). The anchor mesh and the
support surface (the table: everything below the plane ``z = table_z``) are fixed; the action mesh is at its observed pose, and a pose ``T`` (4×4, ``p' = R p + t`` on column
vectors, ``P @ R.T + t`` on row arrays) moves it.

The support surface is the halfspace ``z <= table_z`` (an ``fcl.Halfspace``). Each check tests
it exactly and cheaply as "the action's lowest convex-hull vertex is below ``table_z``" (FCL's
mesh-vs-box traversal costs ~0.5 ms a check when the action rests on the table); FCL's contacts
with the halfspace count towards the penetration depth.

python-fcl's BVHModel is a surface mesh: it reports intersecting triangles, not one object lying
wholly inside another. Such containment is caught with the reconstructions' signed-distance
grids, probed at a few vertices of every connected component (when the surfaces do not
intersect, a component is wholly inside or wholly outside, so the probes agree).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from taxpose_cli.geometry import apply_transform
from taxpose_cli.native import import_native

if TYPE_CHECKING:
    from taxpose_cli.planning.meshing import Reconstruction

MAX_CONTACTS = 1000  # contacts gathered for the penetration depth
PROBES_PER_COMPONENT = 8


def table_height(clouds: list[np.ndarray], recs: list["Reconstruction"], support_z: float | None = None) -> float:
    """The support plane's z: ``support_z`` (default: the clouds' lowest z) lowered by how far the
    reconstructed meshes reach below their clouds (+0.1 mm), so that an object resting on the
    table at its observed pose is not in collision with it."""
    if support_z is None:
        support_z = min(float(c[:, 2].min()) for c in clouds)
    bulge = max([float(c[:, 2].min() - r.mesh.bounds[0, 2]) for c, r in zip(clouds, recs)] + [0.0])
    return float(support_z) - bulge - 1e-4


def _bvh(mesh):
    """An FCL BVHModel of a trimesh (vertices (V, 3), faces (F, 3))."""
    fcl = import_native("fcl", "collision checking")

    model = fcl.BVHModel()
    model.beginModel(len(mesh.vertices), len(mesh.faces))
    model.addSubModel(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32))
    model.endModel()
    return model


def _probes(mesh) -> tuple[list[np.ndarray], np.ndarray]:
    """Per connected component: up to PROBES_PER_COMPONENT evenly spread vertices (P, 3), and
    the components' vertex means (C, 3) (inside their convex hulls, for quick exclusions)."""
    probes, means = [], []
    for part in mesh.split(only_watertight=False):
        verts = np.asarray(part.vertices)
        idx = np.linspace(0, len(verts) - 1, min(PROBES_PER_COMPONENT, len(verts))).round().astype(int)
        probes.append(verts[idx])
        means.append(verts.mean(axis=0))
    return probes, np.asarray(means).reshape(-1, 3)


def _invert(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R.T, -R.T @ t
    return out


class CollisionChecker:
    """Tests the action object at a pose against the anchor and the table; counts the tests.

    ``table_z`` is the height of the support surface's top face (None: no support surface).
    ``checks`` counts :meth:`in_collision` calls (the planner's budget and the bench use it).
    """

    def __init__(self, anchor: "Reconstruction", action: "Reconstruction", table_z: float | None):
        import fcl

        self.anchor, self.action, self.table_z = anchor, action, table_z
        self._anchor_obj = fcl.CollisionObject(_bvh(anchor.mesh), fcl.Transform())
        self._action_obj = fcl.CollisionObject(_bvh(action.mesh), fcl.Transform())
        self._action_verts = np.asarray(action.mesh.vertices, dtype=np.float64)  # (V, 3)
        self._anchor_verts = np.asarray(anchor.mesh.vertices, dtype=np.float64)  # (W, 3)
        self._anchor_lo, self._anchor_hi = anchor.mesh.bounds  # (3,), (3,)
        self._action_probes = _probes(action.mesh)
        self._anchor_probes = _probes(anchor.mesh)
        # the action's bounding sphere about its AABB centre, for a cheap far-from-anchor test
        self._action_centre = action.mesh.bounds.mean(axis=0)  # (3,)
        self._action_radius = float(np.linalg.norm(self._action_verts - self._action_centre, axis=1).max())
        self._hull_verts = np.asarray(action.mesh.convex_hull.vertices, dtype=np.float64)  # (H, 3)
        self._table_obj = None
        if table_z is not None:
            plane = fcl.Halfspace(np.array([0.0, 0.0, 1.0]), float(table_z))  # n·p <= d
            self._table_obj = fcl.CollisionObject(plane, fcl.Transform())
        self._request = fcl.CollisionRequest()
        self.checks = 0

    def _place(self, T: np.ndarray) -> None:
        import fcl

        self._action_obj.setTransform(fcl.Transform(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])))

    def _near_anchor(self, c: np.ndarray) -> bool:
        """Whether the action's bounding sphere, centred at c (3,), reaches the anchor's box."""
        gap = np.maximum(np.maximum(self._anchor_lo - c, c - self._anchor_hi), 0.0)
        return float(gap @ gap) <= self._action_radius**2

    def _contained(self, T: np.ndarray, c: np.ndarray) -> bool:
        """Whether a component of one object lies wholly inside the other (surfaces apart).

        Only components whose vertex mean lies in the other object's bounding box (anchor) or
        sphere (action, centred at c) can be; their probes' mean signed distance decides."""
        R, t = T[:3, :3], T[:3, 3]
        probes, means = self._action_probes
        moved = means @ R.T + t  # (C, 3)
        for k in np.flatnonzero(((moved >= self._anchor_lo) & (moved <= self._anchor_hi)).all(axis=1)):
            if self.anchor.sdf_at(R @ probes[k][0] + t) > self.anchor.voxel:
                continue  # its first probe is clearly outside: the component is
            if self.anchor.signed_distance_nearest(probes[k] @ R.T + t).mean() < 0.0:
                return True
        probes, means = self._anchor_probes
        close = ((means - c) ** 2).sum(axis=1) <= self._action_radius**2
        for k in np.flatnonzero(close):
            if self.action.sdf_at((probes[k][0] - t) @ R) > self.action.voxel:
                continue
            if self.action.signed_distance_nearest((probes[k] - t) @ R).mean() < 0.0:
                return True
        return False

    def _below_table(self, T: np.ndarray) -> bool:
        """Whether the action at T reaches below the support plane (exact: its lowest hull vertex)."""
        return self.table_z is not None and float((self._hull_verts @ T[2, :3]).min() + T[2, 3]) < self.table_z

    def in_collision(self, T: np.ndarray) -> bool:
        """Whether the action at pose T (4, 4) touches the table or the anchor, or lies inside it."""
        import fcl

        self.checks += 1
        if self._below_table(T):
            return True
        c = T[:3, :3] @ self._action_centre + T[:3, 3]  # (3,) the action's bounding-sphere centre
        if not self._near_anchor(c):
            return False
        self._place(T)
        if fcl.collide(self._anchor_obj, self._action_obj, self._request, fcl.CollisionResult()):
            return True
        return self._contained(T, c)

    def penetration_depth(self, T: np.ndarray) -> float:
        """How deep (metres) the action at pose T is in the anchor or the table; 0 if free.

        The largest of: FCL's contact depths (``enable_contact``, up to MAX_CONTACTS contacts),
        the depth of the action's lowest vertex below the table, and the deepest vertex of either
        object inside the other (signed-distance grids, about half a voxel accurate).
        """
        import fcl

        self._place(T)
        request = fcl.CollisionRequest(num_max_contacts=MAX_CONTACTS, enable_contact=True)
        depth = 0.0
        others = [self._anchor_obj] + ([self._table_obj] if self._table_obj is not None else [])
        for other in others:
            result = fcl.CollisionResult()
            if fcl.collide(other, self._action_obj, request, result):
                depth = max([depth] + [float(c.penetration_depth) for c in result.contacts])
        moved = apply_transform(T, self._action_verts)  # (V, 3)
        if self.table_z is not None:
            depth = max(depth, float(self.table_z - moved[:, 2].min()))
        depth = max(depth, -float(self.anchor.signed_distance(moved).min()))
        depth = max(depth, -float(self.action.signed_distance(apply_transform(_invert(T), self._anchor_verts)).min()))
        return max(depth, 0.0)


def scene_meshes(pts_a, pts_b, voxel: float, support_z: float | None, support: bool):
    """The action's and anchor's reconstructions and the table plane's height (None without ``support``):
    (rec_a, rec_b, table_z, support_z), the support at the lowest point of both clouds by default."""
    from taxpose_cli.planning.meshing import reconstruct

    rec_a = reconstruct(pts_a, voxel, where="action cloud")
    rec_b = reconstruct(pts_b, voxel, where="anchor cloud")
    table_z = None
    if support:
        support_z = float(min(pts_a[:, 2].min(), pts_b[:, 2].min())) if support_z is None else float(support_z)
        table_z = table_height([pts_a, pts_b], [rec_a, rec_b], support_z)
    return rec_a, rec_b, table_z, support_z
