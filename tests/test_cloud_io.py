"""Tests for taxpose_cli.cloud_io: round trips, colours, and every bad input."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from taxpose_cli.cloud_io import (
    SUPPORTED_FORMATS,
    read_cloud,
    read_cloud_with_colors,
    write_cloud,
)
from taxpose_cli.errors import TaxposeError


@pytest.fixture
def points() -> np.ndarray:
    """500 random points (500, 3) with a spread of magnitudes."""
    rng = np.random.default_rng(7)
    return rng.normal(scale=[0.1, 1.0, 10.0], size=(500, 3))


def _raises(path: Path, *fragments: str) -> TaxposeError:
    """read_cloud(path) must raise TaxposeError naming the file and each fragment."""
    with pytest.raises(TaxposeError) as info:
        read_cloud(path)
    msg = str(info.value)
    assert path.name in msg
    for frag in fragments:
        assert frag in msg, msg
    assert "\n" not in msg
    return info.value


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".xyz"])
def test_open3d_round_trip(tmp_path, points, ext):
    path = tmp_path / f"cloud{ext}"
    write_cloud(path, points)
    got = read_cloud(path)
    assert got.shape == (500, 3) and got.dtype == np.float64
    np.testing.assert_allclose(got, points, rtol=1e-6, atol=1e-6)
    assert sorted(os.listdir(tmp_path)) == [path.name]  # no temp files left


@pytest.mark.parametrize("ext", [".npy", ".npz"])
def test_numpy_round_trip_exact(tmp_path, points, ext):
    path = tmp_path / f"cloud{ext}"
    write_cloud(path, points)
    got = read_cloud(path)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, points)
    assert sorted(os.listdir(tmp_path)) == [path.name]


def test_upper_case_extension(tmp_path, points):
    path = tmp_path / "CLOUD.PLY"
    write_cloud(path, points)
    np.testing.assert_allclose(read_cloud(path), points, atol=1e-6)


def test_overwrite_replaces_content(tmp_path, points):
    path = tmp_path / "c.ply"
    write_cloud(path, points)
    write_cloud(path, points[:10] + 1.0)
    np.testing.assert_allclose(read_cloud(path), points[:10] + 1.0, atol=1e-6)


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".npz"])
def test_colors_round_trip(tmp_path, points, ext):
    colors = np.random.default_rng(1).random((500, 3))
    path = tmp_path / f"c{ext}"
    write_cloud(path, points, colors)
    got_pts, got_col = read_cloud_with_colors(path)
    np.testing.assert_allclose(got_pts, points, atol=1e-6)
    assert got_col is not None and got_col.shape == (500, 3)
    np.testing.assert_allclose(got_col, colors, atol=1.0 / 255 + 1e-9)  # stored as 8 bits


def test_no_colors_gives_none(tmp_path, points):
    path = tmp_path / "c.ply"
    write_cloud(path, points)
    assert read_cloud_with_colors(path)[1] is None


def test_npz_single_array_other_key(tmp_path, points):
    path = tmp_path / "c.npz"
    np.savez(path, xyz=points)
    np.testing.assert_array_equal(read_cloud(path), points)


def test_npz_points_key_preferred(tmp_path, points):
    path = tmp_path / "c.npz"
    np.savez(path, other=np.zeros((2, 2)), points=points)
    np.testing.assert_array_equal(read_cloud(path), points)


def test_npy_integer_array_becomes_float(tmp_path):
    path = tmp_path / "c.npy"
    np.save(path, np.arange(12).reshape(4, 3))
    got = read_cloud(path)
    assert got.dtype == np.float64 and got[3, 2] == 11.0


# ---- bad inputs ---------------------------------------------------------------------


def test_missing_file(tmp_path):
    _raises(tmp_path / "nope.ply", "no such file")


def test_directory(tmp_path):
    d = tmp_path / "dir.ply"
    d.mkdir()
    _raises(d, "directory")


def test_unknown_extension(tmp_path):
    p = tmp_path / "cloud.obj"
    p.write_text("v 0 0 0\n")
    err = _raises(p, "unsupported format", ".ply", ".npz")
    assert err.where == str(p)


@pytest.mark.parametrize("ext", SUPPORTED_FORMATS)
def test_empty_file(tmp_path, ext):
    p = tmp_path / f"empty{ext}"
    p.write_bytes(b"")
    _raises(p, "empty")


@pytest.mark.parametrize(
    "ext, problem",
    [(".ply", "not a PLY file"), (".pcd", "empty point cloud"), (".xyz", "line 1 is not 'x y z' numbers")],
)
def test_garbage_text(tmp_path, ext, problem, capfd):
    p = tmp_path / f"junk{ext}"
    p.write_text("hello world\nthis is not a point cloud\n")
    _raises(p, problem)
    assert "RPly" not in capfd.readouterr().err  # open3d's C-level noise is silenced


def test_garbage_npy(tmp_path):
    p = tmp_path / "junk.npy"
    p.write_text("definitely not numpy")
    _raises(p, "cannot parse as .npy")


def test_nan_in_npy(tmp_path, points):
    p = tmp_path / "nan.npy"
    bad = points.copy()
    bad[3, 1] = np.nan
    bad[7, 0] = np.inf
    np.save(p, bad)
    _raises(p, "contains 2 NaN or infinite coordinates")


def test_nan_in_ply(tmp_path, points):
    import open3d as o3d

    bad = points.copy()
    bad[0, 0] = np.nan
    p = tmp_path / "nan.ply"
    o3d.io.write_point_cloud(str(p), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(bad)))
    _raises(p, "contains 1 NaN or infinite coordinates")


@pytest.mark.parametrize("shape", [(10, 6), (30,), (4, 3, 1)])
def test_wrong_shape_npy(tmp_path, shape):
    p = tmp_path / "shape.npy"
    np.save(p, np.zeros(shape))
    _raises(p, "(K, 3)", str(shape))


def test_zero_points_npy(tmp_path):
    p = tmp_path / "zero.npy"
    np.save(p, np.zeros((0, 3)))
    _raises(p, "empty point cloud")


def test_non_numeric_npy(tmp_path):
    p = tmp_path / "str.npy"
    np.save(p, np.array([["a", "b", "c"]]))
    _raises(p, "non-numeric")


def test_npz_two_arrays_no_points(tmp_path, points):
    p = tmp_path / "two.npz"
    np.savez(p, alpha=points, beta=points)
    _raises(p, "alpha", "beta")


# ---- bad writes ---------------------------------------------------------------------


def test_write_unknown_extension_leaves_nothing(tmp_path, points):
    p = tmp_path / "out.obj"
    with pytest.raises(TaxposeError, match="out.obj.*unsupported format"):
        write_cloud(p, points)
    assert os.listdir(tmp_path) == []


def test_write_bad_shape(tmp_path):
    with pytest.raises(TaxposeError, match=r"\(K, 3\)"):
        write_cloud(tmp_path / "o.ply", np.zeros((5, 2)))
    assert os.listdir(tmp_path) == []


def test_write_colors_to_xyz_refused(tmp_path, points):
    with pytest.raises(TaxposeError, match="cannot store colours"):
        write_cloud(tmp_path / "o.xyz", points, np.zeros((500, 3)))


def test_failed_write_leaves_no_temp(tmp_path, points, monkeypatch):
    """An exception mid-write (open3d failure) removes every temporary file."""
    import open3d as o3d

    real = o3d.io.write_point_cloud

    def half_write(name, cloud, **kw):
        real(name, cloud, **kw)  # the temp file exists on disk ...
        return False  # ... but open3d reports failure

    monkeypatch.setattr(o3d.io, "write_point_cloud", half_write)
    with pytest.raises(TaxposeError, match="could not write"):
        write_cloud(tmp_path / "o.pcd", points)
    assert os.listdir(tmp_path) == []


def test_failed_numpy_write_keeps_old_file(tmp_path, points, monkeypatch):
    p = tmp_path / "o.npy"
    write_cloud(p, points)

    def boom(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "save", boom)
    with pytest.raises(TaxposeError, match="No space left"):
        write_cloud(p, points + 1)
    assert os.listdir(tmp_path) == ["o.npy"]
    monkeypatch.undo()
    np.testing.assert_array_equal(read_cloud(p), points)


def test_write_into_directory_path(tmp_path, points):
    d = tmp_path / "d.ply"
    d.mkdir()
    with pytest.raises(TaxposeError, match="directory"):
        write_cloud(d, points)
    assert os.listdir(tmp_path) == ["d.ply"]


def test_unreadable_simulated(tmp_path, points, monkeypatch):
    """Same check as root, where chmod cannot make a file unreadable."""
    p = tmp_path / "secret.ply"
    write_cloud(p, points)
    monkeypatch.setattr(os, "access", lambda path, mode: False)
    _raises(p, "permission denied")
