"""Every option with a fixed set of values is an Enum choice: `--help` lists the values, and a wrong value is
refused with exit code 2 by the parser, before the command's body runs (no model loads, nothing is written).
The old spellings of renamed options still work, hidden; the Enums agree with the values the code below them
accepts."""

from __future__ import annotations

import importlib
import re

import pytest
from typer.testing import CliRunner

from taxpose_cli.cli import app

# (command words and the arguments it needs, option, its choices)
TRAIN = ("train", "data.h5", "-o", "run")
PREDICT = ("predict", "a.xyz", "b.xyz")
PLAN = ("plan", "a.xyz", "b.xyz")
IMPORT = ("data", "import", "m.jsonl", "-o", "x.h5", "--task", "my.place")
GEN_NDF = ("data", "generate", "ndf", "--object", "mug", "--phase", "place")
EVAL_NDF = ("eval", "ndf", "--object", "mug")
GEN_PN = ("data", "generate", "partnet")
EVAL_PN = ("eval", "partnet", "-m", "model.pt")
DEVICE, PRECISION = ("auto", "cpu", "cuda"), ("auto", "fp32", "bf16")
CASES = [
    (TRAIN, "--device", DEVICE), (TRAIN, "--precision", PRECISION), (TRAIN, "--method", ("taxpose", "goal-flow", "e2e-bc", "e2e-dagger", "traj-flow")),
    (("pretrain", "--category", "mug", "-o", "e.pt"), "--device", DEVICE),
    (("pretrain", "--category", "mug", "-o", "e.pt"), "--precision", PRECISION),
    (PREDICT, "--device", DEVICE), (PREDICT, "--precision", PRECISION), (PREDICT, "--combine", ("mean", "robust")),
    (PLAN, "--device", DEVICE), (PLAN, "--precision", PRECISION),
    (IMPORT, "--from", ("manifest", "ndf")),
    (IMPORT, "--ndf-cloud", ("teleport", "pre_grasp", "post_grasp", "init", "post_teleport")),
    (("data", "generate", "ndf", "--phase", "place"), "--object", ("mug", "bowl", "bottle")),
    (("data", "generate", "ndf", "--object", "mug"), "--phase", ("grasp", "place")),
    (GEN_NDF, "--split", ("train", "val", "test")), (GEN_NDF, "--gripper-view", ("parked", "grasp")),
    (("eval", "ndf"), "--object", ("mug", "bowl", "bottle")),
    (EVAL_NDF, "--pose", ("upright", "arbitrary")), (EVAL_NDF, "--split", ("test", "val")),
    (EVAL_NDF, "--device", DEVICE), (EVAL_NDF, "--precision", PRECISION),
    (EVAL_NDF, "--hold", ("constraint", "friction")),
    (EVAL_NDF, "--protocol", ("ndf-original-v1", "taxpose-v0-easy")),
    (("data", "objects", "ndf"), "--object", ("mug", "bowl", "bottle")),
    (GEN_PN, "--goal", ("in", "on", "left", "right", "all")), (GEN_PN, "--split", ("train", "test")),
    (GEN_PN, "--action-cloud", ("full", "rendered")),
    (GEN_PN, "--site", ("labelled", "random", "nominal")), (GEN_PN, "--camera", ("random", "fixed", "arc")),
    (EVAL_PN, "--method", ("auto", "taxpose", "goal-flow", "e2e-bc", "e2e-dagger", "traj-flow")), (EVAL_PN, "--goal", ("in", "on", "left", "right", "all")),
    (EVAL_PN, "--device", DEVICE), (EVAL_PN, "--precision", PRECISION),
]


def _words(args) -> tuple[str, ...]:
    """The command's words (up to its first option or argument), for `--help`."""
    words = []
    for a in args:
        if a.startswith("-") or "." in a:
            break
        words.append(a)
    return tuple(words)


@pytest.fixture
def nothing_loads(monkeypatch):
    """Loading a checkpoint or building a predictor fails the test: a refused choice must not get that far."""
    import taxpose_cli.checkpoint
    import taxpose_cli.inference

    def refuse(*a, **k):
        raise AssertionError("a model was loaded for a command line the parser should have refused")

    monkeypatch.setattr(taxpose_cli.checkpoint, "load_checkpoint", refuse)
    monkeypatch.setattr(taxpose_cli.inference.Predictor, "__init__", refuse)


@pytest.mark.parametrize("args, option, choices", CASES, ids=lambda v: v if isinstance(v, str) else None)
def test_help_lists_the_choices_and_a_wrong_one_is_exit_2(args, option, choices, nothing_loads, tmp_path,
                                                         monkeypatch):
    monkeypatch.chdir(tmp_path)  # whatever happens, nothing lands in the work tree
    runner = CliRunner()
    shown = runner.invoke(app, [*_words(args), "--help"], terminal_width=250)
    assert shown.exit_code == 0, shown.output
    assert re.search(rf"{re.escape(option)} <(list\[)?{re.escape('|'.join(choices))}\]?>", shown.output), shown.output
    wrong = runner.invoke(app, [*args, option, "nonsense"])
    assert wrong.exit_code == 2, wrong.output
    assert f"Invalid value for '{option}'" in wrong.output and "'nonsense' is not one of" in wrong.output
    assert list(tmp_path.iterdir()) == []


def test_the_enums_agree_with_the_values_the_code_accepts():
    import taxpose_partnet

    # (the packages' hook functions shadow their modules' names: import the modules by name)
    ndf, pn_eval, pn_gen = map(importlib.import_module, ("taxpose_ndf.commands", "taxpose_partnet.evaluate",
                                                         "taxpose_partnet.generate"))
    from taxpose_cli.checkpoint import WEIGHT_FORMATS
    from taxpose_cli.commands.export import WeightFormat
    from taxpose_cli.commands.predict import Combine
    from taxpose_cli.commands.train import Method
    from taxpose_cli.inference import COMBINE_MODES
    from taxpose_cli.model.taxpose import METHODS
    from taxpose_ndf.demos import GRIPPER_VIEWS
    from taxpose_ndf.objects import CATEGORIES
    from taxpose_ndf.scene import PROTOCOLS
    from taxpose_ndf.shapes import SPLIT_NAMES

    values = lambda enum: tuple(m.value for m in enum)  # noqa: E731
    assert values(Combine) == COMBINE_MODES and values(WeightFormat) == WEIGHT_FORMATS
    from taxpose_cli.commands.train import STEP_METHODS

    networks = {STEP_METHODS.get(v.replace("-", "_"), v.replace("-", "_")) for v in values(Method)}
    assert networks == set(METHODS)  # every network is trainable, and every --method names one
    assert values(ndf.NDFObject) == CATEGORIES and values(ndf.Protocol) == PROTOCOLS
    assert values(ndf.GripperView) == GRIPPER_VIEWS and values(ndf.Split) == SPLIT_NAMES
    assert set(values(ndf.EvalSplit)) == set(SPLIT_NAMES) - {"train"}
    assert values(pn_gen.Goal) == (*taxpose_partnet.GOALS, "all")
    assert values(pn_eval.Method)[1:] == values(Method)


def test_old_spellings_still_work_hidden(monkeypatch, tmp_path):
    """--width/--height (now --image-size WxH) and partnet's --num (now -n/--num-demos) and eval's -n/--num
    (now --trials) reach the code as before; --help shows only the new names; both at once is refused."""
    seen = {}

    def fake_ndf(category, phase, n, out, **kw):
        seen["ndf"] = (n, kw["width"], kw["height"])
        return {"path": out, "demos": n, "made": n, "attempts": n, "seconds_per_demo": 0.0}

    monkeypatch.setattr(importlib.import_module("taxpose_ndf.generate"), "generate_dataset", fake_ndf)
    monkeypatch.setattr(importlib.import_module("taxpose_partnet.generate"), "write",
                        lambda out, s, idx, *a, **k: seen.update(pn=(len(idx), s.width)))
    runner = CliRunner()
    ndf = ["data", "generate", "ndf", "--object", "mug", "--phase", "place", "-n", "2", "-o", str(tmp_path / "m.h5")]
    assert runner.invoke(app, [*ndf, "--width", "320", "--height", "240"]).exit_code == 0
    assert seen["ndf"] == (2, 320, 240)
    assert runner.invoke(app, [*ndf, "--image-size", "160x120"]).exit_code == 0
    assert seen["ndf"] == (2, 160, 120)
    both = runner.invoke(app, [*ndf, "--image-size", "160x120", "--width", "320"])
    assert both.exit_code == 2 and "--width: is the old spelling of --image-size" in both.output
    bad = runner.invoke(app, [*ndf, "--image-size", "320 by 240"])
    assert bad.exit_code == 2 and "--image-size: '320 by 240' is not WxH" in bad.output
    pn = ["data", "generate", "partnet", "--image-size", "64x48", "-o", str(tmp_path / "p.h5")]
    assert runner.invoke(app, [*pn, "--num", "3"]).exit_code == 0 and seen["pn"] == (3, 64)
    assert runner.invoke(app, [*pn, "--num-demos", "4"]).exit_code == 0 and seen["pn"] == (4, 64)
    for words in (("data", "generate", "ndf"), ("eval", "ndf"), ("data", "generate", "partnet"), ("eval", "partnet")):
        text = runner.invoke(app, [*words, "--help"], terminal_width=250).output
        assert "--image-size" in text or "--trials" in text
        assert not re.search(r"--width|--height|--num(?![\w-])", text), words
    assert "-n, --num-demos" in runner.invoke(app, ["data", "generate", "partnet", "--help"]).output


def test_eval_partnet_old_count_spelling_reaches_the_pair_maker(monkeypatch, tmp_path):
    """eval partnet's test pairs made here: --trials (default 250), or the old -n/--num; seed 0 by default."""
    import taxpose_cli.checkpoint

    class Stop(Exception):
        pass

    def write(out, settings, indices, workers):
        raise Stop((settings.n, len(indices), settings.seed))

    monkeypatch.setattr(taxpose_cli.checkpoint, "load_checkpoint", lambda path: {})
    monkeypatch.setattr(importlib.import_module("taxpose_partnet.generate"), "write", write)
    runner = CliRunner()
    for flags, want in ((["-n", "3"], 3), (["--num", "5"], 5), (["--trials", "7"], 7), ([], 250)):
        r = runner.invoke(app, ["eval", "partnet", "-m", "x.pt", "-o", str(tmp_path / "r.json"), *flags])
        assert isinstance(r.exception, Stop) and r.exception.args[0] == (want, want, 0), (flags, r.output)
