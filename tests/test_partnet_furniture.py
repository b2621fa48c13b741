"""Procedural furniture in PartNet-Mobility's layout, and the loader of that layout (plugin taxpose_partnet)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from taxpose_cli.errors import TaxposeError
from taxpose_partnet import furniture, layout
from taxpose_partnet.mobility import Library, parse_urdf, read_instance


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    root = tmp_path_factory.mktemp("pm")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TAXPOSE_PARTNET_OBJECTS", str(root))
        layout.write_library()
        yield Library()


def test_split_sizes_and_determinism(library):
    seen, unseen = library.ids("train"), library.ids("test")
    assert len(seen) == 54 and len(unseen) == 14 and not set(seen) & set(unseen)
    assert {library.category(i) for i in unseen} == set(furniture.CATEGORIES)
    a, _ = furniture.make_instance("oven_003")
    b, _ = furniture.make_instance("oven_003")
    assert all(np.array_equal(x[0], y[0]) for pa, pb in zip(a, b) for x, y in zip(pa.boxes, pb.boxes))
    hinges = {furniture.make_instance(f"fridge_{i:03d}")[1]["hinge"] for i in range(9)}
    assert {"left", "right"} <= hinges  # door sides vary (and the unseen French doors open both ways)


def test_layout_files(library):
    folder = library.root / "microwave_000"
    assert (folder / "mobility.urdf").exists() and list((folder / "textured_objs").glob("*.obj"))
    assert json.loads((folder / "meta.json").read_text())["model_cat"] == "Microwave"
    inst = library.get("microwave_000")
    assert inst.category == "microwave" and inst.key == "microwave/microwave_000"
    assert [j.kind for j in inst.candidates()] == ["revolute"]
    assert [j.kind for j in library.get("drawer_000").candidates()][0] == "prismatic"


def test_every_urdf_loads_and_joints_stay_within_limits(library):
    import pybullet as p

    from taxpose_partnet.render import quiet

    client = p.connect(p.DIRECT)
    try:
        for i in library.ids("train") + library.ids("test"):
            with quiet():
                body = p.loadURDF(str(library.get(i).urdf), useFixedBase=True, physicsClientId=client)
            moving = []
            for j in range(p.getNumJoints(body, physicsClientId=client)):
                info = p.getJointInfo(body, j, physicsClientId=client)
                if info[2] in (p.JOINT_REVOLUTE, p.JOINT_PRISMATIC):
                    lo, hi = info[8], info[9]
                    assert hi > lo, f"{i}: joint {info[1]} has no range"
                    moving.append((j, lo, hi))
                    # drive past the upper limit: the joint must stop at it
                    p.setJointMotorControl2(body, j, p.POSITION_CONTROL, targetPosition=hi + 1.0, force=50,
                                            physicsClientId=client)
            assert moving, f"{i} has no articulated joint"
            for _ in range(120):
                p.stepSimulation(physicsClientId=client)
            for j, lo, hi in moving:
                q = p.getJointState(body, j, physicsClientId=client)[0]
                assert lo - 0.02 <= q <= hi + 0.02, f"{i}: joint {j} at {q} outside [{lo}, {hi}]"
                assert q > lo + 0.3 * (hi - lo), f"{i}: joint {j} did not move ({q})"
            p.removeBody(body, physicsClientId=client)
    finally:
        p.disconnect(client)


def _write_fixture(root, with_semantics=True):
    """A tiny hand-written object in PartNet-Mobility's format: a box with a door, y-up meshes."""
    obj = root / "7236"
    (obj / "textured_objs").mkdir(parents=True)
    box = ("v -0.5 0 -0.5\nv 0.5 0 -0.5\nv 0.5 1 -0.5\nv -0.5 1 -0.5\nv -0.5 0 0.5\nv 0.5 0 0.5\nv 0.5 1 0.5\n"
           "v -0.5 1 0.5\nf 1 2 3\nf 1 3 4\nf 5 7 6\nf 5 8 7\nf 1 5 6\nf 1 6 2\nf 4 3 7\nf 4 7 8\nf 1 4 8\n"
           "f 1 8 5\nf 2 6 7\nf 2 7 3\n")
    (obj / "textured_objs" / "original-1.obj").write_text(box)
    door = box.replace("0.5\n", "0.53\n").replace("-0.5\n", "0.5\n")  # a slab in front (+z) of the box
    (obj / "textured_objs" / "original-2.obj").write_text(door)
    (obj / "mobility.urdf").write_text("""<?xml version="1.0" ?>
<robot name="partnet_7236">
  <link name="base"/>
  <link name="link_0">
    <visual name="door-1"><origin xyz="0.5 0 -0.53"/><geometry><mesh filename="textured_objs/original-2.obj"/></geometry></visual>
    <collision><origin xyz="0.5 0 -0.53"/><geometry><mesh filename="textured_objs/original-2.obj"/></geometry></collision>
  </link>
  <joint name="joint_0" type="revolute">
    <origin xyz="-0.5 0 0.53"/><axis xyz="0 -1 0"/>
    <child link="link_0"/><parent link="link_1"/>
    <limit lower="0.0" upper="1.5707963"/>
  </joint>
  <link name="link_1">
    <visual name="body-2"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/original-1.obj"/></geometry></visual>
    <collision><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/original-1.obj"/></geometry></collision>
  </link>
  <joint name="joint_1" type="fixed">
    <origin rpy="1.570796326794897 0 -1.570796326794897" xyz="0 0 0"/>
    <child link="link_1"/><parent link="base"/>
  </joint>
</robot>
""")
    (obj / "meta.json").write_text(json.dumps({"model_cat": "Microwave", "anno_id": "x", "model_id": "7236"}))
    if with_semantics:
        (obj / "semantics.txt").write_text("link_0 hinge door\nlink_1 static other_leaf\n")
    other = root / "9999"  # not a task category: ignored
    other.mkdir()
    (other / "meta.json").write_text(json.dumps({"model_cat": "Bucket"}))
    (other / "mobility.urdf").write_text("<robot name='x'/>")
    return obj


def test_loader_reads_a_hand_written_partnet_mobility_object(tmp_path):
    obj = _write_fixture(tmp_path)
    inst = read_instance(obj)
    assert inst.category == "microwave" and inst.id == "7236"
    (door,) = inst.candidates()
    assert (door.name, door.kind, door.parent, door.child) == ("joint_0", "revolute", "link_1", "link_0")
    assert door.upper == pytest.approx(1.5707963) and inst.semantics["link_0"] == ("hinge", "door")
    lib = Library(tmp_path)
    assert lib.ids("train") + lib.ids("test") == ["7236"]  # the Bucket is skipped
    assert lib.category("7236") == "microwave"


def test_loader_scene_opens_the_door_and_sits_on_the_floor(tmp_path):
    from taxpose_partnet.render import OPEN_FRACTION, Scene

    inst = read_instance(_write_fixture(tmp_path, with_semantics=False))
    scene = Scene()
    try:
        a = scene.load_anchor(inst)
        q = scene.p.getJointState(a.body, a.joint, physicsClientId=scene.client)[0]
        assert q == pytest.approx(OPEN_FRACTION * 1.5707963, abs=1e-4)
        lo, hi = scene.anchor_aabb("static")
        assert lo[2] == pytest.approx(0.0, abs=0.02) and hi[2] == pytest.approx(1.0, abs=0.03)
        assert lo[0] == pytest.approx(-0.5, abs=0.03)  # the mesh's +z front faces world −x
    finally:
        scene.close()


def test_loader_errors_name_the_file(tmp_path):
    obj = _write_fixture(tmp_path)
    (obj / "mobility.urdf").write_text("<robot><joint name='j' type='revolute'></joint></robot>")
    with pytest.raises(TaxposeError, match="mobility.urdf"):
        parse_urdf(obj / "mobility.urdf")
    (obj / "meta.json").write_text(json.dumps({"model_cat": "Bucket"}))
    with pytest.raises(TaxposeError, match="model_cat"):
        read_instance(obj)
    with pytest.raises(TaxposeError, match="no such folder"):
        Library(tmp_path / "missing")


def test_unseen_instances_are_new_designs():
    # seen and unseen instances come from disjoint structural templates, every category has two seen ones
    for category in furniture.CATEGORIES:
        seen = {furniture.make_instance(i)[1]["variant"] for i in furniture.instance_ids(category, "train")}
        unseen = {furniture.make_instance(i)[1]["variant"] for i in furniture.instance_ids(category, "test")}
        assert len(seen) >= 2 and unseen and not seen & unseen, category
        assert seen == set(furniture.VARIANTS[category][0]) and unseen <= set(furniture.VARIANTS[category][1])


def test_templates_differ_in_structure():
    # a top-freezer and French-door fridge have two doors; a two-column cabinet twice the drawers per row
    def doors(i):
        return sum(p.kind == "revolute" for p in furniture.make_instance(i)[0])

    by_variant = {furniture.make_instance(f"fridge_{k:03d}")[1]["variant"]: f"fridge_{k:03d}" for k in range(9)}
    assert doors(by_variant["one_door"]) == 1
    assert doors(by_variant["top_freezer"]) == 2 and doors(by_variant["french_doors"]) == 2
    wm = furniture.make_instance("washingmachine_000")[0][1]  # the round door: slabs narrowing to the rim
    n = furniture.ROUND_SLABS
    widths = [hi[1] - lo[1] for lo, hi in wm.boxes[:n]]
    mid = widths[n // 2]
    assert mid == max(widths) and widths[0] < 0.5 * mid and widths[-1] < 0.5 * mid
    assert widths[: n // 2] == sorted(widths[: n // 2])  # widening to the middle
