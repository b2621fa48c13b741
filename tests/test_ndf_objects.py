"""NDF plugin: procedural objects, their collision pieces, the splits and the ShapeNet-layout loader."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from trimesh.collision import CollisionManager

from taxpose_cli.errors import TaxposeError
from taxpose_ndf import objects
from taxpose_ndf.objects import SPLITS, ObjectLibrary, instance_ids, make_instance, write_library
from taxpose_ndf.shapes import GRIPPER_OPENING, MAX_SCALE, MIN_SCALE, PEG_DIAMETER


@pytest.fixture(autouse=True)
def _objects_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("TAXPOSE_NDF_OBJECTS", str(tmp_path_factory.getbasetemp() / "ndf-objects"))


def _all(category):
    n_train, n_test = SPLITS[category]
    return range(n_train + n_test)


@pytest.mark.parametrize("category", ["mug", "bowl", "bottle"])
def test_meshes_are_watertight_normalised_and_deterministic(category):
    step = 1 if category == "mug" else 7
    for i in list(_all(category))[::step]:
        v, f, pieces, g = make_instance(category, i)
        mesh = trimesh.Trimesh(v, f, process=True)
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0, (category, i)
        lo, hi = v.min(0), v.max(0)
        assert np.linalg.norm(hi - lo) == pytest.approx(1.0)  # unit bounding-box diagonal
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)  # centred on the box centre
        assert len(pieces) > 5 and all(len(p) >= 4 for p in pieces)
    v2 = make_instance(category, 3)
    np.testing.assert_array_equal(make_instance(category, 3)[0], v2[0])


def _probe_transform(centre, normal):
    """A 17 mm cylinder (trimesh: along z) turned to lie along ``normal`` through ``centre``."""
    T = trimesh.geometry.align_vectors([0, 0, 1.0], normal)
    T[:3, 3] = centre
    return T


def test_a_peg_sized_probe_passes_through_every_mug_handle():
    probe = trimesh.creation.cylinder(radius=PEG_DIAMETER / 2, height=0.3)
    for i in _all("mug"):
        v, f, _, g = make_instance("mug", i)
        s = MIN_SCALE["mug"]  # the tightest case: the smallest scale a trial draws
        manager = CollisionManager()
        manager.add_object("mug", trimesh.Trimesh(v * s, f))
        centre, normal = np.array(g["handle_centre"]) * s, np.array(g["handle_normal"])
        assert manager.min_distance_single(probe, transform=_probe_transform(centre, normal)) > 0.0015, i
        # ...and the handle surrounds it: shifted outwards, up or down by the opening's size it hits the tube
        w, h = np.array(g["handle_opening"]) * s
        for shift in ([w, 0, 0], [0, 0, h / 2 + 0.004], [0, 0, -h / 2 - 0.004]):
            assert manager.in_collision_single(probe, transform=_probe_transform(centre + shift, normal)), (i, shift)


def test_the_pybullet_collision_pieces_keep_the_handle_open():
    import pybullet as p

    lib = ObjectLibrary("mug")
    asset = lib.get(lib.ids("test")[0])
    g, s = asset.geometry, 0.3
    cid = p.connect(p.DIRECT)
    try:
        col = p.createCollisionShape(p.GEOM_MESH, fileName=str(asset.collision), meshScale=[s] * 3,
                                     physicsClientId=cid)
        body = p.createMultiBody(0, col, baseOrientation=_quat(objects.UPRIGHT_R), physicsClientId=cid)
        assert p.getCollisionShapeData(body, -1, physicsClientId=cid).__len__() > 20  # a compound of pieces
        n = np.array(g["handle_normal"])
        centre = np.array(g["handle_centre"]) * s
        far = (np.array(g["handle_far"]) + [g["handle_tube_radius"], 0, 0]) * s  # on the tube's centre line
        through = p.rayTest((centre - 0.2 * n).tolist(), (centre + 0.2 * n).tolist(), physicsClientId=cid)[0]
        tube = p.rayTest((far - 0.2 * n).tolist(), (far + 0.2 * n).tolist(), physicsClientId=cid)[0]
        assert through[0] == -1 and tube[0] == body
        peg = p.createMultiBody(0, p.createCollisionShape(p.GEOM_CYLINDER, radius=PEG_DIAMETER / 2, height=0.3,
                                                          physicsClientId=cid),
                                basePosition=centre.tolist(), baseOrientation=_quat(_rot_z_to(n)),
                                physicsClientId=cid)
        assert not p.getClosestPoints(body, peg, 0.001, physicsClientId=cid)
    finally:
        p.disconnect(cid)


def _quat(R):
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat().tolist()


def _rot_z_to(n):
    return trimesh.geometry.align_vectors([0, 0, 1.0], n)[:3, :3]


def test_bottles_fit_the_gripper_at_the_largest_scale():
    for i in list(_all("bottle"))[::3]:
        g = make_instance("bottle", i)[3]
        assert 2 * g["body_radius"] * MAX_SCALE["bottle"] < 0.95 * GRIPPER_OPENING, i


@pytest.mark.parametrize("category", ["mug", "bowl", "bottle"])
def test_train_and_test_instances_are_disjoint_and_large_enough(category):
    train, test = set(instance_ids(category, "train")), set(instance_ids(category, "test"))
    assert not train & test
    assert (len(train), len(test)) >= SPLITS[category]
    assert SPLITS[category] == {"mug": (102, 12), "bowl": (156, 18), "bottle": (316, 36)}[category]


def test_the_loader_reads_what_the_generator_wrote(tmp_path):
    root = write_library(tmp_path / "mugs", "mug", splits=("test",))
    lib = ObjectLibrary("mug", root)
    assert lib.ids("test") == instance_ids("mug", "test")
    first = lib.ids("test")[0]
    assert (root / first / "models" / "model_normalized.obj").exists()
    asset = lib.get(first)
    v, _, pieces, g = make_instance("mug", int(first.split("_")[1]))
    np.testing.assert_allclose(asset.lo, v.min(0), atol=1e-6)
    np.testing.assert_allclose(asset.hi, v.max(0), atol=1e-6)
    assert asset.geometry["handle_centre"] == pytest.approx(g["handle_centre"])
    assert sum(line.startswith("o ") for line in asset.collision.read_text().splitlines()) == len(pieces)
    # the file frame is ShapeNet's (y up): the mug's height is along y in the file
    file_v = trimesh.load(asset.visual, force="mesh", process=False).vertices
    assert np.ptp(file_v[:, 1]) == pytest.approx(np.ptp(v[:, 2]), rel=1e-5)


def test_a_real_mesh_without_pieces_gets_a_convex_decomposition(tmp_path):
    import shutil

    src = ObjectLibrary("mug").get("mug_0000")
    dst = tmp_path / "shapenet" / "1a2b3c" / "models"
    dst.mkdir(parents=True)
    shutil.copy(src.visual, dst / "model_normalized.obj")
    with pytest.warns(UserWarning, match="one object only"):
        lib = ObjectLibrary("mug", tmp_path / "shapenet")
    asset = lib.get("1a2b3c")
    assert asset.geometry is None and asset.collision.exists() and asset.collision != asset.visual


def test_an_empty_objects_folder_is_refused(tmp_path):
    with pytest.raises(TaxposeError, match="no objects"):
        ObjectLibrary("mug", tmp_path)
    with pytest.raises(TaxposeError, match="no such folder"):
        ObjectLibrary("mug", tmp_path / "missing")
    with pytest.raises(TaxposeError, match="unknown object"):
        ObjectLibrary("teapot")


def test_ndf_categories_pretrain_through_the_cli(tmp_path):
    """`taxpose pretrain --category mug` samples the procedural mugs and writes an embedding checkpoint."""
    import torch
    from typer.testing import CliRunner

    from taxpose_cli.cli import app
    from taxpose_cli.plugins import all_categories

    cats = all_categories()
    assert {"mug", "bowl", "bottle", "rack", "slab", "gripper"} <= set(cats)
    rack = cats["rack"][1].sample_cloud("rack", np.random.default_rng(0))
    assert rack.shape[1] == 3 and len(rack) > 1000 and abs(rack[:, 0].mean() - 0.59) < 0.05  # the post at x 0.59
    mug = cats["mug"][1]
    assert len(mug.instances("train")) == 102 and not set(mug.instances("train")) & set(mug.instances("test"))
    cloud = mug.sample_cloud("mug_0003", np.random.default_rng(0))
    extent = cloud.max(0) - cloud.min(0)
    assert cloud.shape[1] == 3 and 0.08 < np.linalg.norm(extent) < 0.4  # unit diagonal × scale 0.175–0.35
    settings = ["train.emb_dims=16", "train.k=8", "train.num_points=64", "train.batch_size=2", "train.steps=2",
                "train.max_instances=2", "train.clouds_per_instance=1"]
    args = ["pretrain", "--category", "mug", "-o", str(tmp_path / "mug.pt")]
    result = CliRunner().invoke(app, args + [a for s in settings for a in ("--set", s)])
    assert result.exit_code == 0, result.output
    assert torch.load(tmp_path / "mug.pt", weights_only=True)["category"] == "mug"
