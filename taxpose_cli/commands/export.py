"""``taxpose export``: a trained model as a small file to ship (weights only, float16)."""

from __future__ import annotations

from pathlib import Path

import typer


def export(
    model: Path = typer.Argument(..., help="Model checkpoint (model.pt or a checkpoint of `taxpose train`)."),
    out: Path = typer.Option(..., "--out", "-o", help="File to write, e.g. data/models/ndf_mug_place.pt."),
    half: bool = typer.Option(True, "--half/--full", help="Store the weights as float16 (half the size)."),
):
    """Strip a model checkpoint to what prediction needs (config, weights, task, step, metrics).

    The optimiser and sampler state go; with --half the weights are stored as float16 and cast back to
    float32 when loaded. `taxpose predict --task T` and `taxpose eval` use data/models/<T>.pt by default.
    Example: taxpose export runs/mug_place/model.pt -o data/models/ndf_mug_place.pt
    """
    from taxpose_cli.checkpoint import export_model

    payload = export_model(model, out, half)
    size = out.stat().st_size / 2**20
    typer.echo(f"wrote {out}: task {payload.get('task') or '-'}, step {payload['step']}, "
               f"{'float16' if half else 'float32'} weights, {size:.1f} MiB", err=True)  # stdout stays for data
