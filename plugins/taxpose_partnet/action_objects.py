"""The small rigid action objects of the placement task (Ravens' block, bowl, disks, slim disk, ell, suction tip).

Each object is rebuilt from primitives at the shape and size of the Ravens point clouds (metres at scale 1,
in the clouds' own frame: the object's origin is where the cloud has it, z up):

==========  ==========================================================  ===========
name        shape (scale 1)                                            scale range
==========  ==========================================================  ===========
block       cube, edge 0.04, centred                                    2 – 4
bowl        shallow bowl, Ø 0.12, height 0.04, bottom at z = 0 (*)      2 – 3
disk0..3    annulus (the Hanoi rings), r 0.015 – 0.030/.035/.040/.045,  2 – 4
            height 0.01, centred
slimdisk    annulus r 0.015 – 0.045, height 0.005, centred              2 – 4
ell         L of two 0.08 × 0.03 × 0.04 bars meeting at the origin      2 – 3
suctiontip  stem r 0.005 (z 0 – 0.03) flaring to a cup r 0.0105 at 0.044   2 – 4
==========  ==========================================================  ===========

(*) no cloud of the bowl ships with the task data: its size is a guess after Ravens' ``bowl_size``
(0.12 × 0.12). Scale ranges are the reference implementation's.

The clouds the tool uses at run time are ``data/<name>.npy`` (float32, 3000 points each, farthest-point
subsets of the shared clouds; the bowl's is sampled from its mesh): see :func:`write_cloud_files`.
Meshes and URDFs for PyBullet are written on first use into a cache folder (:func:`urdf_path`).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

DATA_DIR = Path(__file__).parent / "data"
CLOUD_POINTS = 3000  # points per packaged cloud


@dataclass(frozen=True)
class ActionObject:
    name: str
    scale: tuple[float, float]  # (low, high) of the uniform random scale

    def random_scale(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(*self.scale))


ACTION_OBJECTS: dict[str, ActionObject] = {
    name: ActionObject(name, (2.0, 3.0) if name in ("bowl", "ell") else (2.0, 4.0))
    for name in ("block", "bowl", "disk0", "disk1", "disk2", "disk3", "slimdisk", "ell", "suctiontip")
}


def _box(lo, hi):
    import trimesh

    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(extents=hi - lo, transform=_translation((lo + hi) / 2))


def _translation(t):
    T = np.eye(4)
    T[:3, 3] = t
    return T


def pieces(name: str) -> list:
    """The object as a list of trimesh meshes at scale 1: each piece convex except the annuli and the bowl.

    The visual mesh is their concatenation; each piece is one collision shape (PyBullet takes a piece's
    convex hull, which for an annulus or a bowl only fills the hole or the hollow).
    """
    import trimesh

    if name == "block":
        return [_box([-0.02] * 3, [0.02] * 3)]
    if name.startswith("disk") or name == "slimdisk":
        r_out = {"disk0": 0.03, "disk1": 0.035, "disk2": 0.04, "disk3": 0.045, "slimdisk": 0.045}[name]
        return [trimesh.creation.annulus(0.015, r_out, height=0.005 if name == "slimdisk" else 0.01, sections=48)]
    if name == "ell":
        return [_box([-0.015, -0.015, -0.02], [0.065, 0.015, 0.02]), _box([-0.015, 0.015, -0.02], [0.015, 0.065, 0.02])]
    if name == "suctiontip":
        profile = [[0, 0], [0.005, 0], [0.005, 0.03], [0.0105, 0.044], [0, 0.044]]
        return [trimesh.creation.revolve(np.array(profile), sections=32)]
    if name == "bowl":
        profile = [[0, 0], [0.035, 0], [0.06, 0.04], [0.056, 0.04], [0.033, 0.004], [0, 0.004]]
        return [trimesh.creation.revolve(np.array(profile), sections=48)]
    raise KeyError(f"unknown action object {name!r} (known: {', '.join(ACTION_OBJECTS)})")


def mesh(name: str):
    """The visual mesh (trimesh) at scale 1."""
    import trimesh

    return trimesh.util.concatenate(pieces(name))


@lru_cache(maxsize=None)
def cloud(name: str) -> np.ndarray:
    """The packaged cloud of the object, (3000, 3) float64, metres at scale 1 (read-only)."""
    if name not in ACTION_OBJECTS:
        raise KeyError(f"unknown action object {name!r} (known: {', '.join(ACTION_OBJECTS)})")
    pts = np.load(DATA_DIR / f"{name}.npy").astype(np.float64)
    pts.setflags(write=False)
    return pts


def bounds(name: str) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the mesh at scale 1."""
    b = mesh(name).bounds
    return b[0].copy(), b[1].copy()


def write_cloud_files(src_dir: str | os.PathLike, out_dir: str | os.PathLike = DATA_DIR, seed: int = 0) -> None:
    """Remake ``data/*.npy``: a farthest-point subset of each shared cloud (the bowl: its mesh's surface)."""
    from taxpose_cli.sampling import farthest_point_sample

    rng = np.random.default_rng(seed)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in ACTION_OBJECTS:
        src = Path(src_dir) / f"{name}.npy"
        if src.exists():
            pts = np.load(src)
        else:
            pts = np.asarray(mesh(name).sample(40000, seed=seed))
        pts = pts[rng.permutation(len(pts))[:40000]]
        np.save(out_dir / f"{name}.npy", farthest_point_sample([pts], CLOUD_POINTS, rng)[0].astype(np.float32))


def _obj(m) -> str:
    v = "\n".join(f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in m.vertices)
    f = "\n".join(f"f {a + 1} {b + 1} {c + 1}" for a, b, c in m.faces)
    return v + "\n" + f + "\n"


def cache_root() -> Path:
    base = os.environ.get("TAXPOSE_PARTNET_OBJECTS") or Path.home() / ".cache" / "taxpose" / "partnet-objects"
    return Path(base) / "ravens-v1"


def urdf_path(name: str, root: str | os.PathLike | None = None) -> Path:
    """A URDF of the object (visual mesh + one collision element per piece), written on first use."""
    folder = Path(root) if root is not None else cache_root()
    folder = folder / name
    urdf = folder / f"{name}.urdf"
    if urdf.exists():
        return urdf
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=folder.parent))
    parts = pieces(name)
    (tmp / "visual.obj").write_text(_obj(mesh(name)))
    collisions = []
    for i, piece in enumerate(parts):
        (tmp / f"collision_{i}.obj").write_text(_obj(piece))
        collisions.append(f'    <collision><geometry><mesh filename="collision_{i}.obj"/></geometry></collision>')
    (tmp / f"{name}.urdf").write_text(
        f'<?xml version="1.0"?>\n<robot name="{name}">\n  <link name="base">\n'
        '    <inertial><mass value="0.1"/><inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>\n'
        '    <visual><geometry><mesh filename="visual.obj"/></geometry>'
        '<material name="blue"><color rgba="0.2 0.3 0.9 1"/></material></visual>\n'
        + "\n".join(collisions) + "\n  </link>\n</robot>\n")
    try:
        os.rename(tmp, folder)
    except OSError:  # another process wrote it first
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    return urdf
