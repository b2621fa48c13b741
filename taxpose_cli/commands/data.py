"""`taxpose data`: inspect (and make) HDF5 datasets of demonstrations.

Only typer is imported at module level; h5py/numpy/rich load when a command runs, so
that ``taxpose --help`` stays instant.
"""

from __future__ import annotations

from pathlib import Path

import typer

from taxpose_cli.commands.plugin_hooks import DataGroup

app = typer.Typer(help="Inspect and make HDF5 datasets.", no_args_is_help=True, cls=DataGroup, rich_markup_mode=None)


@app.callback()
def _data() -> None:
    # Present so that `data` stays a group even while it has a single command.
    pass


def _rows(s: dict) -> list[tuple[str, str]]:
    import json

    def pts(d: dict) -> str:
        return f"{d['min']} / {d['mean']:.1f} / {d['max']}"

    goals = ", ".join(f"{name}: {n}" for name, n in s["goal_histogram"].items()) or "(not goal-conditioned)"
    return [
        ("file", s["path"]),
        ("size", f"{s['file_size'] / 1024:.1f} KiB"),
        ("task", s["task"]),
        ("phase", s["phase"] or "-"),
        ("demos", str(s["n_demos"])),
        ("seed", str(s["seed"])),
        ("action points (min/mean/max)", pts(s["action_points"])),
        ("anchor points (min/mean/max)", pts(s["anchor_points"])),
        ("distinct action ids", str(s["unique_action_ids"])),
        ("distinct anchor ids", str(s["unique_anchor_ids"])),
        ("goals", goals),
        ("demos without goal", str(s["demos_without_goal"])),
        ("demos with transform", str(s["demos_with_transform"])),
        ("generator", json.dumps(s["generator"], sort_keys=True)),
        ("schema / taxpose version", f"{s['schema_version']} / {s['taxpose_version']}"),
        ("created", s["created"]),
    ]


@app.command("info")
def info(
    file: Path = typer.Argument(..., help="Dataset file (.h5) to summarize."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout."),
) -> None:
    """Validate a dataset and summarize it: task, phase, demo count, point counts, goals.

    Example: taxpose data info data/mug_place_train.h5 --json
    """
    import json

    from taxpose_cli.dataset import summarize

    summary = summarize(file)
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text  # plain text: values may contain "[...]" that is not markup

    table = Table(title=Text(f"dataset {file.name}"), show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value", overflow="fold")
    for key, value in _rows(summary):
        table.add_row(key, Text(value))
    Console().print(table)


SHARD_KEYS = ("shard", "workers")  # generator settings that may differ between the shards of one dataset


@app.command("merge")
def merge(
    files: list[Path] = typer.Argument(..., help="HDF5 datasets to join, e.g. the shards of one `generate` job."),
    out: Path = typer.Option(..., "--out", "-o", help="The merged HDF5 dataset."),
):
    """Join datasets of the same task into one file (e.g. `--shard I/N` outputs), demos in argument order.

    Task, phase, seed, goal names and the generator settings (apart from shard and workers) must agree.

    Example: taxpose data merge mug_0.h5 mug_1.h5 -o data/ndf/mug_place.h5
    """
    from taxpose_cli.dataset import Dataset, write_dataset
    from taxpose_cli.errors import TaxposeError

    datasets = [Dataset(f) for f in files]
    first = datasets[0].info

    def key(info):
        generator = {k: v for k, v in info.generator.items() if k not in SHARD_KEYS}
        return info.task, info.phase, info.seed, list(info.goal_names), generator

    for f, ds in zip(files[1:], datasets[1:]):
        if key(ds.info) != key(first):
            raise TaxposeError(f, f"does not match {files[0]} (task, phase, seed, goal_names or generator settings)")
    generator = {**key(first)[4], "merged_from": [str(f) for f in files]}
    write_dataset(out, [demo for ds in datasets for demo in ds], task=first.task, phase=first.phase,
                  generator=generator, seed=first.seed, goal_names=first.goal_names)
    typer.echo(f"wrote {out}: {sum(len(ds) for ds in datasets)} demos from {len(files)} files", err=True)
