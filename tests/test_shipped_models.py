"""The shipped NDF models (data/models/): small enough, loadable for their tasks, and trained.

"Trained" is checked on a fresh place demo of an unseen test mug: with the mug moved by random rigid
transforms, the shipped place model must put it back near its demo pose, in rotation and in the mean
distance of its points from where they were (an untrained network is off by tens of degrees and decimetres).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from taxpose_cli import se3
from taxpose_cli.checkpoint import load_checkpoint, models_dir, shipped_model
from taxpose_cli.inference import Predictor

TASKS = ("ndf.mug_grasp", "ndf.mug_place", "partnet.gc")


@pytest.fixture(autouse=True)
def _real_models(monkeypatch):
    monkeypatch.delenv("TAXPOSE_MODELS", raising=False)


def test_shipped_models_fit_the_size_budget_and_load_for_their_tasks():
    """Every shipped file is an int8 export (the Transformer's weight matrices int8 with their scales, the
    rest float16) of the task its name says, and all of data/models/ stays under 100 MB."""
    from taxpose_cli.checkpoint import int8_weight

    files = sorted(models_dir().glob("*.pt"))
    assert {shipped_model(t) for t in TASKS} <= set(files)
    assert sum(f.stat().st_size for f in models_dir().rglob("*") if f.is_file()) < 100e6
    for f in files:
        task = f.stem.replace("_", ".", 1)
        data = load_checkpoint(f, task)
        assert data["task"] == task and "optimizer" not in data
        quantized = {k for k, v in data["model"].items() if v.dtype == torch.int8}
        assert quantized and quantized == set(data["quant"])
        assert all(int8_weight(k, data["model"][k].float()) for k in quantized)
        assert all(v.dtype == torch.float16 for k, v in data["model"].items()
                   if v.is_floating_point() and k not in quantized)


@pytest.mark.usefixtures("ndf_objects")
def test_the_shipped_place_model_puts_a_moved_unseen_mug_back_on_the_peg():
    from taxpose_ndf.demos import demo_seed, make_demo
    from taxpose_ndf.objects import ObjectLibrary
    from taxpose_ndf.scene import Scene

    scene = Scene("rack", 320, 240)
    try:
        demo, why = None, ""
        for attempt in range(5):
            demo, why = make_demo(scene, ObjectLibrary("mug"), "place", demo_seed(3, 0, attempt), split="test")
            if demo is not None:
                break
        assert demo is not None, why
    finally:
        scene.close()
    predictor = Predictor(shipped_model("ndf.mug_place"), "cpu", "auto", 0, "ndf.mug_place")
    gen = torch.Generator().manual_seed(0)
    action = torch.as_tensor(demo.action_points, dtype=torch.float64)
    anchor = predictor.prepare(demo.anchor_points, "anchor", "anchor")
    rot, drift = [], []
    for R, t in zip(se3.random_rotation(4, generator=gen), se3.random_translation(4, 0.3, generator=gen)):
        T = se3.make_transform(R, t)  # the mug moved away from its place on the peg
        moved = se3.transform_points(T, action).numpy()
        T_pred = torch.as_tensor(predictor.run(predictor.prepare(moved, "action", "action"), anchor, None))
        rot.append(float(se3.rotation_error_deg(T_pred[:3, :3], se3.invert(T)[:3, :3])))
        back = se3.transform_points(T_pred, torch.as_tensor(moved))  # where the prediction puts the mug
        drift.append(float((back - action).norm(dim=-1).mean()))  # mean point distance from its demo place
    assert np.median(rot) < 25.0 and np.median(drift) < 0.04, (rot, drift)


def test_eval_partnet_runs_the_shipped_goal_conditioned_model(tmp_path_factory, monkeypatch, tmp_path):
    """`taxpose eval partnet --goal in` with no model flag scores the shipped GC model on pairs it makes."""
    import json

    from typer.testing import CliRunner

    import taxpose_partnet
    from taxpose_cli.cli import app
    from taxpose_cli.plugins import register, unregister

    monkeypatch.setenv("TAXPOSE_PARTNET_OBJECTS", str(tmp_path_factory.getbasetemp() / "pm-objects"))
    register(taxpose_partnet.plugin)
    runs = {}
    try:
        for name, flags in (("default", []), ("explicit", ["-m", str(shipped_model("partnet.gc"))])):
            r = CliRunner().invoke(app, ["eval", "partnet", "--goal", "in", "--trials", "2", "-o",
                                         str(tmp_path / f"{name}.json"), "--device", "cpu", *flags])
            assert r.exit_code == 0, r.output
            runs[name] = json.loads((tmp_path / f"{name}.json").read_text())
    finally:
        unregister("partnet")
    res = runs["default"]
    assert res["model"]["path"].endswith("partnet_gc.pt") and res["model"]["task"] == "partnet.gc"
    assert res["pairs"] == 2 and set(res["per_goal"]) == {"in"}
    assert [r["transform"] for r in res["results"]] == [r["transform"] for r in runs["explicit"]["results"]]
