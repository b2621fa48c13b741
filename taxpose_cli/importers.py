"""Readers that turn a user's demonstrations into :class:`~taxpose_cli.dataset.Demo` records.

Two source formats, both file formats rather than tasks (so they live in the core, which never
imports a task plugin):

- **manifest**: JSON Lines, one demo a line, naming cloud files (:func:`read_manifest`);
- **ndf**: the original NDF / TAX-Pose demonstration ``.npz`` files (:func:`read_ndf`).

Each reader checks everything before it hands a demo on, and names what is wrong on one line
(:class:`~taxpose_cli.errors.TaxposeError`): a manifest's bad line by its number, an NDF file by
its name. `taxpose data import` writes the demos with :func:`~taxpose_cli.dataset.write_dataset`,
which writes a temporary file beside the output and renames it when every demo is in, so an import
that fails leaves no output and no temporary file (an older output of the same name stays as it was).
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from taxpose_cli.cloud_io import read_cloud_with_colors
from taxpose_cli.dataset_schema import Demo, Invalid, check_demo, coerce_demo
from taxpose_cli.errors import TaxposeError

__all__ = ["MANIFEST_KEYS", "ManifestLine", "parse_manifest", "manifest_goals", "read_manifest",
           "NDF_PHASES", "NDF_CLOUDS", "NDF_LABELS", "ndf_files", "read_ndf"]

# --- manifest (JSON Lines) --------------------------------------------------------------------------

REQUIRED = ("action", "anchor")
OPTIONAL = ("transform", "goal", "action_id", "anchor_id", "action_labels", "anchor_labels",
            "action_scale", "anchor_scale")
MANIFEST_KEYS = REQUIRED + OPTIONAL


class _LineError(Exception):
    """A problem with one manifest line (the message has no line number yet)."""


@dataclass
class ManifestLine:
    """One demo line of a manifest, parsed and type-checked (files not read yet)."""

    number: int  # 1-based line number in the manifest
    fields: dict


def _string(entry: dict, key: str, empty_ok: bool = False) -> str | None:
    if key not in entry:
        return None
    v = entry[key]
    if not isinstance(v, str) or (not empty_ok and not v):
        raise _LineError(f"'{key}' must be a {'' if empty_ok else 'non-empty '}string, got {json.dumps(v)}")
    return v


def _transform(v: Any) -> np.ndarray:
    ok = (isinstance(v, list) and len(v) == 4
          and all(isinstance(row, list) and len(row) == 4 for row in v)
          and all(isinstance(x, (int, float)) and not isinstance(x, bool) for row in v for x in row))
    if not ok:
        raise _LineError("'transform' must be a 4x4 nested list of numbers (row-major, p' = R p + t)")
    t = np.array(v, dtype=np.float64)
    if not np.isfinite(t).all():
        raise _LineError("'transform' has NaN or infinite entries")
    return t


def _check_entry(entry: Any) -> dict:
    """The line's JSON object checked for keys and value types; values parsed where cheap."""
    if not isinstance(entry, dict):
        raise _LineError(f"expected a JSON object, got {type(entry).__name__}")
    for key in REQUIRED:
        if key not in entry:
            raise _LineError(f"missing key '{key}'")
    unknown = [k for k in entry if k not in MANIFEST_KEYS]
    if unknown:
        raise _LineError(f"unknown key '{unknown[0]}' (known: {', '.join(MANIFEST_KEYS)})")
    out: dict[str, Any] = {}
    for key in ("action", "anchor", "action_labels", "anchor_labels", "goal"):
        v = _string(entry, key)
        if v is not None:
            out[key] = v
    for key in ("action_id", "anchor_id"):
        out[key] = _string(entry, key, empty_ok=True) or ""
    for key in ("action_scale", "anchor_scale"):
        v = entry.get(key, 1.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (np.isfinite(v) and v > 0):
            raise _LineError(f"'{key}' must be a positive number, got {json.dumps(v)}")
        out[key] = float(v)
    if "transform" in entry:
        out["transform"] = _transform(entry["transform"])
    return out


def _read_manifest_text(path: Path) -> str:
    if not path.exists():
        raise TaxposeError(path, "no such file")
    if path.is_dir():
        raise TaxposeError(path, "is a directory, not a manifest (.jsonl); for the original's NDF demos "
                                 "use --from ndf")
    try:
        return path.read_text(encoding="utf-8")
    except PermissionError:
        raise TaxposeError(path, "permission denied (file is not readable)") from None
    except UnicodeDecodeError as err:
        raise TaxposeError(path, f"not UTF-8 text ({err.reason} at byte {err.start})") from None


def parse_manifest(path: str | os.PathLike) -> list[ManifestLine]:
    """The manifest's demo lines, each checked for JSON, keys and value types (no file is read).

    Blank lines and lines whose first non-blank character is ``#`` are skipped.
    """
    path = Path(path)
    lines = []
    for number, raw in enumerate(_read_manifest_text(path).splitlines(), start=1):
        text = raw.strip()
        if not text or text.startswith("#"):
            continue
        try:
            try:
                entry = json.loads(text)
            except json.JSONDecodeError as err:
                raise _LineError(f"not valid JSON ({err.msg} at column {err.colno})") from None
            lines.append(ManifestLine(number, _check_entry(entry)))
        except _LineError as err:
            raise TaxposeError(path, f"line {number}: {err}") from None
    if not lines:
        raise TaxposeError(path, "no demos (every line is blank or a comment)")
    return lines


def _resolve(base: Path, name: str) -> Path:
    p = Path(name).expanduser()
    return p if p.is_absolute() else base / p


def _colors_u8(colors: np.ndarray | None) -> np.ndarray | None:
    """cloud_io's colours in [0, 1] -> uint8 RGB."""
    if colors is None:
        return None
    return np.clip(np.rint(colors * 255.0), 0, 255).astype(np.uint8)


def _read_labels(path: Path, role: str, k: int) -> np.ndarray:
    """A ``.npy`` of k integer labels."""
    if path.suffix.lower() != ".npy":
        raise _LineError(f"{role}_labels: {path}: labels must be a .npy file of integers")
    if not path.is_file():
        raise _LineError(f"{role}_labels: {path}: {'is a directory' if path.is_dir() else 'no such file'}")
    try:
        labels = np.load(path, allow_pickle=False)
    except Exception as err:  # permission, truncated file, pickled object array
        raise _LineError(f"{role}_labels: {path}: cannot read as .npy ({err})") from None
    if not isinstance(labels, np.ndarray) or labels.dtype == bool or labels.dtype.kind not in "iu":
        kind = labels.dtype if isinstance(labels, np.ndarray) else type(labels).__name__
        raise _LineError(f"{role}_labels: {path}: labels must be integers, got {kind}")
    if labels.ndim != 1:
        raise _LineError(f"{role}_labels: {path}: expected a 1-D array of labels, got shape {labels.shape}")
    if len(labels) != k:
        raise _LineError(f"{role}_labels: {path}: {len(labels)} labels for the {role} cloud's {k} points")
    return labels


def _manifest_demo(line: ManifestLine, base: Path, goal_index: dict[str, int]) -> Demo:
    f = line.fields
    arrays: dict[str, Any] = {}
    for role in ("action", "anchor"):
        cloud = _resolve(base, f[role])
        try:
            points, colors = read_cloud_with_colors(cloud)
        except TaxposeError as err:
            raise _LineError(f"{role}: {err}") from None
        arrays[f"{role}_points"] = points
        arrays[f"{role}_colors"] = _colors_u8(colors)
        if f"{role}_labels" in f:
            arrays[f"{role}_labels"] = _read_labels(_resolve(base, f[f"{role}_labels"]), role, len(points))
    demo = Demo(**arrays, action_id=f["action_id"], anchor_id=f["anchor_id"], action_scale=f["action_scale"],
                anchor_scale=f["anchor_scale"], goal=goal_index[f["goal"]] if "goal" in f else -1,
                transform=f.get("transform"))
    try:
        return check_demo(coerce_demo(demo), len(goal_index))
    except Invalid as err:  # e.g. a transform that is not rigid
        raise _LineError(str(err)) from None


def manifest_goals(path: Path, lines: Sequence[ManifestLine], goals: Sequence[str] | None) -> list[str]:
    """The goal names: ``goals`` (every line's goal must be one of them), else in order of first use."""
    if goals is None:
        names: list[str] = []
        for line in lines:
            g = line.fields.get("goal")
            if g is not None and g not in names:
                names.append(g)
        return names
    names = list(goals)
    for line in lines:
        g = line.fields.get("goal")
        if g is not None and g not in names:
            raise TaxposeError(path, f"line {line.number}: goal {g!r} is not one of --goals ({', '.join(names)})")
    return names


def read_manifest(path: str | os.PathLike, goals: Sequence[str] | None = None
                  ) -> tuple[list[str], int, Iterator[Demo]]:
    """Parse a manifest: (goal names, demo count, the demos, read lazily one line at a time).

    Every line's JSON, keys and types are checked before the first demo is yielded; its files are read
    and checked as it is yielded. Cloud paths are relative to the manifest's folder.
    """
    path = Path(path)
    lines = parse_manifest(path)
    names = manifest_goals(path, lines, goals)
    index = {name: i for i, name in enumerate(names)}

    def demos() -> Iterator[Demo]:
        for line in lines:
            try:
                yield _manifest_demo(line, path.parent, index)
            except _LineError as err:
                raise TaxposeError(path, f"line {line.number}: {err}") from None

    return names, len(lines), demos()


# --- the original NDF / TAX-Pose demonstrations ---------------------------------------------------------

# Per-point ``classes`` in the original's .npz files: get_object_clouds (taxpose/utils/ndf_sim_utils.py)
# labels each camera's points j for its ids=[mug_id, rack_id, gripper_ids]; OBJECT_DEMO_LABELS in
# taxpose/datasets/ndf.py names them: 0 the object (mug, bowl, bottle), 1 the rack or slab, 2 the gripper.
NDF_LABELS = {"object": 0, "rack_or_slab": 1, "gripper": 2}
# (action class, anchor class, cloud type) per phase, from configs/task/ndf/<object>/phase/<phase>.yaml.
NDF_PHASES = {"place": (0, 1, "teleport"), "grasp": (2, 0, "pre_grasp")}
# The cloud types the original's evaluate_ndf_mug.py writes as <i>_<cloud>_obj_points.npz.
NDF_CLOUDS = ("teleport", "pre_grasp", "post_grasp", "init", "post_teleport")


def ndf_files(root: str | os.PathLike, cloud: str) -> list[tuple[int, Path]]:
    """(index, path) of every ``<index>_<cloud>_obj_points.npz`` in ``root``, by index."""
    root = Path(root)
    if not root.exists():
        raise TaxposeError(root, "no such folder")
    if not root.is_dir():
        raise TaxposeError(root, "is not a folder; --from ndf takes the folder of <i>_<cloud>_obj_points.npz "
                                 "files (the original's <object>_<phase>/train_data/renders)")
    pattern = re.compile(rf"^(\d+)_{re.escape(cloud)}_obj_points\.npz$")
    found = sorted((int(m.group(1)), root / name) for name in os.listdir(root) if (m := pattern.match(name)))
    if not found:
        others = sorted({m.group(1) for name in os.listdir(root)
                         if (m := re.match(r"^\d+_(.+)_obj_points\.npz$", name))})
        hint = f"; it has cloud types {', '.join(others)} (--ndf-cloud)" if others else \
            " (the original keeps them in <object>_<phase>/train_data/renders)"
        raise TaxposeError(root, f"no files named <i>_{cloud}_obj_points.npz{hint}")
    return found


def _colors_any(colors: np.ndarray, path: Path) -> np.ndarray:
    """RGB as the simulator's cameras give it (uint8 0..255; floats in [0, 1] are scaled) -> uint8."""
    c = np.asarray(colors)
    if c.dtype == bool or c.dtype.kind not in "iuf":
        raise TaxposeError(path, f"'colors' must be numbers, got dtype {c.dtype}")
    c = c.astype(np.float64)
    if not np.isfinite(c).all():
        raise TaxposeError(path, "'colors' has NaN or infinite values")
    if np.asarray(colors).dtype.kind == "f" and c.size and c.max() <= 1.0:
        c = c * 255.0
    if c.size and (c.min() < 0 or c.max() > 255):
        raise TaxposeError(path, "'colors' has values outside 0..255")
    return np.rint(c).astype(np.uint8)


def _ndf_object_id(data: Any) -> str:
    """``shapenet_id`` as text, or "" when the file has none (or only a pickled one)."""
    if "shapenet_id" not in data.files:
        return ""
    try:
        v = data["shapenet_id"]
    except ValueError:  # an object array needs pickle, which is not loaded
        return ""
    return str(v.item() if v.ndim == 0 else v.reshape(-1)[0]) if v.size else ""


def _ndf_demo(path: Path, action_class: int, anchor_class: int) -> tuple[Demo, int, int]:
    """One .npz -> (demo, action point count, anchor point count); the clouds stay in the world frame."""
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as err:
        raise TaxposeError(path, f"cannot read as .npz ({err})") from None
    with data:
        for key in ("clouds", "classes"):
            if key not in data.files:
                raise TaxposeError(path, f"missing array '{key}' (has {', '.join(data.files) or 'none'})")
        try:
            clouds, classes = np.asarray(data["clouds"]), np.asarray(data["classes"])
            colors = data["colors"] if "colors" in data.files else None
        except ValueError as err:
            raise TaxposeError(path, f"cannot read its arrays without pickle ({err})") from None
        object_id = _ndf_object_id(data)
    if clouds.ndim != 2 or clouds.shape[1] != 3 or clouds.dtype.kind not in "iuf":
        raise TaxposeError(path, f"'clouds' must be (N, 3) numbers, got shape {clouds.shape} dtype {clouds.dtype}")
    if classes.shape != (len(clouds),) or classes.dtype.kind not in "iuf":
        raise TaxposeError(path, f"'classes' must be ({len(clouds)},) numbers, got shape {classes.shape}")
    if colors is not None and np.shape(colors) != clouds.shape:
        raise TaxposeError(path, f"'colors' has shape {np.shape(colors)}, expected {clouds.shape}")
    rgb = None if colors is None else _colors_any(colors, path)
    masks = {"action": classes == action_class, "anchor": classes == anchor_class}
    arrays = {}
    for role, mask in masks.items():
        arrays[f"{role}_points"] = clouds[mask]
        arrays[f"{role}_colors"] = None if rgb is None else rgb[mask]
    # The object (class 0) is the one with a ShapeNet id; the rack, slab and gripper are always the same.
    ids = {role: object_id if cls == NDF_LABELS["object"] else ""
           for role, cls in (("action", action_class), ("anchor", anchor_class))}
    demo = Demo(**arrays, action_id=ids["action"], anchor_id=ids["anchor"])
    return demo, int(masks["action"].sum()), int(masks["anchor"].sum())


def read_ndf(root: str | os.PathLike, *, phase: str, cloud: str | None = None,
             classes: tuple[int, int] | None = None, min_points: int = 1024, num_demos: int | None = None
             ) -> tuple[dict, list[tuple[int, str]], Iterator[Demo]]:
    """Read the original TAX-Pose NDF demonstrations: (settings, skipped files, the demos, lazily).

    The layout is that of ``NDFPointCloudDataset`` in r-pad/taxpose ``taxpose/datasets/ndf.py``
    (``__init__``, ``get_existing_data_indices``, ``go_through_list`` and ``load_data``), written by
    ``scripts/evaluate_ndf_mug.py`` through ``get_object_clouds`` in ``taxpose/utils/ndf_sim_utils.py``:

    - the files ``<root>/<i>_<cloud>_obj_points.npz``; ``cloud`` is ``teleport`` for place and
      ``pre_grasp`` for grasp (``configs/task/ndf/<object>/phase/*.yaml``);
    - arrays ``clouds`` (N, 3), the four cameras' points one after another in the world frame, in metres,
      and ``classes`` (N,): 0 the object (mug, bowl, bottle), 1 the rack or slab, 2 the gripper;
      ``colors`` (N, 3) RGB and ``shapenet_id`` are there too;
    - the action is the points of ``action_class`` and the anchor those of ``anchor_class``: place 0 / 1
      (object on rack or slab), grasp 2 / 0 (gripper to object);
    - a demo with fewer than ``min_num_points`` (1024) action or anchor points is left out.

    The clouds are stored as the files have them, in their task pose (no ``transform``), in the world
    frame. ``load_data`` subtracts the action's mean from both clouds; that common shift does not change
    the relative pose, and taxpose's sampler centres on the action's mean itself. The original also
    keeps only 4 of 4 cameras (``min_num_cameras``), so nothing is dropped here either. Files are taken
    in index order (the original takes ``os.listdir``'s order), the first ``num_demos`` kept.
    """
    if phase not in NDF_PHASES:
        raise TaxposeError("--phase", f"{phase!r}: the NDF demos are 'grasp' or 'place'")
    action_class, anchor_class, default_cloud = NDF_PHASES[phase]
    if classes is not None:
        action_class, anchor_class = classes
    cloud = cloud or default_cloud
    if min_points < 1:
        raise TaxposeError("--ndf-min-points", f"{min_points}; expected at least 1")
    if num_demos is not None and num_demos < 1:
        raise TaxposeError("-n", f"{num_demos}; expected at least one demo")
    root = Path(root)
    files = ndf_files(root, cloud)
    kept: list[tuple[int, Demo]] = []
    skipped: list[tuple[int, str]] = []
    for index, path in files:
        if num_demos is not None and len(kept) == num_demos:
            break
        demo, ka, kb = _ndf_demo(path, action_class, anchor_class)
        if min(ka, kb) < min_points:
            skipped.append((index, f"{path.name}: {ka} action and {kb} anchor points (< {min_points})"))
            continue
        kept.append((index, demo))
    if not kept:
        raise TaxposeError(root, f"no demo has {min_points} action and anchor points "
                                 f"(classes {action_class} and {anchor_class}); see --ndf-min-points")
    settings = {"importer": "ndf", "dir": str(root), "cloud": cloud, "action_class": action_class,
                "anchor_class": anchor_class, "min_points": min_points, "indices": [i for i, _ in kept]}

    def demos() -> Iterator[Demo]:
        for index, demo in kept:
            try:
                yield check_demo(coerce_demo(demo), 0)
            except Invalid as err:
                raise TaxposeError(root / f"{index}_{cloud}_obj_points.npz", str(err)) from None

    return settings, skipped, demos()
