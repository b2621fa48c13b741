"""`taxpose pretrain`: SE(3)-invariant embedding pretraining of one object category (App. E.2)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from taxpose_cli.options import Device, Precision, device_option, precision_option


def pretrain(
    category: Optional[str] = typer.Option(None, "--category", help="Object category (see --list)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Embedding checkpoint to write, e.g. emb.pt."),
    set_: List[str] = typer.Option([], "--set", help="Override a setting: --set train.steps=3 (repeatable)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in <out>.run/ from its last checkpoint."),
    device: Device = device_option(),
    precision: Precision = precision_option(),
    list_: bool = typer.Option(False, "--list", help="List the categories the installed plugins offer."),
):
    """Pretrain a category's DGCNN embedding to be SE(3)-invariant (weighted InfoNCE, Eq. 19-21).

    Use the result with `taxpose train --pretrained-action emb.pt` (or --pretrained-anchor).

    Example: taxpose pretrain --category mug -o data/emb/mug.pt --set train.steps=5000
    """
    from rich.console import Console
    from rich.table import Table

    from taxpose_cli.commands.train import ProgressBar
    from taxpose_cli.errors import TaxposeError
    from taxpose_cli.plugins import all_categories
    from taxpose_cli.pretraining import CloudBank, parse_pretrain_sets
    from taxpose_cli.pretraining import pretrain as run_pretraining

    device, precision = device.value, precision.value
    categories = all_categories()
    console = Console(stderr=True)
    if list_:
        table = Table(title="categories for pretraining")
        for col in ("category", "plugin", "train instances", "description"):
            table.add_column(col)
        for name, (plugin, cat) in sorted(categories.items()):
            table.add_row(name, plugin.name, str(len(cat.instances("train"))), cat.description)
        Console().print(table if categories else "no installed plugin declares categories")
        return
    if category is None or out is None:
        raise TaxposeError(None, "give --category NAME and -o OUT.pt (or --list)")
    from taxpose_cli.runtime import resolve_device

    resolve_device(device)  # an unusable --device fails now, not after the clouds are sampled
    if category not in categories:
        known = ", ".join(sorted(categories)) or "none installed"
        raise TaxposeError("--category", f"unknown category {category!r} (known: {known})")
    cfg = parse_pretrain_sets(set_)
    _, cat = categories[category]
    instances = cat.instances("train")
    if not instances:
        raise TaxposeError("--category", f"category {category!r} has no training instances")
    with console.status(f"sampling clouds of {min(len(instances), cfg.max_instances)} {category} instances"):
        bank = CloudBank(instances, cat.sample_cloud, cfg)
    with ProgressBar(console, label="pretrain") as progress:
        metrics = run_pretraining(bank, cfg, out, category=category, resume=resume, device=device,
                                  precision=precision, progress=progress)
    console.print(f"[green]done[/green]: {out}  (invariance {metrics.get('invariance_before', float('nan')):.3f} "
                  f"→ {metrics['invariance_after']:.3f})")
