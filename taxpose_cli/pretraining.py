"""SE(3)-invariant embedding pretraining (App. E.2, F.1.2) behind ``taxpose pretrain``.

For one object category, a DGCNN (the same module as the task model's embedding) is trained from
Kaiming initialisation with the weighted InfoNCE loss (Eq. 19–21) so that a point's feature is the
same whatever rigid transform the cloud undergoes: view 1 is a sampled cloud of an instance, view 2
the same points under a uniformly random rotation (and translation, irrelevant after centring).

Run directory ``<out>.run/``: ``config.toml``, ``metrics.jsonl``, ``last.pt`` (for ``--resume``);
the embedding checkpoint itself is ``<out>`` (kind ``taxpose-embedding``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from taxpose_cli import se3
from taxpose_cli.errors import TaxposeError, atomic_write
from taxpose_cli.losses import weighted_infonce
from taxpose_cli.model.dgcnn import DGCNN
from taxpose_cli.model.taxpose import precision_context
from taxpose_cli.runtime import MetricsLog, resolve_device, resolve_precision
from taxpose_cli.sampling import farthest_point_sample

EMBEDDING_KIND = "taxpose-embedding"


@dataclass
class PretrainConfig:
    """Settings of ``taxpose pretrain`` (``--set key=value`` with these names, e.g. ``train.steps=3``)."""

    emb_dims: int = 512  # must match the task model's model.emb_dims
    k: int = 20  # must match model.k
    num_points: int = 1024
    steps: int = 5000
    batch_size: int = 8
    lr: float = 1e-4
    lam: float = 10.0  # λ of Eq. 20
    tau: float = 0.1  # temperature of the similarities
    clouds_per_instance: int = 4  # clouds sampled (rendered) once per instance and reused
    max_instances: int = 200  # the paper pretrains mugs on 200 instances
    seed: int = 0
    checkpoint_every: int = 500
    log_every: int = 10
    dgcnn: str = "chained"  # must match model.dgcnn ("chained" or "dcp")
    kernels: str = "auto"  # as model.kernels: "auto" or "portable" (how, not what: may change on resume)

    def __post_init__(self):
        from taxpose_cli.model.dgcnn import DGCNN_FORMS, KERNELS

        for name, allowed in (("dgcnn", DGCNN_FORMS), ("kernels", KERNELS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"train.{name} = {getattr(self, name)!r}; expected one of {', '.join(allowed)}")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, str):
                continue
            if f.name != "seed" and not (value > 0 and math.isfinite(value)):
                raise ValueError(f"train.{f.name} = {value}; expected > 0")
        if self.num_points < self.k:
            raise ValueError(f"train.num_points = {self.num_points} is fewer than train.k = {self.k}")


def parse_pretrain_sets(items: Sequence[str]) -> PretrainConfig:
    """``train.steps=3`` style overrides (the section prefix ``train.`` is optional)."""
    from taxpose_cli.config import coerce, field_types, parse_set

    types = field_types(PretrainConfig)
    values = {}
    for key, value in parse_set(list(items)).items():
        name = key.removeprefix("train.").removeprefix("pretrain.")
        if name not in types:
            raise TaxposeError("--set", f"unknown setting {key!r} (known: {', '.join(types)})")
        values[name] = coerce(key, value, types[name], "--set")
    try:
        return PretrainConfig(**values)
    except ValueError as err:
        raise TaxposeError("--set", str(err)) from None


def random_rigid(n: int, gen: torch.Generator) -> torch.Tensor:
    return se3.make_transform(se3.random_rotation(n, math.pi, gen), se3.random_translation(n, 0.5, gen)).float()


@torch.no_grad()
def invariance_score(embed: DGCNN, clouds: torch.Tensor, gen: torch.Generator) -> float:
    """How often a point's nearest feature (cosine) in a randomly transformed copy is the same point.

    clouds (B, N, 3). 1.0 = perfectly SE(3)-invariant features; 1/N = chance.
    """
    was = embed.training
    embed.eval()
    # the transforms are drawn on the CPU (the generator's device, reproducible anywhere), used on the clouds'
    moved = se3.transform_points(random_rigid(clouds.shape[0], gen).to(clouds.device), clouds)
    phi = torch.nn.functional.normalize(embed(clouds - clouds.mean(1, keepdim=True)), dim=-1)
    psi = torch.nn.functional.normalize(embed(moved - moved.mean(1, keepdim=True)), dim=-1)
    hit = (phi @ psi.transpose(1, 2)).argmax(-1) == torch.arange(clouds.shape[1], device=clouds.device)
    embed.train(was)
    return float(hit.float().mean())


class CloudBank:
    """Clouds of a category's instances, sampled once (``clouds_per_instance`` each) and reused."""

    def __init__(self, instances: list[str], sample_cloud: Callable, cfg: PretrainConfig, progress=None):
        rng = np.random.default_rng(cfg.seed)
        self.clouds = []
        ids = instances[: cfg.max_instances]
        for n, inst in enumerate(ids):
            for _ in range(cfg.clouds_per_instance):
                pts = np.asarray(sample_cloud(inst, rng), dtype=np.float64)
                if len(pts) < cfg.k:
                    raise TaxposeError(inst, f"sampled cloud has {len(pts)} points, fewer than k = {cfg.k}")
                self.clouds.append(farthest_point_sample([pts], cfg.num_points, rng)[0])
            if progress:
                progress(n + 1, len(ids))
        self.clouds = torch.from_numpy(np.stack(self.clouds))  # (M, N, 3)

    def batch(self, size: int, gen: torch.Generator) -> torch.Tensor:
        return self.clouds[torch.randint(len(self.clouds), (size,), generator=gen)]


def pretrain(bank: CloudBank, cfg: PretrainConfig, out: Path, *, category: str, resume: bool = False,
             device: str = "auto", precision: str = "auto", progress: Callable | None = None) -> dict:
    """Pretrain a DGCNN on ``bank``'s clouds; writes ``out`` and returns the final metrics."""
    from taxpose_cli.checkpoint import load_checkpoint, save_checkpoint

    dev = resolve_device(device)
    prec = resolve_precision(precision, dev)
    out = Path(out)
    run = out.with_name(out.name + ".run")
    last = run / "last.pt"
    torch.manual_seed(cfg.seed)
    embed = DGCNN(cfg.emb_dims, cfg.k, form=cfg.dgcnn, kernels=cfg.kernels).to(dev)
    optim = torch.optim.Adam(embed.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    start = 0
    if resume:
        if not last.exists():
            raise TaxposeError(run, "nothing to resume: no last.pt")
        state = load_checkpoint(last, kind=EMBEDDING_KIND)
        # settings that may differ on resume: the step count and the kernels; a run saved before a setting
        # existed ran with its default
        free = ("steps", "kernels")
        saved = {k: v for k, v in {**dataclasses.asdict(PretrainConfig()), **state["pretrain"]}.items() if k not in free}
        if saved != {k: v for k, v in dataclasses.asdict(cfg).items() if k not in free}:
            raise TaxposeError(last, "cannot resume with different settings than the checkpoint")
        embed.load_state_dict(state["model"])
        optim.load_state_dict(state["optimizer"])
        gen.set_state(state["rng"])
        start = int(state["step"])
    elif last.exists():
        raise TaxposeError(run, "already holds a pretraining run: pass --resume, or another -o")
    run.mkdir(parents=True, exist_ok=True)
    with atomic_write(run / "config.toml") as tmp:
        tmp.write_text("".join(f"{k} = {json.dumps(v)}\n" for k, v in dataclasses.asdict(cfg).items()))
    log = MetricsLog(run / "metrics.jsonl", start if resume else None)
    probe = bank.batch(min(8, len(bank.clouds)), torch.Generator().manual_seed(cfg.seed + 1)).to(dev)
    metrics = {"invariance_before": invariance_score(embed, probe, torch.Generator().manual_seed(0))} if not resume \
        else dict(state.get("metrics", {}))

    def payload(step: int, with_state: bool) -> dict:
        data = {"task": "", "category": category, "config": {}, "pretrain": dataclasses.asdict(cfg),
                "model": embed.state_dict(), "step": step, "metrics": metrics}
        if with_state:
            data.update(optimizer=optim.state_dict(), rng=gen.get_state())
        return data

    embed.train()
    for step in range(start + 1, cfg.steps + 1):
        clouds = bank.batch(cfg.batch_size, gen).to(dev)  # (B, N, 3)
        moved = se3.transform_points(random_rigid(cfg.batch_size, gen).to(dev), clouds)
        with precision_context(dev, prec):
            phi = embed(clouds - clouds.mean(1, keepdim=True))
            psi = embed(moved - moved.mean(1, keepdim=True))
        loss = weighted_infonce(phi, psi, clouds, cfg.lam, cfg.tau)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        if progress:
            progress(step, cfg.steps, {"loss": float(loss.detach())})
        if step % cfg.log_every == 0 or step == cfg.steps:
            log.write({"step": step, "loss": float(loss.detach())})
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            save_checkpoint(last, payload(step, True), kind=EMBEDDING_KIND)
    metrics["invariance_after"] = invariance_score(embed, probe, torch.Generator().manual_seed(0))
    log.write({"step": cfg.steps, **metrics})
    log.close()
    save_checkpoint(out, payload(cfg.steps, False), kind=EMBEDDING_KIND)
    return metrics


def load_embedding(path: str | Path, model_cfg) -> dict:
    """The DGCNN state_dict of an embedding checkpoint, refused unless it fits ``model_cfg``."""
    from taxpose_cli.checkpoint import load_checkpoint

    data = load_checkpoint(path, kind=EMBEDDING_KIND)
    p = data["pretrain"]
    form = p.get("dgcnn", "chained")  # embeddings saved before model.dgcnn existed are chained
    if (p["emb_dims"], p["k"], form) != (model_cfg.emb_dims, model_cfg.k, model_cfg.dgcnn) or model_cfg.num_goals:
        raise TaxposeError(path, f"embedding has emb_dims {p['emb_dims']}, k {p['k']}, dgcnn {form}; the model has "
                                 f"emb_dims {model_cfg.emb_dims}, k {model_cfg.k}, dgcnn {model_cfg.dgcnn}"
                                 + (", goal-conditioned" if model_cfg.num_goals else ""))
    return data["model"]
