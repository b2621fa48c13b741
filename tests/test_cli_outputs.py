"""`-o` that names a directory or a path that cannot be written: one line naming it, exit code 2, and no
temporary file left behind, for every command that writes through the atomic writer."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from taxpose_cli.checkpoint import shipped_model
from taxpose_cli.cloud_io import write_cloud
from taxpose_cli.errors import TaxposeError, atomic_write


@pytest.fixture
def pair(tmp_path):
    rng = np.random.default_rng(0)
    write_cloud(tmp_path / "a.xyz", rng.random((300, 3)) * 0.1)
    write_cloud(tmp_path / "b.xyz", rng.random((300, 3)) * 0.1 + 0.3)
    return tmp_path / "a.xyz", tmp_path / "b.xyz"


def _run(*args) -> tuple[int, str]:
    from taxpose_cli.cli import app

    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.output.strip()


@pytest.mark.parametrize("command", ["predict", "export"])
def test_output_directory_is_one_line_exit_2(tmp_path, pair, command):
    out = tmp_path / "somewhere"
    out.mkdir()
    if command == "predict":
        code, text = _run("predict", *pair, "--task", "ndf.mug_place", "-o", out)
    else:
        code, text = _run("export", shipped_model("ndf.mug_place"), "-o", out)
    assert code == 2
    assert text == f"error: {out}: is a directory: name the file to write"
    assert list(out.iterdir()) == []


@pytest.mark.parametrize("command", [("eval", "ndf", "--object", "mug", "--grasp-model", "none.pt"),
                                     ("eval", "partnet", "-m", "none.pt")])
def test_an_evaluation_refuses_its_output_directory_before_it_starts(tmp_path, command):
    """A benchmark runs for hours: an -o it could not write at the end is refused at the start (before any
    model loads: here the models do not even exist)."""
    out = tmp_path / "somewhere"
    out.mkdir()
    code, text = _run(*command, "-o", out)
    assert code == 2 and text == f"error: {out}: is a directory: name the file to write"


def test_unwritable_target_is_one_line_exit_2(pair):
    code, text = _run("predict", *pair, "--task", "ndf.mug_place", "-o", "/proc/taxpose_pose.json")
    assert code == 2 and text.startswith("error: /proc/taxpose_pose.json: cannot write") and "\n" not in text


def test_a_failing_writer_leaves_nothing(tmp_path):
    target = tmp_path / "x.json"
    with pytest.raises(TaxposeError, match="cannot write: No space left"):
        with atomic_write(target) as tmp:
            tmp.write_text("half")
            raise OSError(28, "No space left on device")
    assert list(tmp_path.iterdir()) == []


def test_confirmations_go_to_stderr(tmp_path):
    """export and merge write files: their "wrote ..." lines are for the user (stderr), stdout stays empty."""
    from taxpose_cli.cli import app
    from taxpose_cli.dataset import write_dataset
    from taxpose_cli.dataset_schema import Demo

    runner = CliRunner()
    exported = runner.invoke(app, ["export", str(shipped_model("ndf.mug_place")), "-o", str(tmp_path / "m.pt")])
    assert exported.exit_code == 0 and exported.stdout == "" and "wrote" in exported.stderr
    rng = np.random.default_rng(1)
    for name in ("s0.h5", "s1.h5"):
        write_dataset(tmp_path / name, [Demo(rng.random((20, 3)), rng.random((30, 3)))], task="test.place", seed=0)
    merged = runner.invoke(app, ["data", "merge", str(tmp_path / "s0.h5"), str(tmp_path / "s1.h5"), "-o",
                                 str(tmp_path / "all.h5")])
    assert merged.exit_code == 0, merged.output
    assert merged.stdout == "" and "wrote" in merged.stderr and "2 demos" in merged.stderr


def test_models_lists_the_shipped_models(tmp_path, monkeypatch):
    import json
    import shutil

    from taxpose_cli.cli import app
    from taxpose_cli.checkpoint import models_dir

    runner = CliRunner()
    listing = json.loads(runner.invoke(app, ["models", "--json"]).stdout)
    by_task = {m["task"]: m for m in listing}
    assert {"ndf.mug_place", "ndf.mug_grasp"} <= set(by_task)
    place = by_task["ndf.mug_place"]
    assert place["size_mib"] == round((models_dir() / place["file"]).stat().st_size / 2**20, 1)
    assert place["step"] > 0 and place["validation"]["val_rot_err_deg"] > 0 and place["trained_on"]
    # a folder of the user's own ($TAXPOSE_MODELS): listed from the checkpoint alone, no manifest needed
    shutil.copy(models_dir() / place["file"], tmp_path / "mine.pt")
    monkeypatch.setenv("TAXPOSE_MODELS", str(tmp_path))
    mine = json.loads(runner.invoke(app, ["models", "--json"]).stdout)
    assert [(m["file"], m["task"], "trained_on" in m) for m in mine] == [("mine.pt", "ndf.mug_place", False)]
    (tmp_path / "models.json").write_text("{not json")
    bad = runner.invoke(app, ["models"])
    assert bad.exit_code == 2 and "models.json: not valid JSON" in bad.output


def test_predict_without_a_model_names_the_shipped_ones(pair):
    code, text = _run("predict", *pair)
    assert code == 2 and text.startswith("error: --model: missing")
    from taxpose_cli.checkpoint import models_dir

    tasks = sorted(f.stem.replace("_", ".", 1) for f in models_dir().glob("*.pt"))
    assert {"ndf.mug_grasp", "ndf.mug_place"} <= set(tasks)
    assert f"shipped: {', '.join(tasks)})" in text


def test_plan_takes_device_precision_and_task_like_predict(tmp_path, pair):
    import json

    out = tmp_path / "path.json"
    code, text = _run("plan", *pair, "--task", "ndf.mug_place", "--device", "cpu", "--precision", "fp32",
                      "--max-checks", "500", "-o", out)
    assert code in (0, 3, 5), text  # the goal of random clouds may collide; the path.json says which
    inputs = json.loads(out.read_text())["inputs"]
    assert inputs["model"]["task"] == "ndf.mug_place" and inputs["precision"] == "fp32" and inputs["device"] == "cpu"
    code, text = _run("plan", *pair, "-m", shipped_model("ndf.mug_place"), "--task", "ndf.mug_grasp", "-o", out)
    assert code == 2 and "checkpoint is for task 'ndf.mug_place', not 'ndf.mug_grasp'" in text
