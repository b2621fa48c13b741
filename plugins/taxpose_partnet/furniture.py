"""Procedural articulated furniture: the shapes (written to disk in PartNet-Mobility's layout by ``layout``).

Eight categories (the paper's order): microwave, dishwasher, oven, fridge, table, washing machine, safe, drawer
(a cabinet of drawers, PartNet-Mobility's StorageFurniture). Boxes with a revolute door (side-hinged, left or
right, or bottom-hinged for the dishwasher and oven), cabinets and tables with prismatic drawers; random
dimensions, handles and hinge sides, seeded by (category, index). 54 seen and 14 unseen instances.

World frame (as PyBullet shows a PartNet-Mobility object, and as the task's goals are defined): z up, the
front faces −x, +y is the viewer's left; the object stands on z = 0, centred on x = y = 0. Sizes are those
of the reference's scenes (PartNet-Mobility models are about unit size): 0.7 – 2.1 m. Every part is a list
of axis-aligned boxes (closed state), each one convex collision piece.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GENERATOR_VERSION = 1
CATEGORIES = ("microwave", "dishwasher", "oven", "fridge", "table", "washingmachine", "safe", "drawer")
SPLITS = {"microwave": (7, 2), "dishwasher": (7, 2), "oven": (8, 2), "fridge": (7, 2), "table": (7, 2),
          "washingmachine": (6, 1), "safe": (6, 2), "drawer": (6, 1)}  # (seen, unseen): 54 and 14
MODEL_CAT = {"microwave": "Microwave", "dishwasher": "Dishwasher", "oven": "Oven", "fridge": "Refrigerator",
             "table": "Table", "washingmachine": "WashingMachine", "safe": "Safe", "drawer": "StorageFurniture"}


@dataclass
class Part:
    """One link: boxes (world frame, closed state) and the joint that moves it relative to the body."""

    semantic: str  # PartNet-Mobility part label: base_body, door, rotation_door, drawer, shelf, ...
    boxes: list = field(default_factory=list)  # [(lo (3,), hi (3,))]
    kind: str = "fixed"  # fixed | revolute | prismatic
    origin: tuple = (0.0, 0.0, 0.0)  # a point on the hinge axis / the slider origin, world frame
    axis: tuple = (0.0, 0.0, 1.0)  # positive motion opens, world frame
    limit: tuple = (0.0, 0.0)


def instance_ids(category: str, split: str) -> list[str]:
    """Ids of a split; seen ("train") and unseen ("test") are disjoint ranges of one numbering."""
    n_seen, n_unseen = SPLITS[category]
    rng = range(n_seen) if split == "train" else range(n_seen, n_seen + n_unseen)
    return [f"{category}_{i:03d}" for i in rng]


def _b(lo, hi):
    return (np.asarray(lo, float), np.asarray(hi, float))


def _shell(lo, hi, t):
    """A hollow box open at the front (−x): back, two sides, top, bottom (walls of thickness t)."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    return [_b([x1 - t, y0, z0], [x1, y1, z1]), _b([x0, y0, z0], [x1 - t, y0 + t, z1]),
            _b([x0, y1 - t, z0], [x1 - t, y1, z1]), _b([x0, y0 + t, z0], [x1 - t, y1 - t, z0 + t]),
            _b([x0, y0 + t, z1 - t], [x1 - t, y1 - t, z1])]


class _Maker:
    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.parts: list[Part] = []
        self.cavity = None

    def u(self, lo, hi):
        return float(self.rng.uniform(lo, hi))

    def dims(self, d, w, h):
        self.D, self.W, self.H = self.u(*d), self.u(*w), self.u(*h)
        return -self.D / 2, self.D / 2, self.W, self.H

    def body(self, boxes):
        self.parts.insert(0, Part("base_body", boxes))

    def side_door(self, y0, y1, z0, z1, th=0.03, upper=(0.5 * np.pi, 0.7 * np.pi), hinge=None, label="door"):
        """A door on the front face over y ∈ [y0, y1], z ∈ [z0, z1], hinged at its left (+y) or right edge."""
        x = -self.D / 2
        hinge = hinge or ("left" if self.rng.random() < 0.5 else "right")
        free = y0 if hinge == "left" else y1  # the handle goes near the free edge
        hy = np.sign(free - (y0 + y1) / 2) * -0.06 + free
        hz = (z0 + z1) / 2 + self.u(-0.1, 0.1) * (z1 - z0)
        hl, hd = self.u(0.1, 0.25) * (z1 - z0), self.u(0.03, 0.05)
        boxes = [_b([x - th, y0, z0], [x, y1, z1]),
                 _b([x - th - hd, hy - 0.012, hz - hl / 2], [x - th, hy + 0.012, hz + hl / 2])]
        origin = (x - th, y1 if hinge == "left" else y0, z0)
        axis = (0.0, 0.0, -1.0 if hinge == "left" else 1.0)
        self.parts.append(Part(label, boxes, "revolute", origin, axis, (0.0, self.u(*upper))))
        return hinge

    def bottom_door(self, y0, y1, z0, z1, th=0.03):
        """A door hinged at its bottom edge, opening down to the front (dishwasher, oven)."""
        x = -self.D / 2
        hz, hw, hd = z1 - 0.08, self.u(0.4, 0.7) * (y1 - y0), self.u(0.03, 0.05)
        boxes = [_b([x - th, y0, z0], [x, y1, z1]),
                 _b([x - th - hd, -hw / 2, hz - 0.012], [x - th, hw / 2, hz + 0.012])]
        self.parts.append(Part("door", boxes, "revolute", (x - th, 0.0, z0), (0.0, -1.0, 0.0), (0.0, np.pi / 2)))

    def drawer(self, y0, y1, z0, z1, depth, t=0.015):
        """A drawer (tray + front panel + handle) in the slot y ∈ [y0, y1], z ∈ [z0, z1] behind x = −D/2."""
        x = -self.D / 2
        g = 0.01  # clearance to the slot
        a, b = (y0 + g, y1 - g)
        lo_z, hi_z = z0 + g, z1 - 0.03
        back = x + depth
        boxes = [_b([x, a, lo_z], [back, b, lo_z + t]), _b([back - t, a, lo_z], [back, b, hi_z]),
                 _b([x, a, lo_z], [back - t, a + t, hi_z]), _b([x, b - t, lo_z], [back - t, b, hi_z]),
                 _b([x - 0.02, y0, z0], [x + t, y1, z1])]
        hw, hd, hz = self.u(0.25, 0.5) * (y1 - y0), self.u(0.03, 0.05), (z0 + z1) / 2 + 0.2 * (z1 - z0)
        boxes.append(_b([x - 0.02 - hd, -hw / 2 + (y0 + y1) / 2, hz - 0.012], [x - 0.02, hw / 2 + (y0 + y1) / 2, hz + 0.012]))
        upper = 0.8 * depth
        self.parts.append(Part("drawer", boxes, "prismatic", (x, (y0 + y1) / 2, z0), (-1.0, 0.0, 0.0), (0.0, upper)))
        inner = (np.array([x + t, a + t, lo_z + t]), np.array([back - t, b - t, hi_z]))
        return inner, 0.9 * upper


def _boxed(m: _Maker, d, w, h, t, cav_z, cav_y=None, door="side", shelves=0):
    """A cabinet with one cavity (z range cav_z, y range cav_y) closed by a door; returns the hinge side."""
    x0, x1, W, H = m.dims(d, w, h)
    z0, z1 = cav_z(H)
    y0, y1 = cav_y(W) if cav_y else (-W / 2 + t, W / 2 - t)
    boxes = _shell([x0, y0 - t, z0 - t], [x1, y1 + t, z1 + t], t)
    if z0 - t > 0:  # base below the cavity
        boxes.append(_b([x0, -W / 2, 0], [x1, W / 2, z0 - t]))
    if z1 + t < H:  # top part above it
        boxes.append(_b([x0, -W / 2, z1 + t], [x1, W / 2, H]))
    if y0 - t > -W / 2 + 1e-9:  # side panel (controls)
        boxes.append(_b([x0, -W / 2, z0 - t], [x1, y0 - t, z1 + t]))
    if y1 + t < W / 2 - 1e-9:
        boxes.append(_b([x0, y1 + t, z0 - t], [x1, W / 2, z1 + t]))
    for k in range(shelves):
        zs = z0 + (z1 - z0) * (k + 1) / (shelves + 1)
        boxes.append(_b([x0 + 0.05, y0, zs - 0.01], [x1 - t, y1, zs + 0.01]))
    m.body(boxes)
    m.cavity = (np.array([x0, y0, z0]), np.array([x1 - t, y1, z1]))
    if door == "bottom":
        m.bottom_door(y0 - t, y1 + t, z0 - t, z1 + t)
        return "bottom"
    return m.side_door(y0 - t, y1 + t, z0 - t, z1 + t, th=0.03 if door == "side" else 0.07)


def _make(category: str, m: _Maker) -> dict:
    u = m.u
    info: dict = {}
    if category == "microwave":
        side = "left" if m.rng.random() < 0.5 else "right"  # the control panel's side
        panel = u(0.2, 0.3)
        t = u(0.02, 0.04)
        cav_y = (lambda W: (-W / 2 + t, W / 2 - panel * W)) if side == "left" else (lambda W: (-W / 2 + panel * W, W / 2 - t))
        info["hinge"] = _boxed(m, (0.7, 1.0), (1.0, 1.5), (0.6, 0.95), t, lambda H: (t, H - t), cav_y)
    elif category == "dishwasher":
        t = u(0.02, 0.04)
        info["hinge"] = _boxed(m, (0.85, 1.05), (0.8, 1.1), (1.0, 1.45), t, lambda H: (0.12 + t, H - 0.12 - t), door="bottom")
    elif category == "oven":
        t = u(0.03, 0.05)
        frac = u(0.45, 0.6)
        info["hinge"] = _boxed(m, (0.85, 1.05), (1.0, 1.35), (0.9, 1.5), t, lambda H: (0.12 + t, 0.12 + frac * H), door="bottom")
        for i, (sx, sy) in enumerate([(-1, -1), (-1, 1), (1, -1), (1, 1)]):  # burners on the cooktop
            c = np.array([sx * m.D / 5, sy * m.W / 5])
            m.parts[0].boxes.append(_b([*(c - 0.09), m.H], [*(c + 0.09), m.H + 0.015]))
    elif category == "fridge":
        t = u(0.03, 0.05)
        info["hinge"] = _boxed(m, (0.8, 1.0), (0.8, 1.1), (1.6, 2.1), t, lambda H: (0.08 + t, H - t), shelves=int(m.rng.integers(1, 4)))
    elif category == "safe":
        t = u(0.06, 0.1)
        info["hinge"] = _boxed(m, (0.7, 1.0), (0.75, 1.1), (0.8, 1.4), t, lambda H: (0.05 + t, H - t), door="thick")
        knob = m.parts[-1]  # a dial on the door's front
        x = -m.D / 2 - 0.07
        knob.boxes.append(_b([x - 0.03, -0.06, m.H * 0.55 - 0.06], [x, 0.06, m.H * 0.55 + 0.06]))
    elif category == "washingmachine":
        t = u(0.03, 0.05)
        lo, hi = u(0.15, 0.25), u(0.65, 0.75)
        info["hinge"] = _boxed(m, (0.8, 1.0), (0.8, 1.1), (1.0, 1.45), t, lambda H: (lo * H, hi * H),
                               lambda W: (-W / 2 + 0.12, W / 2 - 0.12))
    elif category == "drawer":
        x0, x1, W, H = m.dims((0.6, 0.9), (0.8, 1.4), (0.9, 1.8))
        t, plinth = 0.02, u(0.05, 0.12)
        n = max(2, int((H - plinth - 2 * t) // u(0.2, 0.3)))  # drawers 0.2 – 0.3 m tall: their insides stay visible
        edges = np.linspace(plinth + t, H - t, n + 1)
        boxes = _shell([x0, -W / 2, plinth], [x1, W / 2, H], t) + [_b([x0 + 0.02, -W / 2, 0], [x1, W / 2, plinth])]
        boxes += [_b([x0, -W / 2 + t, e - t / 2], [x1 - t, W / 2 - t, e + t / 2]) for e in edges[1:-1]]
        m.body(boxes)
        inners = [m.drawer(-W / 2 + t, W / 2 - t, a + t / 2, b - t / 2, m.D - t - 0.02) for a, b in zip(edges[:-1], edges[1:])]
        info["drawers"] = len(inners)
        _open_drawer(m, inners)
    elif category == "table":
        x0, x1, W, H = m.dims((0.7, 1.0), (1.0, 1.6), (0.9, 1.4))
        top, leg, dh = u(0.04, 0.06), u(0.05, 0.08), u(0.12, 0.2)
        boxes = [_b([x0, -W / 2, H - top], [x1, W / 2, H])]
        for sx in (x0 + 0.03, x1 - 0.03 - leg):
            for sy in (-W / 2 + 0.03, W / 2 - 0.03 - leg):
                boxes.append(_b([sx, sy, 0], [sx + leg, sy + leg, H - top]))
        n = int(m.rng.integers(1, 3))
        span = (W - 0.2 - 2 * leg) / n
        slots = [(-W / 2 + 0.1 + leg + k * span, -W / 2 + 0.1 + leg + (k + 1) * span) for k in range(n)]
        z0 = H - top - dh
        for a, b in slots:  # an apron housing per drawer: open at the front
            boxes += _shell([x0 + 0.03, a - 0.015, z0 - 0.015], [x1 - 0.03, b + 0.015, H - top + 0.015], 0.015)[:4]
        m.body(boxes)
        inners = [m.drawer(a, b, z0, H - top, m.D - 0.1) for a, b in slots]
        info["drawers"] = len(inners)
        _open_drawer(m, inners)
    else:
        raise KeyError(f"unknown furniture category {category!r} (known: {', '.join(CATEGORIES)})")
    return info


def _open_drawer(m: _Maker, inners) -> None:
    """The drawer the opening rule picks (see mobility.choose_part); the cavity is its tray, pulled out."""
    centres = []
    for p in (p for p in m.parts if p.kind == "prismatic"):
        lo, hi = np.min([b[0] for b in p.boxes], axis=0), np.max([b[1] for b in p.boxes], axis=0)
        centres.append((lo[2] + hi[2]) / 2)
    k = choose_drawer_index(centres)
    (lo, hi), shift = inners[k]
    m.cavity = (lo - [shift, 0, 0], hi - [shift, 0, 0])
    m.open_index = k


def choose_drawer_index(centre_z: list[float], max_z: float = 1.1) -> int:
    """The drawer to open: the highest whose centre is below ``max_z`` (visible to the cameras), else the lowest."""
    z = [round(float(c), 2) for c in centre_z]  # ties (side-by-side drawers) go to the lowest index
    below = [i for i in range(len(z)) if z[i] <= max_z]
    if below:
        return max(below, key=lambda i: (z[i], -i))
    return min(range(len(z)), key=lambda i: (z[i], i))


def make_instance(instance_id: str) -> tuple[list[Part], dict]:
    """Parts and facts of a procedural instance ``<category>_<index>`` (deterministic)."""
    category, index = instance_id.rsplit("_", 1)
    m = _Maker(np.random.default_rng([GENERATOR_VERSION, CATEGORIES.index(category), int(index)]))
    info = _make(category, m)
    moving = [i for i, p in enumerate(m.parts) if p.kind != "fixed"]
    open_link = moving[getattr(m, "open_index", 0)]
    info.update(category=category, size=[m.D, m.W, m.H], open_link=f"link_{open_link}",
                cavity=[m.cavity[0].tolist(), m.cavity[1].tolist()])
    return m.parts, info
