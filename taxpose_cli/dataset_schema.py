"""The HDF5 dataset schema (version 1): the Demo record, its checks, and the file attributes.

The layout is documented in :mod:`taxpose_cli.dataset`, which reads and writes it; this module says what
a valid demo and a valid file header are, and names exactly what is wrong when they are not.
"""

from __future__ import annotations

import json
import numbers
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from taxpose_cli.errors import TaxposeError

SCHEMA_VERSION = 1
DEMO_ATTRS = ("action_id", "anchor_id", "action_scale", "anchor_scale", "goal", "seed")
PER_POINT = ("action_labels", "anchor_labels", "action_colors", "anchor_colors")
_DTYPES = {"points": np.float32, "labels": np.int32, "colors": np.uint8, "transform": np.float64}


@dataclass
class Demo:
    """One demonstration: an action and an anchor point cloud (see the module schema)."""

    action_points: np.ndarray
    anchor_points: np.ndarray
    action_id: str = ""
    anchor_id: str = ""
    action_scale: float = 1.0
    anchor_scale: float = 1.0
    goal: int = -1
    seed: int = -1
    transform: np.ndarray | None = None
    action_labels: np.ndarray | None = None
    anchor_labels: np.ndarray | None = None
    action_colors: np.ndarray | None = None
    anchor_colors: np.ndarray | None = None


@dataclass
class DatasetInfo:
    """The file-level attributes of a dataset, decoded."""

    task: str
    phase: str
    seed: int
    generator: dict
    goal_names: list
    schema_version: int
    taxpose_version: str
    created: str
    n_demos: int


class Invalid(Exception):
    """A schema violation; the message names exactly what is wrong (no file name)."""


def _is_int(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_))


def _is_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def _check_array(name: str, arr: Any, dtype: Any, shape: tuple) -> None:
    if not isinstance(arr, np.ndarray):
        raise Invalid(f"{name} is not an array (got {type(arr).__name__})")
    if arr.ndim != len(shape) or any(w not in ("K", a) for w, a in zip(shape, arr.shape)):
        want = "(" + ", ".join(map(str, shape)) + ("," if len(shape) == 1 else "") + ")"
        raise Invalid(f"{name} has shape {arr.shape}, expected {want}")
    if arr.dtype != dtype:
        raise Invalid(f"{name} has dtype {arr.dtype}, expected {np.dtype(dtype)}")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise Invalid(f"{name} contains NaN or infinite values")


def _check_rigid(t: np.ndarray) -> None:
    r = t[:3, :3]
    if not (np.allclose(t[3], [0, 0, 0, 1], rtol=0, atol=1e-8)
            and np.allclose(r.T @ r, np.eye(3), rtol=0, atol=1e-4)
            and abs(np.linalg.det(r) - 1.0) < 1e-4):
        raise Invalid("transform is not a rigid transform (need R^T R = I, det R = +1, last row 0 0 0 1)")


def check_demo(demo: Demo, n_goals: int) -> Demo:
    """Raise :class:`Invalid` unless ``demo`` follows the schema; return it with plain scalars."""
    for side in ("action", "anchor"):
        pts = getattr(demo, f"{side}_points")
        _check_array(f"{side}_points", pts, np.float32, ("K", 3))
        if len(pts) == 0:
            raise Invalid(f"{side}_points has no points")
        for kind, shape in (("labels", (len(pts),)), ("colors", (len(pts), 3))):
            arr = getattr(demo, f"{side}_{kind}")
            if arr is not None:
                _check_array(f"{side}_{kind}", arr, _DTYPES[kind], shape)
    if demo.transform is not None:
        _check_array("transform", demo.transform, np.float64, (4, 4))
        _check_rigid(demo.transform)
    for key in ("action_id", "anchor_id"):
        if not isinstance(getattr(demo, key), str):
            raise Invalid(f"{key} must be a string, got {getattr(demo, key)!r}")
    for key in ("action_scale", "anchor_scale"):
        v = getattr(demo, key)
        if not (_is_real(v) and np.isfinite(v) and v > 0):
            raise Invalid(f"{key} must be a positive finite number, got {v!r}")
    for key in ("goal", "seed"):
        if not _is_int(getattr(demo, key)) or getattr(demo, key) < -1:
            raise Invalid(f"{key} must be an integer >= -1, got {getattr(demo, key)!r}")
    if demo.goal >= n_goals:
        raise Invalid(f"goal {demo.goal} out of range for {n_goals} goal_names")
    return replace(demo, action_scale=float(demo.action_scale), anchor_scale=float(demo.anchor_scale),
                   goal=int(demo.goal), seed=int(demo.seed))


def _cast(name: str, x: Any, dtype: Any) -> np.ndarray | None:
    if x is None:
        return None
    a, dt = np.asarray(x), np.dtype(dtype)
    if a.dtype.kind not in ("fiu" if dt.kind == "f" else "iu"):
        raise Invalid(f"{name} has dtype {a.dtype}, expected {dt}")
    if dt.kind in "iu" and a.size and (a.min() < np.iinfo(dt).min or a.max() > np.iinfo(dt).max):
        raise Invalid(f"{name} has values outside the {dt} range")
    with np.errstate(over="ignore", invalid="ignore"):
        return np.ascontiguousarray(a, dtype=dt)  # overflow to inf is caught by check_demo


def coerce_demo(demo: Demo) -> Demo:
    """``demo`` with its arrays cast to the schema's dtypes (lossless kinds only)."""
    cast = {k: _cast(k, getattr(demo, k), _DTYPES[k.split("_")[-1]])
            for k in ("action_points", "anchor_points", *PER_POINT, "transform")}
    return replace(demo, **cast)


def _check_goal_names(names: Any) -> list:
    if not isinstance(names, (list, tuple)) or not all(isinstance(n, str) for n in names):
        raise Invalid(f"goal_names must be a list of strings, got {names!r}")
    if len(set(names)) != len(names):
        raise Invalid(f"goal_names has duplicates: {list(names)!r}")
    return list(names)


def settings(where: Path, task: Any, phase: Any, generator: Any, seed: Any, goal_names: Any) -> dict:
    """The dataset-level settings, validated and JSON-normalized (TaxposeError if invalid)."""
    try:
        if not isinstance(task, str) or not task:
            raise Invalid(f"task must be a non-empty string, got {task!r}")
        if not isinstance(phase, str):
            raise Invalid(f"phase must be a string, got {phase!r}")
        if not _is_int(seed) or seed < -1:
            raise Invalid(f"seed must be an integer >= -1, got {seed!r}")
        if not isinstance(generator, (dict, type(None))):
            raise Invalid(f"generator must be a dict, got {type(generator).__name__}")
        try:
            gen = json.loads(json.dumps(generator or {}, allow_nan=False))
        except (TypeError, ValueError) as err:
            raise Invalid(f"generator settings are not JSON-serializable ({err})") from None
        names = _check_goal_names(goal_names)
    except Invalid as err:
        raise TaxposeError(where, str(err)) from None
    return {"task": task, "phase": phase, "generator": gen, "seed": int(seed), "goal_names": names}


def _attr(attrs: Any, key: str, want: type) -> Any:
    if key not in attrs:
        raise Invalid(f"missing attribute '{key}'")
    v = attrs[key]
    v = v.decode() if isinstance(v, bytes) else v
    if not (_is_int(v) if want is int else isinstance(v, want)):
        raise Invalid(f"attribute '{key}' must be {want.__name__}, got {v!r}")
    return int(v) if want is int else v


def _json_attr(attrs: Any, key: str, want: type) -> Any:
    try:
        v = json.loads(_attr(attrs, key, str))
    except json.JSONDecodeError as err:
        raise Invalid(f"attribute '{key}' is not valid JSON ({err})") from None
    if not isinstance(v, want):
        raise Invalid(f"attribute '{key}' must be a JSON {'object' if want is dict else 'list'}, got {v!r}")
    return v


def parse_file_attrs(attrs: Any) -> dict:
    """The file attributes decoded (all :class:`DatasetInfo` fields but ``n_demos``)."""
    version = _attr(attrs, "schema_version", int)
    if version > SCHEMA_VERSION:
        raise Invalid(f"schema_version {version} is newer than this taxpose understands ({SCHEMA_VERSION})")
    if version < 1:
        raise Invalid(f"schema_version {version} is not valid (must be >= 1)")
    out = {k: _attr(attrs, k, str) for k in ("task", "phase", "taxpose_version", "created")}
    if not out["task"]:
        raise Invalid("attribute 'task' is empty")
    out.update(schema_version=version, seed=_attr(attrs, "seed", int),
               generator=_json_attr(attrs, "generator", dict),
               goal_names=_check_goal_names(_json_attr(attrs, "goal_names", list)))
    return out
