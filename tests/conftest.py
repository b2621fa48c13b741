"""Shared fixtures: tiny procedural demos and the tiny model settings the CLI tests train with."""

from __future__ import annotations

import numpy as np
import pytest

from taxpose_cli.dataset import Demo, write_dataset


def pytest_addoption(parser):
    parser.addoption("--kernels", choices=("auto", "portable"), default="auto",
                     help="portable: run every DGCNN in this process on the portable kernels, as on a GPU "
                          "(model.kernels = auto then means portable on the CPU too)")


def pytest_configure(config):
    config.addinivalue_line("markers", "fast_path: tests the CPU fast path itself (skipped under --kernels=portable)")


@pytest.fixture(autouse=True)
def _forced_kernels(request, monkeypatch):
    if request.config.getoption("--kernels") == "portable":
        if request.node.get_closest_marker("fast_path"):
            pytest.skip("tests the CPU fast path, which --kernels=portable turns off")
        import taxpose_cli.model.edgeconv_fast as fast

        fast_kernels = fast.fast_kernels
        monkeypatch.setattr(fast, "fast_kernels", lambda kernels, device: fast_kernels(kernels, device) and False)

# A model small enough to train a few steps in seconds on 2 CPU cores.
TINY = ["model.emb_dims=32", "model.ff_dims=64", "model.k=8", "sample.num_points=96", "train.batch_size=2",
        "train.val_samples=4", "train.log_every=1"]


def box_surface(n: int, size, rng: np.random.Generator) -> np.ndarray:
    """n points on the surface of an axis-aligned box of the given size, centred at 0."""
    p = rng.uniform(-0.5, 0.5, (n, 3))
    face = rng.integers(0, 3, n)
    p[np.arange(n), face] = np.sign(p[np.arange(n), face]) * 0.5
    return p * np.asarray(size)


def make_demo(rng: np.random.Generator, i: int = 0) -> Demo:
    """An anchor (a plate with a post) and an action (a small box) beside the post, in task pose."""
    anchor = np.concatenate([box_surface(400, [0.3, 0.2, 0.04], rng),
                             box_surface(200, [0.05, 0.05, 0.2], rng) + [0.1, 0.05, 0.12]])
    action = box_surface(200, [0.06, 0.04, 0.1], rng) + [-0.05, -0.03, 0.08]
    return Demo(action.astype(np.float32), anchor.astype(np.float32), action_id=f"box{i}", anchor_id="post")


@pytest.fixture(scope="session")
def device():
    """The torch device of the model tests that take it: TAXPOSE_TEST_DEVICE (cpu when unset; cuda under
    `make bench-gpu`). A device that is asked for and absent fails the test rather than falling back."""
    import os

    import torch

    name = os.environ.get("TAXPOSE_TEST_DEVICE", "cpu") or "cpu"
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        pytest.fail(f"TAXPOSE_TEST_DEVICE={name} but torch.cuda.is_available() is False")
    return dev


@pytest.fixture
def tiny_dataset(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "tiny.h5"
    write_dataset(path, [make_demo(rng, i) for i in range(3)], task="test.place", phase="train", seed=0)
    return path


@pytest.fixture
def ndf_objects(tmp_path_factory, monkeypatch):
    """The NDF plugin's object library built once per test process, in its temporary folder, not the user's cache."""
    path = tmp_path_factory.getbasetemp() / "ndf-objects"
    monkeypatch.setenv("TAXPOSE_NDF_OBJECTS", str(path))
    return path


# Settings of an untrained tiny TAX-Pose checkpoint for plugin tests (dotted, as `--set` takes them).
TINY_MODEL = {"model.emb_dims": 32, "model.ff_dims": 64, "model.k": 8, "sample.num_points": 96}


def untrained_checkpoint(path, task: str, goal_names=(), overrides=None):
    """Save an untrained tiny TAX-Pose model (seed 0) as a checkpoint of ``task`` at ``path``; returns the path."""
    import torch

    from taxpose_cli.checkpoint import save_checkpoint
    from taxpose_cli.config import Config, apply_overrides
    from taxpose_cli.model.taxpose import TAXPose

    settings = dict(overrides or TINY_MODEL, **({"model.num_goals": len(goal_names)} if goal_names else {}))
    cfg = apply_overrides(Config(), settings)
    torch.manual_seed(0)
    return save_checkpoint(path, {"task": task, "goal_names": list(goal_names), "config": cfg.to_dict(),
                                  "model": TAXPose(cfg.model).state_dict(), "step": 0})


@pytest.fixture(scope="module")
def ndf_mug_models(tmp_path_factory):
    """Untrained tiny grasp and place checkpoints of the NDF mug tasks: {task: path}, for the evaluator's tests."""
    folder = tmp_path_factory.mktemp("models")
    return {task: untrained_checkpoint(folder / f"{task}.pt", task) for task in ("ndf.mug_grasp", "ndf.mug_place")}
