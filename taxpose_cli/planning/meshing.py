"""Watertight triangle meshes from observed point clouds: a signed-distance grid + marching cubes.

Conventions: the cloud is a row array (K, 3) in the frame of its file (metres); the mesh's
vertices are in that same frame. The grid is axis-aligned with voxel centres at
``origin + voxel * (i, j, k)`` and is padded so that the surface always closes.

Method (``s`` = the cloud's median nearest-neighbour spacing):

1. ``d(x)``: distance from each voxel centre to the nearest cloud point (KD-tree, capped);
2. shell ``S = {d < t}``, ``t = max(2 voxels, 3 s)``, bridges the gaps between samples (a
   random sampling has holes a few spacings wide), then a binary closing of 2 voxels patches
   the pinholes of sparser regions; ``F = binary_fill_holes(S)`` is the shell and what it
   encloses, i.e. the object dilated by t;
3. closed solid: the voxels of ``F`` farther than t from ``F``'s boundary (sub-voxel distance
   to that boundary's marching-cubes vertices), i.e. ``F`` eroded by t: a morphological
   closing of the object, exact on planes, convex corners and spheres; its field is
   ``t - distance``;
4. the points this solid does not explain (thin parts ≤ 2t thick, partial single-view scans,
   plates, pegs, handles) get a slab ``d - h``, ``h = max(1 voxel, 1.5 s)``: the observed surface
   thickened by h on each side (collision checks stay conservative);
5. the union (minimum) of the fields, cut by marching cubes at 0.

The solid's signed distance (metres, negative inside; Euclidean distance transform, accurate to
about half a voxel) is kept for containment and penetration-depth queries.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from taxpose_cli.errors import TaxposeError

if TYPE_CHECKING:
    import trimesh

MAX_VOXELS = 24_000_000  # ~100 MB per float32 grid
CLOSING = 2  # voxels: holes up to ~2 × CLOSING voxels wide in the shell are closed
_EPS = 1e-9


@dataclass
class Reconstruction:
    """A mesh and the signed distance of the solid it bounds, on the voxel grid."""

    mesh: "trimesh.Trimesh"
    sdf: np.ndarray  # (nx, ny, nz) float32, metres, negative inside
    origin: np.ndarray  # (3,) centre of voxel (0, 0, 0)
    voxel: float
    shell: float  # t, the closing shell's half-thickness (metres)
    slab: float  # h, the half-thickness given to thin or partial surfaces (metres)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Trilinear signed distance (N,) at row-array points (N, 3); far positive off the grid."""
        from scipy.ndimage import map_coordinates

        idx = ((np.asarray(points, dtype=np.float64) - self.origin) / self.voxel).T  # (3, N)
        far = float(self.voxel * max(self.sdf.shape))
        return map_coordinates(self.sdf, idx, order=1, mode="constant", cval=far)

    def sdf_at(self, p) -> float:
        """Signed distance of the voxel centre nearest to one point (3,); plain Python, fast."""
        n = self.sdf.shape
        i = round((p[0] - self.origin[0]) / self.voxel)
        j = round((p[1] - self.origin[1]) / self.voxel)
        k = round((p[2] - self.origin[2]) / self.voxel)
        if 0 <= i < n[0] and 0 <= j < n[1] and 0 <= k < n[2]:
            return float(self.sdf[i, j, k])
        return float(self.voxel * max(n))

    def signed_distance_nearest(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (N,) of the nearest voxel centre to each point (N, 3); fast, ±½ voxel."""
        idx = np.rint((points - self.origin) * (1.0 / self.voxel)).astype(np.intp)  # (N, 3)
        inside = ((idx >= 0) & (idx < self.sdf.shape)).all(axis=1)  # (N,)
        out = np.full(len(idx), float(self.voxel * max(self.sdf.shape)))
        i = idx[inside]
        out[inside] = self.sdf[i[:, 0], i[:, 1], i[:, 2]]
        return out


def point_spacing(points: np.ndarray, sample: int = 20_000) -> float:
    """Median nearest-neighbour distance of (up to ``sample`` evenly spaced) points (K, 3)."""
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return 0.0
    step = max(1, len(points) // sample)
    sub = points[::step]  # (<=sample, 3)
    dist, _ = cKDTree(points).query(sub, k=2)
    return float(np.median(dist[:, 1]))


def _grid(points: np.ndarray, voxel: float, pad: int, where: str) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Origin (3,) and shape of a grid holding the points with ``pad`` voxels on each side."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    origin = lo - pad * voxel
    shape = tuple(int(n) for n in np.ceil((hi - lo) / voxel).astype(int) + 2 * pad + 1)
    if int(np.prod(shape, dtype=np.int64)) > MAX_VOXELS:
        raise TaxposeError(where, f"voxel size {voxel:g} m gives a {shape[0]}x{shape[1]}x{shape[2]} grid "
                                  f"(over {MAX_VOXELS:,} voxels); use a larger --voxel")
    return origin, shape  # type: ignore[return-value]


def _centres(origin: np.ndarray, shape, voxel: float, mask: np.ndarray | None = None) -> np.ndarray:
    """Voxel centres (V, 3) of the whole grid, or of the voxels where ``mask`` is true, in C order."""
    if mask is None:
        axes = [origin[i] + voxel * np.arange(shape[i]) for i in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return origin + voxel * np.argwhere(mask)


def _distance_grid(points: np.ndarray, origin: np.ndarray, shape, voxel: float, cap: float) -> np.ndarray:
    """Distance (nx, ny, nz) from each voxel centre to the nearest point, capped at ``cap``."""
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(points).query(_centres(origin, shape, voxel), k=1, distance_upper_bound=cap)
    return np.minimum(dist, cap).reshape(shape)


def _closed_solid(d: np.ndarray, origin, voxel: float, t: float) -> np.ndarray:
    """Field (nx, ny, nz), ``t - distance to F's boundary`` inside ``F``, +inf outside it.

    ``F`` (the shell and what it encloses) is the object dilated by t; the distance from inside
    ``F`` to its boundary (sub-voxel: to the marching-cubes vertices of ``F``'s boundary), minus
    t, erodes it back: a morphological closing, exact on planes, convex corners and spheres.
    """
    from scipy import ndimage
    from scipy.spatial import cKDTree
    from skimage.measure import marching_cubes

    shell = ndimage.binary_closing(d < t, iterations=CLOSING)  # patches pinholes of sparse regions
    filled = ndimage.binary_fill_holes(shell) | (d < t)
    outer = np.where(filled, np.minimum(d - t, -_EPS), np.maximum(d - t, _EPS))  # < 0 exactly on F
    verts, _, _, _ = marching_cubes(outer.astype(np.float32), level=0.0, spacing=(voxel,) * 3)
    cap = t + 3 * voxel
    dist, _ = cKDTree(verts + origin).query(_centres(origin, d.shape, voxel, filled), k=1,
                                            distance_upper_bound=cap)
    field = np.full(d.shape, np.inf)
    field[filled] = t - np.minimum(dist, cap)
    return field


def _fields(points, origin, shape, voxel: float, t: float, h: float) -> np.ndarray:
    """The implicit field (nx, ny, nz): negative inside the solid, positive outside."""
    from scipy.ndimage import map_coordinates, minimum_filter

    cap = 3.0 * max(t, h)
    d = _distance_grid(points, origin, shape, voxel, cap)  # (nx, ny, nz)
    solid = _closed_solid(d, origin, voxel, t)
    field = np.where(np.isfinite(solid), solid, d + _EPS)
    # A point is explained by the closed solid if it lies on it (within a voxel) where the solid is
    # over a voxel deep; the rest (thin parts, partial views) get a slab of half-width h.
    finite = np.where(np.isfinite(solid), solid, cap)
    coords = ((points - origin) / voxel).T  # (3, K)
    on = map_coordinates(finite, coords, order=1, mode="nearest") <= voxel
    deep = map_coordinates(minimum_filter(finite, size=5), coords, order=0, mode="nearest") <= -voxel
    loose = ~(on & deep)
    if loose.any():
        field = np.minimum(field, _distance_grid(points[loose], origin, shape, voxel, cap) - h)
    return field


def _signed_distance_grid(solid: np.ndarray, voxel: float) -> np.ndarray:
    """Signed distance (metres, float32) of a boolean solid grid, negative inside (±½ voxel)."""
    from scipy import ndimage

    outside = ndimage.distance_transform_edt(~solid) - 0.5
    inside = ndimage.distance_transform_edt(solid) - 0.5
    return (np.where(solid, -inside, outside) * voxel).astype(np.float32)


def reconstruct(points: np.ndarray, voxel: float = 0.005, *, where: str = "cloud",
                shell: float | None = None, slab: float | None = None) -> Reconstruction:
    """A watertight mesh (and the solid's signed distance) from a cloud (K, 3).

    ``voxel`` is the grid spacing in metres; ``shell`` (``t``) and ``slab`` (``h``) override the
    half-thicknesses of the module docstring.
    """
    import trimesh
    from skimage.measure import marching_cubes

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0 or not np.isfinite(points).all():
        raise TaxposeError(where, f"expected a finite (K, 3) cloud with K >= 1, got shape {points.shape}")
    if not (np.isfinite(voxel) and voxel > 0):
        raise TaxposeError("--voxel", f"must be a positive length in metres, got {voxel}")
    spacing = point_spacing(points)
    t = float(shell) if shell is not None else max(2.0 * voxel, 3.0 * spacing)
    h = float(slab) if slab is not None else max(1.0 * voxel, 1.5 * spacing)
    pad = int(np.ceil(max(t, h) / voxel)) + CLOSING + 2
    origin, shape = _grid(points, voxel, pad, where)
    field = _fields(points, origin, shape, voxel, t, h)  # (nx, ny, nz)
    if not (field < 0).any():
        raise TaxposeError(where, "the cloud gives an empty solid at this voxel size")
    verts, faces, _, _ = marching_cubes(field.astype(np.float32), level=0.0, spacing=(voxel,) * 3,
                                        gradient_direction="ascent", allow_degenerate=False)
    mesh = trimesh.Trimesh(verts.astype(np.float64) + origin, faces, process=True)
    if mesh.volume < 0:
        mesh.invert()
    return Reconstruction(mesh, _signed_distance_grid(field < 0, voxel), origin, float(voxel), t, h)
