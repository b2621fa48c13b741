"""Read a folder in PartNet-Mobility's layout: the real dataset unchanged, or the procedural furniture.

A usable instance is ``<root>/<id>/`` with ``mobility.urdf`` and ``meta.json`` (``model_cat``), of one of the
task's categories, with at least one articulated joint of the kind its goals need: a revolute door for the
boxes, a prismatic drawer for cabinets of drawers and tables. ``semantics.txt`` (``link_k hinge door``), where
present, narrows the joints to the ones labelled door / drawer. Which one of them to open takes geometry and
is decided in the scene (``render.choose_part``).

Splits: ``<root>/splits.json`` ({"train": [ids], "test": [ids]}) if present, else per category every fifth
id (sorted) is unseen ("test"), the rest seen ("train").
"""

from __future__ import annotations

import json
import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

from taxpose_cli.errors import TaxposeError

CATEGORY_OF = {"Microwave": "microwave", "Dishwasher": "dishwasher", "Oven": "oven", "Refrigerator": "fridge",
               "Table": "table", "WashingMachine": "washingmachine", "Safe": "safe", "StorageFurniture": "drawer"}
DRAWER_CATEGORIES = ("table", "drawer")  # the others open a door


@dataclass
class Joint:
    name: str
    kind: str  # revolute | prismatic | continuous | fixed | ...
    parent: str
    child: str
    lower: float = 0.0
    upper: float = 0.0


@dataclass
class Instance:
    """One anchor object, as read from its folder."""

    id: str
    category: str
    folder: Path
    joints: list[Joint]
    semantics: dict[str, tuple[str, str]] = field(default_factory=dict)  # link -> (joint kind, label)
    procedural: dict | None = None  # procedural.json of generated instances

    @property
    def urdf(self) -> Path:
        return self.folder / "mobility.urdf"

    @property
    def key(self) -> str:
        """The anchor id stored in demos: ``<category>/<id>``."""
        return f"{self.category}/{self.id}"

    def candidates(self) -> list[Joint]:
        """The joints that may be opened for the goals: right kind, finite limits, labelled so if labelled."""
        kind, word = ("prismatic", "drawer") if self.category in DRAWER_CATEGORIES else ("revolute", "door")
        out = [j for j in self.joints if j.kind == kind and math.isfinite(j.lower) and j.upper > j.lower]
        if self.semantics:
            labelled = [j for j in out if word in self.semantics.get(j.child, ("", ""))[1]]
            out = labelled or out
        return out


def parse_urdf(path: Path) -> list[Joint]:
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as err:
        raise TaxposeError(path, f"not a readable URDF ({err})") from None
    joints = []
    for j in root.iter("joint"):
        parent, child, limit = j.find("parent"), j.find("child"), j.find("limit")
        if parent is None or child is None:
            raise TaxposeError(path, f"joint {j.get('name')!r} lacks a parent or a child link")
        lower = float(limit.get("lower", 0.0)) if limit is not None else 0.0
        upper = float(limit.get("upper", 0.0)) if limit is not None else 0.0
        joints.append(Joint(j.get("name", ""), j.get("type", ""), parent.get("link", ""), child.get("link", ""),
                            lower, upper))
    return joints


def read_instance(folder: str | os.PathLike) -> Instance:
    """An instance folder read (TaxposeError naming the file at fault)."""
    folder = Path(folder)
    meta_path = folder / "meta.json"
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise TaxposeError(meta_path, f"cannot read meta.json ({err})") from None
    cat = CATEGORY_OF.get(meta.get("model_cat", "") if isinstance(meta, dict) else "")
    if cat is None:
        raise TaxposeError(meta_path, f"model_cat {meta.get('model_cat')!r} is not one of the task's categories "
                                      f"({', '.join(CATEGORY_OF)})")
    if not (folder / "mobility.urdf").exists():
        raise TaxposeError(folder, "no mobility.urdf")
    semantics = {}
    sem = folder / "semantics.txt"
    if sem.exists():
        for line in sem.read_text().splitlines():
            fields = line.split()
            if len(fields) >= 3:
                semantics[fields[0]] = (fields[1], fields[2])
    proc = folder / "procedural.json"
    inst = Instance(folder.name, cat, folder, parse_urdf(folder / "mobility.urdf"), semantics,
                    json.loads(proc.read_text()) if proc.exists() else None)
    if not inst.candidates():
        what = "prismatic drawer" if cat in DRAWER_CATEGORIES else "revolute door"
        raise TaxposeError(inst.urdf, f"no {what} joint with finite limits to open")
    return inst


class Library:
    """The anchor instances: the procedural furniture (``root=None``) or a PartNet-Mobility-layout folder."""

    def __init__(self, root: str | os.PathLike | None = None):
        from taxpose_partnet import furniture
        from taxpose_partnet.layout import default_root

        self.procedural = root is None
        self.root = default_root() if root is None else Path(root)
        if self.procedural:
            self._category = {i: c for c in furniture.CATEGORIES for s in ("train", "test")
                              for i in furniture.instance_ids(c, s)}
            self._splits = {s: [i for c in furniture.CATEGORIES for i in furniture.instance_ids(c, s)]
                            for s in ("train", "test")}
            return
        if not self.root.is_dir():
            raise TaxposeError(self.root, "no such folder of objects")
        self._category = {}
        for meta in sorted(self.root.glob("*/meta.json")):
            try:
                cat = CATEGORY_OF.get(json.loads(meta.read_text()).get("model_cat", ""))
            except (OSError, json.JSONDecodeError, AttributeError):
                continue
            if cat is not None and (meta.parent / "mobility.urdf").exists():
                self._category[meta.parent.name] = cat
        if not self._category:
            raise TaxposeError(self.root, "no objects of the task's categories in it "
                                          "(expected <id>/mobility.urdf and <id>/meta.json with model_cat "
                                          f"one of {', '.join(CATEGORY_OF)})")
        split_file = self.root / "splits.json"
        if split_file.exists():
            try:
                data = json.loads(split_file.read_text())
                self._splits = {s: [str(i) for i in data.get(s, []) if str(i) in self._category]
                                for s in ("train", "test")}
            except (json.JSONDecodeError, AttributeError) as err:
                raise TaxposeError(split_file, f"not a JSON object of id lists ({err})") from None
        else:
            self._splits = {"train": [], "test": []}
            for cat in sorted(set(self._category.values())):
                ids = sorted((i for i, c in self._category.items() if c == cat), key=_id_key)
                for k, i in enumerate(ids):
                    self._splits["test" if k % 5 == 4 else "train"].append(i)

    def ids(self, split: str, categories: tuple[str, ...] | None = None) -> list[str]:
        if split not in self._splits:
            raise TaxposeError("--split", f"{split!r}; expected train or test")
        return [i for i in self._splits[split] if categories is None or self._category[i] in categories]

    def category(self, instance_id: str) -> str:
        return self._category[instance_id]

    def get(self, instance_id: str) -> Instance:
        if instance_id not in self._category:
            raise TaxposeError(self.root, f"no instance {instance_id!r}")
        folder = self.root / instance_id
        if self.procedural and not (folder / "procedural.json").exists():
            from taxpose_partnet.layout import write_instance

            write_instance(folder, instance_id)
        return read_instance(folder)


def _id_key(i: str):
    return (0, int(i), "") if i.isdigit() else (1, 0, i)
