"""`taxpose data trajectories` and `taxpose data dagger`: step demos of the expert for the end-to-end
baselines (E2E BC, E2E DAgger, Trajectory Flow; :mod:`taxpose_cli.imitation`).

Both write a dataset of step demos of the input's task: the action cloud at a state, the anchor, and the
expert's step from there as the ``transform``. Each step demo's ``seed`` is the index of the input demo it
comes from. A killed run resumes (``OUT.partial``): the input demos finished are skipped, and the one cut
short is planned again (plans are seeded) and its steps written from where they stopped.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer


def _settings(step_m, step_deg, max_checks, voxel, seed, turn):
    from taxpose_cli.imitation import ExpertSettings

    return ExpertSettings(step_m=step_m, step_deg=step_deg, max_checks=max_checks, voxel=voxel, seed=seed,
                          turn=turn)


TURN_HELP = ("How the expert's path turns: planned (the planner's own turns; a sampling planner's wander) or "
             "even (the turn from start to goal spread over the path's travel, where that is collision-free).")


def _write(out: Path, info, total: int, generator: dict, jobs, restart: bool) -> dict:
    """Run ``jobs`` (input index 0 .. total - 1 -> (step demos, hows)) into ``out``, a dataset of the task that
    ``info`` names, with resume; returns the hows' counts."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from taxpose_cli.dataset import DatasetWriter, partial_path
    from taxpose_cli.errors import atomic_write

    progress_file = Path(str(partial_path(out)) + ".progress.json")
    writer = DatasetWriter(out, task=info.task, phase=info.phase, generator=generator, seed=info.seed,
                           goal_names=info.goal_names, resume=not restart)
    done = {"inputs": 0, "steps": 0, "how": {}}
    if len(writer) and progress_file.is_file():
        done = json.loads(progress_file.read_text())
    skip = len(writer) - done["steps"]  # steps of the input cut short that are on disk already
    bar = Progress(TextColumn("[bold]expert"), BarColumn(), MofNCompleteColumn(), console=Console(stderr=True))
    with writer, bar:
        task = bar.add_task("demos", total=total, completed=done["inputs"])
        for i in range(done["inputs"], total):
            demos, hows = jobs(i)
            for d in demos[skip:]:
                writer.append(d)
            skip = 0
            for h in hows:
                done["how"][h] = done["how"].get(h, 0) + 1
            done["inputs"], done["steps"] = i + 1, len(writer)
            with atomic_write(progress_file) as tmp:
                tmp.write_text(json.dumps(done))
            bar.update(task, advance=1)
    progress_file.unlink(missing_ok=True)
    return done


def trajectories(
    data: Path = typer.Argument(..., help="HDF5 demos (with their goal transforms)."),
    out: Path = typer.Option(..., "--out", "-o", help="The step demos' HDF5 dataset."),
    step_m: float = typer.Option(0.05, "--step-m", help="Most centroid travel of one step (m)."),
    step_deg: float = typer.Option(10.0, "--step-deg", help="Most rotation of one step (degrees)."),
    max_checks: int = typer.Option(20_000, "--max-checks", help="Collision checks the planner may spend per plan."),
    voxel: float = typer.Option(0.02, "--voxel", help="Reconstruction grid of the clouds (m)."),
    seed: int = typer.Option(0, "--seed", help="Planner seed."),
    turn: str = typer.Option("planned", "--turn", help=TURN_HELP),
    shard: Optional[str] = typer.Option(None, "--shard", help="I/N: plan only the I-th of N contiguous blocks of "
                                                                "the demos; `taxpose data merge` of the N outputs "
                                                                "in order hold the unsharded run's steps."),
    restart: bool = typer.Option(False, "--restart", help="Start over instead of resuming OUT.partial."),
):
    """Expert trajectories (OMPL, as `taxpose plan`) from each demo's start to its goal, cut into steps: the
    training data of E2E BC, and of DAgger's first round.

    Example: taxpose data trajectories data/partnet/all.h5 -o data/partnet/all_steps.h5
    """
    from taxpose_cli.dataset import Dataset, shard_block
    from taxpose_cli.errors import TaxposeError
    from taxpose_cli.imitation import trajectory_demos

    s = _settings(step_m, step_deg, max_checks, voxel, seed, turn)
    if out.exists():
        raise TaxposeError(out, "exists: remove it first")
    source = Dataset(data)
    block = shard_block(shard, len(source)) if shard is not None else range(len(source))
    generator = {"expert": "ompl-se3", "source": str(data), "source_generator": source.info.generator,
                 **{k: v for k, v in vars(s).items()}, **({"shard": shard} if shard is not None else {})}

    def job(j):
        i = block[j]
        demo = source[i]
        steps, how = trajectory_demos(demo, s)
        for d in steps:
            d.seed = i
        return steps, [how]

    done = _write(out, source.info, len(block), generator, job, restart)
    typer.echo(f"wrote {out}: {done['steps']} steps of {done['inputs']} demos (expert: {done['how']})", err=True)


def dagger(
    data: Path = typer.Argument(..., help="HDF5 demos (with their goal transforms): where the rollouts start."),
    model: Path = typer.Option(..., "--model", "-m", help="The current step policy (model.pt of `taxpose train`)."),
    out: Path = typer.Option(..., "--out", "-o", help="The relabelled states' HDF5 dataset."),
    steps: Optional[Path] = typer.Option(None, "--steps", help="Step demos to aggregate with (the earlier rounds'); "
                                                              "they are copied into OUT first."),
    states: int = typer.Option(8, "--states", help="Visited states relabelled per rollout (evenly spread)."),
    demos: int = typer.Option(0, "--demos", help="Roll out from this many of the demos, evenly spread (0: all); "
                                                 "the expert plans once per relabelled state, the round's cost."),
    step_m: float = typer.Option(0.05, "--step-m", help="Most centroid travel of one expert step (m)."),
    step_deg: float = typer.Option(10.0, "--step-deg", help="Most rotation of one expert step (degrees)."),
    max_checks: int = typer.Option(20_000, "--max-checks", help="Collision checks the planner may spend per plan."),
    voxel: float = typer.Option(0.02, "--voxel", help="Reconstruction grid of the clouds (m)."),
    seed: int = typer.Option(0, "--seed", help="Planner and downsampling seed."),
    turn: str = typer.Option("planned", "--turn", help=TURN_HELP),
    device: str = typer.Option("auto", "--device", help="Where the policy runs: auto, cpu or cuda."),
    shard: Optional[str] = typer.Option(None, "--shard", help="I/N: roll out only the I-th of N contiguous blocks "
                                                                "of the starts (shard 0 also copies --steps); "
                                                                "`taxpose data merge` of the N outputs in order "
                                                                "holds the unsharded run's steps."),
    restart: bool = typer.Option(False, "--restart", help="Start over instead of resuming OUT.partial."),
):
    """One DAgger round: roll the policy out from each demo's start, label the states it visits with the
    expert's step from there, and write them (after --steps, the aggregate) for the next round's training.

    Example: taxpose data dagger data/partnet/all.h5 -m runs/pm_bc/model.pt --steps all_steps.h5 -o agg1.h5
    """
    import numpy as np

    from taxpose_cli.dataset import Dataset, parse_shard, read_info, shard_block
    from taxpose_cli.errors import TaxposeError
    from taxpose_cli.imitation import relabel
    from taxpose_cli.inference import Predictor

    s = _settings(step_m, step_deg, max_checks, voxel, seed, turn)
    if out.exists():
        raise TaxposeError(out, "exists: remove it first")
    if states < 1:
        raise TaxposeError("--states", f"{states}; expected ≥ 1")
    if demos < 0:
        raise TaxposeError("--demos", f"{demos}; expected ≥ 0 (0: all)")
    source = Dataset(data)
    starts = list(range(len(source)))
    if 0 < demos < len(source):
        starts = sorted({int(round(x)) for x in np.linspace(0, len(source) - 1, demos)})
    first, round_demos = True, len(starts)
    if shard is not None:  # blocks of the starts, the earlier steps in the first: merged in order, the shards are
        block = shard_block(shard, len(starts))  # the unsharded aggregate (rollouts are seeded per start)
        starts, first = [starts[j] for j in block], parse_shard(shard)[0] == 0  # not block.start: empty blocks
    policy = Predictor(model, device, "auto", seed)
    if policy.cfg.policy.max_steps < 1:
        raise TaxposeError(model, "is not a step policy (policy.max_steps = 0)")
    earlier = Dataset(steps) if steps is not None and first else None  # loaded only where it is copied
    if steps is not None:  # every shard checks its task
        task = (earlier.info if earlier is not None else read_info(steps)).task
        if task != source.info.task:
            raise TaxposeError(steps, f"is of task {task}, not {source.info.task}")
    generator = {"expert": "ompl-se3", "dagger_policy": str(model), "source": str(data),
                 "aggregated": str(steps) if steps else None, "states": states, "demos": round_demos, **vars(s),
                 **({"shard": shard} if shard is not None else {})}
    names = source.info.goal_names
    n_before = len(earlier) if earlier is not None else 0

    def job(i):
        if i < n_before:  # the aggregate's earlier step demos first, one "input" each
            return [earlier[i]], []
        k = starts[i - n_before]
        demo = source[k]
        goal = policy.goal_index(names[demo.goal] if names and demo.goal >= 0 else None, f"{data} demo {k}")
        visited = [np.eye(4)]
        policy.rollout(np.asarray(demo.action_points, np.float64), np.asarray(demo.anchor_points, np.float64), goal,
                       visited)
        pick = sorted({int(round(x)) for x in np.linspace(0, len(visited) - 1, min(states, len(visited)))})
        demos, hows = relabel(demo, [visited[j] for j in pick], s)
        for d in demos:
            d.seed = k
        return demos, hows

    # the job's inputs: the earlier steps, then the rollouts' demos
    done = _write(out, source.info, n_before + len(starts), generator, job, restart)
    typer.echo(f"wrote {out}: {done['steps']} step demos ({n_before} aggregated; expert: {done['how']})", err=True)
