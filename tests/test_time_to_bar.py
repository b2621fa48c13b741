"""python -m taxpose_cli.time_to_bar on a real tiny run: the first validation meeting a bar, and a task-level
check run on the checkpoints in step order with its own cost counted."""

from __future__ import annotations

import json
import shlex
import sys

import pytest
import torch
from typer.testing import CliRunner

from taxpose_cli import time_to_bar
from taxpose_cli.cli import app
from conftest import TINY


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    import numpy as np

    from taxpose_cli.dataset import write_dataset
    from conftest import make_demo

    root = tmp_path_factory.mktemp("ttb")
    data = root / "tiny.h5"
    write_dataset(data, [make_demo(np.random.default_rng(0), i) for i in range(3)], task="test.place", seed=0)
    sets = [x for s in (*TINY, "train.steps=6", "train.val_every=2", "train.checkpoint_every=2")
            for x in ("--set", s)]
    result = CliRunner().invoke(app, ["train", str(data), "-o", str(root / "run"), *sets])
    assert result.exit_code == 0, result.output
    return root / "run"


def vals(run):
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if "fit_rot_err_deg" in x]


def test_first_validation_meeting_the_bar(run, capsys, tmp_path):
    v = vals(run)
    rot = [r["fit_rot_err_deg"] for r in v]
    target = min(range(len(rot)), key=rot.__getitem__)
    bar = rot[target]
    first = next(i for i, r in enumerate(rot) if r <= bar)
    code = time_to_bar.main([str(run), "--until", f"fit_rot_err_deg <= {bar!r}", "--json", str(tmp_path / "r.json")])
    assert code == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["step"] == v[first]["step"] and report["minutes"] == pytest.approx(v[first]["elapsed_s"] / 60)
    assert report["fit_rot_err_deg_median"] == v[first]["fit_rot_err_deg_median"]
    assert report["fit_trans_err_m"] == v[first]["fit_trans_err_m"]
    assert f"bar met at step {v[first]['step']}" in capsys.readouterr().out
    assert time_to_bar.main([str(run), "--until", "fit_rot_err_deg < 0"]) == 1
    assert "bar not met (3 validations)" in capsys.readouterr().out
    assert time_to_bar.main([str(run), "--until", "val_rot_err_deg < 3"]) == 2
    assert "unknown metric 'val_rot_err_deg'" in capsys.readouterr().err
    assert time_to_bar.main([str(tmp_path), "--until", "fit_rot_err_deg < 3"]) == 2


# a real evaluation command: it checks the checkpoint is the step's, takes a known time, logs the order it
# was called in, and passes from step 4 on
EVAL = """
import json, os, sys, time
ckpt, out, step, log = sys.argv[1:]
assert os.path.isfile(ckpt) and ckpt.endswith(f"step_{int(step):06d}.pt")
time.sleep(0.3)
open(log, "a").write(step + "\\n")
json.dump({"summary": {"place": 1.0 if int(step) >= 4 else 0.5}}, open(out, "w"))
"""


def _cmd(tmp_path):
    script = tmp_path / "fake_eval.py"
    script.write_text(EVAL)
    return " ".join(shlex.quote(a) for a in (sys.executable, str(script), "{ckpt}", "{out}", "{step}",
                                             str(tmp_path / "order.log")))


def test_eval_cmd_runs_checkpoints_in_step_order_and_counts_their_time(run, tmp_path, capsys):
    code = time_to_bar.main([str(run), "--eval-cmd", _cmd(tmp_path), "--success-key", "summary.place",
                             "--min", "0.95", "--json", str(tmp_path / "r.json")])
    assert code == 0, capsys.readouterr().err
    assert (tmp_path / "order.log").read_text().split() == ["2", "4"]  # in step order, stopping at the bar
    report = json.loads((tmp_path / "r.json").read_text())
    trained = torch.load(run / "checkpoints" / "step_000004.pt", weights_only=True)["elapsed_s"]
    assert report["step"] == 4 and report["train_min"] == pytest.approx(trained / 60)
    assert [e["step"] for e in report["evaluations"]] == [2, 4]
    costs = [e["eval_s"] for e in report["evaluations"]]
    assert all(c >= 0.3 for c in costs)  # both evaluations, the failed one too, are counted
    assert report["eval_min"] == pytest.approx(sum(costs) / 60)
    assert report["minutes"] == pytest.approx((trained + sum(costs)) / 60)
    assert "bar met at step 4" in capsys.readouterr().out


def test_eval_cmd_with_a_validation_prefilter_and_failures(run, tmp_path, capsys):
    rot = {r["step"]: r["fit_rot_err_deg"] for r in vals(run)}
    # only the checkpoints whose validation meets the bar are evaluated: here not step 2's
    bar = min(rot[4], rot[6])
    skip2 = rot[2] > bar
    code = time_to_bar.main([str(run), "--until", f"fit_rot_err_deg <= {bar!r}", "--eval-cmd", _cmd(tmp_path),
                             "--success-key", "summary.place", "--json", str(tmp_path / "r.json")])
    assert code == 0
    order = (tmp_path / "order.log").read_text().split()
    expected = [str(s) for s in (2, 4, 6) if rot[s] <= bar]
    expected = expected[:expected.index("4") + 1] if "4" in expected else expected
    assert order == expected and (order[0] != "2") == skip2
    # the bar never met: exit 1; a failing command or a missing key: one line, exit 2
    (tmp_path / "order.log").unlink()
    assert time_to_bar.main([str(run), "--eval-cmd", _cmd(tmp_path), "--success-key", "summary.place",
                             "--min", "2"]) == 1
    assert (tmp_path / "order.log").read_text().split() == ["2", "4", "6"]
    assert time_to_bar.main([str(run), "--eval-cmd", _cmd(tmp_path), "--success-key", "place"]) == 2
    assert "no 'place' in the evaluation's JSON" in capsys.readouterr().err
    assert time_to_bar.main([str(run), "--eval-cmd", f"{sys.executable} -c 'raise SystemExit(3)' {{ckpt}} {{out}}"]) == 2
    assert "exited 3 on step_000002.pt" in capsys.readouterr().err
    assert time_to_bar.main([str(run), "--eval-cmd", "true"]) == 2
    assert "must name the checkpoint" in capsys.readouterr().err


def test_success_keys_whose_parts_hold_dots(tmp_path):
    # the NDF evaluation's Place@2 cm is place_at["0.02"]: the key is found whole, not split at its dot
    from taxpose_cli.time_to_bar import _lookup
    from taxpose_cli.errors import TaxposeError

    data = {"place_at": {"0.01": 0.5, "0.02": 0.9}, "summary": {"place": 1.0}}
    assert _lookup(data, "place_at.0.02", tmp_path) == 0.9
    assert _lookup(data, "place_at.0.01", tmp_path) == 0.5
    assert _lookup(data, "summary.place", tmp_path) == 1.0
    for bad in ("place_at.0.03", "place_at", "summary.place.x"):
        with pytest.raises(TaxposeError):
            _lookup(data, bad, tmp_path)
