"""The Panda fingers' two collision models (taxpose_cli.planning.panda): ``ndf``, pybullet_data's finger.obj (the
original benchmark's), and ``franka``, the manufacturer's boxes with a flat rubber tip. The franka URDF is written
once into the cache, named by its text; it loads in PyBullet with the boxes where franka_description puts them,
mirrored on the right finger; the planner's hull of a finger holds all of its boxes and reaches no further; its rubber tip meets a shallowly gripped wall square on,
at the depth it was pressed in; and a bad model name is refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import taxpose_cli.planning.panda as panda
from taxpose_cli.planning.panda import (FINGERS, FRANKA_FINGER_BOXES, PandaGeometry, inside_hull, panda_client,
                                        urdf_path)


@pytest.fixture(autouse=True)
def _finger_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("TAXPOSE_PANDA_CACHE", str(tmp_path_factory.getbasetemp() / "panda"))
    panda._franka_fingers_urdf.cache_clear()
    yield
    panda._franka_fingers_urdf.cache_clear()


def test_the_franka_urdf_is_written_once_into_the_cache_and_named_by_its_text(tmp_path, monkeypatch):
    monkeypatch.setenv("TAXPOSE_PANDA_CACHE", str(tmp_path))
    panda._franka_fingers_urdf.cache_clear()
    first = Path(urdf_path("franka"))
    assert first.parent == tmp_path and [p.name for p in tmp_path.iterdir()] == [first.name]  # no temporary left
    stamp = first.stat().st_mtime_ns
    panda._franka_fingers_urdf.cache_clear()  # another process: finds the file, does not write it again
    assert Path(urdf_path("franka")) == first and first.stat().st_mtime_ns == stamp
    text = first.read_text()
    assert text.count("<box ") == 8 and "finger.obj" in text and "package://" not in text  # visuals by path


def _finger_frame(kin, link: int) -> np.ndarray:
    """The finger link's URDF frame (4, 4) in the world (its joint frame; PyBullet reports the inertial one)."""
    return kin.link_poses([link])[0]


def test_the_franka_fingers_are_four_boxes_mirrored_and_ndf_is_the_original_mesh():
    import pybullet as p

    kin = panda_client(fingers="franka")
    try:
        for link, side in zip(FINGERS, (1.0, -1.0)):
            shapes = p.getCollisionShapeData(kin.body, link, physicsClientId=kin.cid)
            assert [s[2] for s in shapes] == [p.GEOM_BOX] * 4
            assert [tuple(np.round(s[3], 6)) for s in shapes] == [tuple(b[2]) for b in FRANKA_FINGER_BOXES]
        # the rubber tips face each other: the left's pad face at +y of the right's, both at the fingers' joints
        kin.set_joints(np.zeros(7), fingers=0.02)
        left, right = (_finger_frame(kin, f) for f in FINGERS)
        assert np.allclose(np.linalg.inv(left)[:3, :3] @ right[:3, :3], np.eye(3), atol=1e-9)
        assert np.isclose((np.linalg.inv(right) @ left)[1, 3], 0.04, atol=1e-6)  # 2 x 0.02 apart along y
    finally:
        p.disconnect(kin.cid)
    assert urdf_path("ndf").endswith("pybullet_data/franka_panda/panda.urdf")
    with pytest.raises(ValueError, match="fingers must be one of ndf, franka"):
        urdf_path("robotiq")


def test_the_planners_finger_hull_holds_every_box_of_the_physics():
    import trimesh

    kin = panda_client(fingers="franka")
    try:
        geo = PandaGeometry(kin)
        frames = geo.place(np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]))
        for link, side in zip(FINGERS, (1.0, -1.0)):
            i = geo.links.index(link)
            T = frames[i]
            for xyz, rpy, size in FRANKA_FINGER_BOXES:
                from scipy.spatial.transform import Rotation

                box = trimesh.creation.box(size)
                B = np.eye(4)
                B[:3, :3] = Rotation.from_euler("xyz", [side * rpy[0], rpy[1], rpy[2]]).as_matrix()
                B[:3, 3] = [xyz[0], side * xyz[1], xyz[2]]
                corners = (np.asarray(box.vertices) * 0.999) @ B[:3, :3].T + B[:3, 3]  # just inside each corner
                world = corners @ T[:3, :3].T + T[:3, 3]
                assert all(inside_hull(geo.planes[i], T, w[None]) for w in world)
            # and not much more: the hull reaches no further than the boxes' corners
            assert np.abs(geo.hulls[i]).max(axis=0) == pytest.approx([0.011, 0.026, 0.0545], abs=1e-6)
    finally:
        kin.p.disconnect(kin.cid)


def _pad_contact(kin, overlap: float, depth: float = 0.0005) -> tuple[float, float]:
    """A thin wall (0.5 mm, 20 mm wide) reaching ``overlap`` between the left finger's pad and past its tip, as a
    mug's rim is gripped, pressed ``depth`` past the pad's face (y = 0 of the finger frame): the deepest
    contact's normal, as its angle (deg) from the closing axis, and its penetration (m, positive)."""
    from taxpose_cli.geometry import quat_of

    p, c = kin.p, kin.cid
    kin.set_joints(np.zeros(7), fingers=0.02)
    F = _finger_frame(kin, FINGERS[0])
    tip = FRANKA_FINGER_BOXES[-1][0][2] + FRANKA_FINGER_BOXES[-1][2][2] / 2  # the rubber tip's end, z 0.0545
    half = np.array([0.010, 0.00025, 0.006])
    centre = np.array([0.0, -half[1] + depth, tip - overlap + half[2]])
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half.tolist(), physicsClientId=c)
    body = p.createMultiBody(0, shape, basePosition=(F[:3, :3] @ centre + F[:3, 3]).tolist(),
                             baseOrientation=quat_of(F[:3, :3]), physicsClientId=c)
    try:
        pts = p.getClosestPoints(kin.body, body, 0.001, linkIndexA=FINGERS[0], physicsClientId=c)
        assert pts, "the wall must touch the pad"
        deepest = min(pts, key=lambda q: q[8])
        cos = min(1.0, abs(float(np.asarray(deepest[7]) @ F[:3, 1])))
        return float(np.degrees(np.arccos(cos))), -float(deepest[8])
    finally:
        p.removeBody(body, physicsClientId=c)


@pytest.mark.parametrize("overlap", [0.0025, 0.004, 0.008])
def test_the_rubber_tip_is_flat_at_the_pads_face_down_to_its_last_2_mm(overlap):
    """The franka pad meets a shallowly gripped wall square on (normal along the closing axis), at the depth
    it was pressed in: the tip box is where franka_description puts it, its face at the finger frame's y = 0."""
    kin = panda_client(fingers="franka")
    try:
        tilt, depth = _pad_contact(kin, overlap)
        assert tilt < 1.0
        assert depth == pytest.approx(0.0005, abs=5e-5)
    finally:
        kin.p.disconnect(kin.cid)
