"""`taxpose data`: inspect (and make) HDF5 datasets of demonstrations.

Only typer is imported at module level; h5py/numpy/rich load when a command runs, so
that ``taxpose --help`` stays instant.
"""

from __future__ import annotations

from enum import Enum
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


class ImportFormat(str, Enum):
    manifest = "manifest"
    ndf = "ndf"


class NDFCloud(str, Enum):
    teleport = "teleport"
    pre_grasp = "pre_grasp"
    post_grasp = "post_grasp"
    init = "init"
    post_teleport = "post_teleport"


def _pair(option: str, text: str) -> tuple[int, int]:
    from taxpose_cli.errors import TaxposeError

    try:
        a, b = (int(v) for v in text.split(","))
    except ValueError:
        raise TaxposeError(option, f"{text!r} is not ACTION,ANCHOR class labels (e.g. 0,1)") from None
    return a, b


@app.command("import")
def import_(
    source: Path = typer.Argument(..., help="The manifest (.jsonl), or with --from ndf the folder of the "
                                            "original's <i>_<cloud>_obj_points.npz files."),
    out: Path = typer.Option(..., "--out", "-o", help="The HDF5 dataset to write."),
    task: str = typer.Option(..., "--task", help="Task name recorded in the file, e.g. my.place or ndf.mug_place."),
    source_format: ImportFormat = typer.Option(ImportFormat.manifest, "--from",
                                               help="What SOURCE is: a JSON Lines manifest, or the original "
                                                    "TAX-Pose NDF demos."),
    phase: str = typer.Option(None, "--phase", help="Phase recorded in the file (free text; default empty). "
                                                    "With --from ndf: grasp or place, default from the task "
                                                    "name's ending (ndf.mug_place -> place)."),
    seed: int = typer.Option(-1, "--seed", help="Dataset seed recorded in the file (-1 unknown)."),
    goals: str = typer.Option(None, "--goals", help="Manifest: the goal names in order, e.g. in,on,left; "
                                                    "default: the lines' goals in order of first use."),
    ndf_cloud: NDFCloud = typer.Option(None, "--ndf-cloud", help="NDF: which clouds to read, "
                                                                 "<i>_<cloud>_obj_points.npz (default: teleport "
                                                                 "for place, pre_grasp for grasp)."),
    ndf_classes: str = typer.Option(None, "--ndf-classes", help="NDF: action,anchor class labels (default: "
                                                                "place 0,1 object on rack/slab; grasp 2,0 "
                                                                "gripper to object)."),
    ndf_min_points: int = typer.Option(1024, "--ndf-min-points", help="NDF: leave out demos with fewer action "
                                                                      "or anchor points, as the original does."),
    num_demos: int = typer.Option(None, "-n", "--num-demos", help="NDF: keep the first N demos by index "
                                                                  "(default all)."),
) -> None:
    """Make an HDF5 dataset from your own demos (a JSON Lines manifest) or the original's NDF demos.

    A manifest has one demo a line: {"action": "mug.ply", "anchor": "rack.ply"} and optionally "transform"
    (4x4 rigid, the T_AB that moves this action cloud to its task pose relative to the anchor; absent: the
    clouds are in task pose already), "goal", "action_id", "anchor_id",
    "action_labels" and "anchor_labels" (.npy of ints), "action_scale", "anchor_scale". Paths are relative
    to the manifest; blank lines and # comments are skipped. A bad line is named by its number and
    nothing is written.

    Examples:
      taxpose data import demos/manifest.jsonl -o data/my_place.h5 --task my.place
      taxpose data import --from ndf ndf/mug_place/train_data/renders -o data/mug_place.h5 --task ndf.mug_place
    """
    import re

    from taxpose_cli import importers
    from taxpose_cli.dataset import write_dataset
    from taxpose_cli.errors import TaxposeError

    if source_format is ImportFormat.manifest:
        for flag, value in (("--ndf-cloud", ndf_cloud), ("--ndf-classes", ndf_classes), ("-n", num_demos)):
            if value is not None:
                raise TaxposeError(flag, "only for --from ndf")
        names = None
        if goals is not None:
            names = [g.strip() for g in goals.split(",")]
            if not all(names):
                raise TaxposeError("--goals", f"{goals!r}: empty goal name")
        goal_names, n, demos = importers.read_manifest(source, names)
        generator = {"importer": "manifest", "manifest": str(source)}
        phase = phase or ""
    else:
        if goals is not None:
            raise TaxposeError("--goals", "only for --from manifest (the NDF demos have no goals)")
        if phase is None:
            phase = next((p for p in importers.NDF_PHASES if re.search(rf"(^|[._]){p}$", task)), None)
            if phase is None:
                raise TaxposeError("--phase", f"give grasp or place (the task {task!r} does not end in either)")
        classes = None if ndf_classes is None else _pair("--ndf-classes", ndf_classes)
        generator, skipped, demos = importers.read_ndf(
            source, phase=phase, cloud=None if ndf_cloud is None else ndf_cloud.value, classes=classes,
            min_points=ndf_min_points, num_demos=num_demos)
        for _, why in skipped:
            typer.echo(f"left out {why}", err=True)
        goal_names, n = [], len(generator["indices"])
    write_dataset(out, demos, task=task, phase=phase, generator=generator, seed=seed, goal_names=goal_names)
    typer.echo(f"wrote {out}: {n} demos from {source}", err=True)


from taxpose_cli.commands.trajectories import dagger, trajectories  # noqa: E402  (typer-only at import)

app.command("trajectories")(trajectories)
app.command("dagger")(dagger)
