"""The training loop behind ``taxpose train``: one process, or data-parallel under ``torchrun``.

A run directory holds::

    config.toml        the resolved settings (loadable with --config)
    metrics.jsonl      one JSON object per logged step and per validation, each with elapsed_s
    checkpoints/       step_000500.pt, ... and last.pt (written atomically); best_000250.pt when stopping
    model.pt           the final model (no optimiser state); when stopping on validation, the best one
    best.json          when stopping on validation: the best validation's step, metrics and why the run ended

``resume=True`` loads ``checkpoints/last.pt``: model, optimiser, step, the sample stream's RNG state of
every process, the run's elapsed wall-clock time and the stopping state (best validation so far, patience
counter), so a killed run continues exactly where its last checkpoint stood and takes the same decisions.
"""

from __future__ import annotations

import json
import math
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
from taxpose_cli.pretraining import load_embedding
from taxpose_cli.runtime import MetricsLog, resolve_device, resolve_precision  # noqa: F401  (re-exported)
from taxpose_cli.samples import PairSampler, Prefetcher, flipped_ground_truth
from taxpose_cli.stopping import StopState, lr_at, metric_names, parse_until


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


def pose_errors(T_pred: torch.Tensor, T_gt: torch.Tensor, T_alpha: torch.Tensor | None = None,
                symmetry: str = "none") -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation (°) and translation errors (B,) of predicted cross-poses; under a ``symmetry`` ("flip_z", ...,
    see samples.flipped_ground_truth) against whichever of the ground truth and its twin is the nearer in
    rotation, both errors from that one."""
    rot = se3.rotation_error_deg(T_pred[:, :3, :3], T_gt[:, :3, :3])
    trans = se3.translation_error(T_pred[:, :3, 3], T_gt[:, :3, 3])
    if symmetry != "none":
        twin = flipped_ground_truth(T_gt, T_alpha, symmetry)
        rot_f = se3.rotation_error_deg(T_pred[:, :3, :3], twin[:, :3, :3])
        use = rot_f < rot
        rot = torch.where(use, rot_f, rot)
        trans = torch.where(use, se3.translation_error(T_pred[:, :3, 3], twin[:, :3, 3]), trans)
    return rot, trans


@torch.no_grad()
def evaluate(model, batches: Sequence, device, precision: str, symmetry: str = "none") -> dict[str, float]:
    """Mean and median rotation (°) and translation (m) errors of the predicted T_AB on fixed batches."""
    modes = [m.training for m in model.modules()]
    model.eval()
    rot, trans = [], []
    for b in batches:
        with precision_context(device, precision):
            pred = model(b.P_a.to(device), b.P_b.to(device), b.goal.to(device) if (b.goal >= 0).all() else None)
        r, t = pose_errors(pred.T_ab.cpu().double(), b.T_gt.double(), b.T_alpha, symmetry)
        rot.append(r)
        trans.append(t)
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


def validation_batches(demos, cfg: Config) -> list:
    """The fixed, seeded validation samples `taxpose train --val` scores (another seed than training's draws)."""
    return fixed_batches(demos, cfg, cfg.train.seed + 777, cfg.train.batch_size)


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
    until: str | None = None,
    patience: int = 0,
    select: str | None = None,
    max_minutes: float = 0.0,
    finish: bool = False,
    started: float | None = None,
    report: dict | None = None,
    init: Path | None = None,
) -> dict:
    """Train a TAX-Pose model on ``demos``; returns the final validation metrics.

    ``progress(step, total, terms: dict)`` is called after every step on the main process.
    ``pretrained``: {"action": path, "anchor": path} embedding checkpoints of ``taxpose pretrain``
    loaded into the DGCNNs before training (ignored on resume, where the checkpoint has the weights).

    Stopping (:mod:`taxpose_cli.stopping`): ``until`` (an expression over the validation metrics) and
    ``patience`` (validations without improvement of ``select``, 0 = off) end the run early; with either,
    ``model.pt`` is the best validation's weights (``best.json`` names its step). ``max_minutes`` (0 = off)
    ends this invocation at a wall-clock budget with a checkpoint and no ``model.pt``: ``resume`` continues.
    A resume that trains further removes the run's earlier ``model.pt`` and ``best.json``, final no more.
    ``finish`` (with ``resume``) trains no further: it writes ``model.pt`` from the run as it stands (the best
    validation's when stopping on validation), e.g. to make a budget-stopped or killed run final.
    ``started``: the ``time.perf_counter()`` the run's clock starts from (default: now); every metrics line
    gets ``elapsed_s``, accumulated over resumes. ``init``: a model file (``model.pt``, or ``taxpose export``'s,
    int8 weights dequantized) whose weights a new run starts from, with a new optimiser and step 0: fine-tuning,
    or going on from a model whose run is gone; its model settings and goals must be the run's, and when
    stopping on validation it is validated first, as step 0, so ``model.pt`` is the start again if no step
    does better (ignored on resume, where the checkpoint has the weights). ``report``, if given, is filled
    with {"stopped": "steps" | "until" | "patience" | "max_minutes" | "finished", "step", "best_step",
    "elapsed_s"}.
    """
    t_start = time.perf_counter() if started is None else started
    if patience < 0:
        raise TaxposeError("--patience", f"{patience}; expected ≥ 0 (0 = off)")
    if not (max_minutes >= 0 and math.isfinite(max_minutes)):
        raise TaxposeError("--max-minutes", f"{max_minutes}; expected > 0")
    if finish and not resume:
        raise TaxposeError("--finish", "finishes a run in --out: pass --resume too")
    val_name = "val" if val_demos else "fit"  # "fit": fixed fresh transforms of the training demos
    known = metric_names(val_name)
    condition = parse_until(until, known) if until else None
    select = select or f"{val_name}_rot_err_deg"
    if select not in known:
        raise TaxposeError("--select", f"unknown metric {select!r} (this run logs {', '.join(known)})")
    stopping = condition is not None or patience > 0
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
        saved_stop = state.get("stop")
        if stopping and saved_stop and (saved_stop["select"], saved_stop.get("until")) != (select, until):
            raise TaxposeError(last, f"cannot resume with other --select/--until than the run's "
                                     f"({saved_stop['select']}, {saved_stop.get('until')!r})")
    elif dist.main and last.exists():
        raise TaxposeError(out_dir, "already holds a run (checkpoints/last.pt): pass --resume, or a new --out")
    if init is not None and pretrained:
        raise TaxposeError("--init", "starts from a whole model's weights: not with --pretrained-*")
    init_info = state.get("init") if state else None
    start_weights = None
    if init is not None and state is None:
        start_weights, init_info = _initial_weights(init, cfg, goal_names, task)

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
    elif start_weights is not None:
        model.load_state_dict(start_weights)
    elif pretrained:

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

    val = validation_batches(val_demos or demos, cfg) if dist.main else []
    stop = StopState(select, until)
    if stopping and state is not None and state.get("stop"):
        stop = StopState.from_state(state["stop"])
    elapsed_before = float(state.get("elapsed_s", 0.0)) if state else 0.0

    def elapsed() -> float:
        return elapsed_before + time.perf_counter() - t_start

    log = None
    if dist.main:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        with atomic_write(out_dir / "config.toml") as tmp:
            tmp.write_text(to_toml(cfg))
        log = MetricsLog(out_dir / "metrics.jsonl", start_step if resume else None)

    def checkpoint(step: int, metrics: dict) -> None:
        states = [feed.state_dict()]
        if dist.world > 1:
            import torch.distributed as tdist

            states = [None] * dist.world
            tdist.all_gather_object(states, feed.state_dict())
        if not dist.main:
            return
        payload = {"task": task, "goal_names": list(goal_names), "config": cfg.to_dict(),
                   "model": model.state_dict(), "step": step, "optimizer": optim.state_dict(),
                   "sampler_states": states, "metrics": metrics, "precision": prec, "elapsed_s": elapsed()}
        if stopping:
            payload["stop"] = stop.state_dict()
        if init_info:
            payload["init"] = init_info
        save_checkpoint(ckpt_dir / f"step_{step:06d}.pt", payload)
        save_checkpoint(last, payload)
        if stopping:  # the best weights this checkpoint's state names stay; those of a killed run's future go
            for old in ckpt_dir.glob("best_*.pt"):
                if old.name != _best_name(stop.best_step):
                    old.unlink()

    def model_payload(step: int, metrics: dict) -> dict:
        payload = {"task": task, "goal_names": list(goal_names), "config": cfg.to_dict(), "model": model.state_dict(),
                   "step": step, "metrics": metrics, "precision": prec, "elapsed_s": elapsed()}
        if init_info:
            payload["init"] = init_info
        return payload

    metrics: dict = dict(state.get("metrics", {})) if state else {}

    def train_mode() -> None:
        model.train()
        if cfg.train.freeze_embedding:  # frozen: batch-norm statistics stay fixed too
            for e in embeds:
                e.eval()

    if dist.main and stopping and start_weights is not None and not finish:
        # the start is a candidate too: the run's model.pt is the init model if no step validates better
        metrics = {f"{val_name}_{k}": v for k, v in evaluate(model, val, dev, prec, cfg.train.val_symmetry).items()}
        if stop.update(0, metrics, condition)[0]:
            save_checkpoint(ckpt_dir / _best_name(0), model_payload(0, metrics))
        log.write({"step": 0, **metrics, "elapsed_s": elapsed(), "best_step": stop.best_step, "init": init_info})
    train_mode()
    scheduled = cfg.train.lr_schedule != "constant" or cfg.train.warmup_steps > 0
    reasons = (None, "until", "patience", "max_minutes")
    reason, step = None, start_step
    t_last, steps_since = time.perf_counter(), 0
    # the batches in a background thread (train.prefetch); if the loop raises, the idle thread ends with `feed`
    end_step = start_step if finish else cfg.train.steps
    if dist.main and state is not None and start_step < end_step:
        # a resumed run that trains on: the model.pt and best.json of an earlier end of it are final no more.
        # This run writes its own when it ends; a budget stop or a kill leaves none (`--resume --finish` makes it)
        for stale in (out_dir / "model.pt", out_dir / "best.json"):
            stale.unlink(missing_ok=True)
    feed = Prefetcher(sampler, cfg.train.batch_size, cfg.train.prefetch and start_step < end_step)
    for step in range(start_step + 1, end_step + 1):
        if scheduled:
            for group in optim.param_groups:
                group["lr"] = lr_at(step, cfg.train)
        b = feed.next()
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
            log.write({"step": step, **values, "steps_per_s": steps_since / max(now - t_last, 1e-9),
                       "lr": optim.param_groups[0]["lr"], "elapsed_s": elapsed()})
            t_last, steps_since = now, 0
        if dist.main and (step % cfg.train.val_every == 0 or step == cfg.train.steps):
            metrics = {f"{val_name}_{k}": v for k, v in evaluate(model, val, dev, prec, cfg.train.val_symmetry).items()}
            record = {"step": step, **metrics, "elapsed_s": elapsed()}
            if stopping:
                improved, met = stop.update(step, metrics, condition)
                if improved:
                    save_checkpoint(ckpt_dir / _best_name(step), model_payload(step, metrics))
                if met:
                    reason = "until"
                elif patience and stop.bad >= patience:
                    reason = "patience"
                record["best_step"] = stop.best_step
            log.write(record)
        if (dist.main and reason is None and max_minutes and step < cfg.train.steps
                and time.perf_counter() - t_start >= 60.0 * max_minutes):  # the one decision wall-clock takes
            reason = "max_minutes"
        if dist.world > 1 and (stopping or max_minutes):  # rank 0 decides; every process stops alike
            import torch.distributed as tdist

            flag = torch.tensor([reasons.index(reason)], device=dev if dev.type == "cuda" else "cpu")
            tdist.broadcast(flag, 0)
            reason = reasons[int(flag.item())]
        if step % cfg.train.checkpoint_every == 0 or step == cfg.train.steps or reason is not None:
            checkpoint(step, metrics)
        if reason is not None:
            break
    feed.close()
    reason = reason or ("finished" if finish else "steps")
    if dist.main:
        if reason != "max_minutes":
            final = model_payload(step if stopping or finish else cfg.train.steps, metrics)
            if stopping and stop.best_step is not None:
                final = load_checkpoint(ckpt_dir / _best_name(stop.best_step), task or None)
                final = {k: v for k, v in final.items() if k not in ("format", "taxpose_version", "kind")}
                best = {"step": stop.best_step, **({"init": init_info} if init_info else {}), "select": select,
                        "value": stop.best_value, "until": until, "met_until": stop.best_met,
                        "metrics": final["metrics"], "elapsed_s": final["elapsed_s"], "stopped": reason,
                        "last_step": step}
                final.update(best_step=stop.best_step, stopped=reason, last_step=step)
                with atomic_write(out_dir / "best.json") as tmp:
                    tmp.write_text(json.dumps(best, indent=1) + "\n")
                metrics = final["metrics"]
            save_checkpoint(out_dir / "model.pt", final)
        log.close()
    if report is not None:
        report.update(stopped=reason, step=step, best_step=stop.best_step if stopping else None, elapsed_s=elapsed())
    if dist.world > 1:
        _check_replicas_agree(model, dist)
    return metrics


def _initial_weights(path: Path, cfg: Config, goal_names: Sequence[str], task: str) -> tuple[dict, dict]:
    """``--init``'s float32 weights and what the run records of them ({"path", "step"}), refused unless the
    model file's model settings and goals are the run's."""
    from taxpose_cli.checkpoint import model_state

    data = load_checkpoint(path, task or None)
    saved = from_dict(data["config"], str(path))
    saved.model.kernels = cfg.model.kernels  # how the model is computed, not what it is
    for section in ("model", "goal_flow"):
        if getattr(saved, section) != getattr(cfg, section):
            diff = [k for k, v in vars(getattr(cfg, section)).items() if getattr(getattr(saved, section), k) != v]
            raise TaxposeError(path, f"--init model has other {section} settings than this run: {', '.join(diff)}")
    if list(data.get("goal_names", [])) != list(goal_names):
        raise TaxposeError(path, f"--init model's goals {list(data.get('goal_names', []))} are not the dataset's "
                                 f"{list(goal_names)}")
    return model_state(data, path), {"path": str(path), "step": data.get("step")}


def _best_name(step: int | None) -> str:
    return f"best_{step:06d}.pt" if step is not None else ""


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
