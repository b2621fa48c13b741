"""`eval ndf --model-seed`: the same trials, other farthest-point subsets for the models."""

from __future__ import annotations

import pytest

import taxpose_ndf.evaluate as E
from conftest import untrained_checkpoint



pytestmark = pytest.mark.usefixtures("ndf_objects")


def test_model_seed_changes_the_subsets_not_the_trial(tmp_path):
    models = {t: untrained_checkpoint(tmp_path / f"{t}.pt", t) for t in ("ndf.mug_grasp", "ndf.mug_place")}
    base = {"object": "mug", "pose": "upright", "trials": 1, "seed": 2, "grasp_model": str(models["ndf.mug_grasp"]),
            "place_model": str(models["ndf.mug_place"]), "workers": 1, "render": None, "objects": None,
            "width": 320, "height": 240, "device": "cpu", "precision": "fp32"}
    recs = []
    for extra in ({}, {"model_seed": 2}, {"model_seed": 5}):
        E._init({**base, **extra})
        try:
            recs.append(E.run_trial(0))
        finally:
            E._state.pop("scene").close()
    default, same, other = recs
    assert default["T_grasp"] == same["T_grasp"]  # absent = the trials' seed
    assert other["instance"] == default["instance"] and other["start"] == default["start"]
    assert other["T_grasp"] != default["T_grasp"] and other["T_place"] != default["T_place"]
