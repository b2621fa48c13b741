"""Object instances in ShapeNet's layout: procedural ones (seeded by instance id) or a folder of real meshes.

Layout of one instance, as ShapeNetCore v2 has it::

    <root>/<id>/models/model_normalized.obj   the visual mesh: unit bounding-box diagonal, centred on the
                                              box centre, y up (ShapeNet's convention)
    <root>/<id>/models/collision.obj          convex collision pieces, one OBJ object ("o") each, same frame
    <root>/<id>/models/geometry.json          features the demos need (procedural instances only)
    <root>/splits.json                        {"train": [ids], "val": [ids], "test": [ids]} (optional)

Frames: the *file* frame is y up; the *upright* frame is the file frame rotated by +90° about x
(``UPRIGHT_R``: file y -> upright z), as the NDF code stands ShapeNet meshes up. geometry.json is in the
upright frame, in normalised units (multiply by the per-trial scale for metres).

A real mesh without collision.obj gets a V-HACD convex decomposition (PyBullet's ``vhacd``), cached beside it
or in a temporary folder; this may close a mug's handle hole, which explicit pieces never do.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from taxpose_ndf.shapes import FAMILY_VERSION, SPLIT_NAMES  # noqa: F401 (FAMILY_VERSION: re-exported)

GENERATOR_VERSION = 2  # bump when the procedural shapes change (it names the cache folder)
CATEGORIES = ("mug", "bowl", "bottle")
SPLITS = {"mug": (102, 12), "bowl": (156, 18), "bottle": (316, 36)}  # train, test instances
VAL_SPLITS = {"mug": 12, "bowl": 18, "bottle": 36}  # validation instances (numbered after the test ones)
_CODE = {"mug": 1, "bowl": 2, "bottle": 3}
UPRIGHT_R = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # Rx(+90°): file (y up) -> upright (z up)
_POINT_KEYS = ("handle_centre", "handle_far")
_DIRECTION_KEYS = ("handle_normal",)


def _ranges(category: str) -> dict[str, range]:
    n_train, n_test = SPLITS[category]
    n_val = VAL_SPLITS[category]
    return {"train": range(n_train), "test": range(n_train, n_train + n_test),
            "val": range(n_train + n_test, n_train + n_test + n_val)}


def instance_ids(category: str, split: str) -> list[str]:
    """The procedural instance ids of a split: train, test and val are disjoint ranges of one numbering
    (train first, then test, then val, so the train and test ids are those of version 1)."""
    if split not in SPLIT_NAMES:
        raise ValueError(f"split {split!r}; expected one of {', '.join(SPLIT_NAMES)}")
    return [f"{category}_{i:04d}" for i in _ranges(category)[split]]


def split_of(category: str, index: int) -> str:
    """The split instance ``index`` belongs to: its shape is drawn from that split's region of the family."""
    for split, r in _ranges(category).items():
        if index in r:
            return split
    raise ValueError(f"{category} instance {index} is in no split")


def make_instance(category: str, index: int):
    """The normalised procedural instance ``index`` of ``category`` (deterministic).

    Returns (vertices, faces, pieces, geometry) in the upright frame, unit bounding-box diagonal, centred.
    """
    from taxpose_ndf.shapes import MAKERS

    shape = MAKERS[category](np.random.default_rng([_CODE[category], GENERATOR_VERSION, index]),
                             split_of(category, index))
    lo, hi = shape.vertices.min(0), shape.vertices.max(0)
    c, k = (lo + hi) / 2, 1.0 / np.linalg.norm(hi - lo)
    g = {}
    for key, v in shape.geometry.items():
        if key in _POINT_KEYS:
            g[key] = ((np.asarray(v) - c) * k).tolist()
        elif key in _DIRECTION_KEYS:
            g[key] = list(v)
        elif isinstance(v, list):
            g[key] = [x * k for x in v]
        elif isinstance(v, dict):  # family types, split axes, descriptors: dimensionless
            g[key] = v
        else:
            g[key] = v * k
    g.update(category=category, axis_xy=(-c[:2] * k).tolist(), bottom_z=float(-c[2] * k),
             top_z=float((hi[2] - c[2]) * k), real_diagonal=float(1 / k))
    return (shape.vertices - c) * k, shape.faces, [(p - c) * k for p in shape.pieces], g


def _obj_text(parts: list[tuple[np.ndarray, np.ndarray]], names: list[str] | None = None) -> str:
    lines, off = [], 1
    for i, (v, f) in enumerate(parts):
        if names:
            lines.append(f"o {names[i]}")
        lines += [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in v]
        lines += [f"f {a + off} {b + off} {c + off}" for a, b, c in f]
        off += len(v)
    return "\n".join(lines) + "\n"


def write_instance(folder: Path, category: str, index: int) -> Path:
    """Write instance ``index`` as ``folder/models/*`` (atomically: a temporary folder renamed)."""
    from scipy.spatial import ConvexHull

    verts, faces, pieces, geometry = make_instance(category, index)
    to_file = UPRIGHT_R.T  # upright -> file frame
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    models = tmp / "models"
    models.mkdir()
    (models / "model_normalized.obj").write_text(_obj_text([(verts @ to_file.T, faces)]))
    hulls = []
    for p in pieces:
        h = ConvexHull(p)
        hulls.append((p[h.vertices] @ to_file.T, np.searchsorted(h.vertices, h.simplices)))
    (models / "collision.obj").write_text(_obj_text(hulls, [f"piece{i:03d}" for i in range(len(hulls))]))
    (models / "geometry.json").write_text(json.dumps({"frame": "upright (z up), normalised units",
                                                      **geometry}, indent=1))
    try:
        os.rename(tmp, folder)
    except OSError:  # another process wrote it first
        shutil.rmtree(tmp, ignore_errors=True)
    return folder


def write_library(root: str | os.PathLike, category: str, splits=("train", "val", "test")) -> Path:
    """Write every procedural instance of ``splits`` and ``splits.json`` under ``root``."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    ids = {s: instance_ids(category, s) for s in splits}
    for s in splits:
        for i in ids[s]:
            if not (root / i / "models" / "model_normalized.obj").exists():
                write_instance(root / i, category, int(i.rsplit("_", 1)[1]))
    (root / "splits.json").write_text(json.dumps(ids, indent=1))
    return root


def default_root(category: str) -> Path:
    """Where procedural instances are cached: $TAXPOSE_NDF_OBJECTS or ~/.cache/taxpose/ndf-objects."""
    base = os.environ.get("TAXPOSE_NDF_OBJECTS") or Path.home() / ".cache" / "taxpose" / "ndf-objects"
    return Path(base) / f"v{GENERATOR_VERSION}" / category


@dataclass
class Asset:
    """One instance ready for the scene: file paths, bounds and (when known) geometry, upright frame."""

    id: str
    category: str
    visual: Path  # model_normalized.obj (file frame)
    collision: Path  # convex pieces (file frame)
    lo: np.ndarray  # (3,) upright-frame bounding box, normalised units
    hi: np.ndarray
    geometry: dict | None


class ObjectLibrary:
    """The instances of one category: procedural (``root=None``) or a ShapeNet-layout folder."""

    def __init__(self, category: str, root: str | os.PathLike | None = None):
        from taxpose_cli.errors import TaxposeError

        if category not in CATEGORIES:
            raise TaxposeError("--object", f"unknown object {category!r} (known: {', '.join(CATEGORIES)})")
        self.category = category
        self.procedural = root is None
        self.root = default_root(category) if root is None else Path(root)
        if self.procedural:
            self.root.mkdir(parents=True, exist_ok=True)
            self._splits = {s: instance_ids(category, s) for s in SPLIT_NAMES}
            return
        if not self.root.is_dir():
            raise TaxposeError(self.root, "no such folder of objects")
        found = sorted(p.parent.parent.name for p in self.root.glob("*/models/model_normalized.obj"))
        if not found:
            raise TaxposeError(self.root, "no objects in it (expected <id>/models/model_normalized.obj)")
        splits_file = self.root / "splits.json"
        if splits_file.exists():
            try:
                data = json.loads(splits_file.read_text())
                self._splits = {s: [i for i in data.get(s, []) if i in found] for s in SPLIT_NAMES}
            except (json.JSONDecodeError, AttributeError) as err:
                raise TaxposeError(splits_file, f"not a JSON object of id lists ({err})") from None
        elif len(found) < 2:
            warnings.warn(f"{self.root}: one object only: it is used for both train and test", stacklevel=2)
            self._splits = {"train": found, "test": found}
        else:  # every ninth instance (sorted ids) is held out for test
            self._splits = {"train": [i for k, i in enumerate(found) if k % 9 != 8],
                            "test": [i for k, i in enumerate(found) if k % 9 == 8] or found[-1:]}

    def ids(self, split: str) -> list[str]:
        """The instance ids of ``split`` (train, val or test); none is a TaxposeError."""
        if not self._splits.get(split):
            from taxpose_cli.errors import TaxposeError

            raise TaxposeError(self.root / "splits.json", f"no {split} objects listed that exist in the folder")
        return list(self._splits[split])

    def get(self, instance_id: str) -> Asset:
        models = self.root / instance_id / "models"
        if self.procedural and not (models / "geometry.json").exists():
            write_instance(self.root / instance_id, self.category, int(instance_id.rsplit("_", 1)[1]))
        import trimesh

        visual = models / "model_normalized.obj"
        mesh = trimesh.load(visual, force="mesh", process=False)
        pts = np.asarray(mesh.vertices) @ UPRIGHT_R.T
        geometry = None
        if (models / "geometry.json").exists():
            geometry = json.loads((models / "geometry.json").read_text())
        collision = models / "collision.obj"
        if not collision.exists():
            collision = _decompose(visual)
        return Asset(instance_id, self.category, visual, collision, pts.min(0), pts.max(0), geometry)


def _decompose(visual: Path) -> Path:
    """Convex pieces of a real mesh: V-HACD if PyBullet has it, else the mesh itself (one convex hull)."""
    import hashlib

    import pybullet as p

    if not hasattr(p, "vhacd"):
        warnings.warn(f"{visual}: no V-HACD in this PyBullet: colliding with its convex hull", stacklevel=2)
        return visual
    key = hashlib.sha1(visual.read_bytes()).hexdigest()[:16]
    for folder in (visual.parent, Path(tempfile.gettempdir()) / "taxpose-ndf-vhacd"):
        out = folder / f"collision_vhacd_{key}.obj"
        if out.exists():
            return out
        try:
            folder.mkdir(parents=True, exist_ok=True)
            tmp = folder / f".{out.name}.tmp{os.getpid()}.obj"
            with tempfile.TemporaryDirectory() as logs, _quiet():
                p.vhacd(str(visual), str(tmp), str(Path(logs) / "vhacd.log"), resolution=200000)
            os.replace(tmp, out)
            return out
        except OSError:
            continue
    return visual


def _quiet():
    """Silence the C-level stdout (V-HACD prints its progress there)."""
    from taxpose_cli.quiet import silenced

    return silenced(1)


# ---------------------------------------------------------------------------------------------------------------
# How far each instance is from training: nearest-training-neighbour distances per split.
# ---------------------------------------------------------------------------------------------------------------

def _param_vector(category: str, geometry: dict) -> np.ndarray:
    """An instance's design in a normalised parameter space: each descriptor scaled by the category's range
    to [0, 1], and each family type one-hot with entries 1/√2 (a differing type adds 1 to the squared distance,
    as much as one descriptor across its whole range)."""
    from taxpose_ndf.shapes import BOTTLE_SHOULDERS, DESCRIPTORS, MUG_HANDLES, MUG_PROFILES

    ranges = DESCRIPTORS[category]
    x = [_unit(geometry["descriptors"][k], *ranges[k]) for k in ranges]
    types = {"mug": {"profile": list(MUG_PROFILES), "handle": list(MUG_HANDLES)},
             "bowl": {"profile": ["flared", "rounded", "straight"], "depth": ["plate", "bowl", "basin"]},
             "bottle": {"shoulder": list(BOTTLE_SHOULDERS), "body": ["cylindrical", "bellied"]}}[category]
    for key, options in types.items():
        x += [float(geometry["family"][key] == o) / np.sqrt(2) for o in options]
    return np.array(x)


def _unit(v: float, lo: float, hi: float) -> float:
    return (v - lo) / (hi - lo)


def _surface(category: str, index: int, points: int) -> np.ndarray:
    import trimesh

    v, f, _, _ = make_instance(category, index)
    pts, _ = trimesh.sample.sample_surface(trimesh.Trimesh(v, f, process=False), points, seed=index)
    return np.asarray(pts)


DENSE = 8192  # surface samples per instance that the Chamfer distance's query points are looked up in


def neighbour_report(category: str, splits=SPLIT_NAMES, chamfer: bool = True, points: int = 1024) -> dict:
    """Each instance's distance to its nearest *training* instance (a training instance: the nearest other one).

    Three distances: ``axes`` in the two split axes (the plane the split regions are cut from), ``params`` in
    the normalised parameter space (:func:`_param_vector`: every descriptor and type), and ``chamfer``, the
    symmetric Chamfer distance (mean nearest-point distance, both ways, averaged) from ``points`` surface
    samples of one normalised mesh (unit diagonal, upright frame) to ``DENSE`` samples of the other (dense,
    so that the sampling's own spacing, the distance's floor, is small: about 0.003). Deterministic. Returns
    ``{"category", "version", "splits": {split: {"summary": {...}, "instances": [...]}}}``.
    """
    from scipy.spatial import cKDTree

    from taxpose_ndf.shapes import FAMILY_VERSION, SPLIT_AXES

    ids = {s: instance_ids(category, s) for s in splits if s in SPLIT_NAMES}
    ids["train"] = instance_ids(category, "train")
    index = {i: int(i.rsplit("_", 1)[1]) for s in ids for i in ids[s]}
    geo = {i: make_instance(category, k)[3] for i, k in index.items()}
    axes = {i: np.array([geo[i]["split_axes"][a] for a in SPLIT_AXES[category]]) for i in geo}
    params = {i: _param_vector(category, geo[i]) for i in geo}
    train = ids["train"]
    A_train = np.stack([axes[i] for i in train])
    P_train = np.stack([params[i] for i in train])
    if chamfer:
        surf = {i: _surface(category, k, DENSE) for i, k in index.items()}
        trees = {i: cKDTree(surf[i]) for i in surf}
        q = slice(None, None, DENSE // points)  # query points: a subset of each dense sample
        cache: dict = {}

        def one_way(i, j):  # mean distance from i's query points to j's dense sample
            if (i, j) not in cache:
                cache[i, j] = float(trees[j].query(surf[i][q])[0].mean())
            return cache[i, j]
    out = {"category": category, "version": FAMILY_VERSION, "split_axes": list(SPLIT_AXES[category]),
           "points": points if chamfer else None, "splits": {}}
    for split in [s for s in splits if s in ids]:
        rows = []
        for i in ids[split]:
            others = [k for k, j in enumerate(train) if j != i]
            da = np.linalg.norm(A_train[others] - axes[i], axis=1)
            dp = np.linalg.norm(P_train[others] - params[i], axis=1)
            row = {"id": i, "family": geo[i]["family"], "split_axes": geo[i]["split_axes"],
                   "axes": float(da.min()), "params": float(dp.min()), "params_nearest": train[others[dp.argmin()]]}
            if chamfer:
                dc = np.array([(one_way(i, train[k]) + one_way(train[k], i)) / 2 for k in others])
                row.update(chamfer=float(dc.min()), chamfer_nearest=train[others[dc.argmin()]])
            rows.append(row)
        keys = ("axes", "params") + (("chamfer",) if chamfer else ())
        summary = {k: {"mean": float(np.mean([r[k] for r in rows])), "median": float(np.median([r[k] for r in rows])),
                       "min": float(np.min([r[k] for r in rows])), "max": float(np.max([r[k] for r in rows]))}
                   for k in keys}
        out["splits"][split] = {"n": len(rows), "summary": summary, "instances": rows}
    return out


def print_report(report: dict, console=None, instances: bool = True) -> None:
    """The report as Rich tables: a summary per split, then the val and test instances one by one."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    keys = [k for k in ("axes", "params", "chamfer") if k in next(iter(report["splits"].values()))["summary"]]
    t = Table(title=f"{report['category']} ({report['version']}): nearest-training-neighbour distance, "
                    f"mean [min–max] (train: nearest other training instance)")
    t.add_column("split")
    t.add_column("n")
    for k in keys:
        t.add_column({"axes": f"split axes ({', '.join(report['split_axes'])})", "params": "parameters",
                      "chamfer": "Chamfer (unit diagonal)"}[k])
    for split, r in report["splits"].items():
        s = r["summary"]
        t.add_row(split, str(r["n"]), *[f"{s[k]['mean']:.3f} [{s[k]['min']:.3f}–{s[k]['max']:.3f}]" for k in keys])
    console.print(t)
    if not instances:
        return
    for split in [s for s in ("val", "test") if s in report["splits"]]:
        t = Table(title=f"{report['category']} {split} instances")
        for col in ("id", "family", "split axes", *keys, "nearest (params)"):
            t.add_column(col)
        for r in report["splits"][split]["instances"]:
            t.add_row(r["id"], "/".join(r["family"].values()),
                      ", ".join(f"{v:.2f}" for v in r["split_axes"].values()),
                      *[f"{r[k]:.3f}" for k in keys], r["params_nearest"])
        console.print(t)


def main(argv=None) -> None:
    """``python -m taxpose_ndf.objects [--object mug] [--json out.json] [--no-chamfer]``: the neighbour report."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m taxpose_ndf.objects", description=main.__doc__)
    ap.add_argument("--object", action="append", choices=CATEGORIES, help="category (repeatable; default all)")
    ap.add_argument("--json", help="write the reports (a list) as JSON here")
    ap.add_argument("--no-chamfer", action="store_true", help="skip the (slower) Chamfer distances")
    args = ap.parse_args(argv)
    reports = []
    for c in args.object or CATEGORIES:
        reports.append(neighbour_report(c, chamfer=not args.no_chamfer))
        print_report(reports[-1])
    if args.json:
        Path(args.json).write_text(json.dumps(reports, indent=1) + "\n")


if __name__ == "__main__":
    main()
