"""Tests of the HDF5 dataset layer (taxpose_cli.dataset) and `taxpose data info`."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
import textwrap
from datetime import datetime, timezone
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from taxpose_cli.commands.data import app as data_app
from taxpose_cli.dataset import (
    Dataset, DatasetWriter, Demo, partial_path, read_info, summarize, write_dataset,
)
from taxpose_cli.errors import TaxposeError

REPO = Path(__file__).resolve().parents[1]
GOALS = ["rack", "shelf", "bowl", "box"]
SETTINGS = dict(task="ndf.mug_place", phase="place", generator={"n": 5, "noise": [0.1, 0.2]},
                seed=7, goal_names=GOALS)


def rigid(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = q, rng.normal(size=3)
    return t


def make_demo(i: int, full: bool = True) -> Demo:
    """A deterministic demo: point counts vary with ``i``; optional fields when ``full``."""
    rng = np.random.default_rng(i)
    ka, kb = 10 + i, 20 + 2 * i
    demo = Demo(rng.normal(size=(ka, 3)).astype(np.float32), rng.normal(size=(kb, 3)).astype(np.float32),
                action_id=f"mug{i % 2}", anchor_id="rack0", action_scale=1.0 + i / 10,
                anchor_scale=0.5, goal=i % len(GOALS), seed=100 + i)
    if full:
        demo = dataclasses.replace(
            demo, transform=rigid(rng),
            action_labels=rng.integers(0, 5, ka).astype(np.int32),
            anchor_labels=rng.integers(0, 5, kb).astype(np.int32),
            action_colors=rng.integers(0, 256, (ka, 3)).astype(np.uint8),
            anchor_colors=rng.integers(0, 256, (kb, 3)).astype(np.uint8))
    return demo


def assert_same(a: Demo, b: Demo) -> None:
    for f in dataclasses.fields(Demo):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert isinstance(x, np.ndarray) and isinstance(y, np.ndarray), f.name
            assert x.dtype == y.dtype and np.array_equal(x, y), f.name
        else:
            assert x == y and type(x) is type(y), f.name


@pytest.fixture
def good(tmp_path: Path) -> Path:
    """A valid 5-demo file (demo 1 has no optional fields)."""
    demos = [make_demo(i, full=i != 1) for i in range(5)]
    return write_dataset(tmp_path / "good.h5", demos, **SETTINGS)


# --- writing and reading back ---------------------------------------------------------

def test_roundtrip_equal(good: Path):
    ds = Dataset(good)
    assert len(ds) == 5 and ds.num_goals == 4
    for i, demo in enumerate(ds):
        assert_same(demo, make_demo(i, full=i != 1))
    assert ds[1].transform is None and ds[1].action_labels is None and ds[1].anchor_colors is None
    info = ds.info
    assert (info.task, info.phase, info.seed, info.n_demos) == ("ndf.mug_place", "place", 7, 5)
    assert info.generator == {"n": 5, "noise": [0.1, 0.2]} and info.goal_names == GOALS
    assert info.schema_version == 1 and info.taxpose_version
    assert datetime.fromisoformat(info.created).utcoffset() == timezone.utc.utcoffset(None)


def test_file_layout_and_compression(good: Path):
    with h5py.File(good, "r") as f:
        assert f.attrs["schema_version"] == 1 and json.loads(f.attrs["goal_names"]) == GOALS
        assert sorted(f["demos"]) == [f"{i:06d}" for i in range(5)]
        assert "transform" not in f["demos/000001"] and "action_labels" not in f["demos/000001"]
        g = f["demos/000000"]
        for key in ("action_points", "anchor_points", "action_labels", "anchor_colors"):
            assert g[key].compression == "gzip" and g[key].compression_opts == 4, key
            assert g[key].shuffle and g[key].chunks is not None, key
        assert g["transform"].dtype == np.float64 and g["action_labels"].dtype == np.int32
        assert g.attrs["goal"] == 0 and g.attrs["action_id"] == "mug0"


def test_write_casts_float64_points(tmp_path: Path):
    pts = np.random.default_rng(0).normal(size=(7, 3))
    path = write_dataset(tmp_path / "a.h5", [Demo(pts, pts[:3])], task="t")
    back = Dataset(path)[0]
    assert back.action_points.dtype == np.float32 and np.array_equal(back.action_points, pts.astype(np.float32))
    assert back.goal == -1 and back.transform is None and Dataset(path).info.goal_names == []


def test_failed_write_leaves_no_file(tmp_path: Path):
    def demos():
        yield make_demo(0)
        yield make_demo(1)
        yield dataclasses.replace(make_demo(2), anchor_points=np.zeros((4, 2), np.float32))

    with pytest.raises(TaxposeError) as err:
        write_dataset(tmp_path / "bad.h5", demos(), **SETTINGS)
    assert str(err.value) == f"{tmp_path / 'bad.h5'}: demo 000002: anchor_points has shape (4, 2), expected (K, 3)"
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("change, problem", [
    (dict(goal=4), "demo 000000: goal 4 out of range for 4 goal_names"),
    (dict(action_points=np.full((3, 3), np.nan, np.float32)), "demo 000000: action_points contains NaN"),
    (dict(transform=np.diag([2.0, 1, 1, 1])), "demo 000000: transform is not a rigid transform"),
    (dict(action_labels=np.zeros(3, np.int32)), "demo 000000: action_labels has shape (3,), expected (10,)"),
    (dict(action_colors=np.full((10, 3), 300)), "demo 000000: action_colors has values outside the uint8 range"),
])
def test_write_validates(tmp_path: Path, change: dict, problem: str):
    with pytest.raises(TaxposeError, match=problem.replace("(", r"\(").replace(")", r"\)")):
        write_dataset(tmp_path / "x.h5", [dataclasses.replace(make_demo(0), **change)], **SETTINGS)
    assert not (tmp_path / "x.h5").exists()


def test_write_no_demos(tmp_path: Path):
    with pytest.raises(TaxposeError, match="no demos"):
        write_dataset(tmp_path / "x.h5", [], task="t")
    assert list(tmp_path.iterdir()) == []


# --- validation of crafted bad files ----------------------------------------------------

def _replace(g: h5py.Group, key: str, value: np.ndarray) -> None:
    del g[key]
    g.create_dataset(key, data=value)


CORRUPTIONS = {
    "bad shape": (lambda f: _replace(f["demos/000003"], "action_points", np.zeros((10, 2), np.float32)),
                  "demo 000003: action_points has shape (10, 2), expected (K, 3)"),
    "missing attr": (lambda f: f.attrs.__delitem__("task"), "missing attribute 'task'"),
    "newer schema": (lambda f: f.attrs.__setitem__("schema_version", 7),
                     "schema_version 7 is newer than this taxpose understands (1)"),
    "nan": (lambda f: _replace(f["demos/000002"], "anchor_points", np.full((5, 3), np.inf, np.float32)),
            "demo 000002: anchor_points contains NaN or infinite values"),
    "goal range": (lambda f: f["demos/000001"].attrs.__setitem__("goal", 5),
                   "demo 000001: goal 5 out of range for 4 goal_names"),
    "no demos": (lambda f: [f["demos"].__delitem__(n) for n in list(f["demos"])], "no demos"),
    "not rigid": (lambda f: _replace(f["demos/000004"], "transform", np.diag([1.0, 1, 1.5, 1])),
                  "demo 000004: transform is not a rigid transform"),
    "reflection": (lambda f: _replace(f["demos/000004"], "transform", np.diag([1.0, 1, -1, 1])),
                   "demo 000004: transform is not a rigid transform"),
    "last row": (lambda f: _replace(f["demos/000004"], "transform", np.array(
        [[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]])), "demo 000004: transform is not a rigid transform"),
    "dtype": (lambda f: _replace(f["demos/000000"], "action_points", np.zeros((4, 3))),
              "demo 000000: action_points has dtype float64, expected float32"),
    "labels": (lambda f: _replace(f["demos/000000"], "anchor_labels", np.zeros(3, np.int32)),
               "demo 000000: anchor_labels has shape (3,), expected (20,)"),
    "missing points": (lambda f: f["demos/000002"].__delitem__("anchor_points"),
                       "demo 000002: missing dataset 'anchor_points'"),
    "missing demo attr": (lambda f: f["demos/000002"].attrs.__delitem__("seed"),
                          "demo 000002: missing attribute 'seed'"),
    "gap": (lambda f: f["demos"].move("000002", "000009"), "expected 000002, found '000003'"),
    "bad json": (lambda f: f.attrs.__setitem__("goal_names", "[oops"), "attribute 'goal_names' is not valid JSON"),
    "no group": (lambda f: f.__delitem__("demos"), "missing group '/demos'"),
    "bad scale": (lambda f: f["demos/000000"].attrs.__setitem__("action_scale", -1.0),
                  "demo 000000: action_scale must be a positive finite number"),
}


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_reader_rejects(good: Path, name: str):
    corrupt, problem = CORRUPTIONS[name]
    with h5py.File(good, "a") as f:
        corrupt(f)
    with pytest.raises(TaxposeError) as err:
        Dataset(good)
    assert err.value.where == str(good) and str(err.value).startswith(f"{good}: ")
    assert problem in err.value.problem


def test_missing_and_non_hdf5(tmp_path: Path):
    with pytest.raises(TaxposeError) as err:
        Dataset(tmp_path / "nope.h5")
    assert str(err.value) == f"{tmp_path / 'nope.h5'}: no such file"
    (tmp_path / "text.h5").write_text("hello")
    with pytest.raises(TaxposeError) as err:
        Dataset(tmp_path / "text.h5")
    assert str(err.value) == f"{tmp_path / 'text.h5'}: not an HDF5 file"


def test_read_info_is_the_loaded_info_without_the_demos(good: Path, tmp_path: Path):
    assert read_info(good) == Dataset(good).info
    with h5py.File(good, "a") as f:  # a demo read_info does not look at: only Dataset refuses it
        del f["demos/000003/anchor_points"]
    assert read_info(good).n_demos == 5
    with pytest.raises(TaxposeError):
        Dataset(good)
    with h5py.File(good, "a") as f:
        del f.attrs["task"]
    with pytest.raises(TaxposeError) as err:
        read_info(good)
    assert str(err.value).startswith(f"{good}: ")
    with pytest.raises(TaxposeError) as err:
        read_info(tmp_path / "nope.h5")
    assert str(err.value) == f"{tmp_path / 'nope.h5'}: no such file"


# --- incremental writer ------------------------------------------------------------------

def test_writer_publishes_on_close(tmp_path: Path):
    path = tmp_path / "w.h5"
    with DatasetWriter(path, **SETTINGS) as w:
        for i in range(3):
            w.append(make_demo(i))
            assert partial_path(path).exists() and not path.exists()
        with pytest.raises(TaxposeError, match="demo 000003: goal 9 out of range"):
            w.append(dataclasses.replace(make_demo(3), goal=9))
        assert len(w) == 3
    assert path.exists() and not partial_path(path).exists()
    for i, demo in enumerate(Dataset(path)):
        assert_same(demo, make_demo(i))


KILLED_RUN = """
import os, sys
sys.path[:0] = [{repo!r}, {tests!r}]
from test_dataset import SETTINGS, make_demo
from taxpose_cli.dataset import DatasetWriter
w = DatasetWriter({path!r}, **SETTINGS)
for i in range(3):
    w.append(make_demo(i))
os._exit(0)  # killed: never closed
"""


@pytest.fixture
def killed(tmp_path: Path) -> Path:
    """The final path of a run that appended 3 demos and died without closing."""
    path = tmp_path / "k.h5"
    script = KILLED_RUN.format(repo=str(REPO), tests=str(REPO / "tests"), path=str(path))
    subprocess.run([sys.executable, "-c", textwrap.dedent(script)], check=True, timeout=60)
    assert partial_path(path).exists() and not path.exists()
    return path


def test_writer_resume_after_kill(killed: Path):
    with h5py.File(partial_path(killed), "a") as f:  # also a half-written 4th demo
        f["demos"].create_group(".incomplete").create_dataset("action_points", data=np.zeros((2, 3)))
    with DatasetWriter(killed, **SETTINGS, resume=True) as w:
        assert len(w) == 3
        for i in range(3, 5):
            w.append(make_demo(i))
    ds = Dataset(killed)
    assert len(ds) == 5 and not partial_path(killed).exists()
    for i, demo in enumerate(ds):
        assert_same(demo, make_demo(i))


def test_writer_resume_refuses_other_settings(killed: Path):
    with pytest.raises(TaxposeError) as err:
        DatasetWriter(killed, **{**SETTINGS, "seed": 8}, resume=True)
    assert err.value.where == str(partial_path(killed))
    assert "cannot resume: seed is 7 in the partial file but 8 was asked for" in str(err.value)


def test_writer_without_resume_starts_over(killed: Path):
    w = DatasetWriter(killed, **SETTINGS)
    assert len(w) == 0
    w.abort()


def test_writer_exception_keeps_partial(tmp_path: Path):
    path = tmp_path / "e.h5"
    with pytest.raises(RuntimeError):
        with DatasetWriter(path, **SETTINGS) as w:
            w.append(make_demo(0))
            raise RuntimeError("generator crashed")
    assert not path.exists() and partial_path(path).exists()
    with DatasetWriter(path, **SETTINGS, resume=True) as w:
        assert len(w) == 1
    assert len(Dataset(path)) == 1


# --- summary and CLI ---------------------------------------------------------------------

def test_summarize(good: Path):
    s = summarize(good)
    assert s["task"] == "ndf.mug_place" and s["n_demos"] == 5 and s["file_size"] == good.stat().st_size
    assert s["action_points"] == {"min": 10, "mean": 12.0, "max": 14}
    assert s["anchor_points"] == {"min": 20, "mean": 24.0, "max": 28}
    assert s["unique_action_ids"] == 2 and s["unique_anchor_ids"] == 1
    assert s["goal_histogram"] == {"rack": 2, "shelf": 1, "bowl": 1, "box": 1}
    assert s["demos_without_goal"] == 0 and s["demos_with_transform"] == 4


def test_cli_info_table(good: Path):
    result = CliRunner().invoke(data_app, ["info", str(good)])
    assert result.exit_code == 0, result.output
    assert "ndf.mug_place" in result.output
    assert re.search(r"\bdemos\s+\S\s+5\s", result.output), result.output


def test_cli_info_json(good: Path):
    result = CliRunner().invoke(data_app, ["info", str(good), "--json"])
    assert result.exit_code == 0, result.output
    s = json.loads(result.output)
    assert s["task"] == "ndf.mug_place" and s["n_demos"] == 5 and s["goal_names"] == GOALS


def test_cli_info_missing_file(tmp_path: Path):
    result = CliRunner().invoke(data_app, ["info", str(tmp_path / "nope.h5")])
    assert result.exit_code != 0
    assert isinstance(result.exception, TaxposeError)
    assert str(result.exception) == f"{tmp_path / 'nope.h5'}: no such file"


def test_writer_resume_damaged_partial(tmp_path: Path):
    path = tmp_path / "d.h5"
    partial_path(path).write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 40)  # truncated by a kill
    with pytest.raises(TaxposeError, match="cannot resume: the partial file is damaged"):
        DatasetWriter(path, **SETTINGS, resume=True)


def test_data_merge_joins_shards_and_refuses_mismatches(tmp_path):
    from taxpose_cli.cli import app as taxpose_app

    rng = np.random.default_rng(3)

    def shard(name, i, seed=7, task="ndf.mug_place"):
        demos = [Demo(rng.normal(size=(30, 3)).astype(np.float32), rng.normal(size=(40, 3)).astype(np.float32),
                      seed=i * 10 + j) for j in range(2)]
        write_dataset(tmp_path / name, demos, task=task, phase="train", seed=seed,
                      generator={"n": 4, "shard": f"{i}/2", "workers": i + 1})
        return demos

    a, b = shard("s0.h5", 0), shard("s1.h5", 1)
    result = CliRunner().invoke(taxpose_app, ["data", "merge", str(tmp_path / "s0.h5"), str(tmp_path / "s1.h5"),
                                              "-o", str(tmp_path / "all.h5")])
    assert result.exit_code == 0, result.output
    merged = Dataset(tmp_path / "all.h5")
    assert [d.seed for d in merged] == [d.seed for d in a + b]
    assert np.array_equal(merged[3].anchor_points, b[1].anchor_points)
    assert merged.info.generator["n"] == 4 and "shard" not in merged.info.generator
    shard("other.h5", 2, seed=8)
    bad = CliRunner().invoke(taxpose_app, ["data", "merge", str(tmp_path / "s0.h5"), str(tmp_path / "other.h5"),
                                           "-o", str(tmp_path / "bad.h5")])
    assert bad.exit_code == 2 and "other.h5" in bad.output and not (tmp_path / "bad.h5").exists()
