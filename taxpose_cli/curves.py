"""Validation curves of several training runs side by side (e.g. with and without pretraining, Table 7).

Reads each run's ``metrics.jsonl`` (``taxpose train -o RUN``), draws its validation rotation and
translation errors against training steps (or, ``--x time``, against the wall-clock minutes since the run
started: its records' ``elapsed_s``) into one PNG, and prints a Markdown table of the errors at the
validation steps the runs share (optionally written as JSON). A benchmark helper, not a subcommand::

    python -m taxpose_cli.curves "no pretraining=runs/mug_place" "pretrained=runs/mug_place_pre" \\
        -o docs/place_curves.png --json results/place_curves.json --max-step 1000
    python -m taxpose_cli.curves "old recipe=runs/mug_place" "new recipe=runs/mug_place_fast" --x time -o t.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from taxpose_cli.errors import TaxposeError, atomic_write
from taxpose_cli.runtime import read_metrics

# (key in metrics.jsonl, axis label, scale to the plotted unit); the `fit_*` keys when a run had no --val
METRICS = (("val_rot_err_deg", "rotation error (°)", 1.0), ("val_trans_err_m", "translation error (cm)", 100.0))


def read_curves(run: Path, max_step: int | None = None) -> dict[str, dict[int, float]]:
    """{metric: {step: value}} of a run's validation lines (``val_*``, else ``fit_*``)."""
    path = run / "metrics.jsonl" if run.is_dir() else run
    curves: dict[str, dict[int, float]] = {key: {} for key, _, _ in METRICS}
    elapsed: dict[int, float] = {}
    for record in read_metrics(path):
        step = int(record.get("step", -1))
        if max_step is not None and step > max_step:
            continue
        for key, _, _ in METRICS:
            value = record.get(key, record.get(key.replace("val_", "fit_")))
            if value is not None:
                curves[key][step] = float(value)
                if "elapsed_s" in record:
                    elapsed[step] = float(record["elapsed_s"])
    if not curves[METRICS[0][0]]:
        raise TaxposeError(path, "no validation lines (val_rot_err_deg) in it")
    if elapsed:
        curves[ELAPSED] = elapsed
    return curves


ELAPSED = "elapsed_s"  # {step: seconds since the run started} of the validation lines that have it


def shared_table(runs: dict[str, dict[str, dict[int, float]]]) -> dict:
    """The errors of every run at the validation steps all runs have: {"steps": [...], label: {metric: [...]}}
    (and each run's "elapsed_min" there, where its lines have the clock)."""
    steps = sorted(set.intersection(*(set(c[METRICS[0][0]]) for c in runs.values())))
    table: dict = {"steps": steps}
    for label, c in runs.items():
        table[label] = {key: [c[key][s] for s in steps] for key, _, _ in METRICS}
        if all(s in c.get(ELAPSED, {}) for s in steps):
            table[label]["elapsed_min"] = [c[ELAPSED][s] / 60 for s in steps]
    return table


def check_time_axis(runs: dict[str, dict[str, dict[int, float]]], paths: dict[str, str]) -> None:
    for label, c in runs.items():
        if set(c.get(ELAPSED, {})) != set(c[METRICS[0][0]]):
            raise TaxposeError(paths[label], "--x time: its validation lines lack elapsed_s (a run from before "
                                             "the clock was logged)")


def draw(runs: dict[str, dict[str, dict[int, float]]], out: Path, title: str | None = None, x: str = "step") -> None:
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import FormatStrFormatter

    # past ten runs the default cycle repeats its colours: take them from tab20, and give the legend its own column
    many = len(runs) > 10
    colours = colormaps["tab20" if many else "tab10"].colors
    fig = Figure(figsize=(13.0 if many else 10.0, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    for i, (key, label, scale) in enumerate(METRICS):
        ax = fig.add_subplot(1, len(METRICS), i + 1)
        for j, (name, curves) in enumerate(runs.items()):
            steps = sorted(curves[key])
            xs = [curves[ELAPSED][s] / 60 for s in steps] if x == "time" else steps
            ax.plot(xs, [curves[key][s] * scale for s in steps], marker="o", markersize=3, label=name,
                    color=colours[j % len(colours)])
        ax.set_xlabel("wall-clock minutes since the run started" if x == "time" else "training step")
        ax.set_ylabel(label)
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(FormatStrFormatter("%g"))
        ax.grid(True, which="both", alpha=0.3)
        if not many:
            ax.legend()
    if many:
        fig.legend(*ax.get_legend_handles_labels(), loc="center right", fontsize="small")
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0.0, 0.0, 0.84, 1.0) if many else None)
    with atomic_write(out) as tmp:
        fig.savefig(tmp, format="png")


def markdown(table: dict) -> str:
    labels = [k for k in table if k != "steps"]
    head = "| step | " + " | ".join(f"{lab}: rot (°) / trans (cm)" for lab in labels) + " |"
    rows = [head, "|---" * (len(labels) + 1) + "|"]
    for j, step in enumerate(table["steps"]):
        cells = [f"{table[lab]['val_rot_err_deg'][j]:.1f} / {100 * table[lab]['val_trans_err_m'][j]:.1f}"
                 for lab in labels]
        rows.append(f"| {step} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m taxpose_cli.curves", description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="LABEL=RUN_DIR (a `taxpose train` run directory)")
    parser.add_argument("-o", "--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--json", type=Path, help="also write the shared-step table as JSON")
    parser.add_argument("--max-step", type=int, help="ignore validations after this step")
    parser.add_argument("--title")
    parser.add_argument("--x", choices=("step", "time"), default="step",
                        help="x axis: training steps, or wall-clock minutes (the runs' elapsed_s)")
    args = parser.parse_args(argv)
    try:
        runs, paths = {}, {}
        for item in args.runs:
            label, sep, run = item.partition("=")
            if not sep or not label or not run:
                raise TaxposeError(item, "expected LABEL=RUN_DIR")
            runs[label], paths[label] = read_curves(Path(run), args.max_step), run
        if args.x == "time":
            check_time_axis(runs, paths)
        table = shared_table(runs)
        draw(runs, args.out, args.title, args.x)
        if args.json:
            with atomic_write(args.json) as tmp:
                tmp.write_text(json.dumps({"runs": paths, **table}, indent=1) + "\n")
    except TaxposeError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(markdown(table))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
