"""HDF5 datasets of demonstrations: one file per dataset.

Schema (version 1)
------------------
File attributes:

- ``schema_version`` (int): 1.
- ``task`` (str): the task name, e.g. ``"ndf.mug_place"``; never empty.
- ``phase`` (str): free text, e.g. ``"place"``, ``"grasp"``, ``"train"``, ``"test"``.
- ``generator`` (str): JSON object of the generator's settings.
- ``seed`` (int): the dataset seed (-1 unknown).
- ``taxpose_version`` (str): the taxpose version that wrote the file.
- ``goal_names`` (str): JSON list of distinct strings; ``[]`` when not goal-conditioned.
- ``created`` (str): ISO-8601 UTC time of creation, e.g. ``"2024-05-01T12:00:00+00:00"``.

Group ``/demos``: one subgroup per demo, named by its zero-padded index ``000000``,
``000001``, ... with no gaps. Datasets in a demo:

- ``action_points`` (K_a, 3) float32 and ``anchor_points`` (K_b, 3) float32: any number
  of points each (at least one), all finite.
- optional ``action_labels`` (K_a,) / ``anchor_labels`` (K_b,) int32: per-point labels.
- optional ``action_colors`` (K_a, 3) / ``anchor_colors`` (K_b, 3) uint8: per-point RGB.
- optional ``transform`` (4, 4) float64: the ground-truth cross-pose T_AB that moves the
  action cloud to its goal relative to the anchor, in the anchor's (world) frame,
  column-vector convention p' = R p + t; rigid (R^T R = I, det R = +1, last row 0 0 0 1).
  Identity for demos stored in their task pose; absent means identity.

Demo attributes: ``action_id``, ``anchor_id`` (str, object-instance identities; may be
empty), ``action_scale``, ``anchor_scale`` (float, > 0), ``goal`` (int index into
``goal_names``, -1 when none), ``seed`` (int, the per-demo seed so it can be remade
alone; -1 unknown).

Point, label and color arrays are stored chunked with gzip (level 4) and shuffle.
Readers ignore extra datasets and attributes. :class:`DatasetWriter` writes into
``<path>.partial`` and renames it onto ``<path>`` when closed.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import h5py
import numpy as np

from taxpose_cli import __version__
from taxpose_cli.dataset_schema import (DEMO_ATTRS, PER_POINT, SCHEMA_VERSION, DatasetInfo, Demo, Invalid,
                                        check_demo, coerce_demo, parse_file_attrs, settings)
from taxpose_cli.errors import TaxposeError, atomic_write

__all__ = ["SCHEMA_VERSION", "Demo", "DatasetInfo", "Dataset", "DatasetWriter", "write_dataset", "summarize",
           "partial_path", "parse_shard", "shard_block", "check_demo"]

_COMPRESS = dict(compression="gzip", compression_opts=4, shuffle=True, chunks=True)
_INCOMPLETE = ".incomplete"  # a demo being written; dropped when a partial file is resumed


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` (a generator's ``--shard``: make only demos i with i % N == I) -> (I, N)."""
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise TaxposeError("--shard", f"{text!r} is not I/N (e.g. 0/4)") from None
    if not (n >= 1 and 0 <= i < n):
        raise TaxposeError("--shard", f"{text!r}: need 0 <= I < N")
    return i, n


def shard_block(shard: str, n: int) -> range:
    """The ``--shard I/N`` of ``n`` items as the I-th of N contiguous blocks (the planners' shards: merged in order,
    the blocks keep the items' order)."""
    i, count = parse_shard(shard)
    return range(i * n // count, (i + 1) * n // count)


def partial_path(path: str | os.PathLike) -> Path:
    """Where :class:`DatasetWriter` writes before publishing: ``<path>.partial``."""
    path = Path(path)
    return path.with_name(path.name + ".partial")


def _init_file(f: h5py.File, s: dict) -> None:
    f.attrs["schema_version"] = SCHEMA_VERSION
    f.attrs["task"] = s["task"]
    f.attrs["phase"] = s["phase"]
    f.attrs["generator"] = json.dumps(s["generator"], sort_keys=True)
    f.attrs["seed"] = s["seed"]
    f.attrs["taxpose_version"] = __version__
    f.attrs["goal_names"] = json.dumps(s["goal_names"])
    f.attrs["created"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    f.create_group("demos")


def _prepare(demo: Any, n_goals: int, where: Path, index: int) -> Demo:
    """The demo cast to the schema's dtypes and validated, or TaxposeError naming it."""
    try:
        if not isinstance(demo, Demo):
            raise Invalid(f"expected a Demo, got {type(demo).__name__}")
        return check_demo(coerce_demo(demo), n_goals)
    except Invalid as err:
        raise TaxposeError(where, f"demo {index:06d}: {err}") from None


def _write_demo(parent: h5py.Group, name: str, demo: Demo) -> None:
    g = parent.create_group(name)
    for key in ("action_points", "anchor_points", *PER_POINT):
        arr = getattr(demo, key)
        if arr is not None:
            g.create_dataset(key, data=arr, **_COMPRESS)
    if demo.transform is not None:
        g.create_dataset("transform", data=demo.transform)
    for key in DEMO_ATTRS:
        g.attrs[key] = getattr(demo, key)


def write_dataset(
    path: str | os.PathLike,
    demos: Iterable[Demo],
    *,
    task: str,
    phase: str = "",
    generator: dict | None = None,
    seed: int = -1,
    goal_names: Sequence[str] = (),
) -> Path:
    """Write ``demos`` to ``path`` atomically; nothing is left behind if a demo is invalid."""
    path = Path(path)
    s = settings(path, task, phase, generator, seed, goal_names)
    with atomic_write(path) as tmp, h5py.File(tmp, "w") as f:
        _init_file(f, s)
        n = 0
        for n, demo in enumerate(demos, 1):
            _write_demo(f["demos"], f"{n - 1:06d}", _prepare(demo, len(s["goal_names"]), path, n - 1))
        if n == 0:
            raise TaxposeError(path, "no demos")
    return path


class DatasetWriter:
    """Appends demos one by one to ``<path>.partial``; :meth:`close` publishes ``<path>``.

    Each demo is flushed to disk as it is appended. With ``resume=True`` an existing
    partial file is reopened (its attributes must match) and its finished demos kept;
    without it an existing partial file is started over. Used as a context manager, an
    exception closes the partial file but keeps it so that the run can be resumed.
    """

    def __init__(self, path: str | os.PathLike, *, task: str, phase: str = "",
                 generator: dict | None = None, seed: int = -1,
                 goal_names: Sequence[str] = (), resume: bool = False):
        self.path = Path(path)
        self.partial = partial_path(self.path)
        self._settings = settings(self.path, task, phase, generator, seed, goal_names)
        if resume and self.partial.exists():
            self._file, self._n = self._reopen()
        else:
            self.partial.parent.mkdir(parents=True, exist_ok=True)
            self._file, self._n = h5py.File(self.partial, "w"), 0
            _init_file(self._file, self._settings)
            self._file.flush()

    def _reopen(self) -> tuple[h5py.File, int]:
        try:
            f = h5py.File(self.partial, "a")
        except OSError as err:
            raise TaxposeError(self.partial, f"cannot resume: the partial file is damaged ({err}); "
                               "delete it to start over") from None
        try:
            stored = parse_file_attrs(f.attrs)
            for key in ("task", "phase", "generator", "seed", "goal_names"):
                if stored[key] != self._settings[key]:
                    raise Invalid(f"{key} is {stored[key]!r} in the partial file but "
                                  f"{self._settings[key]!r} was asked for")
            demos = f.require_group("demos")
            if _INCOMPLETE in demos:
                del demos[_INCOMPLETE]
            return f, len(_read_demos(demos, len(stored["goal_names"]), allow_empty=True))
        except Invalid as err:
            f.close()
            raise TaxposeError(self.partial, f"cannot resume: {err}") from None
        except BaseException:
            f.close()
            raise

    def __len__(self) -> int:
        return self._n

    def append(self, demo: Demo) -> None:
        """Validate ``demo`` and add it as the next demo; it is on disk when this returns."""
        if self._file is None:
            raise TaxposeError(self.partial, "the dataset writer is closed")
        clean = _prepare(demo, len(self._settings["goal_names"]), self.path, self._n)
        demos = self._file["demos"]
        _write_demo(demos, _INCOMPLETE, clean)
        demos.move(_INCOMPLETE, f"{self._n:06d}")
        self._file.flush()
        self._n += 1

    def abort(self) -> None:
        """Close the partial file without publishing it (it can be resumed later)."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def close(self) -> Path:
        """Close the partial file and rename it onto the final path; returns that path."""
        if self._file is None:
            return self.path
        self.abort()
        if self._n == 0:
            raise TaxposeError(self.partial, "no demos were written, so there is no dataset to publish")
        os.replace(self.partial, self.path)
        return self.path

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False


def _read_demo(g: Any, name: str, n_goals: int) -> Demo:
    if not isinstance(g, h5py.Group):
        raise Invalid(f"demo {name}: is not a group")
    fields: dict[str, Any] = {}
    for key in ("action_points", "anchor_points", *PER_POINT, "transform"):
        if key in g:
            if not isinstance(g[key], h5py.Dataset):
                raise Invalid(f"demo {name}: {key} is not a dataset")
            fields[key] = g[key][()]
        elif key.endswith("_points"):
            raise Invalid(f"demo {name}: missing dataset '{key}'")
    for key in DEMO_ATTRS:
        if key not in g.attrs:
            raise Invalid(f"demo {name}: missing attribute '{key}'")
        value = g.attrs[key]
        fields[key] = value.decode() if isinstance(value, bytes) else value
    try:
        return check_demo(Demo(**fields), n_goals)
    except Invalid as err:
        raise Invalid(f"demo {name}: {err}") from None


def _read_demos(group: Any, n_goals: int, allow_empty: bool = False) -> list[Demo]:
    if not isinstance(group, h5py.Group):
        raise Invalid("missing group '/demos'")
    names = sorted(group.keys())
    if not names and not allow_empty:
        raise Invalid("no demos")
    demos = []
    for i, name in enumerate(names):
        if name != f"{i:06d}":
            raise Invalid(f"demos must be named 000000, 000001, ... in order: expected {i:06d}, found {name!r}")
        demos.append(_read_demo(group[name], name, n_goals))
    return demos


def _open(path: Path, read: Any) -> Any:
    """read(f) on the HDF5 file at path, its problems raised as one-line errors naming the file."""
    if not path.exists():
        raise TaxposeError(path, "no such file")
    if path.is_dir():
        raise TaxposeError(path, "is a directory, not an HDF5 file")
    if not h5py.is_hdf5(path):
        raise TaxposeError(path, "not an HDF5 file")
    try:
        with h5py.File(path, "r") as f:
            return read(f)
    except Invalid as err:
        raise TaxposeError(path, str(err)) from None
    except OSError as err:
        raise TaxposeError(path, f"cannot read the HDF5 file ({err})") from None


def _load(path: Path) -> tuple[DatasetInfo, list[Demo]]:
    def read(f: h5py.File) -> tuple[DatasetInfo, list[Demo]]:
        attrs = parse_file_attrs(f.attrs)
        demos = _read_demos(f.get("demos"), len(attrs["goal_names"]))
        return DatasetInfo(**attrs, n_demos=len(demos)), demos

    return _open(path, read)


def read_info(path: str | os.PathLike) -> DatasetInfo:
    """A dataset file's validated attributes and its demo count, without reading (or checking) the demos:
    for a job that needs only the task, e.g. a DAgger shard that does not copy the earlier steps."""
    def read(f: h5py.File) -> DatasetInfo:
        attrs = parse_file_attrs(f.attrs)
        group = f.get("demos")
        if not isinstance(group, h5py.Group):
            raise Invalid("missing group '/demos'")
        return DatasetInfo(**attrs, n_demos=len(group))

    return _open(Path(path), read)


class Dataset:
    """A dataset file, validated and loaded into memory when opened."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.info, self._demos = _load(self.path)

    def __len__(self) -> int:
        return len(self._demos)

    def __getitem__(self, i: int) -> Demo:
        return replace(self._demos[i])

    def __iter__(self) -> Iterator[Demo]:
        return (replace(d) for d in self._demos)

    @property
    def num_goals(self) -> int:
        """How many goals the dataset is conditioned on (0 when not goal-conditioned)."""
        return len(self.info.goal_names)


def _stats(counts: list[int]) -> dict:
    return {"min": int(min(counts)), "mean": float(np.mean(counts)), "max": int(max(counts))}


def summarize(path: str | os.PathLike) -> dict:
    """A JSON-ready summary: file info, point-count stats, distinct ids, goal histogram."""
    ds = Dataset(path)
    demos = list(ds._demos)
    goals = [d.goal for d in demos]
    return {
        "path": str(ds.path),
        "file_size": ds.path.stat().st_size,
        **asdict(ds.info),
        "action_points": _stats([len(d.action_points) for d in demos]),
        "anchor_points": _stats([len(d.anchor_points) for d in demos]),
        "unique_action_ids": len({d.action_id for d in demos}),
        "unique_anchor_ids": len({d.anchor_id for d in demos}),
        "goal_histogram": {name: goals.count(i) for i, name in enumerate(ds.info.goal_names)},
        "demos_without_goal": goals.count(-1),
        "demos_with_transform": sum(d.transform is not None for d in demos),
    }
