"""Procedural articulated furniture: the shapes (written to disk in PartNet-Mobility's layout by ``layout``).

Eight categories (the paper's order): microwave, dishwasher, oven, fridge, table, washing machine, safe, drawer
(a cabinet of drawers, PartNet-Mobility's StorageFurniture). Each category has three structural templates
(``VARIANTS``: e.g. microwaves with a side control panel, flush, or with a control strip below the door;
fridges with one door, a top freezer, or French doors; front-loading washing machines with a round door). Two
templates make the 54 seen instances, the third the 14 unseen ones. Doors are revolute (side-hinged, left or
right, or bottom-hinged for the dishwasher and oven), drawers prismatic; windows, recessed panels, bar, block
and knob handles, feet, plinths, countertop lips and shelves vary per instance, with random dimensions and
hinge sides, seeded by (category, index). Other doors and drawers stay closed: the reference sets only the
goal's joint (to 90 % of its range) and leaves every other at zero.

World frame (as PyBullet shows a PartNet-Mobility object, and as the task's goals are defined): z up, the
front faces −x, +y is the viewer's left; the object stands on z = 0, centred on x = y = 0. Sizes are those
of the reference's scenes (PartNet-Mobility models are about unit size): 0.7 – 2.1 m. Every part is a list
of axis-aligned boxes (closed state), each one convex collision piece.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GENERATOR_VERSION = 2
ROUND_SLABS = 11  # horizontal slabs of a round (washing machine) door
CATEGORIES = ("microwave", "dishwasher", "oven", "fridge", "table", "washingmachine", "safe", "drawer")
SPLITS = {"microwave": (7, 2), "dishwasher": (7, 2), "oven": (8, 2), "fridge": (7, 2), "table": (7, 2),
          "washingmachine": (6, 1), "safe": (6, 2), "drawer": (6, 1)}  # (seen, unseen): 54 and 14
MODEL_CAT = {"microwave": "Microwave", "dishwasher": "Dishwasher", "oven": "Oven", "fridge": "Refrigerator",
             "table": "Table", "washingmachine": "WashingMachine", "safe": "Safe", "drawer": "StorageFurniture"}
# Structural templates per category: (seen designs, unseen designs). The unseen instances are built only from
# designs no seen instance has, so an unseen anchor is a new design, not a new draw of a known one.
VARIANTS = {
    "microwave": (("side_panel", "flush"), ("panel_below",)),
    "dishwasher": (("plain", "top_controls"), ("racks",)),
    "oven": (("window", "storage_drawer"), ("range",)),
    "fridge": (("one_door", "top_freezer"), ("french_doors",)),
    "table": (("drawers", "lower_shelf"), ("pedestal",)),
    "washingmachine": (("round_door", "control_panel"), ("on_pedestal",)),
    "safe": (("dial", "wheel"), ("shelf_on_feet",)),
    "drawer": (("one_column", "two_columns"), ("hutch",)),
}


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

    def pick(self, *options):
        return options[int(self.rng.integers(len(options)))]

    def dims(self, d, w, h):
        self.D, self.W, self.H = self.u(*d), self.u(*w), self.u(*h)
        return -self.D / 2, self.D / 2, self.W, self.H

    def body(self, boxes):
        self.parts.insert(0, Part("base_body", boxes))

    def handle(self, x, y, z, length, along="z", style=None):
        """Boxes of a handle on a front face at x (protruding to −x), centred at (y, z): a ``bar`` on two
        standoffs, a ``block`` grip, or a ``knob``."""
        style = style or self.pick("bar", "block", "knob")
        d = self.u(0.03, 0.05)
        if style == "knob":
            k = self.u(0.02, 0.03)
            return [_b([x - d, y - k, z - k], [x, y + k, z + k])]
        lo, hi = (np.array([x - d, y - 0.012, z - length / 2]), np.array([x, y + 0.012, z + length / 2])) if along == "z" \
            else (np.array([x - d, y - length / 2, z - 0.012]), np.array([x, y + length / 2, z + 0.012]))
        if style == "block":
            return [(lo, hi)]
        grip = (np.array([x - d, *lo[1:]]), np.array([x - 0.6 * d, *hi[1:]]))  # the bar, on two standoffs
        ends = []
        for f in (0.1, 0.9):
            c = lo + f * (hi - lo)
            ends.append(_b([x - 0.6 * d, c[1] - 0.01, c[2] - 0.01], [x, c[1] + 0.01, c[2] + 0.01]))
        return [grip, *ends]

    def _slab(self, x, th, y0, y1, z0, z1, window):
        """A door leaf in front of x over y ∈ [y0, y1], z ∈ [z0, z1]: one slab, or a frame around a recessed
        glass panel (``window``)."""
        if not window:
            return [_b([x - th, y0, z0], [x, y1, z1])]
        f = self.u(0.08, 0.14) * min(y1 - y0, z1 - z0)  # frame width
        return [_b([x - th, y0, z0], [x, y1, z0 + f]), _b([x - th, y0, z1 - f], [x, y1, z1]),
                _b([x - th, y0, z0 + f], [x, y0 + f, z1 - f]), _b([x - th, y1 - f, z0 + f], [x, y1, z1 - f]),
                _b([x - 0.4 * th, y0 + f, z0 + f], [x, y1 - f, z1 - f])]  # the glass, set back

    def side_door(self, y0, y1, z0, z1, th=0.03, upper=(0.5 * np.pi, 0.7 * np.pi), hinge=None, label="door",
                  window=False, style=None):
        """A door on the front face over y ∈ [y0, y1], z ∈ [z0, z1], hinged at its left (+y) or right edge."""
        x = -self.D / 2
        hinge = hinge or ("left" if self.rng.random() < 0.5 else "right")
        free = y0 if hinge == "left" else y1  # the handle goes near the free edge
        hy = np.sign(free - (y0 + y1) / 2) * -0.06 + free
        hz = (z0 + z1) / 2 + self.u(-0.1, 0.1) * (z1 - z0)
        hl = self.u(0.1, 0.25) * (z1 - z0)
        boxes = self._slab(x, th, y0, y1, z0, z1, window) + self.handle(x - th, hy, hz, hl, "z", style)
        origin = (x - th, y1 if hinge == "left" else y0, z0)
        axis = (0.0, 0.0, -1.0 if hinge == "left" else 1.0)
        self.parts.append(Part(label, boxes, "revolute", origin, axis, (0.0, self.u(*upper))))
        return hinge

    def round_door(self, cy, cz, radius, th=0.05, hinge=None):
        """A round door (a disk of stacked slabs) on the front face centred at (cy, cz), side-hinged."""
        x = -self.D / 2
        hinge = hinge or ("left" if self.rng.random() < 0.5 else "right")
        n = ROUND_SLABS
        boxes = []
        for k in range(n):  # slab k spans z ∈ [cz − r + 2rk/n, cz − r + 2r(k+1)/n], its width the disk's at its middle
            za, zb = cz - radius + 2 * radius * k / n, cz - radius + 2 * radius * (k + 1) / n
            half = radius * np.sqrt(max(1 - (((za + zb) / 2 - cz) / radius) ** 2, 0.0))
            boxes.append(_b([x - th, cy - half, za], [x, cy + half, zb]))
        edge = cy - radius if hinge == "left" else cy + radius  # the handle at the free edge
        boxes += self.handle(x - th, edge + (0.05 if hinge == "left" else -0.05), cz, 0.4 * radius, "z", "block")
        origin = (x - th, cy + radius if hinge == "left" else cy - radius, cz - radius)
        axis = (0.0, 0.0, -1.0 if hinge == "left" else 1.0)
        self.parts.append(Part("door", boxes, "revolute", origin, axis, (0.0, self.u(0.5 * np.pi, 0.65 * np.pi))))
        return hinge

    def bottom_door(self, y0, y1, z0, z1, th=0.03, window=False):
        """A door hinged at its bottom edge, opening down to the front (dishwasher, oven)."""
        x = -self.D / 2
        hz, hw = z1 - 0.08, self.u(0.4, 0.7) * (y1 - y0)
        boxes = self._slab(x, th, y0, y1, z0, z1, window) + self.handle(x - th, (y0 + y1) / 2, hz, hw, "y",
                                                                       self.pick("bar", "block"))
        self.parts.append(Part("door", boxes, "revolute", (x - th, 0.0, z0), (0.0, -1.0, 0.0), (0.0, np.pi / 2)))

    def drawer(self, y0, y1, z0, z1, depth, t=0.015, style=None):
        """A drawer (tray + front panel + handle) in the slot y ∈ [y0, y1], z ∈ [z0, z1] behind x = −D/2."""
        x = -self.D / 2
        g = 0.01  # clearance to the slot
        a, b = (y0 + g, y1 - g)
        lo_z, hi_z = z0 + g, z1 - 0.03
        back = x + depth
        boxes = [_b([x, a, lo_z], [back, b, lo_z + t]), _b([back - t, a, lo_z], [back, b, hi_z]),
                 _b([x, a, lo_z], [back - t, a + t, hi_z]), _b([x, b - t, lo_z], [back - t, b, hi_z]),
                 _b([x - 0.02, y0, z0], [x + t, y1, z1])]
        hw, hz = self.u(0.25, 0.5) * (y1 - y0), (z0 + z1) / 2 + 0.2 * (z1 - z0)
        boxes += self.handle(x - 0.02, (y0 + y1) / 2, hz, hw, "y", style)
        upper = 0.8 * depth
        self.parts.append(Part("drawer", boxes, "prismatic", (x, (y0 + y1) / 2, z0), (-1.0, 0.0, 0.0), (0.0, upper)))
        inner = (np.array([x + t, a + t, lo_z + t]), np.array([back - t, b - t, hi_z]))
        return inner, 0.9 * upper

    def lip(self, overhang=None):
        """A countertop lip: a thin slab over the top, overhanging the front and sides (a bevelled rim)."""
        o = overhang if overhang is not None else self.u(0.01, 0.03)
        self.parts[0].boxes.append(_b([-self.D / 2 - o, -self.W / 2 - o, self.H], [self.D / 2, self.W / 2 + o, self.H + 0.02]))
        self.H += 0.02

    def raise_on_feet(self, h=None):
        """Lift everything by ``h`` and stand the body on four feet."""
        h = h if h is not None else self.u(0.03, 0.08)
        up = np.array([0.0, 0.0, h])
        for part in self.parts:
            part.boxes = [(lo + up, hi + up) for lo, hi in part.boxes]
            part.origin = tuple(np.asarray(part.origin, float) + up)
        if self.cavity is not None:
            self.cavity = (self.cavity[0] + up, self.cavity[1] + up)
        f = self.u(0.04, 0.07)
        for sx in (-self.D / 2 + 0.02, self.D / 2 - 0.02 - f):
            for sy in (-self.W / 2 + 0.02, self.W / 2 - 0.02 - f):
                self.parts[0].boxes.append(_b([sx, sy, 0.0], [sx + f, sy + f, h]))
        self.H += h


def _boxed(m: _Maker, d, w, h, t, cav_z, cav_y=None, door="side", shelves=0, window=False, style=None,
           kick=0.0, top_block=True):
    """A cabinet with one cavity (z range cav_z, y range cav_y) closed by a door; returns the hinge side.
    ``kick``: the base below the cavity set back by that much (a recessed kick plate)."""
    x0, x1, W, H = m.dims(d, w, h)
    z0, z1 = cav_z(H)
    y0, y1 = cav_y(W) if cav_y else (-W / 2 + t, W / 2 - t)
    boxes = _shell([x0, y0 - t, z0 - t], [x1, y1 + t, z1 + t], t)
    if z0 - t > 0:  # base below the cavity
        boxes.append(_b([x0 + kick, -W / 2, 0], [x1, W / 2, z0 - t]))
        if kick:
            boxes.append(_b([x0, -W / 2, z0 - t - 0.02], [x0 + kick, W / 2, z0 - t]))
    if z1 + t < H and top_block:  # top part above it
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
        m.bottom_door(y0 - t, y1 + t, z0 - t, z1 + t, window=window)
        return "bottom"
    if door == "round":
        r = 0.5 * max(y1 - y0, z1 - z0) * 1.45  # the disk covers the square opening's corners
        return m.round_door((y0 + y1) / 2, (z0 + z1) / 2, r)
    return m.side_door(y0 - t, y1 + t, z0 - t, z1 + t, th=0.03 if door == "side" else 0.07, window=window,
                       style=style)


def _buttons(m: _Maker, y0, y1, z0, z1, n=None, x=None):
    """Knobs or buttons on a front panel region (controls)."""
    x = -m.D / 2 if x is None else x
    n = n or int(m.rng.integers(2, 5))
    out = []
    for k in range(n):
        y = y0 + (k + 0.5) * (y1 - y0) / n
        z = (z0 + z1) / 2
        r = min(0.025, 0.3 * (y1 - y0) / n, 0.3 * (z1 - z0))
        out.append(_b([x - 0.02, y - r, z - r], [x, y + r, z + r]))
    return out


def _make(category: str, m: _Maker, variant: str) -> dict:
    u = m.u
    info: dict = {"variant": variant}
    if category == "microwave":
        t = u(0.02, 0.04)
        if variant == "side_panel":
            side = "left" if m.rng.random() < 0.5 else "right"  # the control panel's side
            panel = u(0.2, 0.3)
            cav_y = (lambda W: (-W / 2 + t, W / 2 - panel * W)) if side == "left" else (lambda W: (-W / 2 + panel * W, W / 2 - t))
            info["hinge"] = _boxed(m, (0.7, 1.0), (1.0, 1.5), (0.6, 0.95), t, lambda H: (t, H - t), cav_y,
                                   window=m.rng.random() < 0.5)
            ya, yb = (m.W / 2 - panel * m.W, m.W / 2) if side == "left" else (-m.W / 2, -m.W / 2 + panel * m.W)
            m.parts[0].boxes += [b for z in (0.3, 0.55, 0.8) for b in _buttons(m, ya + 0.04, yb - 0.04, z * m.H - 0.05, z * m.H + 0.05, 1)]
        elif variant == "flush":
            info["hinge"] = _boxed(m, (0.7, 1.0), (1.0, 1.5), (0.6, 0.95), t, lambda H: (t, H - t),
                                   window=m.rng.random() < 0.5, style="bar")
        else:  # panel_below: a control strip under the door, on feet
            strip = u(0.12, 0.18)
            info["hinge"] = _boxed(m, (0.7, 1.0), (1.0, 1.5), (0.6, 0.95), t, lambda H: (strip * H + t, H - t),
                                   window=True)
            m.parts[0].boxes += _buttons(m, -m.W / 2 + 0.1, m.W / 2 - 0.1, 0.02, strip * m.H - 0.02)
            m.raise_on_feet()
    elif category == "dishwasher":
        t = u(0.02, 0.04)
        if variant == "top_controls":
            strip = u(0.12, 0.2)
            info["hinge"] = _boxed(m, (0.85, 1.05), (0.8, 1.1), (1.0, 1.45), t,
                                   lambda H: (0.12 + t, H - strip - t), door="bottom")
            m.parts[0].boxes += _buttons(m, -m.W / 2 + 0.1, m.W / 2 - 0.1, m.H - strip + 0.03, m.H - 0.03)
        elif variant == "plain":
            info["hinge"] = _boxed(m, (0.85, 1.05), (0.8, 1.1), (1.0, 1.45), t, lambda H: (0.12 + t, H - 0.12 - t),
                                   door="bottom")
        else:  # racks: two wire racks inside, a recessed kick plate and a countertop lip
            info["hinge"] = _boxed(m, (0.85, 1.05), (0.8, 1.1), (1.0, 1.45), t, lambda H: (0.15 + t, H - 0.1 - t),
                                   door="bottom", kick=u(0.04, 0.07))
            (x0, y0, z0), (x1, y1, z1) = m.cavity
            for f in (0.35, 0.7):
                z = z0 + f * (z1 - z0)
                m.parts[0].boxes += [_b([x0 + 0.06, y0, z - 0.008], [x1, y0 + 0.02, z + 0.008]),
                                     _b([x0 + 0.06, y1 - 0.02, z - 0.008], [x1, y1, z + 0.008]),
                                     _b([x0 + 0.06, y0, z - 0.008], [x0 + 0.08, y1, z + 0.008])]
            m.lip()
    elif category == "oven":
        t = u(0.03, 0.05)
        frac = u(0.45, 0.6)
        if variant == "storage_drawer":  # a closed storage drawer under the oven
            dz = u(0.15, 0.22)
            info["hinge"] = _boxed(m, (0.85, 1.05), (1.0, 1.35), (0.9, 1.5), t,
                                   lambda H: (dz + 0.05 + t, dz + 0.05 + frac * H), door="bottom",
                                   window=m.rng.random() < 0.5)
            m.drawer(-m.W / 2 + t, m.W / 2 - t, 0.03, dz + 0.03, m.D - 0.1)
        else:
            info["hinge"] = _boxed(m, (0.85, 1.05), (1.0, 1.35), (0.9, 1.5), t, lambda H: (0.12 + t, 0.12 + frac * H),
                                   door="bottom", window=True)
        for i, (sx, sy) in enumerate([(-1, -1), (-1, 1), (1, -1), (1, 1)]):  # burners on the cooktop
            c = np.array([sx * m.D / 5, sy * m.W / 5])
            m.parts[0].boxes.append(_b([*(c - 0.09), m.H], [*(c + 0.09), m.H + 0.015]))
        if variant == "range":  # a backsplash with knobs at the back, and feet
            bh = u(0.12, 0.2)
            m.parts[0].boxes.append(_b([m.D / 2 - 0.06, -m.W / 2, m.H], [m.D / 2, m.W / 2, m.H + bh]))
            m.parts[0].boxes += _buttons(m, -m.W / 2 + 0.1, m.W / 2 - 0.1, m.H + 0.03, m.H + bh - 0.03, 4, x=m.D / 2 - 0.06)
            m.raise_on_feet()
    elif category == "fridge":
        t = u(0.03, 0.05)
        if variant == "one_door":
            info["hinge"] = _boxed(m, (0.8, 1.0), (0.8, 1.1), (1.6, 2.1), t, lambda H: (0.08 + t, H - t),
                                   shelves=int(m.rng.integers(1, 4)))
        elif variant == "top_freezer":  # the fridge below (the larger door, the one opened), a freezer above
            f = u(0.28, 0.36)
            info["hinge"] = _boxed(m, (0.8, 1.0), (0.8, 1.1), (1.6, 2.1), t,
                                   lambda H: (0.08 + t, (1 - f) * H - t), shelves=int(m.rng.integers(1, 3)),
                                   top_block=False)
            zf0, zf1 = (1 - f) * m.H + t, m.H - t
            y0, y1 = -m.W / 2 + t, m.W / 2 - t
            m.parts[0].boxes += _shell([-m.D / 2, y0 - t, zf0 - t], [m.D / 2, y1 + t, zf1 + t], t)
            m.side_door(y0 - t, y1 + t, zf0 - t + 0.005, zf1 + t, hinge=info["hinge"], label="door")
        else:  # french_doors: two doors hinged at the outer edges over one cavity
            info["hinge"] = _boxed(m, (0.8, 1.0), (0.9, 1.2), (1.6, 2.1), t, lambda H: (0.08 + t, H - t),
                                   shelves=int(m.rng.integers(1, 3)))
            door = m.parts.pop()  # replace the single door by two half-width leaves
            y0, y1 = -m.W / 2, m.W / 2
            z0, z1 = 0.08, m.H
            m.side_door(0.0025, y1, z0, z1, hinge="left", style="bar")
            m.side_door(y0, -0.0025, z0, z1, hinge="right", style="bar")
            info["hinge"] = "french"
            del door
        if m.rng.random() < 0.5:
            m.raise_on_feet(u(0.02, 0.05))
    elif category == "safe":
        t = u(0.06, 0.1)
        info["hinge"] = _boxed(m, (0.7, 1.0), (0.75, 1.1), (0.8, 1.4), t, lambda H: (0.05 + t, H - t), door="thick",
                               shelves=1 if variant == "shelf_on_feet" else 0,
                               style="bar" if variant == "shelf_on_feet" else "block")
        door = m.parts[-1]
        x = -m.D / 2 - 0.07
        if variant == "wheel":  # a spoked wheel on the door's front
            zc = m.H * 0.55
            door.boxes += [_b([x - 0.05, -0.1, zc - 0.012], [x - 0.03, 0.1, zc + 0.012]),
                           _b([x - 0.05, -0.012, zc - 0.1], [x - 0.03, 0.012, zc + 0.1]),
                           _b([x - 0.03, -0.02, zc - 0.02], [x, 0.02, zc + 0.02])]
        else:  # a dial
            door.boxes.append(_b([x - 0.03, -0.06, m.H * 0.55 - 0.06], [x, 0.06, m.H * 0.55 + 0.06]))
        if variant == "shelf_on_feet":
            m.raise_on_feet()
    elif category == "washingmachine":
        t = u(0.03, 0.05)
        lo, hi = u(0.2, 0.28), u(0.68, 0.76)
        base = 0.0
        if variant == "on_pedestal":  # a pedestal with a (closed) drawer front under the machine
            base = u(0.18, 0.28)
        info["hinge"] = _boxed(m, (0.8, 1.0), (0.8, 1.1), (1.0, 1.45), t,
                               lambda H: (base + lo * (H - base), base + hi * (H - base)) if base else (lo * H, hi * H),
                               lambda W: (-min(W / 2 - 0.15, 0.3), min(W / 2 - 0.15, 0.3)), door="round")
        if variant == "control_panel":  # a raised control panel along the top's back
            ph = u(0.1, 0.16)
            m.parts[0].boxes.append(_b([m.D / 2 - 0.12, -m.W / 2, m.H], [m.D / 2, m.W / 2, m.H + ph]))
            m.parts[0].boxes += _buttons(m, -m.W / 2 + 0.1, m.W / 2 - 0.1, m.H + 0.02, m.H + ph - 0.02, 3, x=m.D / 2 - 0.12)
        elif variant == "on_pedestal":
            m.parts[0].boxes += m.handle(-m.D / 2, 0.0, base / 2, 0.3 * m.W, "y", "bar")
            m.raise_on_feet(u(0.02, 0.04))
        else:
            m.parts[0].boxes += _buttons(m, -m.W / 2 + 0.1, m.W / 2 - 0.1, m.H - 0.1, m.H - 0.03, 3)
    elif category == "drawer":
        x0, x1, W, H = m.dims((0.6, 0.9), (0.8, 1.4), (0.9, 1.8) if variant != "hutch" else (0.8, 1.1))
        t, plinth = 0.02, u(0.05, 0.12)
        n = max(2, int((H - plinth - 2 * t) // u(0.2, 0.3)))  # drawers 0.2 – 0.3 m tall: their insides stay visible
        edges = np.linspace(plinth + t, H - t, n + 1)
        cols = 2 if variant == "two_columns" else 1
        boxes = _shell([x0, -W / 2, plinth], [x1, W / 2, H], t) + [_b([x0 + 0.02, -W / 2, 0], [x1, W / 2, plinth])]
        boxes += [_b([x0, -W / 2 + t, e - t / 2], [x1 - t, W / 2 - t, e + t / 2]) for e in edges[1:-1]]
        if cols == 2:
            boxes.append(_b([x0, -t / 2, plinth + t], [x1 - t, t / 2, H - t]))
        m.body(boxes)
        style = m.pick("bar", "block", "knob")
        slots = [(-W / 2 + t, W / 2 - t)] if cols == 1 else [(-W / 2 + t, -t / 2), (t / 2, W / 2 - t)]
        inners = [m.drawer(ya, yb, a + t / 2, b - t / 2, m.D - t - 0.02, style=style)
                  for a, b in zip(edges[:-1], edges[1:]) for ya, yb in slots]
        if variant == "hutch":  # an open shelf unit on top: its top is the "on" surface
            hh = u(0.3, 0.45)
            m.parts[0].boxes += _shell([x0 + 0.2 * m.D, -W / 2, H], [x1, W / 2, H + hh], t)
            m.H += hh
        info["drawers"] = len(inners)
        _open_drawer(m, inners)
    elif category == "table":
        x0, x1, W, H = m.dims((0.7, 1.0), (1.0, 1.6), (0.9, 1.4))
        top, leg, dh = u(0.04, 0.06), u(0.05, 0.08), u(0.12, 0.2)
        boxes = [_b([x0 - 0.02, -W / 2 - 0.02, H - top], [x1 + 0.02, W / 2 + 0.02, H])]  # the top overhangs
        legs = [(sx, sy) for sx in (x0 + 0.03, x1 - 0.03 - leg) for sy in (-W / 2 + 0.03, W / 2 - 0.03 - leg)]
        pedestal_side = m.pick(-1, 1) if variant == "pedestal" else 0
        pw = u(0.3, 0.4) * W
        for sx, sy in legs:
            if pedestal_side and np.sign(sy + leg / 2) == pedestal_side:
                continue
            boxes.append(_b([sx, sy, 0], [sx + leg, sy + leg, H - top]))
        if pedestal_side:  # a closed cabinet under one side instead of its two legs
            ya, yb = (W / 2 - pw, W / 2) if pedestal_side > 0 else (-W / 2, -W / 2 + pw)
            boxes.append(_b([x0 + 0.03, ya + 0.02, 0], [x1 - 0.03, yb - 0.02, H - top - dh - 0.03]))
        if variant == "lower_shelf":
            zs = u(0.15, 0.3)
            boxes.append(_b([x0 + 0.03 + leg, -W / 2 + 0.03 + leg, zs], [x1 - 0.03 - leg, W / 2 - 0.03 - leg, zs + 0.02]))
        free0, free1 = -W / 2 + 0.1 + leg, W / 2 - 0.1 - leg
        if pedestal_side > 0:
            free1 = W / 2 - pw - 0.02
        elif pedestal_side < 0:
            free0 = -W / 2 + pw + 0.02
        n = int(m.rng.integers(1, 3))
        span = (free1 - free0) / n
        slots = [(free0 + k * span, free0 + (k + 1) * span) for k in range(n)]
        z0 = H - top - dh
        for a, b in slots:  # an apron housing per drawer: open at the front
            boxes += _shell([x0 + 0.03, a - 0.015, z0 - 0.015], [x1 - 0.03, b + 0.015, H - top + 0.015], 0.015)[:4]
        m.body(boxes)
        style = m.pick("bar", "block", "knob")
        inners = [m.drawer(a, b, z0, H - top, m.D - 0.1, style=style) for a, b in slots]
        info["drawers"] = len(inners)
        _open_drawer(m, inners)
    else:
        raise KeyError(f"unknown furniture category {category!r} (known: {', '.join(CATEGORIES)})")
    if category in ("microwave", "dishwasher", "safe") and variant != "racks" and m.rng.random() < 0.3:
        m.lip()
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


def variant_of(category: str, index: int) -> str:
    """The structural template of instance ``index``: the seen ones cycle through the seen designs, the unseen
    ones through the designs held out for them."""
    n_seen, _ = SPLITS[category]
    seen, unseen = VARIANTS[category]
    return seen[index % len(seen)] if index < n_seen else unseen[(index - n_seen) % len(unseen)]


def make_instance(instance_id: str) -> tuple[list[Part], dict]:
    """Parts and facts of a procedural instance ``<category>_<index>`` (deterministic)."""
    category, index = instance_id.rsplit("_", 1)
    m = _Maker(np.random.default_rng([GENERATOR_VERSION, CATEGORIES.index(category), int(index)]))
    info = _make(category, m, variant_of(category, int(index)))
    moving = [i for i, p in enumerate(m.parts) if p.kind != "fixed"]
    open_link = moving[getattr(m, "open_index", 0)]
    info.update(category=category, size=[m.D, m.W, m.H], open_link=f"link_{open_link}",
                cavity=[m.cavity[0].tolist(), m.cavity[1].tolist()])
    return m.parts, info
