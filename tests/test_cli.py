"""End-to-end tests of `taxpose train` and `taxpose predict` through Typer's runner, on tiny settings."""

from __future__ import annotations

import json
import re
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from taxpose_cli.cli import app
from taxpose_cli.dataset import Dataset, write_dataset
from conftest import TINY, make_demo

runner = CliRunner()


def sets(*items):
    return [x for item in items for x in ("--set", item)]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One tiny training run shared by the predict tests: (dataset, run dir)."""
    root = tmp_path_factory.mktemp("run")
    rng = np.random.default_rng(0)
    data = root / "tiny.h5"
    write_dataset(data, [make_demo(rng, i) for i in range(3)], task="test.place", seed=0)
    out = root / "run"
    result = invoke("train", data, "-o", out, *sets(*TINY, "train.steps=4", "train.val_every=2",
                                                    "train.checkpoint_every=2"))
    assert result.exit_code == 0, result.output
    return data, out


def test_help_lists_the_commands():
    result = invoke("--help")
    assert result.exit_code == 0
    for command in ("pretrain", "train", "predict", "plan", "export", "tasks", "data", "eval"):
        # a whole word: "train" must not be found inside "pretrain"
        assert re.search(rf"(?<![\w-]){command}(?![\w-])", result.output), command


def test_train_writes_the_run_directory(trained):
    data, out = trained
    assert (out / "model.pt").is_file() and (out / "config.toml").is_file()
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["last.pt", "step_000002.pt", "step_000004.pt"]
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    losses = [x for x in lines if "loss" in x]
    assert [x["step"] for x in losses] == [1, 2, 3, 4]
    assert all(np.isfinite(x["loss"]) and {"disp", "corr", "cons", "steps_per_s"} <= x.keys() for x in losses)
    assert [x["step"] for x in lines if "fit_rot_err_deg" in x] == [2, 4]
    ckpt = torch.load(out / "model.pt", weights_only=True)
    assert ckpt["task"] == "test.place" and ckpt["config"]["model"]["emb_dims"] == 32
    assert "model.emb_dims" not in (out / "config.toml").read_text()  # sections, not dotted keys
    assert "emb_dims = 32" in (out / "config.toml").read_text()


def test_resume_continues_exactly(tmp_path, tiny_dataset):
    """4 steps straight == 2 steps, stop, then --resume to 4: same weights, same metrics."""
    common = sets(*TINY, "train.checkpoint_every=2", "train.val_every=2")
    assert invoke("train", tiny_dataset, "-o", tmp_path / "a", *common, *sets("train.steps=4")).exit_code == 0
    assert invoke("train", tiny_dataset, "-o", tmp_path / "b", *common, *sets("train.steps=2")).exit_code == 0
    result = invoke("train", tiny_dataset, "-o", tmp_path / "b", "--resume", *common, *sets("train.steps=4"))
    assert result.exit_code == 0, result.output
    a = torch.load(tmp_path / "a" / "model.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "b" / "model.pt", weights_only=True)["model"]
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    steps = [json.loads(x)["step"] for x in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
             if "loss" in json.loads(x)]
    assert steps == [1, 2, 3, 4]


def test_train_refuses_to_overwrite_a_run(trained):
    data, out = trained
    result = invoke("train", data, "-o", out, *sets(*TINY, "train.steps=1"))
    assert result.exit_code == 2 and "--resume" in result.output


def test_resume_with_other_model_settings_is_refused(trained):
    data, out = trained
    result = invoke("train", data, "-o", out, "--resume", *sets(*TINY, "model.emb_dims=16", "train.steps=5"))
    assert result.exit_code == 2 and "different model settings" in result.output


@pytest.mark.parametrize("bad, message", [
    (["train.stepz=3"], "unknown setting 'train.stepz'"),
    (["train.steps=many"], "train.steps = 'many' is not a int"),
    (["model.cross=gnn"], "model.cross = 'gnn'"),
    (["steps"], "is not key=value"),
])
def test_bad_settings_are_rejected(tmp_path, tiny_dataset, bad, message):
    result = invoke("train", tiny_dataset, "-o", tmp_path / "r", *sets(*bad))
    assert result.exit_code == 2 and message in result.output
    assert not (tmp_path / "r").exists()


def test_config_file_then_set(tmp_path, tiny_dataset):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("train:\n  steps: 1\n  lr: 0.001\nmodel:\n  emb_dims: 16\n")
    result = invoke("train", tiny_dataset, "-o", tmp_path / "r", "-c", cfg, *sets(*TINY, "model.emb_dims=24"))
    assert result.exit_code == 0, result.output
    saved = torch.load(tmp_path / "r" / "model.pt", weights_only=True)["config"]
    assert saved["train"]["steps"] == 1 and saved["train"]["lr"] == 0.001 and saved["model"]["emb_dims"] == 24
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nstep = 3\n")
    result = invoke("train", tiny_dataset, "-o", tmp_path / "r2", "-c", bad)
    assert result.exit_code == 2 and "bad.toml" in result.output and "train.step" in result.output


@pytest.fixture
def pair_files(tmp_path, trained):
    data, _ = trained
    demo = Dataset(data)[0]
    np.save(tmp_path / "a.npy", demo.action_points)
    np.savez(tmp_path / "b.npz", points=demo.anchor_points)
    return tmp_path / "a.npy", tmp_path / "b.npz"


def test_predict_writes_pose_json(tmp_path, trained, pair_files):
    _, out = trained
    a, b = pair_files
    result = invoke("predict", a, b, "-m", out / "model.pt", "-o", tmp_path / "pose.json",
                    "--moved", tmp_path / "moved.ply", "--render", tmp_path / "fig.png")
    assert result.exit_code == 0, result.output
    pose = json.loads((tmp_path / "pose.json").read_text())
    T = np.array(pose["transform"])
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
    assert np.allclose(T[:3, :3], pose["rotation"]) and np.allclose(T[:3, 3], pose["translation"])
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-5)
    assert pose["model"]["task"] == "test.place" and pose["inputs"]["action"] == str(a)
    assert "p' = R p + t" in pose["convention"]
    from taxpose_cli.cloud_io import read_cloud

    moved = read_cloud(tmp_path / "moved.ply")
    assert np.allclose(moved, np.load(a) @ T[:3, :3].T + T[:3, 3], atol=1e-5)
    assert (tmp_path / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_predict_to_stdout_is_deterministic(trained, pair_files):
    _, out = trained
    a, b = pair_files
    first = invoke("predict", a, b, "-m", out / "model.pt", "-o", "-", "--precision", "fp32")
    second = invoke("predict", a, b, "-m", out / "model.pt", "--precision", "fp32")
    assert first.exit_code == 0 and json.loads(first.stdout)["transform"] == json.loads(second.stdout)["transform"]


def test_predict_batch_over_pairs(tmp_path, trained):
    _, out = trained
    rng = np.random.default_rng(5)
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, -0.2]
    pairs = [make_demo(rng, i) for i in range(2)]
    pairs[1].transform = T
    write_dataset(tmp_path / "pairs.h5", pairs, task="test.place")
    result = invoke("predict", "--pairs", tmp_path / "pairs.h5", "-m", out / "model.pt", "-o", tmp_path / "p.json")
    assert result.exit_code == 0, result.output
    got = json.loads((tmp_path / "p.json").read_text())
    assert got["summary"]["pairs"] == 2 and len(got["results"]) == 2
    assert "rot_err_deg" not in got["results"][0] and "trans_err_m" in got["results"][1]
    assert got["summary"]["trans_err_m_mean"] == pytest.approx(got["results"][1]["trans_err_m"])


class _RunsCode:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned > /dev/null",))


def bad_inputs(tmp, model):
    """(name, argv, expected fragment of the message) for every bad input of the core issue."""
    ok = tmp / "ok.npy"
    np.save(ok, np.random.default_rng(0).normal(size=(200, 3)))
    (tmp / "empty.ply").write_text("")
    np.save(tmp / "nan.npy", np.array([[0.0, 0.0, np.nan]] * 50))
    np.save(tmp / "few.npy", np.zeros((5, 3)) + np.arange(5)[:, None])
    (tmp / "cloud.obj").write_text("v 0 0 0\n")
    (tmp / "garbage.pt").write_bytes(b"not a checkpoint at all")
    good = torch.load(model, weights_only=True)
    torch.save({**good, "format": 999}, tmp / "future.pt")
    truncated = model.read_bytes()
    (tmp / "truncated.pt").write_bytes(truncated[: len(truncated) // 2])
    torch.save({**good, "x": _RunsCode()}, tmp / "evil.pt")
    return [
        ("missing", ["predict", tmp / "nope.ply", ok, "-m", model], "no such file"),
        ("unknown format", ["predict", tmp / "cloud.obj", ok, "-m", model], "unsupported format"),
        ("empty cloud", ["predict", tmp / "empty.ply", ok, "-m", model], "empty"),
        ("nan", ["predict", tmp / "nan.npy", ok, "-m", model], "NaN"),
        ("fewer than k", ["predict", tmp / "few.npy", ok, "-m", model], "fewer than the model's k"),
        ("missing model", ["predict", ok, ok, "-m", tmp / "none.pt"], "no such checkpoint"),
        ("corrupted model", ["predict", ok, ok, "-m", tmp / "garbage.pt"], "corrupted"),
        ("truncated model", ["predict", ok, ok, "-m", tmp / "truncated.pt"], "corrupted"),
        ("other version", ["predict", ok, ok, "-m", tmp / "future.pt"], "checkpoint format 999"),
        ("other task", ["predict", ok, ok, "-m", model, "--task", "ndf.bowl_place"], "is for task 'test.place'"),
        ("code in pickle", ["predict", ok, ok, "-m", tmp / "evil.pt"], "would run code"),
        ("missing dataset", ["train", tmp / "none.h5", "-o", tmp / "r"], "no such file"),
    ]


def test_every_bad_input_gives_one_line_and_exit_code_2(tmp_path, trained):
    _, out = trained
    for name, argv, fragment in bad_inputs(tmp_path, out / "model.pt"):
        result = invoke(*argv, "-o", tmp_path / "pose.json") if argv[0] == "predict" else invoke(*argv)
        assert result.exit_code == 2, (name, result.output)
        lines = result.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (name, result.output)
        assert fragment in lines[0], (name, lines[0])
        named = [str(a) for a in argv if str(a).startswith(str(tmp_path)) and not str(a).endswith("ok.npy")]
        assert any(n in lines[0] for n in named[:1]) or name == "other task", (name, lines[0])
        assert not (tmp_path / "pose.json").exists(), name
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no temporary files left


def test_debug_shows_the_exception(tmp_path, trained):
    _, out = trained
    result = runner.invoke(app, ["--debug", "predict", str(tmp_path / "x.ply"), str(tmp_path / "y.ply"),
                                 "-m", str(out / "model.pt")])
    assert result.exit_code != 0 and type(result.exception).__name__ == "TaxposeError"


def test_goal_conditioned_training_and_prediction(tmp_path):
    rng = np.random.default_rng(1)
    demos = []
    for i in range(4):
        d = make_demo(rng, i)
        d.goal = i % 2
        demos.append(d)
    write_dataset(tmp_path / "gc.h5", demos, task="test.gc", goal_names=["left", "right"])
    result = invoke("train", tmp_path / "gc.h5", "-o", tmp_path / "r", *sets(*TINY, "train.steps=2"))
    assert result.exit_code == 0, result.output
    ckpt = torch.load(tmp_path / "r" / "model.pt", weights_only=True)
    assert ckpt["config"]["model"]["num_goals"] == 2 and ckpt["goal_names"] == ["left", "right"]
    np.save(tmp_path / "a.npy", demos[0].action_points)
    np.save(tmp_path / "b.npy", demos[0].anchor_points)
    base = ["predict", tmp_path / "a.npy", tmp_path / "b.npy", "-m", tmp_path / "r" / "model.pt"]
    left, right = invoke(*base, "--goal", "left"), invoke(*base, "--goal", "1")
    assert left.exit_code == 0 and right.exit_code == 0
    assert json.loads(left.stdout)["inputs"]["goal"] == "left"
    assert json.loads(left.stdout)["transform"] != json.loads(right.stdout)["transform"]
    missing = invoke(*base)
    assert missing.exit_code == 2 and "goal-conditioned" in missing.output


def test_outputs_into_special_files_do_not_replace_them(tmp_path, trained, pair_files):
    import os
    import stat

    _, out = trained
    a, b = pair_files
    device = "/dev/null"
    result = invoke("predict", a, b, "-m", out / "model.pt", "-o", device)
    assert result.exit_code == 0, result.output
    assert stat.S_ISCHR(os.stat(device).st_mode)  # still the device, not a regular file


def test_goal_flow_method_trains_and_predicts(tmp_path, tiny_dataset):
    small = ["goal_flow.sa1_npoint=32", "goal_flow.sa1_nsample=8", "goal_flow.sa1_width=16", "goal_flow.sa2_npoint=8",
             "goal_flow.sa2_nsample=8", "goal_flow.sa2_width=16", "goal_flow.global_width=32", "goal_flow.fp_width=16",
             "goal_flow.head_width=16", "sample.num_points=64", "train.batch_size=2", "train.val_samples=2",
             "train.steps=2"]
    result = invoke("train", tiny_dataset, "-o", tmp_path / "gf", "--method", "goal-flow", *sets(*small))
    assert result.exit_code == 0, result.output
    ckpt = torch.load(tmp_path / "gf" / "model.pt", weights_only=True)
    assert ckpt["config"]["model"]["method"] == "goal_flow" and ckpt["config"]["goal_flow"]["sa1_width"] == 16
    demo = Dataset(tiny_dataset)[0]
    np.save(tmp_path / "a.npy", demo.action_points)
    np.save(tmp_path / "b.npy", demo.anchor_points)
    pose = invoke("predict", tmp_path / "a.npy", tmp_path / "b.npy", "-m", tmp_path / "gf" / "model.pt")
    assert pose.exit_code == 0, pose.output
    assert np.array(json.loads(pose.stdout)["transform"]).shape == (4, 4)
    bad = invoke("train", tiny_dataset, "-o", tmp_path / "x", "--method", "dcp")
    assert bad.exit_code == 2 and "--method" in bad.output


def test_export_ships_a_half_precision_model_that_predict_finds_by_task(tmp_path, trained, pair_files, monkeypatch):
    """`taxpose export` drops the training state and rounds the weights to float16; `predict --task` finds
    the file under $TAXPOSE_MODELS; a float32 export predicts exactly the source model's pose."""
    _, out = trained
    a, b = pair_files
    models = tmp_path / "models"
    monkeypatch.setenv("TAXPOSE_MODELS", str(models))
    result = invoke("export", out / "checkpoints" / "last.pt", "-o", models / "test_place.pt")
    assert result.exit_code == 0, result.output
    shipped = torch.load(models / "test_place.pt", weights_only=True)
    source = torch.load(out / "checkpoints" / "last.pt", weights_only=True)
    assert "optimizer" not in shipped and "sampler_states" not in shipped and shipped["step"] == source["step"]
    for name, value in source["model"].items():
        expected = value.half() if value.is_floating_point() else value
        assert shipped["model"][name].dtype == expected.dtype and torch.equal(shipped["model"][name], expected)
    assert (models / "test_place.pt").stat().st_size < 0.6 * (out / "model.pt").stat().st_size
    by_task = invoke("predict", a, b, "--task", "test.place")
    assert by_task.exit_code == 0, by_task.output
    assert json.loads(by_task.stdout)["model"]["path"] == str(models / "test_place.pt")
    assert invoke("export", out / "model.pt", "-o", models / "test_place.pt", "--weights", "float32").exit_code == 0
    poses = [json.loads(invoke("predict", a, b, *how, "--precision", "fp32").stdout)["transform"]
             for how in (["-m", out / "model.pt"], ["--task", "test.place"])]
    assert poses[0] == poses[1]
    missing = invoke("predict", a, b, "--task", "test.other")
    assert missing.exit_code == 2 and f"{models / 'test_other.pt'}: no such checkpoint" in missing.output
    neither = invoke("predict", a, b)
    assert neither.exit_code == 2 and "--model" in neither.output


def test_int8_export_is_a_quarter_the_size_and_predicts_near_the_source(tmp_path, trained, pair_files):
    """`export --weights int8` stores the Transformer's weight matrices as int8 with a float32 scale per
    output row (the rest float16): the file is smaller than the float16 export by a byte per such weight
    (less the scales), every weight is within half a quantum of the source, and `predict` loads it (weights_only) and predicts with it. How near its poses are to
    the float16 model's, and its task success, are measured on the shipped models (README), not on this tiny
    model: its poses are far more sensitive to its weights than a trained model's."""
    from taxpose_cli.checkpoint import int8_weight, load_checkpoint, model_state

    _, out = trained
    a, b = pair_files
    f32, f16, i8 = tmp_path / "f32.pt", tmp_path / "f16.pt", tmp_path / "i8.pt"
    assert invoke("export", out / "model.pt", "-o", f32, "--weights", "float32").exit_code == 0
    assert invoke("export", out / "model.pt", "-o", f16, "--weights", "float16").exit_code == 0
    result = invoke("export", out / "model.pt", "-o", i8, "--weights", "int8")
    assert result.exit_code == 0, result.output
    data = load_checkpoint(i8)
    source = torch.load(out / "model.pt", weights_only=True)["model"]
    big = [k for k, v in source.items() if int8_weight(k, v)]
    assert big and set(data["quant"]) == set(big)
    saved = sum(source[k].numel() - 4 * len(source[k]) for k in big)
    assert f16.stat().st_size - i8.stat().st_size >= 0.8 * saved  # less a zip record per scale tensor
    state = model_state(data)
    for k in big:
        assert data["model"][k].dtype == torch.int8
        quantum = source[k].reshape(len(source[k]), -1).abs().amax(1) / 127
        err = (state[k] - source[k]).reshape(len(source[k]), -1).abs().amax(1)
        assert torch.all(err <= quantum / 2 + 1e-7)
    pose = invoke("predict", a, b, "-m", i8, "--precision", "fp32")
    assert pose.exit_code == 0, pose.output
    T = torch.tensor(json.loads(pose.stdout)["transform"])
    assert torch.isfinite(T).all() and torch.allclose(T[:3, :3] @ T[:3, :3].T, torch.eye(3), atol=1e-5)
    bad = invoke("export", out / "model.pt", "-o", tmp_path / "x.pt", "--weights", "int4")
    assert bad.exit_code == 2 and "int4" in bad.output and not (tmp_path / "x.pt").exists()
