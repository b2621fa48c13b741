"""Task plugins, found only through the ``taxpose.tasks`` entry-point group.

A plugin is a Python package (under ``plugins/`` in this repository, or anywhere else) that
declares, in its own packaging metadata::

    [options.entry_points]
    taxpose.tasks =
        ndf = taxpose_ndf:plugin

The entry point names a :class:`TaskPlugin` instance. The core never imports a task module
directly; a plugin that fails to load is reported as a warning that names it, and the CLI goes on.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Callable

ENTRY_POINT_GROUP = "taxpose.tasks"


@dataclass
class Task:
    """One task: a pair of object roles and the settings a model for it trains with.

    ``train_defaults`` are dotted overrides of :class:`taxpose_cli.config.TrainConfig`
    (e.g. ``{"model.weight_norm": "softmax", "sample.anchor_rotation": "yaw"}``) applied
    before the user's config file and ``--set`` options.
    """

    name: str  # globally unique, "<plugin>.<task>", e.g. "ndf.mug_place"
    description: str
    action: str  # the action object's category, e.g. "mug"
    anchor: str  # the anchor object's category, e.g. "rack"
    train_defaults: dict[str, Any] = field(default_factory=dict)
    goals: tuple[str, ...] = ()  # goal names of a goal-conditioned task, in one-hot order


@dataclass
class Category:
    """An object category a plugin can sample clouds of, for embedding pretraining (App. E.2).

    ``instances(split)`` lists instance ids ("train" / "test"); ``sample_cloud(instance, rng)``
    returns one observed cloud (K, 3) in metres of that instance, as the task would see it.
    """

    name: str
    description: str
    instances: Callable[[str], list[str]]
    sample_cloud: Callable[[str, Any], Any]


@dataclass
class TaskPlugin:
    """What an entry point of the ``taxpose.tasks`` group points at."""

    name: str
    version: str
    description: str
    tasks: list[Task]
    categories: list[Category] = field(default_factory=list)
    # Optional hooks that later subcommands look up by name (e.g. "generate", "evaluate").
    hooks: dict[str, Callable[..., Any]] = field(default_factory=dict)


_extra: list[TaskPlugin] = []  # plugins registered at run time (tests, notebooks)


def register(plugin: TaskPlugin) -> None:
    """Register a plugin without packaging metadata (used by tests and interactive sessions)."""
    unregister(plugin.name)
    _extra.append(plugin)


def unregister(name: str) -> None:
    _extra[:] = [p for p in _extra if p.name != name]


def load_plugins() -> list[TaskPlugin]:
    """All installed plugins; one that fails to load gives a warning naming it, never a crash."""
    found: list[TaskPlugin] = []
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            plugin = ep.load()
            if callable(plugin) and not isinstance(plugin, TaskPlugin):
                plugin = plugin()
            if not isinstance(plugin, TaskPlugin):
                raise TypeError(f"entry point gives {type(plugin).__name__}, not a TaskPlugin")
        except Exception as err:  # a broken plugin must not take the CLI down
            warnings.warn(f"taxpose: task plugin {ep.name!r} ({ep.value}) failed to load: {err}", stacklevel=2)
            continue
        found.append(plugin)
    names = {p.name for p in _extra}
    return [p for p in found if p.name not in names] + list(_extra)


def all_tasks() -> dict[str, tuple[TaskPlugin, Task]]:
    return {t.name: (p, t) for p in load_plugins() for t in p.tasks}


def all_categories() -> dict[str, tuple[TaskPlugin, Category]]:
    return {c.name: (p, c) for p in load_plugins() for c in p.categories}


def find_task(name: str) -> tuple[TaskPlugin, Task] | None:
    return all_tasks().get(name)
