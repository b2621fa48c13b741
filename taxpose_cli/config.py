"""Typed settings of a training run: dataclasses, a TOML/YAML file, and ``--set key=value``.

Resolution order: the dataclass defaults, then the task plugin's ``train_defaults``, then the
config file, then each ``--set``. Keys are dotted (``train.steps``, ``model.emb_dims``); an
unknown key or a value of the wrong type is rejected with a message naming it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from taxpose_cli.errors import TaxposeError
from taxpose_cli.losses import LossConfig
from taxpose_cli.model.goal_flow import GoalFlowConfig
from taxpose_cli.model.step_policy import PolicyConfig
from taxpose_cli.model.taxpose import ModelConfig

ROTATION_MODES = ("so3", "yaw", "tilt", "yaw_tilt", "none")
FLIP_AXES = ("flip_x", "flip_y", "flip_z")


@dataclass
class SampleConfig:
    """How each training sample is drawn from a demo (App. E.1; the authors' augmentation)."""

    num_points: int = 1024  # points per object after downsampling (N)
    action_points: int = 0  # points of the action cloud; 0 = num_points (PartNet-Mobility: 200)
    anchor_points: int = 0  # points of the anchor cloud; 0 = num_points (PartNet-Mobility: 1800)
    sampling: str = "fps"  # "fps" (farthest-point) or "random"
    fps_variants: int = 8  # FPS results cached per un-occluded cloud (random starts), reused
    # T_α rotation: "so3" (uniform up to the max angle), "yaw" (about z), "tilt" (about a random horizontal
    # axis, angle uniform up to the max: a body of revolution seen at any lean, never spun), "yaw_tilt" (any
    # yaw, then such a tilt: an object of any heading at any lean up to the max), "none"
    action_rotation: str = "so3"
    action_max_angle_deg: float = 180.0
    action_max_translation: float = 0.5  # metres, random direction
    anchor_rotation: str = "so3"  # T_β rotation
    anchor_max_angle_deg: float = 180.0
    anchor_max_translation: float = 0.5
    # "z": the action is a body of revolution about the demo frame's vertical through its centroid (a bowl or
    # bottle standing in its demo), so each sample's ground truth is the least rotation among the equally
    # right ones (samples.least_rotation_about_axis); "none": as drawn
    action_symmetry: str = "none"
    occlude_action: bool = False  # occlusion augmentation of the action cloud
    occlude_anchor: bool = False
    ball_prob: float = 0.5  # remove a ball around a random point
    ball_radius: float = 0.1
    plane_prob: float = 0.5  # cut with a plane inside a random surface point
    plane_depth: float = 0.04

    def __post_init__(self):
        _check_choice("sample.sampling", self.sampling, ("fps", "random"))
        _check_choice("sample.action_rotation", self.action_rotation, ROTATION_MODES)
        _check_choice("sample.anchor_rotation", self.anchor_rotation, ROTATION_MODES)
        for name in ("num_points", "fps_variants"):
            if getattr(self, name) < 1:
                raise ValueError(f"sample.{name} = {getattr(self, name)}; expected ≥ 1")
        for name in ("action_points", "anchor_points"):
            if getattr(self, name) < 0:
                raise ValueError(f"sample.{name} = {getattr(self, name)}; expected ≥ 0 (0 = sample.num_points)")

        for name in ("ball_prob", "plane_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"sample.{name} = {getattr(self, name)}; expected a probability")
        _check_choice("sample.action_symmetry", self.action_symmetry, ("none", "z"))

    def points(self, role: str) -> int:
        """Points per cloud of ``role`` ("action" or "anchor")."""
        return getattr(self, f"{role}_points") or self.num_points


@dataclass
class TrainConfig:
    """The optimisation loop."""

    steps: int = 15000  # optimiser steps (the paper: 15 K with pretraining)
    batch_size: int = 8  # pairs per step (per process under torchrun)
    lr: float = 1e-4  # Adam
    weight_decay: float = 0.0
    grad_clip: float = 0.0  # max global gradient norm; 0 = off
    # learning rate per step (stopping.lr_at): "constant" (lr), "cosine" (warm-up, then a half cosine from lr
    # to min_lr at train.steps), "onecycle" (a rise from lr/25 over warmup_steps, 30 % of the steps if 0,
    # then the cosine down to min_lr)
    lr_schedule: str = "constant"
    warmup_steps: int = 0  # linear warm-up from ~0 to lr (constant, cosine); the rise of onecycle
    min_lr: float = 0.0  # the rate cosine and onecycle end at
    seed: int = 0
    checkpoint_every: int = 500  # steps between checkpoints (always one at the end)
    val_every: int = 500  # steps between validations
    val_samples: int = 32  # validation pairs (fixed random transforms of the held-out demos)
    log_every: int = 10  # steps between metric lines
    prefetch: bool = False  # build the next batch in a background thread during the step (the same batches)
    freeze_embedding: bool = False  # keep both DGCNNs fixed (Table 6 "no fine-tuning"; use with pretrained ones)
    # validation errors: "flip_x|y|z": the action looks the same turned 180° about that axis of its demo frame
    # through its centroid (the Panda hand about its approach axis), so a prediction is scored against the
    # nearer of the ground truth and its flipped twin (the one of lesser rotation error); "none": as drawn
    val_symmetry: str = "none"

    def __post_init__(self):
        for name in ("steps", "batch_size", "checkpoint_every", "val_every", "val_samples", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name} = {getattr(self, name)}; expected ≥ 1")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"train.lr = {self.lr}; expected > 0")
        _check_choice("train.lr_schedule", self.lr_schedule, ("constant", "cosine", "onecycle"))
        if self.warmup_steps < 0:
            raise ValueError(f"train.warmup_steps = {self.warmup_steps}; expected ≥ 0")
        if not 0.0 <= self.min_lr <= self.lr:
            raise ValueError(f"train.min_lr = {self.min_lr}; expected between 0 and train.lr = {self.lr}")
        if not (self.grad_clip >= 0 and math.isfinite(self.grad_clip)):
            raise ValueError(f"train.grad_clip = {self.grad_clip}; expected ≥ 0 (0 = off)")
        _check_choice("train.val_symmetry", self.val_symmetry, ("none", *FLIP_AXES))


@dataclass
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    goal_flow: GoalFlowConfig = field(default_factory=GoalFlowConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    sample: SampleConfig = field(default_factory=SampleConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self):
        if self.model.method == "e2e" and self.policy.max_steps < 1:
            raise ValueError("model.method = 'e2e' is a step policy: policy.max_steps must be ≥ 1")
        for role in ("action", "anchor"):
            if self.model.method == "taxpose" and self.sample.points(role) < self.model.k:
                raise ValueError(f"sample.{role}_points = {self.sample.points(role)} is fewer than model.k = "
                                 f"{self.model.k}")

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return dataclasses.asdict(self)


def _check_choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} = {value!r}; expected one of {', '.join(allowed)}")


def field_types(cls) -> dict[str, type]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def coerce(key: str, value: Any, typ: type, where: str) -> Any:
    """Convert a value from a file or the command line to the field's type, or raise."""
    if isinstance(value, str) and typ is not str:
        text = value.strip()
        if typ is bool:
            if text.lower() in ("true", "1", "yes", "on"):
                return True
            if text.lower() in ("false", "0", "no", "off"):
                return False
        else:
            try:
                value = json.loads(text)
            except json.JSONDecodeError:
                raise TaxposeError(where, f"{key} = {value!r} is not a {typ.__name__}") from None
    if typ is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if typ is bool and not isinstance(value, bool):
        raise TaxposeError(where, f"{key} = {value!r} is not a bool (true/false)")
    if not isinstance(value, typ) or (typ is int and isinstance(value, bool)):
        raise TaxposeError(where, f"{key} = {value!r} is not a {typ.__name__}")
    return value


def apply_overrides(cfg: Config, overrides: dict[str, Any], where: str = "--set") -> Config:
    """A new Config with dotted ``overrides`` applied; unknown keys and wrong types are rejected."""
    data = cfg.to_dict()
    sections = field_types(Config)
    for key, value in overrides.items():
        section, _, name = key.partition(".")
        if section not in sections or not name:
            raise TaxposeError(where, f"unknown setting {key!r} (sections: {', '.join(sections)})")
        types = field_types(sections[section])
        if name not in types:
            raise TaxposeError(where, f"unknown setting {key!r} (known in {section}: {', '.join(types)})")
        data[section][name] = coerce(key, value, types[name], where)
    return from_dict(data, where)


def from_dict(data: dict[str, dict[str, Any]], where: str = "config") -> Config:
    """Build and validate a Config from nested dicts (every section optional)."""
    sections = field_types(Config)
    unknown = set(data) - set(sections)
    if unknown:
        raise TaxposeError(where, f"unknown section(s) {', '.join(sorted(unknown))} (known: {', '.join(sections)})")
    built = {}
    for section, cls in sections.items():
        values = data.get(section, {}) or {}
        if not isinstance(values, dict):
            raise TaxposeError(where, f"section {section!r} must be a table of settings")
        types = field_types(cls)
        for name, value in values.items():
            if name not in types:
                raise TaxposeError(where, f"unknown setting '{section}.{name}' (known: {', '.join(types)})")
        try:
            built[section] = cls(**{n: coerce(f"{section}.{n}", v, types[n], where) for n, v in values.items()})
        except ValueError as err:
            raise TaxposeError(where, str(err)) from None
    try:
        return Config(**built)
    except ValueError as err:
        raise TaxposeError(where, str(err)) from None


def flatten(data: dict[str, dict[str, Any]]) -> dict[str, Any]:
    return {f"{s}.{k}": v for s, values in data.items() for k, v in values.items()}


def load_file(path: str | Path) -> dict[str, Any]:
    """Dotted settings from a TOML (.toml) or YAML (.yaml/.yml) file of sections."""
    path = Path(path)
    if not path.is_file():
        raise TaxposeError(path, "no such config file")
    text = path.read_text()
    try:
        if path.suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        elif path.suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text) or {}
        else:
            raise TaxposeError(path, "unknown config format (use .toml, .yaml or .yml)")
    except TaxposeError:
        raise
    except Exception as err:
        raise TaxposeError(path, f"cannot parse: {err}".splitlines()[0]) from None
    if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
        raise TaxposeError(path, "expected sections of settings, e.g. [train] steps = 100")
    return flatten(data)


def parse_set(items: list[str]) -> dict[str, str]:
    """``["train.steps=3", ...]`` -> ``{"train.steps": "3"}``."""
    out = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise TaxposeError("--set", f"{item!r} is not key=value")
        out[key.strip()] = value
    return out


def resolve(task_defaults: dict[str, Any], file: str | Path | None, sets: list[str]) -> Config:
    """Defaults -> task plugin defaults -> config file -> --set options."""
    cfg = apply_overrides(Config(), task_defaults, "task defaults")
    if file is not None:
        cfg = apply_overrides(cfg, load_file(file), str(file))
    return apply_overrides(cfg, parse_set(sets), "--set")


def to_toml(cfg: Config) -> str:
    """The resolved config as TOML (saved beside the checkpoints; loadable with --config)."""
    lines = []
    for section, values in cfg.to_dict().items():
        lines.append(f"[{section}]")
        for name, value in values.items():
            lines.append(f"{name} = {json.dumps(value) if not isinstance(value, bool) else str(value).lower()}")
        lines.append("")
    return "\n".join(lines)
