"""Commands that task plugins supply: `taxpose data generate|objects <plugin>` and `taxpose eval <plugin>`.

A plugin offers a command by naming a Typer-style function in ``TaskPlugin.hooks`` under ``"generate"``,
``"objects"`` (both under ``taxpose data``) or ``"eval"``. These groups list their subcommands lazily from the
installed plugins, and a group with no plugin behind it does not appear at all.
"""

from __future__ import annotations

import re

import typer
from typer.core import TyperGroup

_COMMAND_LINE = re.compile(r"^\s+(taxpose|torchrun|make|python)\b")


def keep_examples(cmd):
    """Mark each help paragraph that holds indented command lines (an "Examples:" block) with click's
    no-rewrap marker ``\\b``, so that ``--help`` shows one example a line; returns ``cmd``."""
    if cmd is not None and cmd.help and "\b" not in cmd.help:
        paragraphs = re.split(r"\n\s*\n", cmd.help)
        cmd.help = "\n\n".join(
            "\b\n" + par if any(_COMMAND_LINE.match(line) for line in par.splitlines()) else par
            for par in paragraphs
        )
    return cmd

HOOK_HELP = {
    "generate": "Generate a task's HDF5 dataset (demos or test pairs).",
    "eval": "Evaluate models on a task's benchmark.",
    "objects": "Describe a task's object instances and their splits.",
}


def plugins_with(hook: str) -> dict:
    from taxpose_cli.plugins import load_plugins

    return {p.name: p for p in load_plugins() if hook in p.hooks}


class PluginHookGroup(TyperGroup):
    """A click group whose subcommands are the installed plugins' ``hook`` functions."""

    def __init__(self, hook: str):
        super().__init__(name=hook, help=HOOK_HELP[hook], no_args_is_help=True)
        self.hook = hook

    def list_commands(self, ctx) -> list[str]:
        return sorted(plugins_with(self.hook))

    def get_command(self, ctx, name: str):
        plugin = plugins_with(self.hook).get(name)
        if plugin is None:
            return None
        sub = typer.Typer(add_completion=False, rich_markup_mode=None)
        sub.command(name, help=plugin.hooks[self.hook].__doc__ or plugin.description)(plugin.hooks[self.hook])
        return keep_examples(typer.main.get_command(sub))


class HookAwareGroup(TyperGroup):
    """A group that adds a :class:`PluginHookGroup` for each hook that some installed plugin offers."""

    hooks: tuple[str, ...] = ()

    def list_commands(self, ctx) -> list[str]:
        return super().list_commands(ctx) + [h for h in self.hooks if plugins_with(h)]

    def get_command(self, ctx, name: str):
        if name in self.hooks and plugins_with(name):
            return PluginHookGroup(name)
        return keep_examples(super().get_command(ctx, name))


class DataGroup(HookAwareGroup):
    hooks = ("generate", "objects")
