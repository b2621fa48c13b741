"""NDF plugin: the evaluation hook, its seeding, its bookkeeping, its frames (with oracle poses), bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import typer
from typer.testing import CliRunner

import taxpose_ndf
import taxpose_ndf.evaluate as E
from conftest import TINY_MODEL, untrained_checkpoint

SMALL = ["--image-size", "320x240"]


pytestmark = pytest.mark.usefixtures("ndf_objects")


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Untrained tiny checkpoints for the mug tasks (and one of another task)."""
    folder = tmp_path_factory.mktemp("models")
    return {task: untrained_checkpoint(folder / f"{task}.pt", task)
            for task in ("ndf.mug_grasp", "ndf.mug_place", "ndf.bowl_place")}


def _app() -> typer.Typer:
    """The real CLI: `taxpose eval ndf` is mounted from the installed plugin's entry point."""
    from taxpose_cli.cli import app

    return app


def _settings(models, trials=1, pose="upright"):
    return {"object": "mug", "pose": pose, "trials": trials, "seed": 7, "grasp_model": str(models["ndf.mug_grasp"]),
            "place_model": str(models["ndf.mug_place"]), "workers": 1, "render": None, "objects": None,
            "width": 320, "height": 240, "device": "cpu", "precision": "fp32"}


def test_one_trial_through_the_eval_hook(models, tmp_path):
    """... with -o -: the results JSON alone on stdout, the tables on stderr."""
    result = CliRunner().invoke(_app(), ["eval", "ndf", "--object", "mug", "--trials", "1", "--seed", "3",
                                         "--grasp-model", str(models["ndf.mug_grasp"]), "--place-model",
                                         str(models["ndf.mug_place"]), "-o", "-", "--device", "cpu",
                                         "--precision", "fp32", "--render", str(tmp_path / "png"), *SMALL])
    assert result.exit_code == 0, result.output
    r = json.loads(result.stdout)
    for key in ("task", "pose", "trials", "grasp", "place", "overall", "lift", "place_at", "overall_at",
                "failures", "outcomes", "redrawn", "models", "per_trial", "timing"):
        assert key in r, key
    assert r["task"] == "ndf.mug" and r["pose"] == "upright" and r["trials"] == 1 == len(r["per_trial"])
    assert sum(r["outcomes"].values()) == r["trials"]
    assert sum(r["failures"].values()) + r["outcomes"]["success"] == r["trials"]
    assert sum(r["place_outcomes"].values()) == r["trials"]
    assert r["overall"] <= min(r["grasp"], r["place"]) and r["lift"] <= r["grasp"]
    assert list(r["place_at"]) == ["0.00", "0.01", "0.02", "0.03", "0.04", "0.05"]
    at = list(r["place_at"].values())
    assert all(a <= b <= r["place"] for a, b in zip(at, at[1:]))
    assert r["models"]["grasp"]["task"] == "ndf.mug_grasp"
    assert (tmp_path / "png" / "trial_000_place.png").exists()
    assert "overall" in result.stderr and "by start tilt" in result.stderr  # the Rich tables


def test_the_same_seed_gives_the_same_trial(models):
    E._init(_settings(models, pose="arbitrary"))
    try:
        first, second = E.run_trial(4), E.run_trial(4)
        other = E.run_trial(5)
    finally:
        E._state.pop("scene").close()
    for rec in (first, second, other):
        rec.pop("seconds")
    assert first == second
    assert first["start"] != other["start"]


def test_oracle_poses_succeed_so_the_frames_are_right(models, monkeypatch):
    """With the demos' own target poses as 'predictions', grasp and place must succeed."""
    from taxpose_ndf.demos import grasp_target, place_target

    draw = E.draw_trial

    def draw_and_remember(index):
        rng, rec, clouds, hold = draw(index)
        scene, asset = E._state["scene"], E._state["library"].get(rec["instance"])
        T_obj, H0 = scene.object_pose(), scene.robot.hand_pose()
        E._state["oracle"] = {
            "grasp": grasp_target(asset, asset.geometry, rec["scale"], T_obj) @ np.linalg.inv(H0),
            "place": place_target(asset, asset.geometry, rec["scale"], np.random.default_rng(0)) @ np.linalg.inv(T_obj)}
        return rng, rec, clouds, hold

    monkeypatch.setattr(E, "draw_trial", draw_and_remember)
    monkeypatch.setattr(E, "_predict", lambda pred, a, b: E._state["oracle"][
        "grasp" if pred is E._state["grasp"] else "place"])
    r = E.run_eval(_settings(models, trials=2))
    assert r["grasp"] == r["lift"] == r["place"] == r["place_strict"] == r["overall"] == 1.0
    assert r["place_at"]["0.00"] == 1.0


@pytest.mark.parametrize("case", ["missing", "other_task", "empty_objects", "bad_pose", "bad_grip", "bad_mass"])
def test_bad_input_is_refused_with_exit_code_2(models, tmp_path, case):
    grasp, place = str(models["ndf.mug_grasp"]), str(models["ndf.mug_place"])
    extra = []
    if case == "missing":
        grasp, message = str(tmp_path / "nope.pt"), "no such checkpoint"
    elif case == "other_task":
        place, message = str(models["ndf.bowl_place"]), "not 'ndf.mug_place'"
    elif case == "empty_objects":
        (tmp_path / "empty").mkdir()
        extra, message = ["--objects", str(tmp_path / "empty")], "no objects"
    elif case == "bad_grip":
        extra, message = ["--carry-grip", "0"], "--carry-grip"
    elif case == "bad_mass":
        extra, message = ["--carry-mass", "-0.3"], "--carry-mass"
    else:
        extra, message = ["--pose", "sideways"], "--pose"
    result = CliRunner().invoke(_app(), ["eval", "ndf", "--object", "mug", "--trials", "1", "--grasp-model", grasp,
                                         "--place-model", place, "-o", str(tmp_path / "r.json"), *extra, *SMALL])
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert not (tmp_path / "r.json").exists()


def test_the_default_models_are_the_shipped_ones(tmp_path, monkeypatch):
    import taxpose_cli
    from taxpose_cli.checkpoint import models_dir

    # (resolved: an install may reach the checkout's data/models through a link)
    assert models_dir().resolve() == Path(taxpose_cli.__file__).resolve().parents[1] / "data" / "models"
    monkeypatch.setenv("TAXPOSE_MODELS", str(tmp_path / "models"))
    result = CliRunner().invoke(_app(), ["eval", "ndf", "--object", "bottle", "--trials", "1", *SMALL])
    assert result.exit_code == 2
    assert f"{tmp_path / 'models' / 'ndf_bottle_grasp.pt'}: no such checkpoint" in result.output


def test_generate_train_eval_end_to_end(models, tmp_path):
    """Demos from the generate hook train with the core's `taxpose train` (the plugin's defaults) for 2 steps,
    and the trained model evaluates."""
    from taxpose_cli.cli import app as taxpose_app
    from taxpose_cli.plugins import register, unregister

    data = tmp_path / "mug_place.h5"
    result = CliRunner().invoke(taxpose_app, ["data", "generate", "ndf", "--object", "mug", "--phase", "place", "-n", "2", "-o", str(data),
                                      *SMALL])
    assert result.exit_code == 0, result.output
    register(taxpose_ndf.plugin)
    try:
        sets = [f"{k}={v}" for k, v in TINY_MODEL.items()]
        sets += ["train.steps=2", "train.batch_size=2", "train.val_samples=2"]
        result = CliRunner().invoke(taxpose_app, ["train", str(data), "-o", str(tmp_path / "run"),
                                                  *[a for s in sets for a in ("--set", s)]])
        assert result.exit_code == 0, result.output
    finally:
        unregister("ndf")
    trained = torch.load(tmp_path / "run" / "model.pt", weights_only=True)
    assert trained["task"] == "ndf.mug_place" and trained["config"]["sample"]["occlude_action"] is True
    out = tmp_path / "r.json"
    result = CliRunner().invoke(_app(), ["eval", "ndf", "--object", "mug", "--trials", "1", "--grasp-model",
                                         str(models["ndf.mug_grasp"]), "--place-model",
                                         str(tmp_path / "run" / "model.pt"), "-o", str(out), *SMALL])
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())["models"]["place"]["step"] == 2


def test_ensemble_reaches_both_predictors_and_bad_values_are_refused(models, tmp_path):
    """`eval ndf --ensemble K` predicts with K farthest-point subsets per pose (settings["ensemble"])."""
    E._init({**_settings(models), "ensemble": 3})
    try:
        assert E._state["grasp"].ensemble == E._state["place"].ensemble == 3
        rng = np.random.default_rng(0)
        T = E._predict(E._state["place"], rng.normal(size=(300, 3)) * 0.05, rng.normal(size=(400, 3)) * 0.1)
        assert T.shape == (4, 4) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    finally:
        E._state.pop("scene").close()
    out = tmp_path / "r.json"
    result = CliRunner().invoke(_app(), ["eval", "ndf", "--object", "mug", "--trials", "1", "--ensemble", "0",
                                         "--grasp-model", str(models["ndf.mug_grasp"]), "--place-model",
                                         str(models["ndf.mug_place"]), "-o", str(out), *SMALL])
    assert result.exit_code == 2 and "--ensemble" in result.output and not out.exists(), result.output


def test_a_replay_runs_the_same_scenes_on_the_recorded_predictions_and_refuses_other_scenes(models, tmp_path):
    """`--replay RESULTS`: the models are not run; each trial takes its grasp and place from the file and the
    simulation gives the same outcomes; a file of other scenes (another seed) is refused, naming it."""
    first = tmp_path / "first.json"
    args = ["eval", "ndf", "--object", "mug", "--pose", "arbitrary", "--trials", "2", "--seed", "3",
            "--no-executed", "--device", "cpu", "--precision", "fp32", *SMALL]
    result = CliRunner().invoke(_app(), [*args, "--grasp-model", str(models["ndf.mug_grasp"]), "--place-model",
                                         str(models["ndf.mug_place"]), "-o", str(first)])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(_app(), [*args, "--replay", str(first), "-o", "-"])
    assert result.exit_code == 0, result.output
    old, new = json.loads(first.read_text())["per_trial"], json.loads(result.stdout)["per_trial"]
    for a, b in zip(old, new):
        for key in ("instance", "start", "T_grasp", "T_place", "grasp", "place", "penetration", "outcome"):
            assert a[key] == b[key], key
    assert json.loads(result.stdout)["models"]["place"]["task"] == "ndf.mug_place"  # the file's models, recorded
    other = CliRunner().invoke(_app(), [*[a if a != "3" else "4" for a in args], "--replay", str(first), "-o", "-"])
    assert other.exit_code != 0 and "first.json" in other.output and "seed" in other.output
