"""Task plugins through the entry-point group, and data-parallel training under torchrun."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import pytest
import torch
import typer
from typer.testing import CliRunner

from taxpose_cli import plugins
from taxpose_cli.cli import app
from conftest import TINY

runner = CliRunner()


@pytest.fixture
def test_plugin():
    plugin = plugins.TaskPlugin(
        name="testtasks", version="9.9.9", description="tasks defined inside the tests",
        tasks=[plugins.Task("test.place", "box beside a post", action="box", anchor="post",
                            train_defaults={"model.weights": "softmax", "sample.anchor_rotation": "yaw"})])
    plugins.register(plugin)
    yield plugin
    plugins.unregister("testtasks")


def test_tasks_lists_a_registered_plugin(test_plugin):
    result = runner.invoke(app, ["tasks"])
    assert result.exit_code == 0 and "testtasks" in result.output and "9.9.9" in result.output
    listed = json.loads(runner.invoke(app, ["tasks", "--json"]).stdout)
    assert {"plugin": "testtasks", "version": "9.9.9"}.items() <= listed[-1].items()
    assert listed[-1]["tasks"][0]["name"] == "test.place"


def test_plugin_defaults_apply_and_set_overrides_them(tmp_path, tiny_dataset, test_plugin):
    args = ["train", str(tiny_dataset), "-o", str(tmp_path / "r")]
    for item in (*TINY, "train.steps=1", "sample.anchor_rotation=none"):
        args += ["--set", item]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    cfg = torch.load(tmp_path / "r" / "model.pt", weights_only=True)["config"]
    assert cfg["model"]["weights"] == "softmax"  # from the plugin
    assert cfg["sample"]["anchor_rotation"] == "none"  # --set wins over the plugin


def test_a_broken_plugin_warns_and_the_cli_goes_on(tmp_path, monkeypatch):
    dist = tmp_path / "broken_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[taxpose.tasks]\nbroken = broken_taxpose_module:plugin\n")
    (tmp_path / "broken_taxpose_module.py").write_text("raise ImportError('this plugin is broken on purpose')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        found = plugins.load_plugins()
    assert all(p.name != "broken" for p in found)
    assert any("'broken'" in str(w.message) and "broken on purpose" in str(w.message) for w in caught)
    assert runner.invoke(app, ["tasks"]).exit_code == 0


def test_two_process_torchrun_training(tmp_path, tiny_dataset):
    """A 2-process data-parallel run (gloo on CPU): both replicas end equal, one checkpoint per run."""
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29531",
           "-m", "taxpose_cli", "train", str(tiny_dataset), "-o", str(out)]
    for item in (*TINY, "train.steps=3", "train.checkpoint_every=3"):
        cmd += ["--set", item]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    ckpt = torch.load(out / "checkpoints" / "last.pt", weights_only=True)
    assert ckpt["step"] == 3 and len(ckpt["sampler_states"]) == 2
    assert ckpt["sampler_states"][0]["numpy"] != ckpt["sampler_states"][1]["numpy"]  # each rank its own stream
    assert proc.stdout.count("done:") + proc.stderr.count("done:") == 1  # only rank 0 reports


def test_plugin_hooks_become_commands_only_when_offered(monkeypatch):
    monkeypatch.setattr(plugins.metadata, "entry_points", lambda group: [])  # only plugins registered here
    calls = []

    def generate(n: int = typer.Option(1, "-n", help="how many")):
        """Make test demos."""
        calls.append(("generate", n))

    def evaluate(trials: int = typer.Option(2, "--trials")):
        """Evaluate on the test benchmark."""
        calls.append(("eval", trials))

    assert "eval" not in runner.invoke(app, ["--help"]).output
    assert "generate" not in runner.invoke(app, ["data", "--help"]).output
    plugins.register(plugins.TaskPlugin("hooked", "0.1", "with hooks", tasks=[],
                                        hooks={"generate": generate, "eval": evaluate}))
    try:
        assert "eval" in runner.invoke(app, ["--help"]).output
        assert runner.invoke(app, ["data", "generate", "hooked", "-n", "7"]).exit_code == 0
        assert runner.invoke(app, ["eval", "hooked", "--trials", "5"]).exit_code == 0
        assert calls == [("generate", 7), ("eval", 5)]
        assert runner.invoke(app, ["eval", "nope"]).exit_code == 2
    finally:
        plugins.unregister("hooked")
