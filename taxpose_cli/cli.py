"""The `taxpose` command: one Typer app composed of one module per subcommand.

Heavy libraries (torch, open3d, h5py) are imported inside the command bodies so that
``taxpose --help`` is instant. Every :class:`~taxpose_cli.errors.TaxposeError` becomes a
one-line message on stderr and exit code 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import warnings

import typer

from taxpose_cli import __version__
from taxpose_cli.commands import data as data_cmd
from taxpose_cli.commands import export as export_cmd
from taxpose_cli.commands import models as models_cmd
from taxpose_cli.commands import plan as plan_cmd
from taxpose_cli.commands import predict as predict_cmd
from taxpose_cli.commands import pretrain as pretrain_cmd
from taxpose_cli.commands import segment as segment_cmd
from taxpose_cli.commands import tasks as tasks_cmd
from taxpose_cli.commands import train as train_cmd
from taxpose_cli.commands.plugin_hooks import HookAwareGroup
from taxpose_cli.errors import TaxposeError


class _Group(HookAwareGroup):
    """The root group: mounts plugin commands (`eval`) and turns a TaxposeError raised anywhere in a
    command into one line on stderr and its exit code."""

    hooks = ("eval",)

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except TaxposeError as err:
            if _state["debug"]:
                raise
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(err.exit_code) from None


app = typer.Typer(
    name="taxpose",
    cls=_Group,
    help="Learn task-specific cross-poses (TAX-Pose) from a few demonstrations and predict them.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    rich_markup_mode=None,  # help text is shown as written: "[default: ...]" and "[data/models/...]" survive
)

_state = {"debug": False}


def _version(value: bool):
    if value:
        typer.echo(f"taxpose {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks instead of one-line errors."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
):
    _state["debug"] = debug


app.command("tasks")(tasks_cmd.tasks)
app.command("models")(models_cmd.models)
app.add_typer(data_cmd.app, name="data")
app.command("pretrain")(pretrain_cmd.pretrain)
app.command("train")(train_cmd.train)
app.command("segment")(segment_cmd.segment)
app.command("predict")(predict_cmd.predict)
app.command("plan")(plan_cmd.plan)
app.command("export")(export_cmd.export)


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """Warnings as one line on stderr ("warning: ..."), without source lines."""
    typer.echo(f"warning: {message}", err=True)


def main() -> None:
    """Entry point of the `taxpose` console script."""
    from taxpose_cli.memory import keep_freed_memory

    warnings.showwarning = _show_warning
    keep_freed_memory()
    app()


if __name__ == "__main__":
    main()
