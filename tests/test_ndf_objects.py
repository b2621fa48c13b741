"""NDF plugin: procedural objects, their collision pieces, the splits and the ShapeNet-layout loader."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from trimesh.collision import CollisionManager

from taxpose_cli.errors import TaxposeError
from taxpose_ndf import objects
from taxpose_ndf.objects import (FAMILY_VERSION, SPLITS, VAL_SPLITS, ObjectLibrary, instance_ids, make_instance,
                                 neighbour_report, split_of, write_library)
from taxpose_ndf.shapes import (BOTTLE_SHOULDERS, CORNER, CORNERS, GRIPPER_OPENING, MAX_SCALE, MIN_SCALE,
                                MUG_HANDLES, MUG_PROFILES, PEG_DIAMETER, PEG_MARGIN, SPLIT_AXES, SPLIT_NAMES, TEST_GAP,
                                VAL_GAP, in_split)


pytestmark = pytest.mark.usefixtures("ndf_objects")


def _all(category):
    n_train, n_test = SPLITS[category]
    return range(n_train + n_test + VAL_SPLITS[category])


_GEOMETRY: dict = {}


def _geometry(category, i):
    if (category, i) not in _GEOMETRY:
        _GEOMETRY[category, i] = make_instance(category, i)[3]
    return _GEOMETRY[category, i]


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
    """The opening is in normalised units, so in metres it is the trial's scale times it: the smallest scale a
    trial draws is the tightest case (any larger scale only widens it). There, a 17 mm peg through the seat
    clears every handle, and some handles only just: less than 2 mm of room in all."""
    probe = trimesh.creation.cylinder(radius=PEG_DIAMETER / 2, height=0.3)
    s = MIN_SCALE["mug"]
    rooms, seen = [], set()
    for i in _all("mug"):
        v, f, _, g = make_instance("mug", i)
        manager = CollisionManager()
        manager.add_object("mug", trimesh.Trimesh(v * s, f))
        centre, normal = np.array(g["handle_centre"]) * s, np.array(g["handle_normal"])
        clearance = manager.min_distance_single(probe, transform=_probe_transform(centre, normal))
        room = g["handle_opening"][0] * s - PEG_DIAMETER  # the opening's width at this scale, less the peg
        assert room >= PEG_MARGIN - 1e-9 and clearance >= 0.4 * PEG_MARGIN, (i, room, clearance)
        assert clearance <= room / 2 + 0.001, (i, room, clearance)  # the seat is as wide as the opening says
        rooms.append(room)
        seen.add(g["family"]["handle"])
        # ...and the handle surrounds it: shifted outwards, up or down by the opening's size it hits the tube
        w, h = np.array(g["handle_opening"]) * s
        for shift in ([w, 0, 0], [0, 0, h / 2 + 0.004], [0, 0, -h / 2 - 0.004]):
            assert manager.in_collision_single(probe, transform=_probe_transform(centre + shift, normal)), (i, shift)
    assert seen == set(MUG_HANDLES)
    assert min(rooms) < 0.002 and max(rooms) > 0.008  # from just fitting to roomy
    assert sum(r < 0.003 for r in rooms) >= 5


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
    widest = 0.0
    for i in _all("bottle"):
        g = _geometry("bottle", i)
        assert 2 * g["body_radius"] * MAX_SCALE["bottle"] < 0.95 * GRIPPER_OPENING, i
        widest = max(widest, 2 * g["body_radius"] * MAX_SCALE["bottle"])
    assert widest > 0.85 * GRIPPER_OPENING  # the widest bottles are as wide as the gripper allows


@pytest.mark.parametrize("category", ["mug", "bowl", "bottle"])
def test_the_splits_are_disjoint_regions_of_the_family(category):
    ids = {s: instance_ids(category, s) for s in SPLIT_NAMES}
    n_train, n_test = SPLITS[category]
    assert {s: len(v) for s, v in ids.items()} == {"train": n_train, "val": VAL_SPLITS[category], "test": n_test}
    assert {"mug": (102, 12), "bowl": (156, 18), "bottle": (316, 36)}[category] == (n_train, n_test)
    everything = [i for v in ids.values() for i in v]
    assert len(set(everything)) == len(everything)  # no id in two splits
    axes = {s: np.array([[_geometry(category, int(i[-4:]))["split_axes"][a] for a in SPLIT_AXES[category]]
                         for i in v]) for s, v in ids.items()}
    for s, points in axes.items():
        for i, u in zip(ids[s], points):
            assert split_of(category, int(i[-4:])) == s
            assert [t for t in SPLIT_NAMES if in_split(category, t, u)] == [s], (i, u)  # in its region alone
    # the test (val) region is a corner of the split axes, the training instances at least TEST_GAP (VAL_GAP) away
    for s, gap in (("test", TEST_GAP), ("val", VAL_GAP)):
        corner = np.array(CORNERS[category][s])
        end = (corner > 0).astype(float)  # the corner's vertex
        assert np.all(np.abs(axes[s] - end) <= CORNER)
        nearest = np.linalg.norm(axes[s][:, None] - axes["train"][None], axis=2).min(1)
        assert nearest.min() >= gap - 1e-9, (s, nearest.min())
        # no training instance has both axes beyond (CORNER + gap) from the corner's ends
        assert not np.any(np.all(np.abs(axes["train"] - end) < CORNER + gap, axis=1))


def test_the_split_axes_are_the_shapes_numbers():
    """The held-out regions are regions of the shapes themselves: a test mug is taller and narrower at the
    bottom than any training mug that is both (val: squatter); a test bowl deeper and more flared (val: deeper
    and straighter-walled); a test bottle wider with a wider mouth (val: wider with a narrower neck)."""
    d = {c: {s: [_geometry(c, int(i[-4:]))["descriptors"] for i in instance_ids(c, s)] for s in SPLIT_NAMES}
         for c in ("mug", "bowl", "bottle")}
    mug_test = d["mug"]["test"]
    assert min(x["aspect"] for x in mug_test) > 1.6 and max(x["taper"] for x in mug_test) < 0.81
    assert not [x for x in d["mug"]["train"] if x["aspect"] > 1.30 and x["taper"] < 0.91]
    assert max(x["aspect"] for x in d["mug"]["val"]) < 0.83 and max(x["taper"] for x in d["mug"]["val"]) < 0.81
    assert min(x["depth"] for x in d["bowl"]["test"]) > 0.88 and max(x["squareness"] for x in d["bowl"]["test"]) < 1.85
    assert not [x for x in d["bowl"]["train"] if x["depth"] > 0.74 and x["squareness"] < 2.51]
    assert min(x["depth"] for x in d["bowl"]["val"]) > 0.88 and min(x["squareness"] for x in d["bowl"]["val"]) > 3.4
    assert not [x for x in d["bowl"]["train"] if x["depth"] > 0.86 and x["squareness"] > 3.33]
    bottle_test = d["bottle"]["test"]
    assert max(x["slenderness"] for x in bottle_test) < 5.4 and min(x["mouth"] for x in bottle_test) > 0.68
    assert not [x for x in d["bottle"]["train"] if x["slenderness"] < 6.18 and x["mouth"] > 0.56]


def test_every_family_type_appears_in_training():
    families = {c: [_geometry(c, int(i[-4:]))["family"] for i in instance_ids(c, "train")]
                for c in ("mug", "bowl", "bottle")}
    assert {f["profile"] for f in families["mug"]} == set(MUG_PROFILES)
    assert {f["handle"] for f in families["mug"]} == set(MUG_HANDLES)
    assert {f["profile"] for f in families["bowl"]} == {"flared", "rounded", "straight"}
    assert {f["depth"] for f in families["bowl"]} == {"plate", "bowl", "basin"}
    assert {f["shoulder"] for f in families["bottle"]} == set(BOTTLE_SHOULDERS)
    assert {f["body"] for f in families["bottle"]} == {"cylindrical", "bellied"}


@pytest.mark.parametrize("category", ["mug", "bowl", "bottle"])
def test_the_convex_pieces_cover_the_shape_and_stay_near_it(category):
    from scipy.spatial import ConvexHull, cKDTree

    step = {"mug": 5, "bowl": 9, "bottle": 19}[category]
    for i in list(_all(category))[::step]:
        v, f, pieces, _ = make_instance(category, i)
        mesh = trimesh.Trimesh(v, f, process=False)
        surface, _ = trimesh.sample.sample_surface(mesh, 3000, seed=i)
        hulls = [ConvexHull(p).equations for p in pieces]
        # every surface point is inside some piece, or within 5 mm of one at the largest scale (0.015 units):
        # the pieces' flat chords between the sampled profile points
        outside = np.min([np.max(surface @ eq[:, :3].T + eq[:, 3], axis=1) for eq in hulls], axis=0)
        assert np.quantile(outside, 0.99) < 0.006 and outside.max() < 0.015, (category, i, outside.max())
        dense, _ = trimesh.sample.sample_surface(mesh, 30000, seed=i + 1)
        far = cKDTree(dense).query(np.concatenate(pieces))[0]
        assert far.max() < 0.02, (category, i, far.max())  # no piece sticks out of the shape


def test_the_loader_reads_what_the_generator_wrote(tmp_path):
    root = write_library(tmp_path / "mugs", "mug", splits=("test", "val"))
    lib = ObjectLibrary("mug", root)
    assert lib.ids("test") == instance_ids("mug", "test") and lib.ids("val") == instance_ids("mug", "val")
    with pytest.raises(TaxposeError, match="no train objects"):
        lib.ids("train")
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


def test_test_is_farther_from_training_than_val_and_val_than_train():
    """Nearest-training-neighbour distances (for a training instance: the nearest other one), per split."""
    report = neighbour_report("mug")
    mean = {s: {k: v["mean"] for k, v in r["summary"].items()} for s, r in report["splits"].items()}
    assert report["version"] == FAMILY_VERSION == "ndf-families-v2"
    for k in ("axes", "chamfer"):
        assert mean["test"][k] > mean["val"][k] > mean["train"][k], (k, mean)
    assert mean["test"]["axes"] > 3 * mean["train"]["axes"]
    assert [r["id"] for r in report["splits"]["val"]["instances"]] == instance_ids("mug", "val")
    for s in ("bowl", "bottle"):  # the split axes alone (the Chamfer distances take a minute for the bottles)
        r = neighbour_report(s, chamfer=False)["splits"]
        assert r["test"]["summary"]["axes"]["mean"] > r["val"]["summary"]["axes"]["mean"] > \
            r["train"]["summary"]["axes"]["mean"]


def test_generate_and_eval_take_the_val_split(tmp_path):
    """`--split val` draws from the validation instances in both hooks; the dataset names the family version
    and results.json the split; a split the evaluation must not use is refused."""
    import json

    from typer.testing import CliRunner

    from conftest import untrained_checkpoint
    from taxpose_cli.cli import app
    from taxpose_cli.dataset import Dataset

    small = ["--image-size", "320x240"]
    data = tmp_path / "mug_place_val.h5"
    result = CliRunner().invoke(app, ["data", "generate", "ndf", "--object", "mug", "--phase", "place", "-n", "1",
                                      "--split", "val", "-o", str(data), *small])
    assert result.exit_code == 0, result.output
    ds = Dataset(data)
    assert ds.info.generator["objects"] == FAMILY_VERSION and ds.info.generator["split"] == "val"
    assert ds[0].action_id in instance_ids("mug", "val")
    tiny = {"model.emb_dims": 32, "model.ff_dims": 64, "model.k": 8, "sample.num_points": 96}
    models = [untrained_checkpoint(tmp_path / f"{p}.pt", f"ndf.mug_{p}", overrides=tiny) for p in ("grasp", "place")]
    out = tmp_path / "r.json"
    args = ["eval", "ndf", "--object", "mug", "--trials", "1", "--grasp-model", str(models[0]), "--place-model",
            str(models[1]), "-o", str(out), "--no-executed", "--device", "cpu", "--precision", "fp32", *small]
    result = CliRunner().invoke(app, args + ["--split", "val"])
    assert result.exit_code == 0, result.output
    r = json.loads(out.read_text())
    assert r["split"] == "val" and r["per_trial"][0]["instance"] in instance_ids("mug", "val")
    result = CliRunner().invoke(app, args + ["--split", "train", "-o", str(tmp_path / "no.json")])
    assert result.exit_code == 2 and "--split" in result.output and not (tmp_path / "no.json").exists()
