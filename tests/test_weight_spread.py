"""scripts/weight_spread.py and the fact the loss ablations' reading rests on: the SVD weights α learn only
through L_disp (L_cons takes T̂ detached, L_corr does not use T̂), so `loss.disp=0` leaves them as initialised."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from taxpose_cli.config import Config, apply_overrides
from taxpose_cli.losses import LossConfig, taxpose_loss
from taxpose_cli.model.taxpose import TAXPose
from taxpose_cli.se3 import make_transform, random_rotation

from conftest import TINY_MODEL, untrained_checkpoint

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("weight_spread", ROOT / "scripts" / "weight_spread.py")
weight_spread = importlib.util.module_from_spec(spec)
spec.loader.exec_module(weight_spread)


def test_spread_is_one_for_uniform_weights_and_one_over_n_for_one_point():
    n = 50
    uniform = weight_spread.spread(torch.full((3, n), 1.0 / n))
    assert uniform["effective_fraction"] == pytest.approx(1.0)
    assert uniform["top10_mass"] == pytest.approx(0.1)
    one = torch.zeros(2, n)
    one[:, 7] = 1.0
    peaked = weight_spread.spread(one)
    assert peaked["effective_fraction"] == pytest.approx(1.0 / n)
    assert peaked["top10_mass"] == pytest.approx(1.0)


def _weight_head_grads(disp: float) -> list[float]:
    torch.manual_seed(0)
    cfg = apply_overrides(Config(), TINY_MODEL)
    model = TAXPose(cfg.model)
    P_a, P_b = torch.randn(2, 96, 3) * 0.1, torch.randn(2, 96, 3) * 0.1
    T_gt = make_transform(random_rotation(2, dtype=torch.float32), torch.randn(2, 3) * 0.1)
    pred = model(P_a, P_b)
    taxpose_loss(pred, T_gt, P_a, P_b, LossConfig(disp=disp, cons=0.1, corr=1.0)).total.backward()
    return [float(p.grad.abs().sum()) if p.grad is not None else 0.0
            for branch in (model.action, model.anchor) for p in branch.weight.parameters()]


def test_svd_weights_learn_only_through_the_displacement_loss():
    assert max(_weight_head_grads(disp=0.0)) == 0.0
    assert min(_weight_head_grads(disp=1.0)) > 0.0


def test_script_reports_the_spread_of_a_uniform_and_a_peaked_model(tmp_path, tiny_dataset):
    from taxpose_cli.checkpoint import load_checkpoint, save_checkpoint

    small = {**TINY_MODEL, "train.val_samples": 4}
    uniform = untrained_checkpoint(tmp_path / "u.pt", "test.place", overrides={**small, "model.weights": "uniform"})
    peaked = untrained_checkpoint(tmp_path / "p.pt", "test.place", overrides=small)
    data = load_checkpoint(peaked)  # an untrained head is near uniform: make its logits vary by point (the
    # anchor's plate and post give its points distinct features; the small box's stay alike)
    for key in ("action.weight.out.weight", "anchor.weight.out.weight"):
        data["model"][key] = data["model"][key] * 1000.0
    save_checkpoint(peaked, data)
    out = tmp_path / "spread.json"
    weight_spread.main([f"u={uniform}", f"p={peaked}", "--data", str(tiny_dataset), "-o", str(out)])
    res = json.loads(out.read_text())["models"]
    assert res["u"]["samples"] == 4
    assert res["u"]["action"]["effective_fraction"] == pytest.approx(1.0)
    assert res["p"]["anchor"]["effective_fraction"] < 0.9
