"""`taxpose data generate partnet`: render placement demos (or test pairs) into an HDF5 dataset."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from taxpose_cli.options import hidden_alias, image_size_option, merge_alias, parse_image_size
from taxpose_partnet.version import __version__

_MAKER = None  # the worker process's DemoMaker


class Goal(str, Enum):  # taxpose_partnet.GOALS and all (tests/test_cli_choices.py checks them)
    in_ = "in"
    on = "on"
    left = "left"
    right = "right"
    all = "all"


class Split(str, Enum):
    train = "train"
    test = "test"


class CameraModel(str, Enum):
    random = "random"
    fixed = "fixed"
    arc = "arc"


class SiteModel(str, Enum):
    labelled = "labelled"
    random = "random"
    nominal = "nominal"


class ActionCloud(str, Enum):
    full = "full"
    rendered = "rendered"


def generate(
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Dataset file to write [data/partnet/<goal>.h5, "
                                       "data/partnet/<goal>_test.h5 for the test split]."),
    goal: Goal = typer.Option(Goal.all, "--goal", help="One goal, or all (a goal-conditioned dataset)."),
    n: int = typer.Option(100, "-n", "--num-demos", help="Demos in the dataset, dealt evenly over every instance × "
                                                         "goal of the split (e.g. 5400 = 100 per seen instance for "
                                                         "one goal)."),
    num: Optional[int] = hidden_alias("--num-demos", "--num"),
    split: Split = typer.Option(Split.train, "--split", help="train: the seen instances; test: the unseen ones."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed (each demo's seed derives from it and its index)."),
    workers: int = typer.Option(1, "--workers", help="Processes rendering in parallel."),
    shard: str = typer.Option("0/1", "--shard", help="I/N: write only the I-th of N equal slices of the n demos."),
    objects: Optional[Path] = typer.Option(None, "--objects", help="Anchors from a folder in PartNet-Mobility's layout "
                                                                 "(default: the procedural furniture)."),
    categories: str = typer.Option("all", "--categories", help="Comma-separated anchor categories, or all."),
    actions: str = typer.Option("all", "--actions", help="Comma-separated action objects, or all."),
    camera: CameraModel = typer.Option(CameraModel.random, "--camera",
                                       help="random: the reference's one camera, drawn per sample (radius √8, "
                                            "azimuth 30–150°, elevation 30–60°, looking at (0, 0, 0.5)); fixed: "
                                            "its fixed one at (−3, 0, 1.2); arc: --cameras jittered cameras on a "
                                            "±70° arc (this project's earlier, far more complete view)."),
    cameras: int = typer.Option(4, "--cameras", help="Cameras of the arc model."),
    image_size: str = image_size_option("640x480"),
    site: SiteModel = typer.Option(SiteModel.labelled, "--site",
                                   help="labelled: one site per instance and goal, as the reference's hand labels: "
                                        "the region's middle moved by a labeller's scatter (3 cm per axis), drawn "
                                        "from the instance's key; random: each demo's goal drawn anywhere in the "
                                        "goal's region (the free cavity floor, the top surface, beside the "
                                        "object); nominal: the region's middle (the earlier rule)."),
    anchor_yaw: float = typer.Option(22.5, "--anchor-yaw", help="Max |yaw| (degrees) of the anchor and its goal; 0: none."),
    action_cloud: ActionCloud = typer.Option(ActionCloud.full, "--action-cloud",
                                             help="full: the object's whole cloud (as the reference); "
                                                  "rendered: only what the cameras see."),
    action_points: int = typer.Option(200, "--action-points", help="Action points per demo (farthest-point sampled)."),
    anchor_points: int = typer.Option(1800, "--anchor-points", help="Anchor points per demo (farthest-point sampled)."),
    restart: bool = typer.Option(False, "--restart", help="Start over instead of resuming OUT.partial."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUT if it exists."),
):
    """Render PartNet-Mobility placement demos (App. G.2.1): an anchor with its door or drawer opened to 90%,
    a Ravens object at a random start, segmented clouds and the ground-truth cross-pose.

    A killed run resumes from OUT.partial when started again with the same settings.

    Examples:
      taxpose data generate partnet --goal in -n 5400 -o data/partnet/in.h5 --workers 2
      taxpose data generate partnet --goal all -n 1400 --split test          (data/partnet/all_test.h5)
      taxpose data generate partnet --goal on -n 100 -o on.h5 --objects ~/partnet-mobility/raw
    """
    from taxpose_cli.errors import TaxposeError
    from taxpose_partnet.action_objects import ACTION_OBJECTS
    from taxpose_partnet.demos import Settings

    goal, split, action_cloud = goal.value, split.value, action_cloud.value
    n = merge_alias(n, 100, num, "--num", "--num-demos")
    out = out or Path(f"data/partnet/{goal}{'' if split == 'train' else '_' + split}.h5")
    index, count = _parse_shard(shard)
    width, height = parse_image_size(image_size)
    if workers < 1:
        raise TaxposeError("--workers", f"{workers}; expected ≥ 1")
    settings = Settings(goal=goal, split=split, n=n, seed=seed, objects=str(objects.resolve()) if objects else None,
                        categories=_names(categories, None), actions=_names(actions, tuple(ACTION_OBJECTS)),
                        camera=camera.value, cameras=cameras, width=width, height=height, anchor_yaw_deg=anchor_yaw, site=site.value,
                        action_cloud=action_cloud, action_points=action_points, anchor_points=anchor_points,
                        extra={"shard": f"{index}/{count}"})
    if settings.categories:
        from taxpose_partnet.furniture import CATEGORIES

        bad = [c for c in settings.categories if c not in CATEGORIES]
        if bad:
            raise TaxposeError("--categories", f"unknown {', '.join(bad)} (known: {', '.join(CATEGORIES)})")
    if out.exists() and not overwrite:
        raise TaxposeError(out, "exists: pass --overwrite to replace it")
    indices = list(range(index * n // count, (index + 1) * n // count))
    if not indices:
        raise TaxposeError("--shard", f"shard {index}/{count} of {n} demos is empty")
    write(out, settings, indices, workers, resume=not restart)


def _names(text: str, default):
    if text.strip().lower() == "all":
        return () if default is None else default
    return tuple(t.strip() for t in text.split(",") if t.strip())


def _parse_shard(text: str) -> tuple[int, int]:
    from taxpose_cli.dataset import parse_shard as core_parse_shard

    return core_parse_shard(text)


def _init_worker(settings_dict: dict) -> None:
    global _MAKER
    from taxpose_partnet.demos import DemoMaker, Settings

    _MAKER = DemoMaker(Settings(**settings_dict))  # (no torch in the workers: safe to fork)


def _work(i: int):
    return _MAKER.make(i)


def generator_attrs(settings) -> dict:
    """The dataset's ``generator`` attribute: the settings and the plugin's version (a resume must match it)."""

    return {**settings.to_dict(), "plugin": "partnet", "plugin_version": __version__}


def write(out: Path, settings, indices: list[int], workers: int = 1, resume: bool = True, progress: bool = True) -> Path:
    """Make demos ``indices`` of ``settings`` into ``out`` (resuming ``out.partial``); returns ``out``."""
    import time

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from taxpose_cli.dataset import DatasetWriter
    from taxpose_partnet.demos import DemoMaker

    writer = DatasetWriter(out, task=settings.task, phase=settings.split, generator=generator_attrs(settings),
                           seed=settings.seed, goal_names=settings.goal_names, resume=resume)
    todo = indices[len(writer):]
    bar = Progress(TextColumn("[bold]partnet"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]}"),
                   TimeRemainingColumn(), console=Console(stderr=True), disable=not progress)
    t0 = time.perf_counter()
    with writer, bar:
        task = bar.add_task("demos", total=len(indices), completed=len(indices) - len(todo), rate="")
        if workers == 1 or len(todo) <= 1:
            maker = DemoMaker(settings)
            stream = map(maker.make, todo)
        else:
            import multiprocessing as mp

            pool = mp.get_context("fork").Pool(min(workers, len(todo)), _init_worker, (settings.to_dict(),))
            stream = pool.imap(_work, todo, chunksize=max(1, min(8, len(todo) // (4 * workers))))
        try:
            for k, demo in enumerate(stream, 1):
                writer.append(demo)
                dt = (time.perf_counter() - t0) / k
                bar.update(task, advance=1, rate=f"{dt:.2f} s/demo")
        finally:
            if workers == 1 or len(todo) <= 1:
                maker.close()
            else:
                pool.terminate()
    return out
