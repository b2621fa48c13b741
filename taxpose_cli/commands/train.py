"""`taxpose train`: train a TAX-Pose model on an HDF5 dataset of demonstrations."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import List, Optional

import typer

from taxpose_cli.options import Device, Precision, device_option, precision_option


class Method(str, Enum):
    taxpose = "taxpose"
    goal_flow = "goal-flow"
    e2e_bc = "e2e-bc"
    e2e_dagger = "e2e-dagger"
    traj_flow = "traj-flow"


# the end-to-end baselines (App. G.2.4): a step policy rolled out for policy.max_steps, trained on step demos
# (`taxpose data trajectories`, `taxpose data dagger`); E2E BC and DAgger share their network, Trajectory Flow
# is Goal Flow's network predicting each step's flow
STEP_METHODS = {"e2e_bc": "e2e", "e2e_dagger": "e2e", "traj_flow": "goal_flow"}
ROLLOUT_STEPS = 60  # policy.max_steps unless set: the expert's PartNet paths take 15 – 75 steps of ≤ 5 cm, 10°
# no weight decay for them: a step's loss is tiny (a few cm, squared in m²), and Adam's L2 term, whose size does
# not scale with it, then outweighs the loss's gradient and pulls every step to the mean step
STEP_DEFAULTS = {"train.weight_decay": 0.0}


def train(
    data: Path = typer.Argument(..., help="HDF5 dataset of demos (see `taxpose data info`)."),
    out: Path = typer.Option(..., "--out", "-o", help="Run directory: config, metrics, checkpoints, model.pt."),
    val: Optional[Path] = typer.Option(None, "--val", help="HDF5 dataset of held-out demos for validation."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="TOML or YAML file of settings."),
    set_: List[str] = typer.Option([], "--set", help="Override a setting: --set train.steps=100 (repeatable)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last checkpoint."),
    device: Device = device_option(),
    precision: Precision = precision_option(),
    task: Optional[str] = typer.Option(None, "--task", help="Task name (default: the dataset's `task` attribute)."),
    pretrained_action: Optional[Path] = typer.Option(None, "--pretrained-action",
                                                     help="Embedding checkpoint of `taxpose pretrain` for the action."),
    pretrained_anchor: Optional[Path] = typer.Option(None, "--pretrained-anchor",
                                                     help="Embedding checkpoint of `taxpose pretrain` for the anchor."),
    init: Optional[Path] = typer.Option(None, "--init",
                                        help="Start from this model's weights (a model.pt, or a shipped or exported "
                                             "one) with a new optimiser: fine-tuning, or going on from a model whose "
                                             "run is gone. Its model settings must be the run's."),
    freeze_embedding: bool = typer.Option(False, "--freeze-embedding",
                                          help="Keep the DGCNN embeddings fixed (the 'no fine-tuning' ablation)."),
    method: Method = typer.Option(Method.taxpose, "--method",
                                  help="taxpose; or a baseline: goal-flow, or a step policy on step demos "
                                       "(`taxpose data trajectories` / `data dagger`): e2e-bc, e2e-dagger, "
                                       "traj-flow."),
    until: Optional[str] = typer.Option(None, "--until",
                                        help="Stop when the validation metrics meet this, e.g. "
                                             "'val_rot_err_deg<=8 and val_trans_err_m<=0.03' (fit_* without --val)."),
    patience: int = typer.Option(0, "--patience", help="Stop after N validations without a better --select."),
    select: Optional[str] = typer.Option(None, "--select",
                                         help="Metric that ranks validations, lower is better (default "
                                              "val_rot_err_deg, fit_rot_err_deg without --val)."),
    max_minutes: float = typer.Option(0.0, "--max-minutes",
                                      help="End this invocation after M wall-clock minutes with a checkpoint "
                                           "(--resume continues; 0 = no budget)."),
    finish: bool = typer.Option(False, "--finish",
                                help="With --resume: train no further and write model.pt from the run as it "
                                     "stands (the best validation's with --until/--patience), e.g. after a "
                                     "--max-minutes stop."),
):
    """Train a TAX-Pose model (App. E) on demos stored in HDF5.

    Settings come from the dataclass defaults, then the task plugin's defaults, then --config, then
    each --set. Under `torchrun --nproc_per_node N` training is data-parallel.

    With --until or --patience the run stops on validation and model.pt is the best validation's model
    (first the ones meeting --until, then the lowest --select); best.json records its step.

    Example: taxpose train data/ndf/mug_place.h5 -o runs/mug_place --set train.steps=2000
    """
    import time
    import warnings

    started = time.perf_counter()

    from rich.console import Console

    from taxpose_cli.config import resolve
    from taxpose_cli.dataset import Dataset
    from taxpose_cli.errors import TaxposeError
    from taxpose_cli.plugins import find_task
    from taxpose_cli.training import train as run_training

    from taxpose_cli.stopping import metric_names, parse_until

    device, precision = device.value, precision.value
    console = Console(stderr=True)
    known = metric_names("val" if val is not None else "fit")
    if until is not None:
        parse_until(until, known)
    if select is not None and select not in known:
        raise TaxposeError("--select", f"unknown metric {select!r} (this run logs {', '.join(known)})")
    if patience < 0:
        raise TaxposeError("--patience", f"{patience}; expected ≥ 0 (0 = off)")
    if max_minutes < 0:
        raise TaxposeError("--max-minutes", f"{max_minutes}; expected > 0 (0 = no budget)")
    ds = Dataset(data)
    task_name = task or ds.info.task
    found = find_task(task_name)
    if found is None:
        warnings.warn(f"no installed plugin provides task {task_name!r}: using the core defaults", stacklevel=1)
    defaults = dict(found[1].train_defaults) if found else {}
    goal_names = list(ds.info.goal_names)
    method = method.value.replace("-", "_")  # model.method: taxpose or goal_flow, or a step method's network
    if method in STEP_METHODS:
        defaults.update({"policy.label": method.replace("_", "-"), "policy.max_steps": ROLLOUT_STEPS, **STEP_DEFAULTS})
        method = STEP_METHODS[method]
    goal_key = "goal_flow.num_goals" if method in ("goal_flow", "e2e") else "model.num_goals"
    defaults["model.method"] = method
    if goal_names:
        defaults.setdefault(goal_key, len(goal_names))
    if freeze_embedding:
        set_ = [*set_, "train.freeze_embedding=true"]
    cfg = resolve(defaults, config, set_)
    pretrained = {role: path for role, path in (("action", pretrained_action), ("anchor", pretrained_anchor)) if path}
    from taxpose_cli.model import num_goals

    if goal_names and num_goals(cfg) != len(goal_names):
        raise TaxposeError(data, f"dataset has {len(goal_names)} goals but {goal_key} = {num_goals(cfg)}")
    if not goal_names and num_goals(cfg):
        raise TaxposeError(data, f"{goal_key} > 0 but the dataset has no goal_names")
    val_demos = None
    if val is not None:
        vds = Dataset(val)
        if list(vds.info.goal_names) != goal_names:
            raise TaxposeError(val, "validation goal_names differ from the training dataset's")
        val_demos = list(vds)
    import os

    main_process = os.environ.get("RANK", "0") == "0"
    report: dict = {}
    with ProgressBar(console, enabled=main_process) as progress:
        metrics = run_training(list(ds), cfg, out, task=task_name, goal_names=goal_names, val_demos=val_demos,
                               resume=resume, device=device, precision=precision, progress=progress,
                               pretrained=pretrained, until=until, patience=patience, select=select,
                               max_minutes=max_minutes, finish=finish, started=started, report=report,
                               init=init)
    if not main_process:
        return
    minutes = report["elapsed_s"] / 60
    if report["stopped"] == "max_minutes":
        console.print(f"[yellow]stopped[/yellow] at the {max_minutes:g}-minute budget at step {report['step']} "
                      f"({minutes:.1f} min in all): {out / 'checkpoints' / 'last.pt'}; --resume continues")
        return
    shown = ", ".join(f"{k} {v:.4g}" for k, v in metrics.items() if not k.endswith("median"))
    if report["best_step"] is not None:
        why = {"until": "--until met", "patience": f"no better {select or known[0]} in {patience} validations",
               "steps": "all steps done", "finished": "finished by --finish"}[report["stopped"]]
        console.print(f"[green]done[/green] ({why} at step {report['step']}, {minutes:.1f} min): {out / 'model.pt'} "
                      f"= best step {report['best_step']}  ({shown})")
        return
    console.print(f"[green]done[/green]: {out / 'model.pt'}  ({shown})")


class ProgressBar:
    """A Rich progress bar with the loss terms, steps/s and ETA."""

    def __init__(self, console, enabled: bool = True, label: str = "train"):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.bar = Progress(TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(),
                            TextColumn("{task.fields[rate]}"), TimeRemainingColumn(),
                            TextColumn("{task.fields[terms]}"), console=console,
                            disable=not enabled)
        self.task = None
        self.rate = None

    def __enter__(self):
        self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        return self.bar.__exit__(*exc)

    def __call__(self, step: int, total: int, terms: dict) -> None:
        text = " ".join(f"{k} {v:.4f}" for k, v in terms.items())
        if self.task is None:
            self.task = self.bar.add_task("train", total=total, completed=step - 1, rate="", terms=text)
        self.bar.update(self.task, completed=step, terms=text)
        speed = self.bar.tasks[0].speed
        self.bar.update(self.task, rate=f"{speed:.2f} steps/s" if speed else "")
