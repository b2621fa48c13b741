"""Read and write point clouds (PLY, PCD, XYZ, NPY, NPZ) with one-line errors.

Every bad input raises :class:`TaxposeError` naming the file and the problem;
writes are atomic (a temporary file beside the target, renamed onto it).

PLY and XYZ are read and written with numpy alone (:mod:`taxpose_cli.ply`), so the common formats
work where open3d cannot load (its wheel needs the system's libusb); PCD goes through open3d, imported
lazily because it is slow to import, and a failure to load it is a one-line error.
``backend="open3d"`` reads PLY and XYZ through open3d instead (the tests compare the two).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from taxpose_cli import ply
from taxpose_cli.errors import TaxposeError, atomic_write
from taxpose_cli.native import import_native
from taxpose_cli.quiet import silenced

SUPPORTED_FORMATS: tuple[str, ...] = (".ply", ".pcd", ".xyz", ".npy", ".npz")
_OPEN3D_FORMATS = (".pcd",)  # formats only open3d reads here; it can read .ply and .xyz too
_COLOR_FORMATS = (".ply", ".pcd", ".npz")  # formats that can store colours


def _suffix(path: Path) -> str:
    """Lower-case extension, or a TaxposeError when it is not supported."""
    ext = path.suffix.lower()
    if ext not in SUPPORTED_FORMATS:
        shown = f"'{path.suffix}'" if path.suffix else "no extension"
        raise TaxposeError(
            path, f"unsupported format ({shown}); supported: {', '.join(SUPPORTED_FORMATS)}"
        )
    return ext


def _open3d(purpose: str):
    """Import open3d with its own warnings turned down to errors; a one-line error if it cannot load."""
    open3d = import_native("open3d", purpose)  # slow: only when a PCD (or backend="open3d") is touched
    open3d.utility.set_verbosity_level(open3d.utility.VerbosityLevel.Error)
    return open3d


def _check_readable(path: Path) -> None:
    """Missing file, directory, permission, zero size -> TaxposeError."""
    if not path.exists():
        raise TaxposeError(path, "no such file")
    if path.is_dir():
        raise TaxposeError(path, "is a directory, not a point-cloud file")
    if not os.access(path, os.R_OK):
        raise TaxposeError(path, "permission denied (file is not readable)")
    if path.stat().st_size == 0:
        raise TaxposeError(path, "empty point cloud (file is 0 bytes)")


def _check_points(path: Path, arr: np.ndarray) -> np.ndarray:
    """Validate an array as (K, 3) finite numbers; returns float64 (K, 3)."""
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.number):
        raise TaxposeError(path, f"array has non-numeric dtype {arr.dtype}")
    if np.iscomplexobj(arr):
        raise TaxposeError(path, f"array has complex dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise TaxposeError(path, f"expected an array of shape (K, 3), got {arr.shape}")
    if arr.shape[0] == 0:
        raise TaxposeError(path, "empty point cloud (0 points)")
    pts = arr.astype(np.float64)  # (K, 3)
    bad = int(np.count_nonzero(~np.isfinite(pts)))
    if bad:
        raise TaxposeError(path, f"contains {bad} NaN or infinite coordinates")
    return pts


def _check_colors(path: Path, colors: np.ndarray, k: int) -> np.ndarray:
    """Validate colours as (k, 3) in [0, 1]; integers are taken as 0..255."""
    colors = np.asarray(colors)
    if colors.dtype == bool or not np.issubdtype(colors.dtype, np.number):
        raise TaxposeError(path, f"colours have non-numeric dtype {colors.dtype}")
    if colors.shape != (k, 3):
        raise TaxposeError(path, f"expected colours of shape ({k}, 3), got {colors.shape}")
    if np.issubdtype(colors.dtype, np.integer):
        colors = colors / 255.0
    colors = colors.astype(np.float64)  # (K, 3)
    if not np.all(np.isfinite(colors)) or colors.min() < 0.0 or colors.max() > 1.0:
        raise TaxposeError(path, "colours must be finite values in [0, 1]")
    return colors


def _read_open3d(path: Path, ext: str) -> tuple[np.ndarray, np.ndarray | None]:
    """open3d returns an empty cloud (no exception) for garbage: treat that as an error."""
    o3d = _open3d(f"reading {path.name}")
    try:
        with silenced(2):  # open3d's RPly prints parse errors on fd 2
            cloud = o3d.io.read_point_cloud(str(path), format=ext[1:])
    except Exception as err:  # open3d raises RuntimeError on some inputs
        raise TaxposeError(path, f"cannot parse as {ext}: {err}") from None
    pts = np.asarray(cloud.points)  # (K, 3)
    if pts.shape[0] == 0:
        raise TaxposeError(path, f"empty point cloud (0 points; not a valid {ext} file?)")
    colors = np.asarray(cloud.colors) if cloud.has_colors() else None
    return pts, colors


def _read_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        pts, colors = ply.read_ply(path.read_bytes())
    except PermissionError:
        raise TaxposeError(path, "permission denied (file is not readable)") from None
    except ValueError as err:
        raise TaxposeError(path, f"cannot parse as .ply: {err}") from None
    if pts.shape[0] == 0:
        raise TaxposeError(path, "empty point cloud (0 points)")
    return pts, colors


def _read_xyz(path: Path) -> np.ndarray:
    """One point a line, ``x y z`` (further columns ignored); blank lines and ``#`` comments skipped."""
    rows = []
    try:
        text = path.read_text(errors="replace")
    except PermissionError:
        raise TaxposeError(path, "permission denied (file is not readable)") from None
    for number, line in enumerate(text.splitlines(), start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        try:
            if len(words) < 3:
                raise ValueError
            rows.append([float(w) for w in words[:3]])
        except ValueError:
            raise TaxposeError(path, f"cannot parse as .xyz: line {number} is not 'x y z' numbers") from None
    if not rows:
        raise TaxposeError(path, "empty point cloud (0 points)")
    return np.array(rows, dtype=np.float64)  # (K, 3)


def _load_numpy(path: Path, ext: str):
    """np.load without pickles; any parse failure -> TaxposeError."""
    try:
        return np.load(path, allow_pickle=False)
    except PermissionError:
        raise TaxposeError(path, "permission denied (file is not readable)") from None
    except Exception as err:
        raise TaxposeError(path, f"cannot parse as {ext}: {err}") from None


def _read_npz(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Key ``points`` if present, else the only array; ``colors`` optional."""
    with _load_numpy(path, ".npz") as data:
        keys = list(data.keys())
        if "points" in keys:
            key = "points"
        elif len(keys) == 1:
            key = keys[0]
        elif not keys:
            raise TaxposeError(path, "empty point cloud (the .npz holds no arrays)")
        else:
            raise TaxposeError(
                path, f"no 'points' array and several arrays to choose from: {', '.join(keys)}"
            )
        try:
            pts = data[key]
            colors = data["colors"] if key == "points" and "colors" in keys else None
        except Exception as err:
            raise TaxposeError(path, f"cannot read array '{key}': {err}") from None
    return pts, colors


def read_cloud_with_colors(
    path: str | os.PathLike, backend: str = "numpy"
) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a cloud: points (K, 3) float64 and colours (K, 3) in [0, 1] or None.

    ``backend``: ``numpy`` reads PLY and XYZ with numpy (PCD always goes through open3d); ``open3d``
    reads those through open3d as well.
    """
    if backend not in ("numpy", "open3d"):
        raise ValueError(f"unknown backend {backend!r}")
    path = Path(path)
    ext = _suffix(path)
    _check_readable(path)
    if ext in _OPEN3D_FORMATS or (backend == "open3d" and ext in (".ply", ".xyz")):
        pts, colors = _read_open3d(path, ext)
    elif ext == ".ply":
        pts, colors = _read_ply(path)
    elif ext == ".xyz":
        pts, colors = _read_xyz(path), None
    elif ext == ".npy":
        pts, colors = _load_numpy(path, ext), None
        if not isinstance(pts, np.ndarray):
            raise TaxposeError(path, "cannot parse as .npy (not a single array)")
    else:
        pts, colors = _read_npz(path)
    pts = _check_points(path, np.asarray(pts))
    if colors is not None:
        colors = _check_colors(path, colors, pts.shape[0])
    return pts, colors


def read_cloud(path: str | os.PathLike, backend: str = "numpy") -> np.ndarray:
    """Read a cloud's points as a (K, 3) float64 array (K >= 1, all finite)."""
    return read_cloud_with_colors(path, backend)[0]


def _write_open3d(tmp: Path, ext: str, pts: np.ndarray, colors: np.ndarray | None, name: str) -> bool:
    """open3d picks the format from the extension: write to ``tmp + ext``, then rename."""
    o3d = _open3d(f"writing {name}")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if colors is not None:
        cloud.colors = o3d.utility.Vector3dVector(colors)
    inner = tmp.with_name(tmp.name + ext)
    try:
        with silenced(2):  # open3d's RPly prints parse errors on fd 2
            ok = o3d.io.write_point_cloud(str(inner), cloud, write_ascii=(ext == ".xyz"))
        if ok:
            os.replace(inner, tmp)
        return bool(ok)
    finally:
        with contextlib.suppress(FileNotFoundError):
            inner.unlink()


def _write_numpy(tmp: Path, ext: str, pts: np.ndarray, colors: np.ndarray | None) -> None:
    """Through a file object, so numpy does not append its own extension."""
    with open(tmp, "wb") as f:
        if ext == ".ply":
            f.write(ply.ply_bytes(pts, colors))
        elif ext == ".xyz":
            np.savetxt(f, pts, fmt="%.17g")
        elif ext == ".npy":
            np.save(f, pts)
        elif colors is None:
            np.savez(f, points=pts)
        else:
            np.savez(f, points=pts, colors=colors)


def write_cloud(
    path: str | os.PathLike, points: np.ndarray, colors: np.ndarray | None = None
) -> None:
    """Write points (K, 3) and optional colours (K, 3, in [0, 1]) atomically.

    XYZ cannot store colours and NPY stores points only; colours given for
    them are an error rather than silently dropped.
    """
    path = Path(path)
    ext = _suffix(path)
    pts = _check_points(path, np.asarray(points))
    if colors is not None:
        if ext not in _COLOR_FORMATS:
            raise TaxposeError(path, f"{ext} cannot store colours; use .ply, .pcd or .npz")
        colors = _check_colors(path, colors, pts.shape[0])
    if path.is_dir():
        raise TaxposeError(path, "is a directory")
    try:
        with atomic_write(path) as tmp:
            if ext in _OPEN3D_FORMATS:
                if not _write_open3d(tmp, ext, pts, colors, path.name):
                    raise TaxposeError(path, f"open3d could not write the {ext} file")
            else:
                _write_numpy(tmp, ext, pts, colors)
    except OSError as err:  # atomic_write has removed its temporary file
        raise TaxposeError(path, f"cannot write: {err.strerror or err}") from None
