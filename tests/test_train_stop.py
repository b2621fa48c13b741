"""Stopping on validation (--until, --patience, --select), --max-minutes, resumable stopping state, the LR
schedule and the symmetric grasp error, through the real CLI on tiny settings."""

from __future__ import annotations

import json
import re
import math

import pytest
import torch
from typer.testing import CliRunner

from taxpose_cli import se3
from taxpose_cli.cli import app
from taxpose_cli.config import Config, apply_overrides
from taxpose_cli.errors import TaxposeError
from taxpose_cli.stopping import StopState, lr_at, metric_names, parse_until
from conftest import TINY

runner = CliRunner()


def sets(*items):
    return [x for item in items for x in ("--set", item)]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def records(run):
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]


def vals(run):
    return [r for r in records(run) if "fit_rot_err_deg" in r]


# every step validated, a checkpoint every 3 steps: kills between checkpoints lose work that must be redone alike
EVERY = sets(*TINY, "train.val_every=1", "train.checkpoint_every=3", "train.steps=12")


# -- the expression language ----------------------------------------------------------------------

def test_until_expressions_parse_and_evaluate():
    known = metric_names("val")
    c = parse_until("val_rot_err_deg<=8 and val_trans_err_m<=0.03", known)
    assert c.names == {"val_rot_err_deg", "val_trans_err_m"}
    assert c({"val_rot_err_deg": 8.0, "val_trans_err_m": 0.03})
    assert not c({"val_rot_err_deg": 8.01, "val_trans_err_m": 0.01})
    c = parse_until("(val_rot_err_deg < 5 or 0.01 > val_trans_err_m) and val_rot_err_deg_median >= -1", known)
    assert c({"val_rot_err_deg": 9, "val_trans_err_m": 0.005, "val_rot_err_deg_median": 0})
    assert not c({"val_rot_err_deg": 9, "val_trans_err_m": 0.02, "val_rot_err_deg_median": 0})
    for bad, message in (("val_rot_err_deg <", "not an expression"), ("val_rot_err_deg == 3", "not allowed"),
                         ("val_rot_err_deg < val_trans_err_m", "compare a metric name with a number"),
                         ("not val_rot_err_deg < 3", "not allowed"), ("1 < val_rot_err_deg < 3", "not allowed"),
                         ("val_rot_err_deg < 3 and open('x')", "not allowed"),
                         ("val_rot_err_deg < inf", "compare a metric name with a number"), ("val_rot_err_deg < 1e999", "finite"),
                         ("val_rot_err < 3", "unknown metric 'val_rot_err'")):
        with pytest.raises(TaxposeError, match=re.escape(message)):
            parse_until(bad, known)


def test_stop_state_ranks_meeting_the_bar_first_then_the_select_metric():
    c = parse_until("fit_trans_err_m <= 0.1", metric_names("fit"))
    s = StopState("fit_rot_err_deg", c.text)
    m = lambda r, t: {"fit_rot_err_deg": r, "fit_trans_err_m": t}  # noqa: E731
    assert s.update(1, m(10, 0.5), c) == (True, False)
    assert s.update(2, m(5, 0.5), c) == (True, False)
    assert s.update(3, m(20, 0.05), c) == (True, True)  # worse rotation but meets the bar: better
    assert s.update(4, m(4, 0.5), c) == (False, False) and s.bad == 1
    assert StopState.from_state(s.state_dict()).state_dict() == s.state_dict()
    assert s.best_step == 3


# -- the CLI ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("args, message", [
    (["--until", "val_rot_err_deg<=8"], "unknown metric 'val_rot_err_deg' (this run logs fit_rot_err_deg"),
    (["--until", "fit_rot_err_deg<=8 and __import__('os')"], "is not allowed"),
    (["--until", "fit_rot_err_deg<="], "is not an expression"),
    (["--select", "loss"], "--select: unknown metric 'loss'"),
    (["--patience", "-1"], "--patience: -1"),
])
def test_bad_stopping_options_are_one_line_errors_before_training(tmp_path, tiny_dataset, args, message):
    result = invoke("train", tiny_dataset, "-o", tmp_path / "r", *EVERY, *args)
    assert result.exit_code == 2, result.output
    assert message in result.output and len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()  # nothing trained, nothing written


def test_patience_stops_and_model_pt_is_the_best_validation(tmp_path, tiny_dataset):
    run = tmp_path / "p"
    result = invoke("train", tiny_dataset, "-o", run, *EVERY, "--patience", "2")
    assert result.exit_code == 0, result.output
    v = vals(run)
    rot = [r["fit_rot_err_deg"] for r in v]
    # the decisions re-derived from the logged metrics: stop at the first run of 2 non-improving validations
    best, bad, stop_at = 0, 0, None
    for i in range(1, len(rot)):
        if rot[i] < rot[best]:
            best, bad = i, 0
        else:
            bad += 1
        if bad == 2:
            stop_at = i
            break
    assert stop_at is not None and stop_at + 1 < 12, rot  # it did stop early on these settings
    assert len(v) == stop_at + 1 and v[-1]["step"] == stop_at + 1
    info = json.loads((run / "best.json").read_text())
    assert info["step"] == best + 1 and info["stopped"] == "patience" and info["last_step"] == stop_at + 1
    assert info["value"] == rot[best] and info["metrics"]["fit_rot_err_deg"] == rot[best]
    model = torch.load(run / "model.pt", weights_only=True)
    assert model["step"] == best + 1 and model["best_step"] == best + 1 and model["stopped"] == "patience"
    kept = torch.load(run / "checkpoints" / f"best_{best + 1:06d}.pt", weights_only=True)
    last = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert last["step"] == stop_at + 1  # a checkpoint at the stop
    assert all(torch.equal(model["model"][k], kept["model"][k]) for k in kept["model"])
    if best + 1 != stop_at + 1:
        assert any(not torch.equal(model["model"][k], last["model"][k]) for k in last["model"])
    assert f"best step {best + 1}" in " ".join(result.output.split())
    # every record carries the run's clock, increasing
    t = [r["elapsed_s"] for r in records(run)]
    assert all(b >= a for a, b in zip(t, t[1:])) and t[0] > 0


def test_until_stops_at_the_first_validation_meeting_the_bar(tmp_path, tiny_dataset):
    ref = tmp_path / "ref"
    assert invoke("train", tiny_dataset, "-o", ref, *EVERY).exit_code == 0
    rot = [r["fit_rot_err_deg"] for r in vals(ref)]
    # a bar the untouched run first meets at some step k > 1 (the median of the later values)
    bar = sorted(rot[1:])[len(rot[1:]) // 2]
    k = next(i for i, r in enumerate(rot) if r <= bar)
    run = tmp_path / "u"
    result = invoke("train", tiny_dataset, "-o", run, *EVERY, "--until", f"fit_rot_err_deg <= {bar!r}")
    assert result.exit_code == 0, result.output
    assert [r["fit_rot_err_deg"] for r in vals(run)] == rot[:k + 1]
    info = json.loads((run / "best.json").read_text())
    assert info == {**info, "step": k + 1, "met_until": True, "stopped": "until", "last_step": k + 1}
    assert "--until met" in " ".join(result.output.split())


def _kill_after(monkeypatch, n_checkpoints):
    """Make the training loop raise right after its n-th checkpoint write: a killed run."""
    from taxpose_cli import training

    real, count = training.save_checkpoint, {"n": 0}

    def save(path, payload, *a, **k):
        out = real(path, payload, *a, **k)
        if path.name == "last.pt":
            count["n"] += 1
            if count["n"] == n_checkpoints:
                raise RuntimeError("killed")
        return out

    monkeypatch.setattr(training, "save_checkpoint", save)
    return lambda: monkeypatch.setattr(training, "save_checkpoint", real)


def _patience_stop(rot, patience, start=0):
    """The step a --patience run stops at, from the logged errors, counting from validation ``start`` on."""
    best, bad = None, 0
    for i in range(start, len(rot)):
        if best is None or rot[i] < best:
            best, bad = rot[i], 0
        else:
            bad += 1
            if bad >= patience:
                return i + 1
    return None


@pytest.mark.parametrize("kind", ["patience", "until"])
def test_a_killed_run_resumes_to_the_same_decisions(tmp_path, tiny_dataset, monkeypatch, kind):
    ref = tmp_path / "ref"
    assert invoke("train", tiny_dataset, "-o", ref, *EVERY).exit_code == 0
    rot = [r["fit_rot_err_deg"] for r in vals(ref)]
    if kind == "patience":
        # a kill step k (the first checkpoint) and a patience whose decision needs the counter and best value
        # of the validations before k: a run that forgot them at the resume would stop elsewhere
        k, p = next((k, p) for k in (2, 3, 4) for p in (1, 2, 3, 4)
                    if (_patience_stop(rot, p) or 0) > k and _patience_stop(rot, p) != _patience_stop(rot, p, k))
        stop_args = ["--patience", str(p)]
    else:
        # a bar first met after the first checkpoint: a new lowest error at a step > k
        k = 3
        stop_args = ["--until", f"fit_rot_err_deg <= {next(r for j, r in enumerate(rot) if j >= k and r < min(rot[:j]))!r}"]
    every = sets(*TINY, "train.val_every=1", f"train.checkpoint_every={k}", "train.steps=12")
    whole = tmp_path / "whole"
    assert invoke("train", tiny_dataset, "-o", whole, *every, *stop_args).exit_code == 0
    if kind == "patience":
        assert json.loads((whole / "best.json").read_text())["last_step"] == _patience_stop(rot, p)
    # killed after its first checkpoint (step k): the validations after it are lost, then redone
    cut = tmp_path / "cut"
    restore = _kill_after(monkeypatch, 1)
    killed = invoke("train", tiny_dataset, "-o", cut, *every, *stop_args)
    restore()
    assert str(killed.exception) == "killed"
    assert torch.load(cut / "checkpoints" / "last.pt", weights_only=True)["step"] == k
    result = invoke("train", tiny_dataset, "-o", cut, "--resume", *every, *stop_args)
    assert result.exit_code == 0, result.output
    strip = lambda rs: [{k: v for k, v in r.items() if k not in ("elapsed_s", "steps_per_s")} for r in rs]  # noqa
    assert strip(records(cut)) == strip(records(whole))
    a, b = (json.loads((r / "best.json").read_text()) for r in (whole, cut))
    assert {k: v for k, v in a.items() if k != "elapsed_s"} == {k: v for k, v in b.items() if k != "elapsed_s"}
    ma, mb = (torch.load(r / "model.pt", weights_only=True) for r in (whole, cut))
    assert ma["step"] == mb["step"] and all(torch.equal(ma["model"][k], mb["model"][k]) for k in ma["model"])
    assert sorted(p.name for p in (cut / "checkpoints").glob("best_*")) == [f"best_{a['step']:06d}.pt"]


def test_resume_with_other_stopping_criteria_is_refused(tmp_path, tiny_dataset):
    run = tmp_path / "r"
    short = sets(*TINY, "train.val_every=1", "train.checkpoint_every=2", "train.steps=2")
    assert invoke("train", tiny_dataset, "-o", run, *short, "--until", "fit_rot_err_deg<=0.001").exit_code == 0
    result = invoke("train", tiny_dataset, "-o", run, "--resume", *short, "--until", "fit_rot_err_deg<=5")
    assert result.exit_code == 2 and "cannot resume with other --select/--until" in result.output


def ticking_clock(seconds: float = 10.0):
    """A fake clock for the training loop only: each reading is ``seconds`` later, so a budget ends the run
    after a known number of readings, whatever this machine's speed."""
    clock = {"t": 0.0}

    def tick():
        clock["t"] += seconds
        return clock["t"]

    return tick


def test_max_minutes_ends_cleanly_and_resume_continues_exactly(tmp_path, tiny_dataset):
    """A budget stop writes a checkpoint and no model.pt; --resume finishes the run with the weights, metrics
    and elapsed clock of an uninterrupted one."""
    from taxpose_cli import training

    common = sets(*TINY, "train.val_every=2", "train.checkpoint_every=100", "train.steps=6")
    whole = tmp_path / "whole"
    assert invoke("train", tiny_dataset, "-o", whole, *common).exit_code == 0
    tick = ticking_clock()

    run = tmp_path / "b"
    with pytest.MonkeyPatch.context() as clock_patch:  # its own patch: undoing it leaves conftest's patches alone
        clock_patch.setattr(training.time, "perf_counter", tick)
        result = invoke("train", tiny_dataset, "-o", run, *common, "--max-minutes", "1")
    assert result.exit_code == 0, result.output
    assert "budget" in " ".join(result.output.split()) and "--resume continues" in " ".join(result.output.split())
    assert not (run / "model.pt").exists()
    stopped = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert 1 <= stopped["step"] < 6 and stopped["elapsed_s"] >= 60.0
    result = invoke("train", tiny_dataset, "-o", run, "--resume", *common)
    assert result.exit_code == 0, result.output
    a, b = (torch.load(r / "model.pt", weights_only=True) for r in (whole, run))
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    strip = lambda rs: [{k: v for k, v in r.items() if k not in ("elapsed_s", "steps_per_s")} for r in rs]  # noqa
    assert strip(records(run)) == strip(records(whole))
    after = [r["elapsed_s"] for r in records(run) if r["step"] > stopped["step"]]
    assert min(after) >= stopped["elapsed_s"]  # the clock carries on from the budget stop


def test_finish_makes_a_budget_stopped_run_final_from_its_best_validation(tmp_path, tiny_dataset):
    """--resume --finish after a --max-minutes stop trains no step more and writes model.pt = the best
    validation so far, best.json saying it was finished; --finish alone is refused."""
    from taxpose_cli import training

    common = sets(*TINY, "train.val_every=1", "train.checkpoint_every=100", "train.steps=12")
    tick = ticking_clock()

    run = tmp_path / "f"
    with pytest.MonkeyPatch.context() as clock_patch:
        clock_patch.setattr(training.time, "perf_counter", tick)
        result = invoke("train", tiny_dataset, "-o", run, *common, "--patience", "50", "--max-minutes", "3")
    assert result.exit_code == 0, result.output
    assert not (run / "model.pt").exists()
    stopped = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert 2 <= stopped["step"] < 12
    before = records(run)
    result = invoke("train", tiny_dataset, "-o", run, *common, "--patience", "50", "--resume", "--finish")
    assert result.exit_code == 0, result.output
    assert records(run) == before  # not one step more
    rot = [r["fit_rot_err_deg"] for r in vals(run)]
    best = min(range(len(rot)), key=lambda i: (rot[i], i)) + 1
    info = json.loads((run / "best.json").read_text())
    assert info["stopped"] == "finished" and info["step"] == best and info["last_step"] == stopped["step"]
    model = torch.load(run / "model.pt", weights_only=True)
    kept = torch.load(run / "checkpoints" / f"best_{best:06d}.pt", weights_only=True)
    assert model["step"] == best and all(torch.equal(model["model"][k], kept["model"][k]) for k in kept["model"])
    assert "finished by --finish" in " ".join(result.output.split())
    result = invoke("train", tiny_dataset, "-o", tmp_path / "g", *common, "--finish")
    assert result.exit_code != 0 and "--finish" in result.output and "--resume" in result.output


def test_resume_that_trains_on_retires_the_earlier_model(tmp_path, tiny_dataset):
    """A finished run resumed for more steps: its model.pt and best.json are final no more. A budget stop of the
    resumed run leaves neither, so `test -f model.pt` (the Makefile's) still tells whether the run is final, and
    --resume --finish makes them from the whole run's best validation."""
    from taxpose_cli import training

    stop = ["--patience", "50"]
    first, more = (sets(*TINY, "train.val_every=1", "train.checkpoint_every=100", f"train.steps={n}") for n in (4, 12))
    run = tmp_path / "r"
    result = invoke("train", tiny_dataset, "-o", run, *first, *stop)
    assert result.exit_code == 0, result.output
    assert json.loads((run / "best.json").read_text())["last_step"] == 4
    with pytest.MonkeyPatch.context() as clock_patch:
        clock_patch.setattr(training.time, "perf_counter", ticking_clock())
        result = invoke("train", tiny_dataset, "-o", run, *more, *stop, "--resume", "--max-minutes", "3")
    assert result.exit_code == 0, result.output
    assert "budget" in " ".join(result.output.split())
    assert not (run / "model.pt").exists() and not (run / "best.json").exists()
    stopped = torch.load(run / "checkpoints" / "last.pt", weights_only=True)["step"]
    assert 4 < stopped < 12
    result = invoke("train", tiny_dataset, "-o", run, *more, *stop, "--resume", "--finish")
    assert result.exit_code == 0, result.output
    info = json.loads((run / "best.json").read_text())
    rot = [r["fit_rot_err_deg"] for r in vals(run)]
    assert len(rot) == stopped and info["step"] == min(range(stopped), key=lambda i: (rot[i], i)) + 1
    assert info["last_step"] == stopped and info["stopped"] == "finished"
    assert torch.load(run / "model.pt", weights_only=True)["step"] == info["step"]


def test_bad_max_minutes():
    result = invoke("train", "nothing.h5", "-o", "x", "--max-minutes", "-1")
    assert result.exit_code == 2 and "--max-minutes" in result.output


# -- the LR schedule -------------------------------------------------------------------------------

def _train_cfg(**kw):
    return apply_overrides(Config(), {f"train.{k}": v for k, v in kw.items()}).train


def test_lr_schedules():
    c = _train_cfg(steps=100, lr=1e-3)
    assert all(lr_at(s, c) == 1e-3 for s in (1, 50, 100))
    c = _train_cfg(steps=100, lr=1e-3, lr_schedule="cosine", warmup_steps=10, min_lr=1e-5)
    assert lr_at(5, c) == pytest.approx(5e-4) and lr_at(10, c) == pytest.approx(1e-3)
    assert lr_at(55, c) == pytest.approx(1e-5 + (1e-3 - 1e-5) / 2) and lr_at(100, c) == pytest.approx(1e-5)
    c = _train_cfg(steps=100, lr=1e-3, lr_schedule="onecycle")
    assert lr_at(0, c) == pytest.approx(1e-3 / 25) and lr_at(30, c) == pytest.approx(1e-3)
    assert lr_at(100, c) == pytest.approx(0.0, abs=1e-12) and lr_at(15, c) < lr_at(29, c)
    for bad, message in (({"lr_schedule": "step"}, "train.lr_schedule"), ({"min_lr": 1.0}, "train.min_lr"),
                         ({"warmup_steps": -1}, "train.warmup_steps"), ({"grad_clip": -1.0}, "train.grad_clip"),
                         ({"val_symmetry": "flip_w"}, "train.val_symmetry")):
        with pytest.raises(TaxposeError, match=re.escape(message)):
            _train_cfg(**bad)


def test_a_cosine_run_logs_its_rates_and_resumes_exactly(tmp_path, tiny_dataset, monkeypatch):
    common = sets(*TINY, "train.checkpoint_every=2", "train.val_every=2", "train.lr=0.001",
                  "train.lr_schedule=cosine", "train.warmup_steps=2", "train.grad_clip=1.0")
    assert invoke("train", tiny_dataset, "-o", tmp_path / "a", *common, *sets("train.steps=6")).exit_code == 0
    lrs = [r["lr"] for r in records(tmp_path / "a") if "lr" in r]
    expected = [lr_at(s, _train_cfg(steps=6, lr=1e-3, lr_schedule="cosine", warmup_steps=2)) for s in range(1, 7)]
    assert lrs == pytest.approx(expected) and lrs[1] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(0.0)
    restore = _kill_after(monkeypatch, 2)  # killed after the step-4 checkpoint
    killed = invoke("train", tiny_dataset, "-o", tmp_path / "b", *common, *sets("train.steps=6"))
    restore()
    assert str(killed.exception) == "killed" and not (tmp_path / "b" / "model.pt").exists()
    assert invoke("train", tiny_dataset, "-o", tmp_path / "b", "--resume", *common,
                  *sets("train.steps=6")).exit_code == 0
    a, b = (torch.load(tmp_path / r / "model.pt", weights_only=True)["model"] for r in "ab")
    assert all(torch.equal(a[k], b[k]) for k in a)
    # and the schedule does something: a constant rate gives other weights
    assert invoke("train", tiny_dataset, "-o", tmp_path / "c", *common, *sets("train.steps=6",
                  "train.lr_schedule=constant", "train.warmup_steps=0")).exit_code == 0
    c = torch.load(tmp_path / "c" / "model.pt", weights_only=True)["model"]
    assert any(not torch.equal(a[k], c[k]) for k in a)


# -- the symmetric grasp error ---------------------------------------------------------------------

def _rot(axis, deg):
    axis = torch.tensor([axis], dtype=torch.float64)
    return se3.axis_angle_to_matrix(axis / axis.norm(),
                                    torch.tensor([math.radians(deg)], dtype=torch.float64))


def test_the_flip_about_the_approach_axis_counts_as_the_same_grasp():
    from taxpose_cli.training import pose_errors

    # T_α: a known rotation and shift; the ground truth T_gt = T_β · T_α⁻¹ (T_demo = I)
    T_alpha = se3.make_transform(_rot([1.0, 2.0, 0.5], 70.0), torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64))
    T_beta = se3.make_transform(_rot([0.0, 0.0, 1.0], 30.0), torch.tensor([[0.0, 0.4, 0.0]], dtype=torch.float64))
    T_gt = T_beta @ se3.invert(T_alpha)
    # the prediction that puts the action turned 180° about its demo z (through its centroid, the origin)
    F = se3.make_transform(_rot([0.0, 0.0, 1.0], 180.0), torch.zeros(1, 3, dtype=torch.float64))
    flipped = T_beta @ F @ se3.invert(T_alpha)
    rot, trans = pose_errors(flipped, T_gt)
    assert rot.item() == pytest.approx(180.0, abs=1e-6)
    rot, trans = pose_errors(flipped, T_gt, T_alpha, "flip_z")
    assert rot.item() == pytest.approx(0.0, abs=1e-5) and trans.item() == pytest.approx(0.0, abs=1e-9)
    # about another axis it is no twin; a prediction near the ground truth itself keeps its own error
    assert pose_errors(flipped, T_gt, T_alpha, "flip_x")[0].item() == pytest.approx(180.0, abs=1e-5)
    near = T_beta @ se3.make_transform(_rot([0.0, 0.0, 1.0], 10.0), torch.zeros(1, 3, dtype=torch.float64)) \
        @ se3.invert(T_alpha)
    assert pose_errors(near, T_gt, T_alpha, "flip_z")[0].item() == pytest.approx(10.0, abs=1e-6)
    # the flipped twin 10° off: 10°
    off = T_beta @ F @ se3.make_transform(_rot([0.0, 0.0, 1.0], 10.0), torch.zeros(1, 3, dtype=torch.float64)) \
        @ se3.invert(T_alpha)
    assert pose_errors(off, T_gt, T_alpha, "flip_z")[0].item() == pytest.approx(10.0, abs=1e-6)


def test_the_ndf_grasp_tasks_default_to_the_flip_and_the_sampler_gives_T_alpha():
    import taxpose_ndf

    from taxpose_cli.samples import PairSampler
    from conftest import make_demo
    import numpy as np

    tasks = {t.name: t for t in taxpose_ndf.plugin.tasks}
    assert tasks["ndf.mug_grasp"].train_defaults["train.val_symmetry"] == "flip_z"
    assert tasks["ndf.bowl_grasp"].train_defaults["train.val_symmetry"] == "flip_z"
    assert tasks["ndf.bottle_grasp"].train_defaults["train.val_symmetry"] == "flip_y"
    assert "train.val_symmetry" not in tasks["ndf.mug_place"].train_defaults
    cfg = apply_overrides(Config(), {"sample.num_points": 64, "sample.anchor_rotation": "none",
                                     "sample.anchor_max_translation": 0.0})
    b = PairSampler([make_demo(np.random.default_rng(0))], cfg.sample, seed=3).batch(4)
    # with T_β = I and T_demo = I the ground truth is T_α⁻¹
    assert torch.allclose(b.T_gt.double(), se3.invert(b.T_alpha), atol=1e-5)


@pytest.mark.usefixtures("ndf_objects")
@pytest.mark.parametrize("obj, anchor", [("mug", "rack"), ("bottle", "slab")])
def test_the_grasp_demos_gripper_cloud_is_its_own_twin_under_the_tasks_flip(obj, anchor):
    """The axis of each grasp task's train.val_symmetry is the hand's approach axis in its demos: the gripper's
    cloud (centred) turned 180° about it lies on itself, closer than turned about either other axis."""
    import numpy as np
    from scipy.spatial import cKDTree

    import taxpose_ndf
    from taxpose_ndf.demos import demo_seed, make_demo
    from taxpose_ndf.objects import ObjectLibrary
    from taxpose_ndf.scene import Scene

    scene = Scene(anchor, 320, 240)
    try:
        demo = next(d for a in range(5) for d, _ in [make_demo(scene, ObjectLibrary(obj), "grasp",
                                                               demo_seed(1, 0, a))] if d is not None)
    finally:
        scene.close()
    g = demo.action_points.astype(np.float64)
    g -= g.mean(0)
    gap = {}
    for axis in "xyz":
        flipped = g * np.array([1.0 if a == axis else -1.0 for a in "xyz"])  # the half turn about that axis
        gap[f"flip_{axis}"] = float(np.mean(cKDTree(g).query(flipped)[0]))
    chosen = {t.name: t for t in taxpose_ndf.plugin.tasks}[f"ndf.{obj}_grasp"].train_defaults["train.val_symmetry"]
    assert min(gap, key=gap.get) == chosen, gap
    assert gap[chosen] < 0.005 and all(gap[chosen] < 0.7 * v for k, v in gap.items() if k != chosen), gap


# -- sample preparation overlapped with the step ------------------------------------------------------

def test_the_prefetcher_hands_out_the_samplers_batches_and_states():
    import numpy as np

    from taxpose_cli.samples import PairSampler, Prefetcher
    from conftest import make_demo

    cfg = apply_overrides(Config(), {"sample.num_points": 64, "sample.occlude_action": True}).sample
    demos = [make_demo(np.random.default_rng(i), i) for i in range(2)]
    plain, ahead = PairSampler(demos, cfg, seed=5), PairSampler(demos, cfg, seed=5)
    feed = Prefetcher(ahead, 3)
    for _ in range(4):
        want = plain.batch(3)
        got = feed.next()
        assert all(torch.equal(a, b) for a, b in zip(want, got))
        # the state to checkpoint is the plain sampler's after the same batch, though the thread is ahead
        state = feed.state_dict()
        assert state["numpy"] == plain.state_dict()["numpy"] and torch.equal(state["torch"], plain.gen.get_state())
    feed.close()
    assert ahead.state_dict()["numpy"] != plain.state_dict()["numpy"]  # it had drawn one batch ahead


def test_prefetch_trains_the_same_model_and_resumes_exactly(tmp_path, tiny_dataset, monkeypatch):
    common = sets(*TINY, "train.checkpoint_every=2", "train.val_every=2", "train.steps=6")
    assert invoke("train", tiny_dataset, "-o", tmp_path / "a", *common).exit_code == 0
    assert invoke("train", tiny_dataset, "-o", tmp_path / "b", *common, *sets("train.prefetch=true")).exit_code == 0
    restore = _kill_after(monkeypatch, 2)  # killed after the step-4 checkpoint, the thread a batch ahead
    killed = invoke("train", tiny_dataset, "-o", tmp_path / "c", *common, *sets("train.prefetch=true"))
    restore()
    assert str(killed.exception) == "killed"
    assert invoke("train", tiny_dataset, "-o", tmp_path / "c", "--resume", *common,
                  *sets("train.prefetch=true")).exit_code == 0
    strip = lambda rs: [{k: v for k, v in r.items() if k not in ("elapsed_s", "steps_per_s")} for r in rs]  # noqa
    a = torch.load(tmp_path / "a" / "model.pt", weights_only=True)["model"]
    for run in ("b", "c"):
        m = torch.load(tmp_path / run / "model.pt", weights_only=True)["model"]
        assert all(torch.equal(a[k], m[k]) for k in a), run
        assert strip(records(tmp_path / run)) == strip(records(tmp_path / "a")), run


def test_data_parallel_ranks_stop_together(tmp_path, tiny_dataset):
    """Under torchrun rank 0 validates and decides; every process must stop at its step (else the next
    collective would hang or the replicas disagree)."""
    import os
    import subprocess
    import sys

    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29547",
           "-m", "taxpose_cli", "train", str(tiny_dataset), "-o", str(out), "--patience", "1"]
    for item in (*TINY, "train.steps=10", "train.val_every=1", "train.checkpoint_every=4"):
        cmd += ["--set", item]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    info = json.loads((out / "best.json").read_text())
    assert info["stopped"] == "patience" and info["last_step"] < 10
    ckpt = torch.load(out / "checkpoints" / "last.pt", weights_only=True)
    assert ckpt["step"] == info["last_step"] and len(ckpt["sampler_states"]) == 2


# -- starting from a model (--init) ----------------------------------------------------------------

def worsening_validations(monkeypatch):
    """Make every validation after the first worse than the one before (the real first one's numbers)."""
    from taxpose_cli import training

    real, calls = training.evaluate, []

    def evaluate(*args, **kwargs):
        out = real(*args, **kwargs)
        calls.append(1)
        return {k: v + 1e6 * len(calls) for k, v in out.items()}

    monkeypatch.setattr(training, "evaluate", evaluate)


def test_init_starts_from_a_models_weights_and_keeps_it_unless_a_step_validates_better(tmp_path, tiny_dataset,
                                                                                       monkeypatch):
    """--init loads a model's weights into a new run (step 0, new optimiser); with --patience the start is
    validated first, as step 0, with the same numbers as the model's own last validation; when no step does
    better, model.pt is the start again. An int8 export starts the run from its dequantized weights; a model
    of other settings is refused, naming the file and the setting."""
    from taxpose_cli.checkpoint import export_model, model_state

    base = sets(*TINY, "train.val_every=2", "train.checkpoint_every=100")
    first = tmp_path / "first"
    assert invoke("train", tiny_dataset, "-o", first, *base, *sets("train.steps=6")).exit_code == 0
    last_val = vals(first)[-1]
    start = torch.load(first / "model.pt", weights_only=True)

    def from_init(name, init, steps=4, worsening=False):
        with monkeypatch.context() as m:
            if worsening:  # no step validates better than the start
                worsening_validations(m)
            result = invoke("train", tiny_dataset, "-o", tmp_path / name, *base, *sets(f"train.steps={steps}"),
                            "--patience", "5", "--init", init)
        assert result.exit_code == 0, result.output
        return tmp_path / name

    moved = from_init("moved", first / "model.pt")
    zero = vals(moved)[0]
    assert zero["step"] == 0 and zero["init"] == {"path": str(first / "model.pt"), "step": 6}
    for k in ("fit_rot_err_deg", "fit_trans_err_m"):
        assert zero[k] == pytest.approx(last_val[k], rel=1e-5, abs=1e-6)
    assert [r["step"] for r in vals(moved)] == [0, 2, 4]
    trained = torch.load(moved / "checkpoints" / "last.pt", weights_only=True)
    assert trained["step"] == 4 and trained["init"]["step"] == 6
    assert any(not torch.equal(trained["model"][k], start["model"][k]) for k in start["model"]
               if start["model"][k].is_floating_point())

    still = from_init("still", first / "model.pt", worsening=True)
    info = json.loads((still / "best.json").read_text())
    assert info["step"] == 0 and info["init"]["step"] == 6 and info["last_step"] == 4
    kept = torch.load(still / "model.pt", weights_only=True)
    assert kept["step"] == 0 and all(torch.equal(kept["model"][k], start["model"][k]) for k in start["model"])

    export_model(first / "model.pt", tmp_path / "int8.pt", weights="int8")
    shipped = torch.load(tmp_path / "int8.pt", weights_only=True)
    assert shipped.get("quant")
    q = from_init("from_int8", tmp_path / "int8.pt", steps=2, worsening=True)
    got, want = torch.load(q / "model.pt", weights_only=True)["model"], model_state(shipped)
    assert all(torch.equal(got[k].float(), want[k]) for k in want)

    result = invoke("train", tiny_dataset, "-o", tmp_path / "other", *sets(*TINY, "model.emb_dims=16", "train.steps=2"),
                    "--init", first / "model.pt")
    assert result.exit_code != 0 and "model.pt" in result.output and "emb_dims" in result.output
