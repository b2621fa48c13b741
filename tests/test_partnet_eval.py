"""`taxpose eval partnet`: E_t / E_R, the paper's averaging, results.json (plugin taxpose_partnet)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from taxpose_cli import se3
from taxpose_cli.checkpoint import save_checkpoint
from taxpose_cli.dataset import Demo, write_dataset
from taxpose_cli.plugins import register, unregister
from taxpose_partnet.evaluate import aggregate

GOALS = ["in", "on", "left", "right"]


@pytest.fixture
def cli(monkeypatch, tmp_path_factory):
    import taxpose_partnet
    from taxpose_cli.cli import app

    monkeypatch.setenv("TAXPOSE_PARTNET_OBJECTS", str(tmp_path_factory.getbasetemp() / "pm-objects"))
    register(taxpose_partnet.plugin)
    runner = CliRunner()
    yield lambda *args: runner.invoke(app, [str(a) for a in args])
    unregister("partnet")


def test_errors_of_hand_made_poses():
    R = se3.axis_angle_to_matrix(torch.tensor([[0.0, 0, 1]], dtype=torch.float64), torch.tensor([math.radians(30)],
                                                                                                dtype=torch.float64))[0]
    assert float(se3.rotation_error_deg(R, torch.eye(3, dtype=torch.float64))) == pytest.approx(30.0)
    assert float(se3.translation_error(torch.tensor([3.0, 4.0, 0.0]), torch.zeros(3))) == pytest.approx(5.0)


def _records(table: dict) -> list[dict]:
    return [{"goal": g, "category": c, "rot_err_deg": v[0], "trans_err_m": v[1]}
            for g, cats in table.items() for c, v in cats.items()]


def test_averaging_reproduces_table_9_from_tables_11_to_14():
    # TAX-Pose's cells of Tables 11 – 14 (categories in the paper's order, each defined pair)
    cells = {
        "in": dict(zip(["microwave", "dishwasher", "oven", "fridge", "table", "washingmachine", "safe", "drawer"],
                       [(5.81, .11), (1.82, .08), (5.92, .11), (3.67, .07), (19.54, .41), (7.96, .63), (5.96, .12),
                        (43.27, .33)])),
        "on": dict(zip(["microwave", "dishwasher", "oven", "washingmachine", "safe", "drawer"],
                       [(4.21, .12), (2.29, .10), (2.73, .09), (5.77, .10), (5.81, .13), (5.89, .19)])),
        "left": dict(zip(["microwave", "dishwasher", "oven", "fridge", "table", "drawer"],
                         [(12.73, .28), (1.59, .11), (2.91, .12), (4.41, .08), (12.12, .34), (6.38, .12)])),
        "right": dict(zip(["microwave", "dishwasher", "oven", "table", "drawer"],
                          [(4.64, .14), (2.48, .11), (3.91, .15), (6.47, .17), (4.17, .08)])),
    }
    out = aggregate(_records(cells))
    table9 = {"microwave": 6.85, "dishwasher": 2.05, "oven": 3.87, "fridge": 4.04, "table": 12.71,
              "washingmachine": 6.87, "safe": 5.89, "drawer": 14.93}
    for cat, want in table9.items():
        assert out["per_category"][cat]["rot_err_deg"] == pytest.approx(want, abs=0.006), cat
    assert out["per_category"]["table"]["trans_err_m"] == pytest.approx((0.41 + 0.34 + 0.17) / 3)
    for goal, want in (("in", 11.74), ("on", 4.45), ("right", 4.33)):  # (Table 13's AVG, 6.02, is not its cells' mean)
        assert out["per_goal"][goal]["rot_err_deg"] == pytest.approx(want, abs=0.006)
    assert out["average"]["rot_err_deg"] == pytest.approx(np.mean([v["rot_err_deg"] for v in out["per_goal"].values()]))


def test_a_cell_is_the_mean_of_its_pairs():
    recs = [{"goal": "in", "category": "oven", "rot_err_deg": r, "trans_err_m": t} for r, t in ((1, 0.1), (3, 0.3))]
    recs.append({"goal": "on", "category": "oven", "rot_err_deg": 10.0, "trans_err_m": 1.0})
    out = aggregate(recs)
    assert out["per_goal"]["in"]["categories"]["oven"] == {"rot_err_deg": 2.0, "trans_err_m": pytest.approx(0.2), "pairs": 2}
    assert out["per_category"]["oven"]["rot_err_deg"] == pytest.approx(6.0)  # (2 + 10) / 2, not (1 + 3 + 10) / 3
    assert out["average"]["rot_err_deg"] == pytest.approx(6.0)


def test_the_table_names_the_instances_it_scores():
    """Validation pairs (split train: seen instances) are not called unseen; test pairs are; a file that does not
    say is neither."""
    from io import StringIO

    from rich.console import Console

    from taxpose_partnet.evaluate import print_tables

    recs = [{"goal": "in", "category": "oven", "rot_err_deg": 1.0, "trans_err_m": 0.1}]
    titles = {}
    for split in ("train", "test", None):
        buf = StringIO()
        print_tables({"method": "taxpose", "pairs": 1, "split": split, **aggregate(recs)},
                     Console(file=buf, width=120))
        titles[split] = " ".join(buf.getvalue().split("category")[0].split())  # the title, unwrapped
    assert "on seen anchors" in titles["train"] and "unseen" not in titles["train"]
    assert "on unseen anchors" in titles["test"]
    assert "on anchors" in titles[None] and "seen" not in titles[None]


def _taxpose_checkpoint(path, task="partnet.in", goal_names=()):
    from conftest import untrained_checkpoint

    return untrained_checkpoint(path, task, goal_names)


def _pairs(path, rng):
    demos = []
    for k, (cat, goal) in enumerate([("microwave", 0), ("microwave", 1), ("oven", 0), ("drawer", 3)]):
        T = np.eye(4)
        T[:3, 3] = rng.uniform(-1, 1, 3)
        demos.append(Demo(rng.normal(size=(50, 3)).astype(np.float32) * 0.05,
                          rng.normal(size=(300, 3)).astype(np.float32) * 0.5, action_id="block",
                          anchor_id=f"{cat}/{cat}_{k:03d}", goal=goal, transform=T))
    write_dataset(path, demos, task="partnet.gc", phase="test", goal_names=GOALS)
    return path


def test_tiny_eval_writes_results_per_category(cli, tmp_path):
    data = _pairs(tmp_path / "test.h5", np.random.default_rng(0))
    model = _taxpose_checkpoint(tmp_path / "model.pt")
    out = tmp_path / "results.json"
    r = cli("eval", "partnet", "-m", model, "--data", data, "-o", out, "--device", "cpu", "--precision", "fp32")
    assert r.exit_code == 0, r.output
    res = json.loads(out.read_text())
    assert res["method"] == "taxpose" and res["pairs"] == 2  # a partnet.in model is scored on the "in" pairs
    assert set(res["per_category"]) == {"microwave", "oven"} and set(res["per_goal"]) == {"in"}
    cell = res["per_category"]["oven"]["goals"]["in"]
    assert cell["pairs"] == 1 and cell["rot_err_deg"] >= 0 and cell["trans_err_m"] >= 0
    first = res["results"][0]
    T = np.array(first["transform"])
    assert first["trans_err_m"] == pytest.approx(np.linalg.norm(T[:3, 3] - _gt_translation(data, first["index"])))
    assert res["average"]["trans_err_m"] == pytest.approx(res["per_goal"]["in"]["trans_err_m"])


def _gt_translation(path, i):
    from taxpose_cli.dataset import Dataset

    return Dataset(path)[i].transform[:3, 3]


def test_goal_conditioned_and_goal_flow_models(cli, tmp_path):
    from taxpose_cli.model.goal_flow import GoalFlow, GoalFlowConfig

    data = _pairs(tmp_path / "test.h5", np.random.default_rng(1))
    gc = _taxpose_checkpoint(tmp_path / "gc.pt", "partnet.gc", GOALS)
    r = cli("eval", "partnet", "-m", gc, "--data", data, "-o", tmp_path / "gc.json", "--device", "cpu")
    assert r.exit_code == 0, r.output
    assert set(json.loads((tmp_path / "gc.json").read_text())["per_goal"]) == {"in", "on", "right"}
    gf_cfg = GoalFlowConfig(sa1_npoint=16, sa1_radius=0.3, sa1_nsample=8, sa1_width=8, sa2_npoint=4, sa2_radius=0.6,
                            sa2_nsample=4, sa2_width=8, global_width=16, fp_width=8, head_width=8)
    save_checkpoint(tmp_path / "gf.pt", {"task": "partnet.in", "goal_names": [],
                                         "config": {"model": {"method": "goal_flow"}, "goal_flow": gf_cfg.to_dict(),
                                                    "sample": {"num_points": 96}},
                                         "model": GoalFlow(gf_cfg).state_dict(), "step": 0})
    r = cli("eval", "partnet", "-m", tmp_path / "gf.pt", "--data", data, "-o", "-")
    assert r.exit_code == 0, r.output
    res = json.loads(r.output[r.output.index("{"):])
    assert res["method"] == "goal-flow" and res["pairs"] == 2


def test_per_goal_models_evaluate_together(cli, tmp_path):
    data = _pairs(tmp_path / "test.h5", np.random.default_rng(2))
    m_in = _taxpose_checkpoint(tmp_path / "in.pt", "partnet.in")
    m_right = _taxpose_checkpoint(tmp_path / "right.pt", "partnet.right")
    runs = {}
    for name, models in (("in", [m_in]), ("right", [m_right]), ("both", [m_in, m_right])):
        flags = [x for m in models for x in ("-m", m)]
        r = cli("eval", "partnet", *flags, "--data", data, "-o", tmp_path / f"{name}.json", "--device", "cpu",
                "--precision", "fp32")
        assert r.exit_code == 0, r.output
        runs[name] = json.loads((tmp_path / f"{name}.json").read_text())
    both = runs["both"]
    assert both["method"] == "taxpose per goal" and set(both["model"]) == {"in", "right"}
    assert both["pairs"] == 3 and set(both["per_goal"]) == {"in", "right"}  # the "on" pair has no model
    alone = {r["index"]: r["transform"] for name in ("in", "right") for r in runs[name]["results"]}
    assert {r["index"]: r["transform"] for r in both["results"]} == pytest.approx(alone)  # each goal's own model
    assert both["average"]["rot_err_deg"] == pytest.approx(
        (runs["in"]["average"]["rot_err_deg"] + runs["right"]["average"]["rot_err_deg"]) / 2)


def test_models_that_cannot_combine_are_refused(cli, tmp_path):
    data = _pairs(tmp_path / "test.h5", np.random.default_rng(3))
    m_in = _taxpose_checkpoint(tmp_path / "in.pt", "partnet.in")
    twice = cli("eval", "partnet", "-m", m_in, "-m", m_in, "--data", data, "-o", tmp_path / "x.json")
    assert twice.exit_code != 0 and "second model for the goal 'in'" in twice.output
    gc = _taxpose_checkpoint(tmp_path / "gc.pt", "partnet.gc", GOALS)
    mixed = cli("eval", "partnet", "-m", m_in, "-m", gc, "--data", data, "-o", tmp_path / "y.json")
    assert mixed.exit_code != 0 and "only per-goal models combine" in mixed.output
    assert not (tmp_path / "x.json").exists() and not (tmp_path / "y.json").exists()


def test_eval_makes_its_own_test_pairs(cli, tmp_path):
    model = _taxpose_checkpoint(tmp_path / "model.pt", "partnet.on")
    out = tmp_path / "r.json"
    r = cli("eval", "partnet", "-m", model, "--goal", "on", "-n", 2, "-o", out, "--device", "cpu")
    assert r.exit_code == 0, r.output
    res = json.loads(out.read_text())
    assert res["pairs"] == 2 and set(res["per_goal"]) == {"on"}
    assert all(r["anchor_id"].split("/")[1] in _unseen() for r in res["results"])
    assert res["split"] == "test" and "on unseen anchors" in " ".join(r.output.split())  # the table's title


def _unseen():
    from taxpose_partnet.furniture import CATEGORIES, instance_ids

    return {i for c in CATEGORIES for i in instance_ids(c, "test")}


def test_not_moving_scores_each_start_by_its_distance_from_the_goal_in_table_9s_averaging(tmp_path):
    """The reference beside Table 9: T = I's errors are the goal transforms' own angle and length, averaged per
    (goal, category) cell, then per goal, then over goals."""
    from taxpose_partnet.reference import not_moving

    rng = np.random.default_rng(4)
    data = _pairs(tmp_path / "test.h5", rng)
    from taxpose_cli.dataset import Dataset

    lengths = [float(np.linalg.norm(d.transform[:3, 3])) for d in Dataset(data)]
    r = not_moving(data)
    # goals: 0 (microwave, oven: one cell each), 1 (microwave), 3 (drawer); pure translations: no rotation
    in_goal = (lengths[0] + lengths[2]) / 2
    assert r["per_goal"][GOALS[0]]["trans_err_m"] == pytest.approx(in_goal)
    assert r["average"]["trans_err_m"] == pytest.approx((in_goal + lengths[1] + lengths[3]) / 3)
    assert r["average"]["rot_err_deg"] == pytest.approx(0.0, abs=1e-6)


def test_expert_turns_sum_a_paths_steps_against_its_net_turn(tmp_path):
    """The reference's expert figures: a path that turns +20 deg then -20 deg about z turns 40 deg in all and
    none net; a path of one 30 deg step turns 30 both ways; steps are grouped into paths by their seed."""
    from taxpose_partnet.reference import expert_turns

    def rot_z(deg):
        T = np.eye(4)
        c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        T[:2, :2] = [[c, -s], [s, c]]
        return T

    rng = np.random.default_rng(0)
    pts = lambda n: rng.normal(size=(n, 3)).astype(np.float32)  # noqa: E731
    demos = [Demo(pts(20), pts(40), "a", "microwave/0", 1.0, 1.0, goal=-1, seed=seed, transform=rot_z(deg))
             for seed, deg in [(0, 20.0), (0, -20.0), (0, 0.0), (1, 30.0)]]
    write_dataset(tmp_path / "steps.h5", demos, task="partnet.in", phase="train")
    r = expert_turns(tmp_path / "steps.h5")
    assert r["steps"] == 4 and r["paths"] == 2
    assert r["path_turn_deg"]["mean"] == pytest.approx((40.0 + 30.0) / 2)
    assert r["path_net_turn_deg"]["mean"] == pytest.approx((0.0 + 30.0) / 2, abs=1e-4)
    assert r["turn_deg_per_step"]["mean"] == pytest.approx(70.0 / 4)
    assert r["paths_within_1deg_of_net"] == 1  # the 30 deg one


def test_the_identity_step_is_off_by_each_steps_own_turn(tmp_path):
    """The reference's never-moving step policy, scored on a run's validation samples (the step runs' sampling:
    no augmenting rotations): every step turns 20 deg, so the identity is 20 deg off on each sample, wherever
    the sampler centres the scene."""
    from taxpose_cli.config import Config, apply_overrides
    from taxpose_partnet.reference import identity_step

    T = np.eye(4)
    c, s = math.cos(math.radians(20.0)), math.sin(math.radians(20.0))
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [0.03, 0.0, 0.04]
    rng = np.random.default_rng(1)
    demos = [Demo(rng.normal(size=(80, 3)).astype(np.float32), rng.normal(size=(200, 3)).astype(np.float32), "a",
                  "microwave/0", 1.0, 1.0, goal=-1, seed=i, transform=T) for i in range(3)]
    cfg = apply_overrides(Config(), {"model.method": "e2e", "policy.max_steps": 4, "sample.num_points": 64,
                                     "sample.action_points": 64, "sample.anchor_points": 128,
                                     "sample.action_rotation": "none", "sample.anchor_rotation": "none",
                                     "train.val_samples": 6, "train.batch_size": 4})
    r = identity_step(demos, cfg)
    assert r["samples"] == 6
    assert r["rot_err_deg"] == pytest.approx(20.0, abs=1e-3)
    assert r["trans_err_m"] > 0.0
