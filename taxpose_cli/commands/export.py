"""``taxpose export``: a trained model as a small file to ship (weights only, float16)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path

import typer


class WeightFormat(str, Enum):
    float32 = "float32"
    float16 = "float16"
    int8 = "int8"


def export(
    model: Path = typer.Argument(..., help="Model checkpoint (model.pt or a checkpoint of `taxpose train`)."),
    out: Path = typer.Option(..., "--out", "-o", help="File to write, e.g. data/models/ndf_mug_place.pt."),
    weights: WeightFormat = typer.Option(WeightFormat.float16, "--weights",
                                         help="float16 (half the size), int8 (the Transformer's weight matrices "
                                              "in per-channel int8, the rest float16: 0.28 of the size) or float32."),
):
    """Strip a model checkpoint to what prediction needs (config, weights, task, step, metrics).

    The optimiser and sampler state go; the weights are stored as --weights and cast back to float32 when
    loaded. `taxpose predict --task T` and `taxpose eval` use data/models/<T>.pt by default.
    Example: taxpose export runs/mug_place/model.pt -o data/models/ndf_mug_place.pt --weights int8
    """
    from taxpose_cli.checkpoint import export_model

    payload = export_model(model, out, weights.value)
    size = out.stat().st_size / 2**20
    typer.echo(f"wrote {out}: task {payload.get('task') or '-'}, step {payload['step']}, "
               f"{weights.value} weights, {size:.1f} MiB", err=True)  # stdout stays for data
