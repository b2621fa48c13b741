"""`taxpose eval partnet`: goal-inference errors on unseen anchors, laid out as Tables 9 and 11 – 14.

Metrics (App. G.2.2), per test pair: E_t = ‖t_pred − t_gt‖ (metres) and E_R = the geodesic angle of
R_predᵀ R_gt (degrees; the appendix's extra ½ is a typo, see ``taxpose_cli.se3.rotation_error_deg``).

Averaging, as the paper's numbers show it: a cell is the mean over the pairs of one (goal, category); a
goal's average (Tables 11 – 14, "AVG") is the mean of its cells over categories; a category's entry in
Table 9 is the mean of its cells over goals; the overall average is the mean of the four goals' averages
(e.g. TAX-Pose: (11.74 + 4.45 + 6.02 + 4.33) / 4 = 6.64°, Table 9).
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from taxpose_cli.options import Device, Precision, device_option, hidden_alias, merge_alias, precision_option
from taxpose_partnet.generate import Goal

PAPER_ORDER = ("microwave", "dishwasher", "oven", "fridge", "table", "washingmachine", "safe", "drawer")


class Method(str, Enum):
    auto = "auto"
    taxpose = "taxpose"
    goal_flow = "goal-flow"
    e2e_bc = "e2e-bc"
    e2e_dagger = "e2e-dagger"
    traj_flow = "traj-flow"


def evaluate(
    model: Optional[list[Path]] = typer.Option(None, "--model", "-m",
                                               help="Checkpoint (model.pt of `taxpose train`); repeat it with one "
                                                    "per-goal model each to evaluate them together (each on its "
                                                    "goal's pairs) [the shipped data/models/partnet_gc.pt]."),
    data: Optional[Path] = typer.Option(None, "--data", help="HDF5 test pairs (`taxpose data generate partnet "
                                                            "--split test`); without it they are made here."),
    out: str = typer.Option("results.json", "--out", "-o", help="results.json path, or - for stdout."),
    method: Method = typer.Option(Method.auto, "--method", help="auto (from the checkpoint), taxpose, goal-flow, "
                                  "e2e-bc, e2e-dagger or traj-flow (step policies, rolled out to their final "
                                  "pose); other than auto, the checkpoint must be of it."),
    goal: Goal = typer.Option(Goal.all, "--goal", help="Without --data: the goal of the test pairs made here."),
    trials: int = typer.Option(250, "--trials", help="Without --data: test pairs to make, one trial each (over "
                                                     "every unseen instance × goal)."),
    num: Optional[int] = hidden_alias("--trials", "-n", "--num"),
    seed: int = typer.Option(0, "--seed", help="Seed of the test pairs made here and of the downsampling."),
    objects: Optional[Path] = typer.Option(None, "--objects", help="Without --data: anchors from a folder in "
                                                                 "PartNet-Mobility's layout."),
    workers: int = typer.Option(1, "--workers", help="Without --data: processes rendering the pairs."),
    device: Device = device_option(),
    precision: Precision = precision_option(),
):
    """Evaluate a model on unseen PartNet-Mobility anchors: E_R (°) and E_t (m) per category and goal.

    Examples:
      taxpose eval partnet --goal in                 (the shipped goal-conditioned model, pairs made here)
      taxpose eval partnet -m runs/pm_in/model.pt --data data/partnet/test_in.h5 -o results.json
      taxpose eval partnet -m runs/pm_gc/model.pt --goal all --trials 500 -o gc.json
      taxpose eval partnet -m runs/goal_flow/model.pt --method goal-flow --data test.h5
      taxpose eval partnet -m runs/pm_in/model.pt -m runs/pm_on/model.pt --data test.h5
    """
    import json
    import tempfile

    from taxpose_cli.checkpoint import load_checkpoint
    from taxpose_cli.errors import TaxposeError, atomic_write, check_writable

    method, goal, device, precision = method.value, goal.value, device.value, precision.value
    n = merge_alias(trials, 250, num, "-n/--num", "--trials")
    if out != "-":
        check_writable(out)  # now, not after the pairs are rendered and predicted
    if not model:
        from taxpose_cli.checkpoint import shipped_model

        model = [shipped_model("partnet.gc")]
        if not model[0].is_file():
            raise TaxposeError("--model", f"missing: no shipped model {model[0]}; give -m FILE")
    for path in model:
        load_checkpoint(path)  # refuse a bad checkpoint before rendering anything
    with tempfile.TemporaryDirectory() as tmp:
        if data is None:  # rendered before the model is built: forked workers never inherit torch's threads
            from taxpose_partnet.demos import Settings
            from taxpose_partnet.generate import write

            data = Path(tmp) / "pairs.h5"
            settings = Settings(goal=goal, split="test", n=n, seed=seed,
                                objects=str(objects.resolve()) if objects else None)
            write(data, settings, list(range(n)), workers)
        results = run([load_method(path, method, device, precision, seed) for path in model], data)
    results = {"seed": seed, **results}  # the downsampling's (and the pairs made here)
    if not results["results"]:
        raise TaxposeError(data, "no pair of the dataset matches the model's goal")
    print_tables(results)
    text = json.dumps(results, indent=2) + "\n"
    if out == "-":
        typer.echo(text, nl=False)
    else:
        with atomic_write(out) as tmp_path:
            tmp_path.write_text(text)


class _Method:
    """A loaded model behind one interface: ``predict(P_a, P_b, goal_name | None) -> (4, 4) numpy``."""

    def __init__(self, name, predict, goal_names, info, task, path=None):
        self.name, self.predict, self.goal_names, self.info, self.task = name, predict, goal_names, info, task
        self.path = path

    @property
    def only(self) -> str | None:
        """The one goal a per-goal model (task ``partnet.<goal>``) answers; None for a goal-conditioned one."""
        if self.goal_names or not self.task.startswith("partnet."):
            return None
        goal = self.task.split(".", 1)[1]
        return None if goal == "gc" else goal


def route(models: list[_Method]) -> dict:
    """Goal → the model that answers its pairs (key None: every goal). Several models must be per-goal
    ones of distinct goals of one method (TAX-Pose per goal, Table 9's first row)."""
    from taxpose_cli.errors import TaxposeError

    if len(models) == 1:
        return {models[0].only: models[0]}
    table = {}
    for m in models:
        if m.only is None:
            raise TaxposeError(m.path, f"answers every goal (task {m.task}); only per-goal models combine")
        if m.only in table:
            raise TaxposeError(m.path, f"is a second model for the goal {m.only!r}")
        if m.name != models[0].name:
            raise TaxposeError(m.path, f"is a {m.name} model; {models[0].path} is {models[0].name}")
        table[m.only] = m
    return table


def load_method(path: Path, method: str, device: str, precision: str, seed: int) -> _Method:
    """Load a checkpoint through the core's Predictor (it dispatches on ``model.method`` and rolls a step
    policy out); ``method`` other than "auto" must agree with the checkpoint (``policy.label`` names the step
    methods)."""
    from taxpose_cli.inference import Predictor
    from taxpose_cli.errors import TaxposeError
    from taxpose_cli.model import num_goals

    if method not in tuple(Method):
        raise TaxposeError("--method", f"{method!r}; expected one of {', '.join(m.value for m in Method)}")
    pr = Predictor(path, device, precision, seed)
    found = pr.cfg.policy.label or pr.cfg.model.method.replace("_", "-")
    if method != "auto" and method != found:
        raise TaxposeError(path, f"is a {found} checkpoint, not {method}")
    conditioned = num_goals(pr.cfg) > 0

    def predict(P_a, P_b, goal):
        g = pr.goal_index(goal) if conditioned else None
        return pr.pose(P_a, P_b, g)

    return _Method(found, predict, pr.goal_names if conditioned else [], pr.model_info, pr.model_info["task"], path)


def run(models: list[_Method], data: Path) -> dict:
    """Predict every pair of ``data`` and aggregate (the results.json object)."""
    import numpy as np
    import torch
    from rich.progress import Progress

    from taxpose_cli import se3
    from taxpose_cli.dataset import Dataset

    ds = Dataset(data)
    names = ds.info.goal_names
    file_goal = ds.info.generator.get("goal")
    table = route(models)
    records = []
    with Progress(transient=True) as bar:
        job = bar.add_task("eval", total=len(ds))
        for i, demo in enumerate(ds):
            bar.advance(job)
            goal = names[demo.goal] if names and demo.goal >= 0 else file_goal
            model = table.get(goal, table.get(None))
            if demo.transform is None or model is None:
                continue
            T = model.predict(demo.action_points, demo.anchor_points, goal if model.goal_names else None)
            T_gt, T_p = torch.as_tensor(demo.transform), torch.as_tensor(np.asarray(T))
            records.append({"index": i, "anchor_id": demo.anchor_id, "action_id": demo.action_id,
                            "category": demo.anchor_id.split("/", 1)[0] if "/" in demo.anchor_id else "unknown",
                            "goal": goal or "unknown",
                            "rot_err_deg": float(se3.rotation_error_deg(T_p[:3, :3], T_gt[:3, :3])),
                            "trans_err_m": float(se3.translation_error(T_p[:3, 3], T_gt[:3, 3])),
                            "transform": np.asarray(T).tolist()})
    if len(models) == 1:
        name, info = models[0].name, models[0].info
    else:
        name, info = f"{models[0].name} per goal", {g: m.info for g, m in table.items()}
    # the instances' split as the pairs were made: train (seen instances: validation pairs) or test (unseen)
    return {"method": name, "model": info, "data": str(data), "split": ds.info.generator.get("split"),
            "pairs": len(records),
            "metrics": {"rot_err_deg": "E_R: geodesic angle of R_pred^T R_gt, degrees",
                        "trans_err_m": "E_t: L2 distance of the translations, metres"},
            "averaging": "cell = mean over a (goal, category)'s pairs; per goal = mean of its cells over categories; "
                         "per category = mean of its cells over goals; average = mean of the per-goal averages",
            **aggregate(records), "results": records}


def _mean(rows: list[dict]) -> dict:
    return {k: sum(r[k] for r in rows) / len(rows) for k in ("rot_err_deg", "trans_err_m")}


def aggregate(records: list[dict]) -> dict:
    """Cells, per-goal, per-category and overall averages (see the module docstring) of per-pair records."""
    cells: dict[str, dict[str, dict]] = {}
    for r in records:
        cells.setdefault(r["goal"], {}).setdefault(r["category"], []).append(r)
    cell = {g: {c: {**_mean(rows), "pairs": len(rows)} for c, rows in cats.items()} for g, cats in cells.items()}
    per_goal = {g: {**_mean(list(cats.values())), "categories": cats} for g, cats in cell.items()}
    by_cat: dict[str, dict] = {}
    for g, cats in cell.items():
        for c, v in cats.items():
            by_cat.setdefault(c, {})[g] = v
    per_category = {c: {**_mean(list(goals.values())), "goals": goals} for c, goals in by_cat.items()}
    average = _mean([{k: v[k] for k in ("rot_err_deg", "trans_err_m")} for v in per_goal.values()]) if per_goal else {}
    return {"average": average, "per_goal": per_goal, "per_category": per_category}


def _ordered(cats) -> list[str]:
    return [c for c in PAPER_ORDER if c in cats] + sorted(c for c in cats if c not in PAPER_ORDER)


def print_tables(results: dict, console=None) -> None:
    """Tables 9 and 11 – 14 in one, transposed to fit a terminal: a row per category (the paper's order) and
    AVG; per goal the E_R / E_t columns of Tables 11 – 14; "all" (goals) the columns of Table 9."""
    from rich import box
    from rich.console import Console
    from rich.table import Table

    console = console or Console(stderr=True)
    goals = [g for g in ("in", "on", "left", "right") if g in results["per_goal"]]
    goals += sorted(set(results["per_goal"]) - set(goals))
    anchors = {"test": "unseen anchors", "train": "seen anchors"}.get(results.get("split"), "anchors")
    t = Table(title=f"{results['method']}: goal inference errors on {anchors}, {results['pairs']} pairs "
                    "(E_R °, E_t m)", box=box.SIMPLE_HEAD, padding=0)
    t.add_column("category", no_wrap=True, min_width=10)
    for g in [*goals, "all"]:
        t.add_column(f"{g}\nE_R", justify="right", no_wrap=True, width=6)
        t.add_column("\nE_t", justify="right", no_wrap=True, width=5)

    def cells(entry: dict | None) -> list[str]:
        return ["–", "–"] if entry is None else [f"{entry['rot_err_deg']:.1f}", f"{entry['trans_err_m']:.2f}"]

    per_cat = results["per_category"]
    for c in _ordered(per_cat):
        row = [x for g in goals for x in cells(per_cat[c]["goals"].get(g))]
        t.add_row("washer" if c == "washingmachine" else c, *row, *cells(per_cat[c]))
    t.add_section()
    t.add_row("AVG", *[x for g in goals for x in cells(results["per_goal"][g])], *cells(results["average"]),
              style="bold")
    console.print(t)
