"""`taxpose models`: the shipped models, what they were trained on and what they measured."""

from __future__ import annotations

import typer


def _describe(path) -> dict:
    """A shipped file's task, step, size and final validation errors, from the checkpoint itself."""
    from taxpose_cli.checkpoint import load_checkpoint

    ckpt = load_checkpoint(path)
    metrics = ckpt.get("metrics") or {}
    return {
        "file": path.name,
        "task": ckpt.get("task") or "",
        "size_mib": round(path.stat().st_size / 2**20, 1),
        "step": int(ckpt.get("step", 0)),
        "validation": {k: float(v) for k, v in metrics.items() if k.startswith("val_")},
    }


def shipped_models() -> list[dict]:
    """Every model in the models folder, with the notes of its ``models.json`` entry (trained_on, benchmark)."""
    import json

    from taxpose_cli.checkpoint import models_dir
    from taxpose_cli.errors import TaxposeError

    folder = models_dir()
    notes_file = folder / "models.json"
    try:
        notes = json.loads(notes_file.read_text()) if notes_file.is_file() else {}
    except json.JSONDecodeError as err:
        raise TaxposeError(notes_file, f"not valid JSON ({err.msg} at line {err.lineno})") from None
    return [{**_describe(p), **notes.get(p.name, {})} for p in sorted(folder.glob("*.pt"))]


def models(json_out: bool = typer.Option(False, "--json", help="Print JSON instead of a table.")):
    """List the shipped models (found by `predict --task T` and `eval`): task, file, size, training, figures.

    They live in the package taxpose_models (data/models/ of a checkout), or in $TAXPOSE_MODELS.
    Example: taxpose models --json | jq '.[].task'
    """
    import json

    from rich.console import Console
    from rich.table import Table

    from taxpose_cli.checkpoint import models_dir

    found = shipped_models()
    if json_out:
        typer.echo(json.dumps(found, indent=2))
        return
    console = Console()
    if not found:
        console.print(f"no shipped models in {models_dir()}")
        return
    table = Table(title=f"shipped models ({models_dir()})", show_lines=True)
    for col in ("task", "file", "MiB", "trained on", "validation", "benchmark"):
        table.add_column(col, overflow="fold")
    for m in found:
        val = ", ".join(f"{k.removeprefix('val_')} {v:.3g}" for k, v in m["validation"].items() if "median" not in k)
        bench = m.get("benchmark") or {}
        figures = "; ".join(
            f"{pose}: " + " / ".join(f"{bench[pose][k]:.2f}" for k in ("grasp", "place", "overall") if k in bench[pose])
            for pose in ("upright", "arbitrary") if pose in bench
        )
        if figures:
            figures += f" (grasp / place / overall; {bench.get('measured', '')}; protocol: {bench.get('protocol', '?')})"
        table.add_row(m["task"], m["file"], f"{m['size_mib']:.1f}", m.get("trained_on", ""),
                      f"step {m['step']}: {val}", figures)
    console.print(table)
