"""Contract tests over every registered task plugin: each task's defaults resolve to valid settings, each
category samples finite clouds, and each task's generator writes a valid one-demo dataset of that task."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from taxpose_cli.cli import app
from taxpose_cli.config import resolve
from taxpose_cli.dataset import Dataset
from taxpose_cli.plugins import all_categories, all_tasks

TASKS = sorted(all_tasks())
CATEGORIES = sorted(all_categories())


def _generator_args(task: str) -> list[str]:
    """The `taxpose data generate` arguments that make one demo of ``task`` quickly (small images)."""
    plugin, _, name = task.partition(".")
    if plugin == "ndf":
        obj, phase = name.split("_")
        return ["ndf", "--object", obj, "--phase", phase, "-n", "1", "--width", "320", "--height", "240"]
    if plugin == "partnet":
        return ["partnet", "--goal", "all" if name == "gc" else name, "-n", "1", "--categories", "drawer"]
    raise AssertionError(f"task {task} of an unknown plugin: add its generator here")


def test_the_shipped_plugins_register_their_tasks():
    assert {"ndf.mug_place", "ndf.mug_grasp", "ndf.bowl_place", "ndf.bottle_grasp", "partnet.gc"} <= set(TASKS)
    assert {"mug", "bowl", "bottle", "rack", "slab", "gripper"} <= set(CATEGORIES)


@pytest.mark.parametrize("task", TASKS)
def test_defaults_resolve(task):
    plugin, spec = all_tasks()[task]
    cfg = resolve(spec.train_defaults, None, [])
    assert cfg.train.steps > 0 and cfg.sample.num_points > 0
    for key, value in spec.train_defaults.items():  # each default lands where it says
        section, _, field = key.partition(".")
        assert getattr(getattr(cfg, section), field) == value, key
    assert plugin.version and spec.action and spec.anchor


@pytest.mark.parametrize("name", CATEGORIES)
def test_category_samples_clouds(name):
    _, category = all_categories()[name]
    ids = category.instances("train")
    assert ids and len(set(ids)) == len(ids)
    cloud = np.asarray(category.sample_cloud(ids[0], np.random.default_rng(0)))
    assert cloud.ndim == 2 and cloud.shape[1] == 3 and cloud.shape[0] >= 20 and np.isfinite(cloud).all()
    assert 0.005 < np.ptp(cloud, axis=0).max() < 5.0  # metres: an object, not a unit mix-up


@pytest.mark.parametrize("task", TASKS)
def test_generator_writes_a_valid_demo(task, tmp_path):
    out = tmp_path / "one.h5"
    result = CliRunner().invoke(app, ["data", "generate", *_generator_args(task), "-o", str(out)])
    assert result.exit_code == 0, result.output
    data = Dataset(out)
    assert data.info.task == task and len(data) == 1
    demo = data[0]
    assert demo.action_points.shape[1] == 3 and demo.anchor_points.shape[1] == 3
    assert np.isfinite(demo.action_points).all() and np.isfinite(demo.anchor_points).all()
