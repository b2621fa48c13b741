"""Write procedural furniture (``furniture``) in PartNet-Mobility's own layout.

Layout of one instance (what PartNet-Mobility ships, plus one extra file)::

    <root>/<id>/mobility.urdf         links "base", "link_0".. ; joint origins and meshes in the mesh frame
    <root>/<id>/textured_objs/*.obj   one box per file (each one convex collision piece)
    <root>/<id>/meta.json             {"model_cat": "Microwave", "anno_id": ..., "model_id": <id>}
    <root>/<id>/semantics.txt         "link_0 hinge door" lines (link, joint kind, part label)
    <root>/<id>/procedural.json       what the generator knows: cavity box, opened part, sizes (tests)
    <root>/splits.json                {"train": [54 ids], "test": [14 ids]}

The mesh frame is PartNet-Mobility's (y up, front +z): the body link hangs off "base" through a fixed joint
with rpy (π/2, 0, −π/2), which turns it into the world frame of ``furniture`` (mesh = FIX_R.T @ world).
Moving parts hang off the body: joint origin = the hinge point, visual origin = minus it, as PartNet-Mobility
writes them.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from taxpose_partnet.furniture import CATEGORIES, GENERATOR_VERSION, MODEL_CAT, Part, instance_ids, make_instance

FIX_RPY = (np.pi / 2, 0.0, -np.pi / 2)
FIX_R = np.array([[0.0, 0, -1], [-1, 0, 0], [0, 1, 0]])  # world = FIX_R @ mesh (mesh x → −y, y → z, z → −x)


def _box_obj(lo, hi) -> str:
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    corners = corners @ FIX_R  # world -> mesh frame (row vectors: m = FIX_R.T w)
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
             (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    return ("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in corners)
            + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces))


def _xyz(v) -> str:
    return " ".join(f"{x:.6f}" for x in v)


def urdf_text(name: str, parts: list[Part]) -> str:
    """mobility.urdf: link_k per part, all meshes in the mesh frame, joints as PartNet-Mobility writes them."""
    body = 0  # the body link hangs off base; every moving part off the body
    out = [f'<?xml version="1.0" ?>\n<robot name="{name}">', '  <link name="base"/>']
    k_obj = 0
    for i, part in enumerate(parts):
        origin = FIX_R.T @ np.asarray(part.origin) if part.kind != "fixed" else np.zeros(3)
        elems = []
        for lo, hi in part.boxes:
            fname = f"textured_objs/original-{k_obj}.obj"
            k_obj += 1
            geom = f'<origin xyz="{_xyz(-origin)}"/><geometry><mesh filename="{fname}"/></geometry>'
            elems.append(f"    <visual name=\"{part.semantic}-{k_obj}\">{geom}</visual>\n"
                         f"    <collision>{geom}</collision>")
        inertial = ('    <inertial><mass value="1"/><inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/>'
                    '</inertial>\n') if part.kind != "fixed" else ""
        out.append(f'  <link name="link_{i}">\n{inertial}' + "\n".join(elems) + "\n  </link>")
        if i == body:
            out.append(f'  <joint name="joint_{i}" type="fixed">\n    <origin rpy="{_xyz(FIX_RPY)}" xyz="0 0 0"/>\n'
                       f'    <child link="link_{i}"/>\n    <parent link="base"/>\n  </joint>')
        else:
            axis = FIX_R.T @ np.asarray(part.axis)
            out.append(f'  <joint name="joint_{i}" type="{part.kind}">\n    <origin xyz="{_xyz(origin)}"/>\n'
                       f'    <axis xyz="{_xyz(axis)}"/>\n    <child link="link_{i}"/>\n    <parent link="link_{body}"/>\n'
                       f'    <limit lower="{part.limit[0]:.6f}" upper="{part.limit[1]:.6f}" effort="30" velocity="1"/>\n'
                       "  </joint>")
    return "\n".join(out) + "\n</robot>\n"


def write_instance(folder: str | os.PathLike, instance_id: str) -> Path:
    """Write one instance in PartNet-Mobility's layout (atomically: a temporary folder renamed)."""
    folder = Path(folder)
    parts, info = make_instance(instance_id)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    (tmp / "textured_objs").mkdir()
    k = 0
    for part in parts:
        for lo, hi in part.boxes:
            (tmp / "textured_objs" / f"original-{k}.obj").write_text(_box_obj(lo, hi))
            k += 1
    (tmp / "mobility.urdf").write_text(urdf_text(instance_id, parts))
    (tmp / "meta.json").write_text(json.dumps({"model_cat": MODEL_CAT[info["category"]], "anno_id": instance_id,
                                               "model_id": instance_id, "version": GENERATOR_VERSION}))
    kinds = {"fixed": "static", "revolute": "hinge", "prismatic": "slider"}
    (tmp / "semantics.txt").write_text("".join(f"link_{i} {kinds[p.kind]} {p.semantic}\n" for i, p in enumerate(parts)))
    (tmp / "procedural.json").write_text(json.dumps(info, indent=1))
    try:
        os.rename(tmp, folder)
    except OSError:  # another process wrote it first
        shutil.rmtree(tmp, ignore_errors=True)
    return folder


def default_root() -> Path:
    """Where procedural instances are cached: $TAXPOSE_PARTNET_OBJECTS or ~/.cache/taxpose/partnet-objects."""
    base = os.environ.get("TAXPOSE_PARTNET_OBJECTS") or Path.home() / ".cache" / "taxpose" / "partnet-objects"
    return Path(base) / f"furniture-v{GENERATOR_VERSION}"


def write_library(root: str | os.PathLike | None = None) -> Path:
    """Write every procedural instance (both splits) and splits.json under ``root`` (default: the cache)."""
    root = Path(root) if root is not None else default_root()
    root.mkdir(parents=True, exist_ok=True)
    splits = {s: [i for c in CATEGORIES for i in instance_ids(c, s)] for s in ("train", "test")}
    for ids in splits.values():
        for i in ids:
            if not (root / i / "mobility.urdf").exists():
                write_instance(root / i, i)
    (root / "splits.json").write_text(json.dumps(splits, indent=1))
    return root
