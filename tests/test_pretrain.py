"""Embedding pretraining (App. E.2): the weighted InfoNCE loss, its effect, and its use in `train`."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from taxpose_cli import plugins
from taxpose_cli.cli import app
from taxpose_cli.losses import weighted_infonce
from taxpose_cli.pretraining import CloudBank, PretrainConfig, invariance_score, pretrain
from conftest import TINY, box_surface

runner = CliRunner()
TINY_PRE = dict(emb_dims=32, k=8, num_points=64, batch_size=4, lr=1e-3, clouds_per_instance=2, log_every=1)


def sample_post(instance: str, rng: np.random.Generator) -> np.ndarray:
    """A plate with an off-centre post and a side tab: asymmetric, so invariant features are learnable."""
    s = 1.0 + 0.1 * int(instance[-1])
    return np.concatenate([box_surface(300, [0.3 * s, 0.2, 0.04], rng),
                           box_surface(150, [0.05, 0.05, 0.2 * s], rng) + [0.1, 0.05, 0.12],
                           box_surface(80, [0.04, 0.12, 0.03], rng) + [-0.12, 0.1, 0.0]])


@pytest.fixture
def post_category():
    cat = plugins.Category("post", "plates with a post", lambda split: [f"post{i}" for i in range(4)], sample_post)
    plugins.register(plugins.TaskPlugin("pretraintest", "0.1", "test categories", tasks=[], categories=[cat]))
    yield cat
    plugins.unregister("pretraintest")


def test_loss_matches_a_hand_computed_value():
    phi = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]])
    psi = torch.tensor([[[1.0, 0.2], [0.1, 1.0], [0.5, 1.0]]])
    pts = torch.tensor([[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.3, 0.0]]])
    f = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)  # noqa: E731
    a, b, p = f(phi[0].numpy()), f(psi[0].numpy()), pts[0].numpy()
    d = np.tanh(10 * np.linalg.norm(p[:, None] - p[None], axis=-1))
    d = d / d.max()
    np.fill_diagonal(d, 1.0)
    logits = d * (a @ b.T) / 0.1
    expected = np.mean([-(logits[i, i] - np.log(np.exp(logits[i]).sum())) for i in range(3)])
    assert weighted_infonce(phi, psi, pts, lam=10.0, tau=0.1).item() == pytest.approx(expected, rel=1e-5)


def test_pretraining_lowers_the_loss_and_raises_invariance(tmp_path, post_category):
    cfg = PretrainConfig(**TINY_PRE, steps=40, checkpoint_every=40)
    bank = CloudBank(post_category.instances("train"), sample_post, cfg)
    metrics = pretrain(bank, cfg, tmp_path / "emb.pt", category="post", precision="fp32")
    losses = [r["loss"] for r in map(json.loads, (tmp_path / "emb.pt.run" / "metrics.jsonl").read_text().splitlines())
              if "loss" in r]
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5])
    assert metrics["invariance_after"] > metrics["invariance_before"] + 0.05
    emb = torch.load(tmp_path / "emb.pt", weights_only=True)
    assert emb["kind"] == "taxpose-embedding" and emb["category"] == "post"


class _DistanceFeatures(torch.nn.Module):
    """Per-point features that are exactly SE(3)-invariant: sorted distances to every point of the cloud."""

    def forward(self, x):
        return torch.cdist(x, x).sort(dim=-1).values


class _PositionFeatures(torch.nn.Module):
    """Features that rotate with the cloud: the (centred) coordinates themselves."""

    def forward(self, x):
        return x


def test_invariance_score_is_one_for_invariant_features_and_low_for_equivariant_ones():
    torch.manual_seed(0)
    clouds = torch.randn(3, 60, 3)
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    assert invariance_score(_DistanceFeatures(), clouds, gen()) == 1.0
    # coordinates move with the random rotation: the nearest feature is rarely the same point
    assert invariance_score(_PositionFeatures(), clouds, gen()) < 0.3


def sets(*items):
    return [x for item in items for x in ("--set", item)]


def test_pretrain_cli_list_run_and_resume(tmp_path, post_category):
    listing = runner.invoke(app, ["pretrain", "--list"])
    assert listing.exit_code == 0 and "post" in listing.output
    pre = sets(*(f"train.{k}={v}" for k, v in TINY_PRE.items()))
    out = tmp_path / "emb.pt"
    first = runner.invoke(app, ["pretrain", "--category", "post", "-o", str(out), *pre, *sets("train.steps=2")])
    assert first.exit_code == 0, first.output
    again = runner.invoke(app, ["pretrain", "--category", "post", "-o", str(out), "--resume", *pre,
                                *sets("train.steps=4")])
    assert again.exit_code == 0, again.output
    assert torch.load(out, weights_only=True)["step"] == 4
    unknown = runner.invoke(app, ["pretrain", "--category", "teapot", "-o", str(out)])
    assert unknown.exit_code == 2 and "unknown category 'teapot'" in unknown.output


def test_train_with_a_frozen_pretrained_embedding(tmp_path, tiny_dataset, post_category):
    cfg = PretrainConfig(**TINY_PRE, steps=2, checkpoint_every=2)
    pretrain(CloudBank(post_category.instances("train"), sample_post, cfg), cfg, tmp_path / "emb.pt",
             category="post", precision="fp32")
    args = ["train", str(tiny_dataset), "-o", str(tmp_path / "run"), "--pretrained-anchor", str(tmp_path / "emb.pt"),
            "--freeze-embedding", *sets(*TINY, "model.k=8", "sample.num_points=64", "train.steps=3", "train.lr=0.01")]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    emb = torch.load(tmp_path / "emb.pt", weights_only=True)["model"]
    model = torch.load(tmp_path / "run" / "model.pt", weights_only=True)["model"]
    for key, value in emb.items():
        assert torch.equal(model[f"anchor.embed.{key}"], value), key  # frozen: weights and BN stats kept
    init = torch.load(tmp_path / "run" / "checkpoints" / "step_000003.pt", weights_only=True)
    assert init["config"]["train"]["freeze_embedding"] is True
    changed = [k for k in model if k.startswith("anchor.cross.") and model[k].is_floating_point()]
    assert changed  # the rest of the network is there and trained (checked below against a fresh init)
    torch.manual_seed(0)
    from taxpose_cli.config import from_dict
    from taxpose_cli.model.taxpose import TAXPose

    fresh = TAXPose(from_dict(init["config"]).model).state_dict()
    assert any(not torch.equal(model[k], fresh[k]) for k in changed)


def test_an_embedding_of_another_architecture_is_refused(tmp_path, tiny_dataset, post_category):
    cfg = PretrainConfig(**{**TINY_PRE, "emb_dims": 16}, steps=1, checkpoint_every=1)
    pretrain(CloudBank(post_category.instances("train"), sample_post, cfg), cfg, tmp_path / "emb16.pt",
             category="post", precision="fp32")
    result = runner.invoke(app, ["train", str(tiny_dataset), "-o", str(tmp_path / "r"),
                                 "--pretrained-action", str(tmp_path / "emb16.pt"), *sets(*TINY, "train.steps=1")])
    assert result.exit_code == 2 and "emb16.pt" in result.output and "emb_dims 16" in result.output
    model_ckpt = runner.invoke(app, ["train", str(tiny_dataset), "-o", str(tmp_path / "r2"),
                                     "--pretrained-action", str(tmp_path / "nope.pt"), *sets(*TINY, "train.steps=1")])
    assert model_ckpt.exit_code == 2 and "no such checkpoint" in model_ckpt.output


def test_a_dcp_embedding_loads_into_a_dcp_model_only(tmp_path, post_category):
    """train.dgcnn=dcp pretrains the DCP form; its embedding fits model.dgcnn=dcp and is refused by the
    chained form; an embedding saved before the setting existed counts as chained."""
    from taxpose_cli.checkpoint import load_checkpoint, save_checkpoint
    from taxpose_cli.errors import TaxposeError
    from taxpose_cli.model.taxpose import ModelConfig, TAXPose
    from taxpose_cli.pretraining import EMBEDDING_KIND, load_embedding

    cfg = PretrainConfig(**TINY_PRE, steps=1, checkpoint_every=1, dgcnn="dcp", kernels="portable")
    pretrain(CloudBank(post_category.instances("train"), sample_post, cfg), cfg, tmp_path / "dcp.pt",
             category="post", precision="fp32")
    small = dict(emb_dims=32, k=8, ff_dims=64)
    model = TAXPose(ModelConfig(**small, dgcnn="dcp"))
    model.action.embed.load_state_dict(load_embedding(tmp_path / "dcp.pt", model.cfg))
    assert "edge_convs.0.lin.weight" in load_embedding(tmp_path / "dcp.pt", model.cfg)
    with pytest.raises(TaxposeError, match="dgcnn dcp"):
        load_embedding(tmp_path / "dcp.pt", ModelConfig(**small))
    old = load_checkpoint(tmp_path / "dcp.pt", kind=EMBEDDING_KIND)
    for key in ("dgcnn", "kernels"):
        del old["pretrain"][key]
    old["model"] = TAXPose(ModelConfig(**small)).action.embed.state_dict()
    save_checkpoint(tmp_path / "old.pt", old, kind=EMBEDDING_KIND)
    assert set(load_embedding(tmp_path / "old.pt", ModelConfig(**small))) == set(old["model"])
    with pytest.raises(ValueError, match="train.dgcnn"):
        PretrainConfig(dgcnn="other")
