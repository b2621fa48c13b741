"""The Makefile's pipeline targets resolve to the commands the README says they run (`make -n -B`)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _dry(*targets: str) -> list[str]:
    if shutil.which("make") is None:
        pytest.fail("GNU make is required (the README's set-up runs through it)")
    r = subprocess.run(["make", "-n", "-B", "-C", str(ROOT), *targets], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return r.stdout.replace("\\\n", " ").splitlines()


def _one(lines: list[str], *parts: str) -> str:
    hits = [line for line in lines if all(p in line for p in parts)]
    assert len(hits) == 1, (parts, hits)
    return hits[0]


def test_reproduce_ndf_trains_and_evaluates_every_object_from_its_embeddings():
    lines = _dry("reproduce-ndf")
    for obj, anchor in (("mug", "rack"), ("bowl", "slab"), ("bottle", "slab")):
        place = _one(lines, "taxpose train", f"data/ndf/{obj}_place.h5", f"-o runs/{obj}_place ")
        assert f"--pretrained-action data/emb/{obj}.pt" in place and f"--pretrained-anchor data/emb/{anchor}.pt" in place
        grasp = _one(lines, "taxpose train", f"data/ndf/{obj}_grasp.h5", f"-o runs/{obj}_grasp ")
        assert "--pretrained-action data/emb/gripper.pt" in grasp and f"--pretrained-anchor data/emb/{obj}.pt" in grasp
        for pose in ("upright", "arbitrary"):
            ev = _one(lines, "taxpose eval ndf", f"--object {obj} ", f"--pose {pose}")
            model = "data/models/ndf_mug_{}.pt" if obj == "mug" else f"runs/{obj}_{{}}/model.pt"
            assert "--trials 100" in ev
            assert f"--grasp-model {model.format('grasp')}" in ev and f"--place-model {model.format('place')}" in ev
        _one(lines, "taxpose pretrain", f"--category {obj} ")
    assert _one(lines, "-o runs/mug_place ").count("train.steps=3000") == 1
    for phase in ("place", "grasp"):  # Table 7: the scratch runs take no embedding
        assert "--pretrained" not in _one(lines, "taxpose train", f"-o runs/mug_{phase}_scratch ")
    assert len([x for x in lines if x.startswith("taxpose export")]) == 2  # only the mug models ship
    # every demo set is made with the generator's defaults (grasp demos see the gripper parked); validation
    # demos on the validation instances, never on the test ones
    for obj in ("mug", "bowl", "bottle"):
        for stem in (f"{obj}_grasp", f"{obj}_grasp_val", f"{obj}_place", f"{obj}_place_val"):
            line = _one(lines, "taxpose data generate ndf", f"-o data/ndf/{stem}.h5")
            assert "--gripper-view" not in line and "--split test" not in line
            assert ("--split val" in line) == stem.endswith("_val")


def test_reproduce_partnet_trains_each_method_and_evaluates_per_goal_models_together():
    lines = _dry("reproduce-partnet")
    goals = ("in", "on", "left", "right")
    for g in goals:
        _one(lines, "taxpose data generate partnet", f"--goal {g} ", f"data/partnet/goal_{g}.h5")
        _one(lines, "taxpose train", f"data/partnet/goal_{g}.h5", f"-o runs/partnet_{g} ")
    assert "--method goal-flow" in _one(lines, "taxpose train", "-o runs/partnet_goal_flow ")
    per_goal = _one(lines, "taxpose eval partnet", "results/partnet_per_goal.json")
    assert all(f"-m runs/partnet_{g}/model.pt" in per_goal for g in goals)
    _one(lines, "taxpose eval partnet", "-m runs/partnet_gc/model.pt")
    _one(lines, "taxpose eval partnet", "-m runs/partnet_goal_flow/model.pt")
