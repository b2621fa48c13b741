"""Time to the bar of a finished (or stopped) training run: when did it first reach an accuracy?

Reads the run's ``metrics.jsonl`` (``taxpose train -o RUN``; every record carries ``elapsed_s``, the
wall-clock seconds since the run started, accumulated over resumes) and reports the first validation that
meets ``--until`` (the expression of ``taxpose train --until``), its step, its elapsed minutes and the mean
and median errors there.

With ``--eval-cmd`` the bar is a task-level check instead: the command is run on the run's checkpoints
(``checkpoints/step_*.pt``) in step order, only those whose validation meets ``--until`` when that is given
too, until the number at ``--success-key`` (dotted) of the JSON it writes reaches ``--min``. ``{ckpt}``,
``{out}`` and ``{step}`` in the command are replaced by the checkpoint, the JSON file to write and the step;
it is split like a shell line but run without a shell. The reported time is the checkpoint's elapsed time
plus the wall-clock time of every evaluation run so far, the failed ones included: checking the bar is
part of the time to it. A benchmark helper, not a subcommand::

    python -m taxpose_cli.time_to_bar runs/mug_place --until 'val_rot_err_deg<=8 and val_trans_err_m<=0.03'
    python -m taxpose_cli.time_to_bar runs/mug_place --until 'val_rot_err_deg<=10' \\
        --eval-cmd 'taxpose eval ndf --object mug --trials 50 --no-executed --place-model {ckpt} -o {out}' \\
        --success-key place --min 0.95

Exit codes: 0 the bar was met (a line and, with ``--json``, a JSON report), 1 never met, 2 an error.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

from taxpose_cli.errors import TaxposeError, atomic_write
from taxpose_cli.runtime import read_metrics
from taxpose_cli.stopping import METRIC_SUFFIXES, metric_names, parse_until


def validations(run: Path) -> tuple[str, list[dict]]:
    """("val" or "fit", the validation records of a run in step order, the last one kept per step)."""
    path = run / "metrics.jsonl"
    by_step: dict[int, dict] = {}
    prefix = None
    for record in read_metrics(path):
        for p in ("val", "fit"):
            if f"{p}_{METRIC_SUFFIXES[0]}" in record:
                if prefix is not None and p != prefix:
                    raise TaxposeError(path, "holds both val_* and fit_* validation lines")
                prefix = p
                by_step[int(record["step"])] = record
    if prefix is None:
        raise TaxposeError(path, "no validation lines in it")
    return prefix, [by_step[s] for s in sorted(by_step)]


def _errors(record: dict, prefix: str) -> dict:
    return {k: record[k] for k in metric_names(prefix) if k in record}


def _lookup(data, key: str, where: Path):
    """The number at a dotted key; a part may itself hold dots (``place_at.0.02``: the key ``0.02``)."""
    value, rest = data, key
    while rest:
        if not isinstance(value, dict):
            raise TaxposeError(where, f"no {key!r} in the evaluation's JSON")
        parts = rest.split(".")
        for n in range(len(parts), 0, -1):  # the longest part that the dict has
            part = ".".join(parts[:n])
            if part in value:
                value, rest = value[part], ".".join(parts[n:])
                break
        else:
            raise TaxposeError(where, f"no {key!r} in the evaluation's JSON")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TaxposeError(where, f"{key!r} is {value!r}, not a number")
    return float(value)


def checkpoints(run: Path) -> list[tuple[int, Path]]:
    """The run's step checkpoints in step order."""
    found = []
    for p in (run / "checkpoints").glob("step_*.pt"):
        m = re.fullmatch(r"step_(\d+)\.pt", p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


def by_validation(run: Path, until: str) -> dict:
    prefix, records = validations(run)
    cond = parse_until(until, metric_names(prefix))
    for r in records:
        if cond(r):
            if "elapsed_s" not in r:
                raise TaxposeError(run / "metrics.jsonl", "its lines lack elapsed_s (a run from before the clock "
                                                          "was logged)")
            return {"run": str(run), "until": until, "met": True, "step": int(r["step"]),
                    "elapsed_min": r["elapsed_s"] / 60, "minutes": r["elapsed_s"] / 60, **_errors(r, prefix)}
    return {"run": str(run), "until": until, "met": False, "validations": len(records)}


def by_evaluation(run: Path, cmd: str, key: str, minimum: float, until: str | None) -> dict:
    from taxpose_cli.checkpoint import load_checkpoint

    try:
        template = shlex.split(cmd)
    except ValueError as err:
        raise TaxposeError("--eval-cmd", str(err)) from None
    if not template or not any("{ckpt}" in a for a in template) or not any("{out}" in a for a in template):
        raise TaxposeError("--eval-cmd", "must name the checkpoint {ckpt} and the JSON to write {out}")
    prefix, records = validations(run)
    at = {int(r["step"]): r for r in records}
    cond = parse_until(until, metric_names(prefix)) if until else None
    found = checkpoints(run)
    if not found:
        raise TaxposeError(run / "checkpoints", "no step_*.pt checkpoints")
    candidates = [(s, p) for s, p in found if cond is None or (s in at and cond(at[s]))]
    out_dir = run / "time_to_bar"
    evaluations, spent = [], 0.0
    for step, ckpt in candidates:
        out = out_dir / f"eval_{step:06d}.json"
        out.unlink(missing_ok=True)
        args = [a.replace("{ckpt}", str(ckpt)).replace("{out}", str(out)).replace("{step}", str(step))
                for a in template]
        out_dir.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        try:
            done = subprocess.run(args, capture_output=True, text=True)
        except OSError as err:
            raise TaxposeError("--eval-cmd", f"cannot run {args[0]!r}: {err.strerror}") from None
        cost = time.perf_counter() - t0
        spent += cost
        if done.returncode != 0:
            last = (done.stderr.strip().splitlines() or ["(no message)"])[-1]
            raise TaxposeError("--eval-cmd", f"exited {done.returncode} on {ckpt.name}: {last}")
        if not out.is_file():
            raise TaxposeError("--eval-cmd", f"wrote no {out} for {ckpt.name}")
        try:
            value = _lookup(json.loads(out.read_text()), key, out)
        except json.JSONDecodeError:
            raise TaxposeError(out, "is not JSON") from None
        evaluations.append({"step": step, key: value, "eval_s": cost})
        if value >= minimum:
            trained = float(load_checkpoint(ckpt).get("elapsed_s", at.get(step, {}).get("elapsed_s", float("nan"))))
            if trained != trained:
                raise TaxposeError(ckpt, "records no elapsed_s (a run from before the clock was logged)")
            return {"run": str(run), "until": until, "success_key": key, "min": minimum, "met": True,
                    "step": step, "checkpoint": str(ckpt), key: value, "train_min": trained / 60,
                    "eval_min": spent / 60, "minutes": (trained + spent) / 60,
                    **_errors(at.get(step, {}), prefix), "evaluations": evaluations}
    return {"run": str(run), "until": until, "success_key": key, "min": minimum, "met": False,
            "eval_min": spent / 60, "evaluations": evaluations}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m taxpose_cli.time_to_bar", description=__doc__.split("\n")[0])
    parser.add_argument("run", type=Path, help="a `taxpose train` run directory")
    parser.add_argument("--until", help="validation bar, e.g. 'val_rot_err_deg<=8 and val_trans_err_m<=0.03'")
    parser.add_argument("--eval-cmd", help="task-level check per checkpoint, with {ckpt}, {out} (and {step})")
    parser.add_argument("--success-key", default="place", help="dotted key of the number in the command's JSON")
    parser.add_argument("--min", type=float, default=0.95, dest="minimum", help="the bar for that number")
    parser.add_argument("--json", type=Path, help="also write the report as JSON")
    args = parser.parse_args(argv)
    try:
        if args.eval_cmd:
            report = by_evaluation(args.run, args.eval_cmd, args.success_key, args.minimum, args.until)
        elif args.until:
            report = by_validation(args.run, args.until)
        else:
            raise TaxposeError(None, "give --until, --eval-cmd, or both")
        if args.json:
            with atomic_write(args.json) as tmp:
                tmp.write_text(json.dumps(report, indent=1) + "\n")
    except TaxposeError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if not report["met"]:
        tried = f"{len(report['evaluations'])} evaluations" if "evaluations" in report else \
            f"{report['validations']} validations"
        print(f"{args.run}: bar not met ({tried})")
        return 1
    errors = " ".join(f"{k} {v:.4g}" for k, v in report.items() if k.split("_", 1)[-1] in METRIC_SUFFIXES)
    extra = (f" ({report['train_min']:.2f} training + {report['eval_min']:.2f} evaluating, "
             f"{args.success_key} {report[args.success_key]:.3g})") if args.eval_cmd else ""
    print(f"{args.run}: bar met at step {report['step']} after {report['minutes']:.2f} min{extra}; {errors}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
