"""Semantic goal sites of an anchor ("in", "on", "left", "right"), found on its geometry by ray casts.

A site is where the bottom centre of the action object's bounding box goes (anchor frame, yaw 0); the action
is then dropped onto the surface below its footprint (:func:`place`, the reference's "snap to surface") and
must not touch the anchor. Found the same way for the procedural furniture and for real PartNet-Mobility
models, with the chosen part opened:

- **in**: grid points inside the cavity. Behind a door: points of the static body's box whose rays to the
  back, both sides, up and down all hit the anchor while the ray to the front (−x) meets no static link (the
  cavity opens through the opened door). In a drawer: points whose rays to the front, back, sides and down
  hit the drawer. The point nearest the middle of those, snapped down onto the cavity's floor; the region is
  every one of them, snapped down.
- **on**: the highest broad surface of the static body (a level holding at least a quarter of the top-down
  ray hits of the most populated one: not a narrow control panel or backsplash), the site nearest its centre;
  the region is that whole level, 15 % in from the body's edges.
- **left** / **right**: on the floor, beside the whole object (opened part included) on its +y / −y side,
  SIDE_OFFSET beyond it, level with the body's centre in x; the region spans the middle half of the body's
  depth and 0 – 10 cm further out.

Where a demo's goal goes within that region is the label, and the reference's labels are one hand-picked site per
instance and goal. By default (``GoalSite.label``) each instance and goal gets one labelled site, the one nearest
the region's middle moved by a labeller's scatter (Gaussian, ``LABEL_SPREAD`` per horizontal axis), drawn once
from the instance's key: the same for every demo and every dataset of that instance, different from instance to
instance, and not a function of the geometry alone. ``GoalSite.draw`` instead draws a site anywhere in the
region for each demo (``--site random``), a label no model can predict from the clouds. ``fits`` then requires
the action to be collision-free there and, for "in" and "on", its whole footprint to stand on the anchor.

Which (category, goal) pairs are defined follows App. F.2.1 and the reference: a door that hides a side by
its handedness (fridge right, safe, washing machine sides) or a top too tall to see (table) is left out.
A site that none of 20 draws of the reference's random camera sees is left out too (the reference, in its goal
mode, redraws the camera up to 20 times and drops the scene when the object stays out of view).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

GOALS = ("in", "on", "left", "right")
DEFINED = {"microwave": ("in", "on", "left", "right"), "dishwasher": ("in", "on", "left", "right"),
           "oven": ("in", "on", "left", "right"), "fridge": ("in", "left"), "table": ("in", "left", "right"),
           "washingmachine": ("in", "on"), "safe": ("in", "on"), "drawer": ("in", "on", "left", "right")}
SIDE_OFFSET = 0.25  # m beyond the object's side: the largest action half-width (0.18 m) plus 5 cm
CLEARANCE = 0.002  # m left between a placed action object and the surface under it
LABEL_SPREAD = 0.03  # m per horizontal axis: a labeller's scatter about the middle of the goal's region


@dataclass
class GoalSite:
    goal: str
    support: np.ndarray  # (3,) bottom centre of the action's bounding box, anchor frame (yaw 0)
    ceiling: float  # z from which the footprint is dropped onto the surface
    region: np.ndarray | None = None  # (M, 4): the goal's other sites, support (3) and ceiling each

    def draw(self, rng: np.random.Generator) -> "GoalSite":
        """One site drawn uniformly from the goal's region (this site when it has none)."""
        if self.region is None or len(self.region) == 0:
            return self
        x, y, z, ceiling = self.region[int(rng.integers(len(self.region)))]
        return GoalSite(self.goal, np.array([x, y, z]), float(ceiling), None)

    def label(self, key: str, spread: float = LABEL_SPREAD) -> "GoalSite":
        """The labelled site of instance ``key``: this (middle) site moved horizontally by a Gaussian scatter of
        ``spread`` per axis, drawn from the instance's key and the goal alone (the same label in every demo and
        dataset), redrawn until it lies within the region's horizontal bounds and one grid step of one of its sites,
        whose floor and ceiling it takes (this site after 50 draws)."""
        if self.region is None or len(self.region) == 0 or spread <= 0:
            return self
        rng = np.random.default_rng(np.random.SeedSequence([zlib.crc32(key.encode()), GOALS.index(self.goal)]))
        pts = self.region[:, :3]
        gaps = np.linalg.norm(pts[:, None, :2] - pts[None, :, :2], axis=-1)
        gaps[gaps < 1e-6] = np.inf
        step = float(gaps.min()) if np.isfinite(gaps).any() else spread
        lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
        for _ in range(50):
            xy = self.support[:2] + rng.normal(0.0, spread, 2)
            if np.any(xy < lo) or np.any(xy > hi):
                continue
            d = np.linalg.norm(pts - [xy[0], xy[1], self.support[2]], axis=1)
            j = int(np.argmin(d))
            if d[j] <= step:
                return GoalSite(self.goal, np.array([xy[0], xy[1], pts[j, 2]]), float(self.region[j, 3]), None)
        return self


def find_sites(scene, goals=GOALS, grid: int = 12, check_visible: bool = True) -> dict[str, GoalSite | None]:
    """Sites of ``goals`` for the anchor loaded in ``scene`` (at yaw 0); None for an undefined goal."""
    category = scene.anchor.instance.category
    out: dict[str, GoalSite | None] = {}
    for goal in goals:
        site = None
        if goal in DEFINED[category]:
            site = {"in": _inside, "on": _top, "left": _side, "right": _side}[goal](scene, goal, grid)
        if site is not None and check_visible and not visible(scene, site):
            site = None
        if site is not None and site.region is not None:  # only sites a 4 cm block fits on, standing
            keep = [fits(scene, GoalSite(goal, r[:3], float(r[3])), "block", 1.0) is not None for r in site.region]
            site.region = site.region[np.asarray(keep, bool)]
        out[goal] = site
    return out


def _hits_anchor(scene, starts, dirs, length, links=None):
    """Whether each ray hits the anchor (and, with ``links``, one of those links)."""
    body, link, _ = scene.rays(starts, starts + dirs * length)
    ok = body == scene.anchor.body
    if links is not None:
        ok &= np.isin(link, list(links))
    return ok


def _inside(scene, goal, grid):
    drawer = scene.anchor.instance.category in ("table", "drawer")
    lo, hi = scene.anchor_aabb("part" if drawer else "static")
    lo, hi = lo + 0.01, hi - 0.01
    axes = [np.linspace(lo[k], hi[k], grid) for k in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    L = float(np.linalg.norm(hi - lo)) + 0.1
    joints = scene.p.getNumJoints(scene.anchor.body, physicsClientId=scene.client)
    part = [j for j in range(joints) if j not in scene.anchor.static_links]
    if drawer:
        need = [(-1, 0, 0), (1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, -1)]
        ok = np.ones(len(pts), bool)
        for d in need:
            ok &= _hits_anchor(scene, pts, np.array(d, float), L, part)
    else:
        ok = np.ones(len(pts), bool)
        for d in [(1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]:
            ok &= _hits_anchor(scene, pts, np.array(d, float), L)
        ok &= ~_hits_anchor(scene, pts, np.array([-1.0, 0, 0]), L, scene.anchor.static_links)
    cand = pts[ok]
    if len(cand) == 0:
        return None
    if drawer:  # prefer the part of the tray pulled out of the body (nothing above it)
        open_top = ~_hits_anchor(scene, cand, np.array([0, 0, 1.0]), L)
        cand = cand[open_top] if open_top.any() else cand
    body, _, pos = scene.rays(cand, cand - [0, 0, L])
    on = body == scene.anchor.body
    if not on.any():
        return None
    region = {}  # (x, y, floor) -> the lowest candidate above it: drops start below any shelf over it
    for c, z in zip(cand[on], pos[on, 2]):
        key = (round(float(c[0]), 4), round(float(c[1]), 4), round(float(z), 3))
        region[key] = min(region.get(key, np.inf), float(c[2]))
    region = np.array([[*k, v] for k, v in region.items()])
    centre = cand.mean(axis=0)
    for c in cand[np.argsort(np.linalg.norm(cand - centre, axis=1))][:10]:
        body, _, pos = scene.rays(c[None], (c - [0, 0, L])[None])
        if body[0] == scene.anchor.body:
            return GoalSite(goal, np.array([c[0], c[1], pos[0, 2]]), float(c[2]), region)
    return None


def _top(scene, goal, grid):
    lo, hi = scene.anchor_aabb("static")
    ext = hi - lo
    xs = np.linspace(lo[0] + 0.15 * ext[0], hi[0] - 0.15 * ext[0], grid)
    ys = np.linspace(lo[1] + 0.15 * ext[1], hi[1] - 0.15 * ext[1], grid)
    xy = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    starts = np.column_stack([xy, np.full(len(xy), hi[2] + 1.0)])
    body, link, pos = scene.rays(starts, starts - [0, 0, ext[2] + 1.1])
    hit = (body == scene.anchor.body) & np.isin(link, scene.anchor.static_links)
    if not hit.any():
        return None
    z = pos[hit, 2]
    levels, counts = np.unique(np.round(z / 0.03), return_counts=True)  # 3 cm levels
    broad = levels[counts >= 0.25 * counts.max()]
    top = pos[hit][np.abs(np.round(z / 0.03) - broad.max()) < 0.5]
    c = (lo[:2] + hi[:2]) / 2
    best = top[np.argmin(np.linalg.norm(top[:, :2] - c, axis=1))]
    ceiling = float(hi[2] + 1.0)
    return GoalSite(goal, best, ceiling, np.column_stack([top, np.full(len(top), ceiling)]))


def _side(scene, goal, grid):
    lo, hi = scene.anchor_aabb("all")
    slo, shi = scene.anchor_aabb("static")
    sign = 1.0 if goal == "left" else -1.0
    edge = hi[1] if goal == "left" else lo[1]
    ceiling = float(lo[2] + 0.5)
    xs = np.linspace(slo[0] + 0.25 * (shi[0] - slo[0]), shi[0] - 0.25 * (shi[0] - slo[0]), 5)
    region = np.array([[x, edge + sign * (SIDE_OFFSET + d), lo[2], ceiling] for x in xs for d in (0.0, 0.05, 0.1)])
    return GoalSite(goal, np.array([(slo[0] + shi[0]) / 2, edge + sign * SIDE_OFFSET, lo[2]]), ceiling, region)


def place(scene, site: GoalSite, name: str, scale: float, supported: list | None = None) -> np.ndarray:
    """Base position (3,) of action ``name`` at ``scale`` on ``site``: its footprint dropped onto the surface.
    ``supported``, if given, gets whether every footprint ray landed on the anchor."""
    from taxpose_partnet.action_objects import bounds

    lo, hi = bounds(name)
    lo, hi = lo * scale, hi * scale
    c = (lo[:2] + hi[:2]) / 2
    fx = np.linspace(lo[0], hi[0], 5) - c[0] + site.support[0]
    fy = np.linspace(lo[1], hi[1], 5) - c[1] + site.support[1]
    xy = np.stack(np.meshgrid(fx, fy, indexing="ij"), axis=-1).reshape(-1, 2)
    starts = np.column_stack([xy, np.full(len(xy), site.ceiling)])
    body, _, pos = scene.rays(starts, starts - [0, 0, site.ceiling - site.support[2] + 0.3])
    hit = body == scene.anchor.body
    if supported is not None:
        supported.append(bool(hit.all()))
    floor = max(float(pos[hit, 2].max()), site.support[2]) if hit.any() else site.support[2]
    return np.array([site.support[0] - c[0], site.support[1] - c[1], floor + CLEARANCE - lo[2]])


def fits(scene, site: GoalSite, name: str, scale: float) -> np.ndarray | None:
    """The base position of ``place`` if the action there is collision-free and, for "in" and "on", stands
    with its whole footprint on the anchor (not over a cavity's mouth or a top's edge); else None."""
    supported: list = []
    pos = place(scene, site, name, scale, supported)
    if site.goal in ("in", "on") and not supported[0]:
        return None
    body = scene.add_action(name, scale, pos)
    try:
        return None if scene.collides(body, scene.anchor.body) else pos
    finally:
        scene.remove(body)


def visible(scene, site: GoalSite, min_pixels: int = 30, views: int = 20) -> bool:
    """Whether a block (scale 3) on the site is seen by one of ``views`` of the reference's random cameras (a
    fixed, seeded set): the reference, in its goal mode, redraws its camera up to 20 times until the object on
    the goal is in view, and drops the scene when none sees it."""
    from taxpose_partnet.render import reference_camera

    pos = place(scene, site, "block", 3.0)
    body = scene.add_action("block", 3.0, pos)
    rng = np.random.default_rng(0)
    try:
        for _ in range(views):
            _, ids = scene.render([reference_camera(rng, 160, 120)])
            if int((ids == body).sum()) >= min_pixels // 4:
                return True
        return False
    finally:
        scene.remove(body)
