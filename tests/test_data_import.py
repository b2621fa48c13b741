"""`taxpose data import`: JSON Lines manifests and the original TAX-Pose NDF demo files, written here."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import TINY, box_surface
from taxpose_cli.cli import app
from taxpose_cli.cloud_io import read_cloud, write_cloud
from taxpose_cli.dataset import Dataset

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def rigid(angle: float, t) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def write_manifest(path: Path, lines: list) -> Path:
    path.write_text("".join((x if isinstance(x, str) else json.dumps(x)) + "\n" for x in lines))
    return path


@pytest.fixture
def clouds(tmp_path):
    """Cloud files of two demos in PLY (with colours), XYZ and NPY, plus a label file, in tmp/demos/."""
    rng = np.random.default_rng(0)
    d = tmp_path / "demos"
    (d / "sub").mkdir(parents=True)
    mug = box_surface(200, [0.06, 0.04, 0.1], rng) + [-0.05, -0.03, 0.08]
    rack = np.concatenate([box_surface(150, [0.3, 0.2, 0.04], rng), box_surface(100, [0.05, 0.05, 0.2], rng)])
    mug2 = box_surface(180, [0.05, 0.05, 0.09], rng)
    rack2 = rack + [0.01, 0.0, 0.0]
    rgb = rng.integers(0, 256, (200, 3)).astype(np.uint8)
    write_cloud(d / "mug0.ply", mug, rgb / 255.0)
    np.savetxt(d / "rack0.xyz", rack, fmt="%.17g")
    np.save(d / "sub" / "mug1.npy", mug2)
    write_cloud(d / "rack1.ply", rack2)
    labels = rng.integers(0, 3, 200)
    np.save(d / "mug0_labels.npy", labels)
    return {"dir": d, "mug": mug, "rack": rack, "mug2": mug2, "rack2": rack2, "rgb": rgb, "labels": labels}


def good_lines(T):
    return [
        "# two demos; blank lines and comments are skipped",
        {"action": "mug0.ply", "anchor": "rack0.xyz", "goal": "on", "action_id": "mug0", "anchor_id": "rack",
         "action_labels": "mug0_labels.npy"},
        "",
        {"action": "sub/mug1.npy", "anchor": "rack1.ply", "transform": T.tolist(), "goal": "in",
         "action_scale": 1.5},
        "   # an indented comment",
        {"action": "mug0.ply", "anchor": "rack0.xyz"},
    ]


def test_manifest_import_reads_every_format_and_field(tmp_path, clouds):
    T = rigid(0.3, [0.1, -0.2, 0.05])
    manifest = write_manifest(clouds["dir"] / "manifest.jsonl", good_lines(T))
    out = tmp_path / "out" / "demos.h5"
    result = invoke("data", "import", manifest, "-o", out, "--task", "my.place", "--phase", "place", "--seed", 7)
    assert result.exit_code == 0, result.output
    assert result.stdout == "" and f"wrote {out}: 3 demos" in result.output  # the confirmation is on stderr
    ds = Dataset(out)
    info = ds.info
    assert (info.task, info.phase, info.seed, info.goal_names) == ("my.place", "place", 7, ["on", "in"])
    assert info.generator == {"importer": "manifest", "manifest": str(manifest)}
    d0, d1, d2 = ds
    assert np.allclose(d0.action_points, clouds["mug"], atol=1e-6)
    assert np.array_equal(d0.anchor_points, clouds["rack"].astype(np.float32))  # XYZ keeps every digit
    assert np.array_equal(d0.action_colors, clouds["rgb"]) and d0.anchor_colors is None  # XYZ has no colours
    assert np.array_equal(d0.action_labels, clouds["labels"]) and d0.action_labels.dtype == np.int32
    assert d0.anchor_labels is None and d0.transform is None  # absent = identity = clouds in task pose
    assert (d0.action_id, d0.anchor_id, d0.goal) == ("mug0", "rack", 0)
    assert np.array_equal(d1.action_points, clouds["mug2"].astype(np.float32))
    assert np.allclose(d1.anchor_points, clouds["rack2"], atol=1e-6)
    assert np.array_equal(d1.transform, T) and d1.goal == 1 and d1.action_scale == 1.5
    assert d1.action_colors is None and d1.action_id == ""
    assert d2.goal == -1 and d2.transform is None


def test_goals_option_fixes_the_order_and_refuses_others(tmp_path, clouds):
    manifest = write_manifest(clouds["dir"] / "m.jsonl", good_lines(np.eye(4)))
    out = tmp_path / "g.h5"
    result = invoke("data", "import", manifest, "-o", out, "--task", "my.gc", "--goals", "left,in,on")
    assert result.exit_code == 0, result.output
    ds = Dataset(out)
    assert ds.info.goal_names == ["left", "in", "on"] and [d.goal for d in ds] == [2, 1, -1]
    result = invoke("data", "import", manifest, "-o", tmp_path / "h.h5", "--task", "my.gc", "--goals", "in")
    assert result.exit_code == 2
    assert result.output.strip() == f"error: {manifest}: line 2: goal 'on' is not one of --goals (in)"


def bad_cases(d: Path):
    """(name, manifest line 4, fragment expected after 'line 4: ')."""
    (d / "garbage.ply").write_bytes(b"ply\nformat nonsense\n")
    (d / "cloud.txt").write_text("0 0 0\n")
    (d / "folder.ply").mkdir(exist_ok=True)
    np.save(d / "short_labels.npy", np.zeros(199, dtype=np.int64))
    np.save(d / "float_labels.npy", np.zeros(200))
    np.save(d / "grid_labels.npy", np.zeros((200, 1), dtype=np.int64))
    ok = {"action": "mug0.ply", "anchor": "rack0.xyz"}
    scaled = (2 * np.eye(4)).tolist()
    scaled[3][3] = 1.0
    mirrored = np.diag([1.0, 1.0, -1.0, 1.0]).tolist()
    return [
        ("bad JSON", '{"action": "mug0.ply",', "not valid JSON"),
        ("not an object", '["mug0.ply", "rack0.xyz"]', "expected a JSON object, got list"),
        ("missing key", {"action": "mug0.ply"}, "missing key 'anchor'"),
        ("unknown key", {**ok, "transfrom": np.eye(4).tolist()}, "unknown key 'transfrom'"),
        ("missing cloud", {**ok, "anchor": "nope.ply"}, f"anchor: {d / 'nope.ply'}: no such file"),
        ("unreadable cloud", {**ok, "action": "garbage.ply"}, f"action: {d / 'garbage.ply'}: cannot parse as .ply"),
        ("unsupported format", {**ok, "action": "cloud.txt"}, "unsupported format ('.txt')"),
        ("cloud is a folder", {**ok, "anchor": "folder.ply"}, "folder.ply: is a directory"),
        ("path not a string", {**ok, "action": 3}, "'action' must be a non-empty string"),
        ("scaled transform", {**ok, "transform": scaled}, "transform is not a rigid transform"),
        ("mirror transform", {**ok, "transform": mirrored}, "transform is not a rigid transform"),
        ("3x3 transform", {**ok, "transform": np.eye(3).tolist()}, "'transform' must be a 4x4"),
        ("label count", {**ok, "action_labels": "short_labels.npy"}, "199 labels for the action cloud's 200 points"),
        ("float labels", {**ok, "action_labels": "float_labels.npy"}, "labels must be integers, got float64"),
        ("2-D labels", {**ok, "action_labels": "grid_labels.npy"}, "expected a 1-D array of labels"),
        ("missing labels", {**ok, "anchor_labels": "none.npy"}, "anchor_labels: "),
        ("goal not a string", {**ok, "goal": 1}, "'goal' must be a non-empty string"),
        ("bad scale", {**ok, "anchor_scale": -1}, "'anchor_scale' must be a positive number"),
    ]


def test_each_bad_line_is_named_by_number_and_nothing_is_written(tmp_path, clouds):
    d = clouds["dir"]
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "demos.h5"
    out.write_bytes(b"an older output")
    for name, bad, fragment in bad_cases(d):
        manifest = write_manifest(d / "bad.jsonl", [{"action": "mug0.ply", "anchor": "rack0.xyz"}, "# ok", "", bad,
                                                    {"action": "mug0.ply", "anchor": "rack0.xyz"}])
        result = invoke("data", "import", manifest, "-o", out, "--task", "my.place")
        assert result.exit_code == 2, (name, result.output)
        lines = result.output.strip().splitlines()
        assert len(lines) == 1, (name, result.output)
        assert lines[0].startswith(f"error: {manifest}: line 4: ") and fragment in lines[0], (name, lines[0])
        assert sorted(p.name for p in out_dir.iterdir()) == ["demos.h5"], name  # no temporary, no .partial
        assert out.read_bytes() == b"an older output", name
    # the same manifest, fixed, imports cleanly over the old file
    write_manifest(d / "bad.jsonl", [{"action": "mug0.ply", "anchor": "rack0.xyz"}])
    assert invoke("data", "import", d / "bad.jsonl", "-o", out, "--task", "my.place").exit_code == 0
    assert len(Dataset(out)) == 1 and sorted(p.name for p in out_dir.iterdir()) == ["demos.h5"]


def test_manifest_file_errors(tmp_path, clouds):
    d = clouds["dir"]
    empty = write_manifest(d / "empty.jsonl", ["# nothing", ""])
    ok = write_manifest(d / "ok.jsonl", [{"action": "mug0.ply", "anchor": "rack0.xyz"}])
    cases = [
        (["data", "import", empty, "-o", tmp_path / "x.h5", "--task", "t"], f"{empty}: no demos"),
        (["data", "import", d / "none.jsonl", "-o", tmp_path / "x.h5", "--task", "t"], "none.jsonl: no such file"),
        (["data", "import", d, "-o", tmp_path / "x.h5", "--task", "t"], "use --from ndf"),
        (["data", "import", ok, "-o", tmp_path / "x.h5", "--task", "t", "--ndf-cloud", "teleport"],
         "--ndf-cloud: only for --from ndf"),
        (["data", "import", ok, "-o", tmp_path / "x.h5", "--task", "t", "--goals", "a,,b"], "empty goal name"),
        (["data", "import", ok, "-o", tmp_path, "--task", "t"], "is a directory"),
    ]
    for argv, fragment in cases:
        result = invoke(*argv)
        assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1, (argv, result.output)
        assert result.output.startswith("error: ") and fragment in result.output, (argv, result.output)
    assert not (tmp_path / "x.h5").exists()


# --- the original's NDF demos ----------------------------------------------------------------------------

def ndf_npz(path: Path, rng: np.random.Generator, counts=(300, 300, 300), shapenet_id="mug_abc") -> dict:
    """A file as the original's get_object_clouds writes it: 4 cameras, each its mug (0), rack (1) and
    gripper (2) points in turn; ``classes`` as floats (j * np.ones); colours uint8 RGB."""
    offsets = {0: [0.0, 0.0, 0.1], 1: [0.3, 0.0, 0.2], 2: [0.0, 0.4, 0.5]}
    clouds, classes, colors = [], [], []
    for cam in range(4):
        for j, n in enumerate(counts):
            k = n // 4
            clouds.append(rng.normal(scale=0.03, size=(k, 3)) + offsets[j])
            classes.append(j * np.ones(k))
            colors.append(rng.integers(0, 256, (k, 3)).astype(np.uint8))
    arrays = dict(clouds=np.concatenate(clouds), colors=np.concatenate(colors), classes=np.concatenate(classes),
                  shapenet_id=shapenet_id)
    np.savez(path, **arrays)
    return arrays


@pytest.fixture
def ndf_dir(tmp_path):
    rng = np.random.default_rng(3)
    d = tmp_path / "mug_place" / "train_data" / "renders"
    d.mkdir(parents=True)
    files = {i: ndf_npz(d / f"{i}_teleport_obj_points.npz", rng, shapenet_id=f"mug{i}") for i in (0, 1, 10)}
    files[2] = ndf_npz(d / "2_teleport_obj_points.npz", rng, counts=(40, 300, 300), shapenet_id="mug2")
    grasp = {i: ndf_npz(d / f"{i}_pre_grasp_obj_points.npz", rng, shapenet_id=f"g{i}") for i in (0, 1)}
    ndf_npz(d / "0_teleport_all_points.npz", rng)  # the whole scene: not a demo file
    return d, files, grasp


def split(arrays: dict, cls: int):
    m = arrays["classes"] == cls
    return arrays["clouds"][m].astype(np.float32), arrays["colors"][m]


def test_ndf_place_takes_the_mug_as_action_and_the_rack_as_anchor(tmp_path, ndf_dir):
    d, files, _ = ndf_dir
    out = tmp_path / "place.h5"
    result = invoke("data", "import", "--from", "ndf", d, "-o", out, "--task", "ndf.mug_place",
                    "--ndf-min-points", 100)
    assert result.exit_code == 0, result.output
    assert "left out 2_teleport_obj_points.npz: 40 action and 300 anchor points (< 100)" in result.output
    ds = Dataset(out)
    assert ds.info.phase == "place" and ds.info.task == "ndf.mug_place" and ds.info.goal_names == []
    g = ds.info.generator
    assert g["importer"] == "ndf" and g["cloud"] == "teleport" and g["indices"] == [0, 1, 10]
    assert (g["action_class"], g["anchor_class"]) == (0, 1)
    for demo, i in zip(ds, [0, 1, 10]):
        mug, mug_rgb = split(files[i], 0)
        rack, rack_rgb = split(files[i], 1)
        assert np.array_equal(demo.action_points, mug) and np.array_equal(demo.anchor_points, rack)
        assert np.array_equal(demo.action_colors, mug_rgb) and np.array_equal(demo.anchor_colors, rack_rgb)
        assert demo.transform is None  # teleported to the place pose: the demo is in task pose
        assert (demo.action_id, demo.anchor_id) == (f"mug{i}", "")
    # the original's threshold (1024) leaves out every one of these small files; -n keeps the first N
    assert invoke("data", "import", "--from", "ndf", d, "-o", out, "--task", "ndf.mug_place").exit_code == 2
    result = invoke("data", "import", "--from", "ndf", d, "-o", out, "--task", "ndf.mug_place",
                    "--ndf-min-points", 1, "-n", 3)
    assert result.exit_code == 0 and Dataset(out).info.generator["indices"] == [0, 1, 2]


def test_ndf_grasp_takes_the_gripper_as_action_and_the_mug_as_anchor(tmp_path, ndf_dir):
    d, _, grasp = ndf_dir
    out = tmp_path / "grasp.h5"
    result = invoke("data", "import", "--from", "ndf", d, "-o", out, "--task", "ndf.mug_grasp",
                    "--ndf-min-points", 100)
    assert result.exit_code == 0, result.output
    ds = Dataset(out)
    assert ds.info.phase == "grasp" and ds.info.generator["cloud"] == "pre_grasp" and len(ds) == 2
    for demo, i in zip(ds, [0, 1]):
        assert np.array_equal(demo.action_points, split(grasp[i], 2)[0])
        assert np.array_equal(demo.anchor_points, split(grasp[i], 0)[0])
        assert (demo.action_id, demo.anchor_id) == ("", f"g{i}")
    # --ndf-classes and --ndf-cloud override the phase's choices: the rack as action here
    result = invoke("data", "import", "--from", "ndf", d, "-o", out, "--task", "x.y", "--phase", "grasp",
                    "--ndf-cloud", "teleport", "--ndf-classes", "1,0", "--ndf-min-points", 1)
    assert result.exit_code == 0, result.output
    assert np.array_equal(Dataset(out)[0].action_points, split(ndf_dir[1][0], 1)[0])


def test_ndf_errors_name_the_file(tmp_path, ndf_dir):
    d, _, _ = ndf_dir
    np.savez(d / "5_post_grasp_obj_points.npz", clouds=np.zeros((10, 3)))  # no classes
    (d / "6_post_grasp_obj_points.npz").write_bytes(b"not a zip")
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "x.h5"
    base = ["data", "import", "--from", "ndf"]
    cases = [
        ([*base, d, "-o", out, "--task", "ndf.mug_place", "--ndf-cloud", "post_grasp"],
         f"{d / '5_post_grasp_obj_points.npz'}: missing array 'classes' (has clouds)"),
        ([*base, d, "-o", out, "--task", "ndf.mug_place", "--ndf-cloud", "post_teleport"],
         "no files named <i>_post_teleport_obj_points.npz; it has cloud types post_grasp, pre_grasp, teleport"),
        ([*base, empty, "-o", out, "--task", "ndf.mug_place"], "train_data/renders"),
        ([*base, tmp_path / "none", "-o", out, "--task", "ndf.mug_place"], "no such folder"),
        ([*base, d, "-o", out, "--task", "mine"], "--phase: give grasp or place"),
        ([*base, d, "-o", out, "--task", "mine", "--phase", "lift"], "the NDF demos are 'grasp' or 'place'"),
        ([*base, d, "-o", out, "--task", "ndf.mug_place", "--goals", "a"], "--goals: only for --from manifest"),
        ([*base, d, "-o", out, "--task", "ndf.mug_place", "--ndf-classes", "0"], "--ndf-classes: '0' is not"),
    ]
    for argv, fragment in cases:
        result = invoke(*argv)
        assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1, (argv, result.output)
        assert result.output.startswith("error: ") and fragment in result.output, (argv, result.output)
    (d / "5_post_grasp_obj_points.npz").unlink()
    result = invoke(*base, d, "-o", out, "--task", "ndf.mug_place", "--ndf-cloud", "post_grasp")
    assert result.exit_code == 2 and "6_post_grasp_obj_points.npz: cannot read as .npz" in result.output
    assert not out.exists() and not any(p.name.startswith(".") for p in tmp_path.iterdir())


# --- round trip: a folder of PLY pairs -> import -> info -> train -> predict -------------------------------

def test_imported_manifest_passes_info_trains_and_predicts(tmp_path, clouds):
    d = clouds["dir"]
    manifest = write_manifest(d / "manifest.jsonl", good_lines(rigid(0.2, [0.0, 0.1, 0.0]))[:4])
    data = tmp_path / "demos.h5"
    assert invoke("data", "import", manifest, "-o", data, "--task", "my.place").exit_code == 0
    result = invoke("data", "info", data, "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["n_demos"] == 2 and summary["demos_with_transform"] == 1
    assert summary["goal_histogram"] == {"on": 1, "in": 1}
    sets = [x for s in (*TINY, "train.steps=2", "train.val_every=2", "train.checkpoint_every=2") for x in ("--set", s)]
    result = invoke("train", data, "-o", tmp_path / "run", *sets)
    assert result.exit_code == 0, result.output
    result = invoke("predict", d / "mug0.ply", d / "rack0.xyz", "-m", tmp_path / "run" / "model.pt",
                    "--goal", "on", "-o", tmp_path / "pose.json", "--precision", "fp32")
    assert result.exit_code == 0, result.output
    pose = json.loads((tmp_path / "pose.json").read_text())
    assert pose["model"]["task"] == "my.place" and np.array(pose["transform"]).shape == (4, 4)
    assert pose["inputs"]["action_points"] == len(read_cloud(d / "mug0.ply"))
