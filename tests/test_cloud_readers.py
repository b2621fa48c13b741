"""PLY and XYZ without open3d: the numpy readers against open3d's on the same files, and a missing native
library as one line with exit code 2 (open3d made to fail to load in a subprocess)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from taxpose_cli import ply
from taxpose_cli.cloud_io import read_cloud, read_cloud_with_colors, write_cloud
from taxpose_cli.errors import TaxposeError

o3d = pytest.importorskip("open3d")  # installed by `make install`; the comparison needs both readers


@pytest.fixture
def cloud():
    rng = np.random.default_rng(3)
    return rng.normal(scale=[0.1, 1.0, 10.0], size=(257, 3)), rng.random((257, 3))


def _open3d_write(path: Path, pts, colors=None, ascii=False):
    c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if colors is not None:
        c.colors = o3d.utility.Vector3dVector(colors)
    assert o3d.io.write_point_cloud(str(path), c, write_ascii=ascii)


@pytest.mark.parametrize("ascii", [False, True])
@pytest.mark.parametrize("with_colors", [False, True])
def test_ply_written_by_open3d_reads_the_same(tmp_path, cloud, ascii, with_colors):
    pts, colors = cloud
    path = tmp_path / "c.ply"
    _open3d_write(path, pts, colors if with_colors else None, ascii)
    ours = read_cloud_with_colors(path, backend="numpy")
    theirs = read_cloud_with_colors(path, backend="open3d")
    np.testing.assert_array_equal(ours[0], theirs[0])
    if with_colors:
        np.testing.assert_allclose(ours[1], theirs[1], atol=1e-12)
        np.testing.assert_allclose(ours[1], colors, atol=0.5 / 255 + 1e-9)
    else:
        assert ours[1] is None and theirs[1] is None


@pytest.mark.parametrize("ext", [".ply", ".xyz"])
def test_our_files_read_by_open3d(tmp_path, cloud, ext):
    pts, colors = cloud
    path = tmp_path / f"c{ext}"
    write_cloud(path, pts, colors if ext == ".ply" else None)
    theirs = read_cloud_with_colors(path, backend="open3d")
    np.testing.assert_array_equal(read_cloud(path), pts)  # exact: doubles (PLY) or 17 digits (XYZ)
    np.testing.assert_allclose(theirs[0], pts, rtol=1e-15, atol=0)
    if ext == ".ply":
        np.testing.assert_allclose(theirs[1], read_cloud_with_colors(path)[1], atol=1e-12)


def test_xyz_written_by_open3d_reads_the_same(tmp_path, cloud):
    path = tmp_path / "c.xyz"
    _open3d_write(path, cloud[0], ascii=True)
    np.testing.assert_array_equal(read_cloud(path, backend="numpy"), read_cloud(path, backend="open3d"))


def test_big_endian_float_ply_with_a_face_element(tmp_path):
    """float32 big-endian xyz, float colours, an extra property, faces after the vertices (a mesh file)."""
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5]], dtype=">f4")
    header = (
        "ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nproperty float intensity\nproperty float red\nproperty float green\n"
        "property float blue\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    )
    rows = np.zeros(3, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("i", ">f4"), ("r", ">f4"), ("g", ">f4"), ("b", ">f4")])
    rows["x"], rows["y"], rows["z"] = pts.T
    rows["i"], rows["r"], rows["g"], rows["b"] = 7.0, 0.25, 0.5, 1.0
    face = np.array([3], dtype="u1").tobytes() + np.array([0, 1, 2], dtype=">i4").tobytes()
    path = tmp_path / "mesh.ply"
    path.write_bytes(header.encode() + rows.tobytes() + face)
    got, colors = read_cloud_with_colors(path)
    np.testing.assert_array_equal(got, pts.astype(np.float64))
    np.testing.assert_array_equal(colors, np.tile([0.25, 0.5, 1.0], (3, 1)))
    np.testing.assert_array_equal(read_cloud(path, backend="open3d"), got)


def test_ascii_ply_with_an_element_before_the_vertices(tmp_path):
    text = (
        "ply\nformat ascii 1.0\nelement camera 1\nproperty float fx\nelement vertex 2\nproperty double x\n"
        "property double y\nproperty double z\nend_header\n525.0\n1 2 3\n4 5 6\n"
    )
    path = tmp_path / "cam.ply"
    path.write_text(text)
    np.testing.assert_array_equal(read_cloud(path), [[1, 2, 3], [4, 5, 6]])


@pytest.mark.parametrize(
    "body, problem",
    [
        ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n",
         "promises 3 vertices, the file has 1"),
        ("ply\nformat binary_little_endian 1.0\nelement vertex 9\nproperty double x\nproperty double y\n"
         "property double z\nend_header\n" + "x" * 16, "ends before its 9 vertices"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float u\nend_header\n1\n", "no x, y, z"),
        ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "no 'end_header'"),
        ("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
         "empty point cloud"),
    ],
)
def test_bad_ply_is_one_line_naming_the_file(tmp_path, body, problem):
    path = tmp_path / "bad.ply"
    path.write_bytes(body.encode())
    with pytest.raises(TaxposeError) as info:
        read_cloud(path)
    assert problem in str(info.value) and "bad.ply" in str(info.value) and "\n" not in str(info.value)


def test_xyz_comments_blank_lines_and_extra_columns(tmp_path):
    path = tmp_path / "c.xyz"
    path.write_text("# a scan\n\n1 2 3 0.5\n4 5 6  # a note\n")
    np.testing.assert_array_equal(read_cloud(path), [[1, 2, 3], [4, 5, 6]])
    path.write_text("1 2 3\n4 5\n")
    with pytest.raises(TaxposeError, match="line 2"):
        read_cloud(path)


def test_ply_bytes_header_is_what_open3d_writes():
    data = ply.ply_bytes(np.zeros((2, 3)), np.ones((2, 3)))
    assert data.startswith(b"ply\nformat binary_little_endian 1.0\n")
    assert len(data) - data.index(b"end_header\n") - len(b"end_header\n") == 2 * (3 * 8 + 3)


# ---- open3d cannot load -----------------------------------------------------------------------


def _run_without_open3d(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    """`taxpose ARGS` in a subprocess whose `import open3d` fails as it does without libusb."""
    stub = tmp_path / "stub"
    (stub / "open3d").mkdir(parents=True)
    (stub / "open3d" / "__init__.py").write_text(
        "raise ImportError('libusb-1.0.so.0: cannot open shared object file: No such file or directory')\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(stub), *sys.path]))
    return subprocess.run(
        [sys.executable, "-m", "taxpose_cli", *args], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
    )


def test_pcd_without_open3d_is_one_line_exit_2(tmp_path, cloud):
    write_cloud(tmp_path / "mug.pcd", cloud[0])
    write_cloud(tmp_path / "rack.ply", cloud[0])
    out = _run_without_open3d(tmp_path, "predict", "mug.pcd", "rack.ply", "--task", "ndf.mug_place", "-o", "p.json")
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip() == (
        "error: reading mug.pcd needs open3d, which cannot load: libusb-1.0.so.0 missing "
        "(apt-get install -y libusb-1.0-0)"
    )
    assert not (tmp_path / "p.json").exists()


def test_ply_and_xyz_predict_without_open3d(tmp_path, cloud):
    """The common formats need no open3d: the shipped model predicts from PLY and XYZ files."""
    pts = cloud[0] * 0.01
    write_cloud(tmp_path / "mug.xyz", pts)
    write_cloud(tmp_path / "rack.ply", pts + 0.3)
    out = _run_without_open3d(tmp_path, "predict", "mug.xyz", "rack.ply", "--task", "ndf.mug_place", "-o", "p.json")
    assert out.returncode == 0, out.stderr
    import json

    pose = np.array(json.loads((tmp_path / "p.json").read_text())["transform"])
    assert pose.shape == (4, 4) and np.allclose(pose[3], [0, 0, 0, 1])
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-5)
