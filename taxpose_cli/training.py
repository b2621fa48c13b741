"""The training loop behind ``taxpose train``: one process, or data-parallel under ``torchrun``.

A run directory holds::

    config.toml        the resolved settings (loadable with --config)
    metrics.jsonl      one JSON object per logged step and per validation
    checkpoints/       step_000500.pt, ... and last.pt (written atomically)
    model.pt           the final model (no optimiser state)

``resume=True`` loads ``checkpoints/last.pt``: model, optimiser, step and the sample stream's RNG
state of every process, so a killed run continues exactly where its last checkpoint stood.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import torch

from taxpose_cli import se3
from taxpose_cli.checkpoint import load_checkpoint, save_checkpoint
from taxpose_cli.config import Config, from_dict, to_toml
from taxpose_cli.errors import TaxposeError, atomic_write
from taxpose_cli.model import build_network, network_loss, num_goals
from taxpose_cli.model.taxpose import precision_context
from taxpose_cli.samples import PairSampler


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise TaxposeError("--device", "cuda was asked for but no CUDA device is available")
    if name not in ("cpu", "cuda"):
        raise TaxposeError("--device", f"{name!r}; expected auto, cpu or cuda")
    return torch.device(name)


def cpu_has_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(name: str, device: torch.device) -> str:
    """"auto" -> bf16 where the hardware has fast bf16 (AMX/AVX512-BF16 CPUs, Ampere+ GPUs), else fp32."""
    if name == "auto":
        if device.type == "cuda":
            return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
        return "bf16" if cpu_has_bf16() else "fp32"
    if name not in ("fp32", "bf16"):
        raise TaxposeError("--precision", f"{name!r}; expected auto, fp32 or bf16")
    return name


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def process_group_backend(device: torch.device) -> str:
    """The torch.distributed backend for training on ``device``: NCCL on CUDA, gloo otherwise."""
    return "nccl" if device.type == "cuda" else "gloo"


def init_distributed(device: torch.device) -> Dist:
    """Join the torchrun process group if launched under torchrun (:func:`process_group_backend`); on CUDA
    each process uses the GPU of its LOCAL_RANK (``device`` of the caller is then ``cuda:LOCAL_RANK``)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        torch.cuda.set_device(local_rank)  # before NCCL's first collective, which binds to the current device
    if not dist.is_initialized():
        dist.init_process_group(process_group_backend(device))
    return Dist(dist.get_rank(), dist.get_world_size(), local_rank)


@torch.no_grad()
def evaluate(model, batches: Sequence, device, precision: str) -> dict[str, float]:
    """Mean rotation (°) and translation (m) errors of the predicted T_AB on fixed batches."""
    modes = [m.training for m in model.modules()]
    model.eval()
    rot, trans = [], []
    for b in batches:
        with precision_context(device, precision):
            pred = model(b.P_a.to(device), b.P_b.to(device), b.goal.to(device) if (b.goal >= 0).all() else None)
        T_pred, T_gt = pred.T_ab.cpu().double(), b.T_gt.double()
        rot.append(se3.rotation_error_deg(T_pred[:, :3, :3], T_gt[:, :3, :3]))
        trans.append(se3.translation_error(T_pred[:, :3, 3], T_gt[:, :3, 3]))
    for m, mode in zip(model.modules(), modes):
        m.training = mode
    rot_all, trans_all = torch.cat(rot), torch.cat(trans)
    return {"rot_err_deg": float(rot_all.mean()), "trans_err_m": float(trans_all.mean()),
            "rot_err_deg_median": float(rot_all.median()), "trans_err_m_median": float(trans_all.median())}


def _min_points(cfg: Config) -> int:
    return cfg.model.k if cfg.model.method == "taxpose" else 1


def fixed_batches(demos, cfg: Config, seed: int, batch: int) -> list:
    sampler = PairSampler(demos, cfg.sample, seed, _min_points(cfg))
    n = cfg.train.val_samples
    return [sampler.batch(min(batch, n - i)) for i in range(0, n, batch)]


class MetricsLog:
    """metrics.jsonl (append; after a resume, lines past the checkpoint's step are dropped) + TensorBoard."""

    def __init__(self, path: Path, resume_step: int | None):
        self.path = path
        if resume_step is not None and path.exists():
            kept = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln).get("step", 0) <= resume_step]
            with atomic_write(path) as tmp:
                tmp.write_text("".join(ln + "\n" for ln in kept))
        elif path.exists():
            path.unlink()
        self.tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(path.parent / "tensorboard"))
        except Exception:  # tensorboard not installed: JSONL only
            self.tb = None

    def write(self, record: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        if self.tb is not None:
            for key, value in record.items():
                if key != "step" and isinstance(value, (int, float)):
                    self.tb.add_scalar(key, value, record["step"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def train(
    demos: Sequence,
    cfg: Config,
    out_dir: Path,
    *,
    task: str = "",
    goal_names: Sequence[str] = (),
    val_demos: Sequence | None = None,
    resume: bool = False,
    device: str = "auto",
    precision: str = "auto",
    progress: Callable | None = None,
    pretrained: dict[str, Path] | None = None,
) -> dict:
    """Train a TAX-Pose model on ``demos``; returns the final validation metrics.

    ``progress(step, total, terms: dict)`` is called after every step on the main process.
    ``pretrained``: {"action": path, "anchor": path} embedding checkpoints of ``taxpose pretrain``
    loaded into the DGCNNs before training (ignored on resume, where the checkpoint has the weights).
    """
    dev = resolve_device(device)
    prec = resolve_precision(precision, dev)
    dist = init_distributed(dev)
    if dev.type == "cuda" and dist.world > 1:
        dev = torch.device("cuda", dist.local_rank)  # DDP's device_ids need the index
    out_dir = Path(out_dir)
    ckpt_dir = out_dir / "checkpoints"
    last = ckpt_dir / "last.pt"

    start_step, state = 0, None
    if resume:
        if not last.exists():
            raise TaxposeError(out_dir, "nothing to resume: no checkpoints/last.pt")
        state = load_checkpoint(last, task or None)
        saved = from_dict(state["config"], str(last))
        # model.kernels says how the same model is computed, not what it is: it may change on resume
        saved.model.kernels = cfg.model.kernels
        for section in ("model", "loss", "sample"):
            if getattr(saved, section) != getattr(cfg, section):
                raise TaxposeError(last, f"cannot resume with different {section} settings than the checkpoint")
        start_step = int(state["step"])
    elif dist.main and last.exists():
        raise TaxposeError(out_dir, "already holds a run (checkpoints/last.pt): pass --resume, or a new --out")

    torch.manual_seed(cfg.train.seed)
    model = build_network(cfg).to(dev)
    loss_fn = network_loss(cfg)
    goal_conditioned = num_goals(cfg) > 0
    optim = torch.optim.Adam(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay,
                             fused=dev.type in ("cpu", "cuda"))
    sampler = PairSampler(demos, cfg.sample, cfg.train.seed + 1000 * dist.rank, _min_points(cfg))
    if state is not None:
        model.load_state_dict(state["model"])
        optim.load_state_dict(state["optimizer"])
        sampler_states = state["sampler_states"]
        if len(sampler_states) != dist.world:
            raise TaxposeError(last, f"checkpoint was written by {len(sampler_states)} processes, not {dist.world}")
        sampler.load_state_dict(sampler_states[dist.rank])
    elif pretrained:
        from taxpose_cli.pretraining import load_embedding

        if cfg.model.method != "taxpose":
            raise TaxposeError("--pretrained-*", "pretrained embeddings are for TAX-Pose models, not Goal Flow")
        for role, path in pretrained.items():
            getattr(model, role).embed.load_state_dict(load_embedding(path, cfg.model))
    embeds = (model.action.embed, model.anchor.embed) if cfg.model.method == "taxpose" else ()
    if cfg.train.freeze_embedding and not embeds:
        raise TaxposeError("train.freeze_embedding", "only TAX-Pose models have DGCNN embeddings to freeze")
    if cfg.train.freeze_embedding:
        for p in (p for e in embeds for p in e.parameters()):
            p.requires_grad_(False)
    net = model
    if dist.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)

    val = fixed_batches(val_demos or demos, cfg, cfg.train.seed + 777, cfg.train.batch_size) if dist.main else []
    val_name = "val" if val_demos else "fit"  # "fit": fixed fresh transforms of the training demos
    log = None
    if dist.main:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        with atomic_write(out_dir / "config.toml") as tmp:
            tmp.write_text(to_toml(cfg))
        log = MetricsLog(out_dir / "metrics.jsonl", start_step if resume else None)

    def checkpoint(step: int, metrics: dict) -> None:
        states = [sampler.state_dict()]
        if dist.world > 1:
            import torch.distributed as tdist

            states = [None] * dist.world
            tdist.all_gather_object(states, sampler.state_dict())
        if not dist.main:
            return
        payload = {"task": task, "goal_names": list(goal_names), "config": cfg.to_dict(),
                   "model": model.state_dict(), "step": step, "optimizer": optim.state_dict(),
                   "sampler_states": states, "metrics": metrics, "precision": prec}
        save_checkpoint(ckpt_dir / f"step_{step:06d}.pt", payload)
        save_checkpoint(last, payload)

    metrics: dict = dict(state.get("metrics", {})) if state else {}

    def train_mode() -> None:
        model.train()
        if cfg.train.freeze_embedding:  # frozen: batch-norm statistics stay fixed too
            for e in embeds:
                e.eval()

    train_mode()
    t_last, steps_since = time.perf_counter(), 0
    for step in range(start_step + 1, cfg.train.steps + 1):
        b = sampler.batch(cfg.train.batch_size)
        goal = b.goal.to(dev) if goal_conditioned else None
        with precision_context(dev, prec):
            pred = net(b.P_a.to(dev), b.P_b.to(dev), goal)
        terms = loss_fn(pred, b.T_gt.to(dev), b.P_a.to(dev), b.P_b.to(dev), cfg.loss)
        if not torch.isfinite(terms.total):
            raise TaxposeError(out_dir, f"loss became {float(terms.total)} at step {step}; lower train.lr")
        optim.zero_grad(set_to_none=True)
        terms.total.backward()
        if cfg.train.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
        optim.step()
        steps_since += 1
        values = {"loss": float(terms.total.detach()), "disp": float(terms.disp), "corr": float(terms.corr),
                  "cons": float(terms.cons)}
        if dist.main and progress is not None:
            progress(step, cfg.train.steps, values)
        if dist.main and (step % cfg.train.log_every == 0 or step == cfg.train.steps):
            now = time.perf_counter()
            log.write({"step": step, **values, "steps_per_s": steps_since / max(now - t_last, 1e-9)})
            t_last, steps_since = now, 0
        if dist.main and (step % cfg.train.val_every == 0 or step == cfg.train.steps):
            metrics = {f"{val_name}_{k}": v for k, v in evaluate(model, val, dev, prec).items()}
            log.write({"step": step, **metrics})
        if step % cfg.train.checkpoint_every == 0 or step == cfg.train.steps:
            checkpoint(step, metrics)
    if dist.main:
        save_checkpoint(out_dir / "model.pt", {"task": task, "goal_names": list(goal_names), "config": cfg.to_dict(),
                                               "model": model.state_dict(), "step": cfg.train.steps,
                                               "metrics": metrics, "precision": prec})
        log.close()
    if dist.world > 1:
        _check_replicas_agree(model, dist)
    return metrics


def _check_replicas_agree(model, dist: Dist) -> None:
    """After data-parallel training every process must hold the same weights; then leave the group."""
    import torch.distributed as tdist

    checksum = torch.stack([p.detach().double().sum() for p in model.parameters()]).sum().cpu().item()
    sums: list = [None] * dist.world
    tdist.all_gather_object(sums, checksum)
    tdist.barrier()
    tdist.destroy_process_group()
    if any(abs(s - sums[0]) > 1e-9 * max(1.0, abs(sums[0])) for s in sums):
        raise TaxposeError(None, f"data-parallel replicas disagree after training (weight sums {sums})")
