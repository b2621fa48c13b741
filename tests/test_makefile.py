"""The Makefile's pipeline targets resolve to the commands the README says they run (`make -n -B`, a dry run:
nothing is made), and every `taxpose` command line in them parses against the CLI as it is now (its
subcommands, option names, choices and types), so that renaming an option cannot leave a target behind."""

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
            model = f"data/models/ndf_{obj}_{{}}.pt"  # the shipped int8 copies
            assert "--trials 100" in ev
            assert f"--grasp-model {model.format('grasp')}" in ev and f"--place-model {model.format('place')}" in ev
        _one(lines, "taxpose pretrain", f"--category {obj} ")
    # the shipped mug place model's schedule ends at 1200; the others take the task default (1500)
    assert _one(lines, "-o runs/mug_place ").count("train.steps=1200") == 1
    assert "train.steps" not in _one(lines, "-o runs/mug_grasp ")
    for phase in ("place", "grasp"):  # Table 7: the scratch runs take no embedding, the pretrained ones do;
        scratch = _one(lines, "taxpose train", f"-o runs/mug_{phase}_scratch ")  # both on the same recipe
        pretrained = _one(lines, "taxpose train", f"-o runs/mug_{phase}_pretrained ")
        assert "--pretrained" not in scratch and "--pretrained-action" in pretrained
        assert scratch.split("--set", 1)[1].split("--pretrained")[0].strip() in pretrained
    exports = [x for x in lines if x.startswith("taxpose export")]
    assert len(exports) == 6 and all("--weights int8" in x for x in exports)  # all six ship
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
    merge = _one(lines, "scripts/partnet_merge.py", "-o results/partnet_per_goal_128min.json")
    for g in goals:  # the per-goal row: each goal's model evaluated apart, then merged
        _one(lines, "taxpose eval partnet", f"-m runs/partnet_{g}/model.pt ", f"-o results/partnet_{g}.json")
        assert f"{g}=results/partnet_{g}.json" in merge
    _one(lines, "taxpose eval partnet", "-m data/models/partnet_gc.pt")  # the shipped GC model is the measured one
    # the shipped GC model is the second, annealing stage's int8 copy; that stage starts from the first's int8
    # copy, with its own step cap, and the first keeps PN_MAX_STEPS
    for model, copy in (("runs/partnet_gc2/model.pt", "data/models/partnet_gc.pt"),
                        ("runs/partnet_gc/model.pt", "runs/partnet_gc/model_int8.pt")):
        assert "--weights int8" in _one(lines, "taxpose export", model, copy)
    second = _one(lines, "taxpose train", "-o runs/partnet_gc2 ")
    assert "--init runs/partnet_gc/model_int8.pt" in second and "train.lr_schedule=cosine" in second
    assert "train.steps=1000" in second and "--patience 10" in second  # it runs to the end of its schedule
    first = _one(lines, "taxpose train", "-o runs/partnet_gc ")  # the first stage keeps PN_MAX_STEPS, PN_PATIENCE
    assert "train.steps=3000" in first and "--patience 5" in first
    _one(lines, "taxpose eval partnet", "-m runs/partnet_goal_flow/model.pt")
    # every model stops on validation pairs of the seen instances (never the test ones)
    for run in ("gc", "gc2", *goals, "goal_flow", "e2e_bc", "e2e_dagger", "traj_flow"):
        line = _one(lines, "taxpose train", f"-o runs/partnet_{run} ")
        assert "--val data/partnet/" in line and "--patience" in line and "_test" not in line
    for stem in ("all_val", *(f"goal_{g}_val" for g in goals)):
        assert "--split test" not in _one(lines, "taxpose data generate partnet", f"-o data/partnet/{stem}.h5")
    # the end-to-end baselines: expert steps, one DAgger round for DAgger and Trajectory Flow, on the planned
    # expert and on the even-turning one (its steps, its relabelling, its own first policies, its validation steps)
    assert "--method e2e-bc" in _one(lines, "taxpose train", "data/partnet/all_steps.h5", "-o runs/partnet_e2e_bc ")
    for expert, turn in (("", "planned"), ("_even", "even")):
        _one(lines, "taxpose data trajectories", "data/partnet/all.h5 ", f"--turn {turn} ",
             f"-o data/partnet/all{expert}_steps.h5")
        for method, first in (("e2e-dagger", "e2e_bc"), ("traj-flow", "traj_flow0")):
            agg = _one(lines, "taxpose data dagger", f"-m runs/partnet_{first}{expert}/model.pt")
            assert f"--steps data/partnet/all{expert}_steps.h5" in agg and f"--turn {turn} " in agg
            run = method.replace("-", "_") + expert
            line = _one(lines, "taxpose train", f"-o runs/partnet_{run} ")
            assert f"--method {method}" in line and f"data/partnet/dagger_{first}{expert}.h5" in line
            assert f"--val data/partnet/all_val{expert}_steps.h5" in line
            _one(lines, "taxpose eval partnet", f"-m runs/partnet_{run}/model.pt")


def _parse(line: str) -> None:
    """Parse one `taxpose ...` command line as the CLI would, without running it (make_context: every option
    converted and checked, required ones present); a parser error fails the test. (Typer carries its own
    click, so groups and errors are recognised by what they do.)"""
    import shlex

    import typer

    from taxpose_cli.cli import app

    words = shlex.split(line)[1:]
    cmd, name = typer.main.get_command(app), "taxpose"
    while hasattr(cmd, "get_command"):  # a group
        assert words and not words[0].startswith("-"), (line, "a group needs a subcommand")
        sub = cmd.get_command(typer.Context(cmd, info_name=name), words[0])
        assert sub is not None, (line, f"no command {words[0]!r} under {name!r}")
        cmd, name, words = sub, words[0], words[1:]
    try:
        cmd.make_context(name, words)
    except Exception as err:  # click's UsageError / BadParameter
        if not hasattr(err, "format_message"):
            raise
        pytest.fail(f"{line}\n  {err.format_message()}")


def test_every_taxpose_line_of_the_pipelines_parses_against_the_cli():
    lines = [x for x in _dry("demo", "reproduce-ndf", "reproduce-partnet") if x.startswith("taxpose ")]
    assert len(lines) > 40
    for line in lines:
        _parse(line)
    # and the check can fail: an option that is gone, a choice that is not one
    with pytest.raises(pytest.fail.Exception, match="No such option: --num-trials"):
        _parse("taxpose eval ndf --object mug --num-trials 3")
    with pytest.raises(pytest.fail.Exception, match="'sideways' is not one of"):
        _parse("taxpose eval ndf --object mug --pose sideways")
