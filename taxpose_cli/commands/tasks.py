"""`taxpose tasks`: the installed task plugins and their tasks."""

from __future__ import annotations

import typer


def tasks(json_out: bool = typer.Option(False, "--json", help="Print JSON instead of a table.")):
    """List the installed task plugins (entry-point group `taxpose.tasks`) with their versions.

    Example: taxpose tasks
    """
    import json

    from rich.console import Console
    from rich.table import Table

    from taxpose_cli.plugins import load_plugins

    plugins = load_plugins()
    if json_out:
        typer.echo(json.dumps([{"plugin": p.name, "version": p.version, "description": p.description,
                                "tasks": [{"name": t.name, "action": t.action, "anchor": t.anchor,
                                           "goals": list(t.goals), "description": t.description}
                                          for t in p.tasks]} for p in plugins], indent=2))
        return
    console = Console()
    if not plugins:
        console.print("no task plugins installed (they register under the entry-point group 'taxpose.tasks')")
        return
    table = Table(title="taxpose task plugins")
    for col in ("plugin", "version", "task", "action → anchor", "description"):
        table.add_column(col)
    for p in plugins:
        for i, t in enumerate(p.tasks):
            table.add_row(p.name if i == 0 else "", p.version if i == 0 else "", t.name,
                          f"{t.action} → {t.anchor}", t.description)
    console.print(table)
