"""NDF evaluation with sensor realism: the unsegmented scene through `taxpose segment`'s pipeline with the task's
rule (a mug beside the rack, as the simulator renders it), and depth noise drawn from the trial's own stream."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

import taxpose_ndf.evaluate as E
from conftest import untrained_checkpoint



pytestmark = pytest.mark.usefixtures("ndf_objects")


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    folder = tmp_path_factory.mktemp("models")
    return {task: untrained_checkpoint(folder / f"{task}.pt", task)
            for task in ("ndf.mug_grasp", "ndf.mug_place")}


def _settings(models, **extra):
    return {"object": "mug", "pose": "upright", "trials": 2, "seed": 7, "grasp_model": str(models["ndf.mug_grasp"]),
            "place_model": str(models["ndf.mug_place"]), "workers": 1, "render": None, "objects": None,
            "width": 320, "height": 240, "device": "cpu", "precision": "fp32", **extra}


def test_unsegmented_scene_splits_into_the_mug_and_the_rack(models):
    """The oracle's poses, so only the split decides: it must find the mug and the rack as the masks have them,
    and the trials must succeed from the segmented clouds as from the masks."""
    r = E.run_eval(_settings(models, oracle=True, unsegmented=True))
    g = r["segmentation"]
    assert g["refused"] == 0 and g["trials"] == 2
    for role in ("object", "anchor"):
        # recall: the 5 mm above the table go with the plane, and at 320x240 that is a tenth of a small mug
        assert g[role]["precision"] > 0.97 and g[role]["recall"] > 0.85, (role, g)
    assert all(t["segmentation"]["clusters"] == 2 for t in r["per_trial"])
    assert r["overall"] == 1.0


def test_save_scenes_writes_what_the_cameras_saw(models, tmp_path):
    from taxpose_cli.cloud_io import read_cloud
    from taxpose_ndf.scene import POST_TOP

    r = E.run_eval(_settings(models, trials=1, oracle=True, save_scenes=str(tmp_path)))
    P = read_cloud(tmp_path / "trial_000_scene.ply")
    pts = r["per_trial"][0]["points"]
    assert len(P) > pts["object"] + pts["anchor"]  # the table and the floor too
    # nothing above the rack's post: the parked hand there (and the rest of the arm) is masked
    assert (P[:, 2] > POST_TOP + 0.01).sum() == 0 and pts["gripper"] > 1000


def test_depth_noise_is_drawn_from_the_trials_own_stream(models):
    noisy = {"sigma": 0.002, "dropout": 0.05, "flying": 0.2, "edge": 0.02}
    E._init(_settings(models, depth_noise=noisy))
    try:
        first, second = E.run_trial(3), E.run_trial(3)
    finally:
        E._state.pop("scene").close()
    E._init(_settings(models))
    try:
        clean = E.run_trial(3)
    finally:
        E._state.pop("scene").close()
    for rec in (first, second, clean):
        rec.pop("seconds")
    assert first == second  # the same noise for the same trial
    assert first["start"] == clean["start"] and first["instance"] == clean["instance"]  # the same trial
    ratio = first["points"]["object"] / clean["points"]["object"]
    assert 0.9 < ratio < 0.99  # 5 % of the pixels dropped
    assert first["T_grasp"] != clean["T_grasp"]  # the models saw other clouds


@pytest.mark.parametrize("args, message", [(["--depth-noise", "-0.001"], "must be >= 0"),
                                           (["--depth-dropout", "2"], "dropout must be in [0, 1]")])
def test_bad_noise_settings_are_refused(models, args, message):
    from taxpose_cli.cli import app

    res = CliRunner().invoke(app, ["eval", "ndf", "--object", "mug", "--trials", "1", "--grasp-model",
                                   str(models["ndf.mug_grasp"]), "--place-model", str(models["ndf.mug_place"]),
                                   "-o", "-", *args])
    assert res.exit_code == 2 and message in res.stderr, res.output


def test_the_gripper_cloud_is_cleaned_by_the_hands_known_pose():
    import numpy as np

    from conftest import box_surface

    rng = np.random.default_rng(0)
    H = np.eye(4)
    H[:3, 3] = [0.3, 0.3, 1.4]
    hand = box_surface(3000, [0.2, 0.06, 0.1], rng) + H[:3, 3] + [0, 0, E.GRIPPER_CENTRE]
    flying = H[:3, 3] + rng.uniform(0.3, 3.0, (200, 1)) * [0, 0, -1.0]  # streaks from the hand's edge downward
    kept = E.gripper_from_kinematics(np.r_[hand, flying], H)
    assert len(kept) > 0.97 * len(hand)
    assert np.linalg.norm(kept - (H[:3, 3] + [0, 0, E.GRIPPER_CENTRE]), axis=1).max() <= E.GRIPPER_RADIUS
