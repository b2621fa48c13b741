"""PartNet-Mobility object placement (TAX-Pose App. F.2, G.2): put a small Ravens object in, on, left of or
right of a piece of articulated furniture.

Tasks: ``partnet.in``, ``partnet.on``, ``partnet.left``, ``partnet.right`` (one model per goal) and
``partnet.gc`` (one goal-conditioned model, goals in, on, left, right). Commands:
``taxpose data generate partnet`` (demos / test pairs) and ``taxpose eval partnet`` (Table 9 – 14 metrics).
Anchors are procedural furniture in PartNet-Mobility's layout, or the real dataset (``--objects DIR``).

Importing this package is cheap: every heavy module is imported inside the functions that use it.
"""

from __future__ import annotations

from taxpose_cli.plugins import Category, Task, TaskPlugin
from taxpose_partnet.evaluate import evaluate  # these two import only typer at module level
from taxpose_partnet.generate import generate
from taxpose_partnet.version import __version__

GOALS = ("in", "on", "left", "right")  # one-hot order of partnet.gc (the reference codes in 0, top 1, left 2, right 3)

# The reference's recipe (App. F.2 / its configs): batch 16, Adam lr 1e-4 with weight decay 1e-4. Demos store
# the action at a random start and the anchor already yawed within ±22.5° (the generator's --anchor-yaw), so
# the sampler adds no rotation: the action keeps its identity orientation, as in the reference, and no
# translation is needed (the pair is re-centred on the action anyway). 200 action and 1800 anchor points, as the
# reference samples them.
TRAIN_DEFAULTS = {
    "sample.action_points": 200,
    "sample.anchor_points": 1800,
    "sample.action_rotation": "none",
    "sample.action_max_translation": 0.0,
    "sample.anchor_rotation": "none",
    "sample.anchor_max_translation": 0.0,
    "train.batch_size": 16,
    "train.lr": 1e-4,
    "train.weight_decay": 1e-4,
}


def _furniture_instances(split: str) -> list[str]:
    from taxpose_partnet.mobility import Library

    return Library().ids(split)


def _furniture_cloud(instance: str, rng):
    from taxpose_partnet.demos import furniture_cloud

    return furniture_cloud(instance, rng)


def _action_instances(split: str) -> list[str]:
    from taxpose_partnet.action_objects import ACTION_OBJECTS

    return list(ACTION_OBJECTS)


def _action_cloud(instance: str, rng):
    from taxpose_partnet.action_objects import ACTION_OBJECTS, cloud

    return cloud(instance) * ACTION_OBJECTS[instance].random_scale(rng)


_TASKS = [Task(f"partnet.{g}", f"place a Ravens object {g} {'of ' if g in ('left', 'right') else ''}a piece of "
               "articulated furniture", "ravens", "furniture", dict(TRAIN_DEFAULTS)) for g in GOALS]
_TASKS.append(Task("partnet.gc", "goal-conditioned placement (in / on / left / right) of a Ravens object by "
                   "articulated furniture", "ravens", "furniture", dict(TRAIN_DEFAULTS), goals=GOALS))

plugin = TaskPlugin(
    name="partnet",
    version=__version__,
    description="PartNet-Mobility object placement: Ravens objects in / on / left / right of furniture",
    tasks=_TASKS,
    categories=[
        Category("partnet.furniture", "articulated furniture (8 categories), part opened, rendered",
                 _furniture_instances, _furniture_cloud),
        Category("partnet.ravens", "the Ravens action objects at scale 2 – 4", _action_instances, _action_cloud),
    ],
    hooks={"generate": generate, "eval": evaluate},
)
