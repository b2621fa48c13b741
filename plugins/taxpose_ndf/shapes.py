"""Procedural mugs, bowls and bottles: watertight meshes, explicit convex collision pieces, known geometry.

Everything here is in metres at real-world size, in the object's *upright* frame (z up, the body's axis
on the z axis, the bottom at z = 0; a mug's handle points along +x and its opening faces ±y).
:mod:`taxpose_ndf.objects` normalises the result to a unit bounding-box diagonal and writes it in
ShapeNet's layout. Proportions follow ``../shared/notes/ndf-protocol.md`` ("Procedural objects").

Collision pieces are convex point sets (each becomes one convex hull in PyBullet): wedges around a
shell, frusta of a solid of revolution, segments along the handle tube. No convex decomposition is
involved, so the handle's hole stays open.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SECTORS = 24  # azimuthal wedges of a shell's collision pieces
RING = 12  # vertices around the handle tube
PEG_DIAMETER = 2 * 0.0086
PEG_MARGIN = 0.0012  # the smallest clearance around the peg at the smallest scale (0.6 mm a side): "just fits"
MIN_SCALE = {"mug": 0.175, "bowl": 0.15, "bottle": 0.2}  # the smallest per-trial scale (protocol)
MAX_SCALE = {"mug": 0.35, "bowl": 0.325, "bottle": 0.35}
GRIPPER_OPENING = 0.08


@dataclass
class Shape:
    """A mesh (watertight: closed parts), its convex collision pieces and its geometry features."""

    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3) int, counter-clockwise seen from outside
    pieces: list[np.ndarray]  # convex point sets (K_i, 3)
    geometry: dict = field(default_factory=dict)  # category-specific features (points, radii, axes)


def _revolve(profile: np.ndarray, sections: int) -> tuple[np.ndarray, np.ndarray]:
    """Revolve a closed (r, z) profile whose first and last points lie on the axis (r = 0).

    The profile runs counter-clockwise in the (r, z) half-plane, so the faces point outwards.
    Returns (vertices (V, 3), faces (F, 3)); axis points are shared, so the mesh is closed.
    """
    z = profile[:, 1]
    inner = profile[1:-1]  # off-axis points, one ring each
    th = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    ring = np.stack([inner[:, :1] * np.cos(th), inner[:, :1] * np.sin(th),
                     np.repeat(inner[:, 1:], sections, axis=1)], axis=-1).reshape(-1, 3)
    verts = np.concatenate([[[0.0, 0.0, z[0]]], ring, [[0.0, 0.0, z[-1]]]])
    n, top = len(inner), len(verts) - 1
    idx = lambda i, j: 1 + i * sections + (j % sections)  # noqa: E731
    faces = []
    for j in range(sections):
        faces.append([0, idx(0, j + 1), idx(0, j)])
        for i in range(n - 1):
            a, b, c, d = idx(i, j), idx(i, j + 1), idx(i + 1, j + 1), idx(i + 1, j)
            faces += [[a, b, c], [a, c, d]]
        faces.append([top, idx(n - 1, j), idx(n - 1, j + 1)])
    faces = np.array(faces)
    # orient outwards: a positive signed volume means counter-clockwise faces seen from outside
    tri = verts[faces]
    if np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() < 0:
        faces = faces[:, ::-1]
    return verts, faces


def _shell_pieces(outer: np.ndarray, inner: np.ndarray, sections: int = SECTORS) -> list[np.ndarray]:
    """Wedges of a thin revolved wall: outer[k], inner[k] are matching (r, z) points along the wall.

    Each piece spans one sector and one segment of the wall: 8 points, convex. Outer radii are pushed out
    by 1/cos(half-sector) so the flat chords do not cut into the visual surface.
    """
    half = np.pi / sections
    grow = 1.0 / np.cos(half)
    pieces = []
    for s in range(sections):
        angles = (2 * s * half, 2 * (s + 1) * half)
        for k in range(len(outer) - 1):
            pts = []
            for ro_z, ri_z in ((outer[k], inner[k]), (outer[k + 1], inner[k + 1])):
                for a in angles:
                    c, sn = np.cos(a), np.sin(a)
                    pts.append([ro_z[0] * grow * c, ro_z[0] * grow * sn, ro_z[1]])
                    pts.append([ri_z[0] * c, ri_z[0] * sn, ri_z[1]])
            pieces.append(np.array(pts))
    return pieces


def _disc(radius: float, z0: float, z1: float, sections: int = SECTORS) -> np.ndarray:
    th = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    ring = np.stack([radius * np.cos(th), radius * np.sin(th)], axis=1) / np.cos(np.pi / sections)
    return np.concatenate([np.c_[ring, np.full(sections, z0)], np.c_[ring, np.full(sections, z1)]])


def _solid_pieces(profile: np.ndarray) -> list[np.ndarray]:
    """Frusta between consecutive (r, z) points of a solid of revolution's outer profile (convex each)."""
    pieces = []
    th = np.linspace(0, 2 * np.pi, SECTORS, endpoint=False)
    grow = 1.0 / np.cos(np.pi / SECTORS)
    for (r0, z0), (r1, z1) in zip(profile[:-1], profile[1:]):
        if z1 - z0 < 1e-6:
            continue
        pieces.append(np.concatenate([
            np.stack([r0 * grow * np.cos(th), r0 * grow * np.sin(th), np.full(SECTORS, z0)], 1),
            np.stack([r1 * grow * np.cos(th), r1 * grow * np.sin(th), np.full(SECTORS, z1)], 1)]))
    return pieces


def _tube(path: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """A closed tube (capped) along a path in the xz plane; its rings; convex pieces between rings."""
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    binormal = np.array([0.0, 1.0, 0.0])
    normal = np.cross(binormal, tangent)
    th = np.linspace(0, 2 * np.pi, RING, endpoint=False)
    rings = (path[:, None] + radius * (np.cos(th)[None, :, None] * normal[:, None]
                                       + np.sin(th)[None, :, None] * binormal))  # (P, RING, 3)
    P = len(path)
    verts = np.concatenate([rings.reshape(-1, 3), path[[0, -1]]])
    idx = lambda i, j: i * RING + (j % RING)  # noqa: E731
    faces = []
    for i in range(P - 1):
        for j in range(RING):
            a, b, c, d = idx(i, j), idx(i, j + 1), idx(i + 1, j + 1), idx(i + 1, j)
            faces += [[a, b, c], [a, c, d]]
    start, end = P * RING, P * RING + 1
    for j in range(RING):
        faces.append([start, idx(0, j + 1), idx(0, j)])
        faces.append([end, idx(P - 1, j), idx(P - 1, j + 1)])
    faces = np.array(faces)
    tri = verts[faces] - path.mean(axis=0)
    if np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() < 0:
        faces = faces[:, ::-1]
    pieces = [np.concatenate([rings[i], rings[i + 1]]) for i in range(P - 1)]
    return verts, faces, pieces


def _merge(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    verts, faces, off = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + off)
        off += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def _arc(centre, radius, a0, a1, n):
    a = np.linspace(a0, a1, n)
    return np.stack([centre[0] + radius * np.cos(a), np.zeros(n), centre[1] + radius * np.sin(a)], 1)


def _fillet_path(corners, radii, n_arc: int = 7, n_seg: int = 3) -> np.ndarray:
    """A centre line in the xz plane through ``corners`` ((x, z) points), each interior corner rounded by a
    circular arc of its radius (shrunk where a segment is too short for it). Returns (P, 3) points, y = 0."""
    P = np.asarray(corners, float)
    out = [P[0]]

    def straight(a, b):
        return [a + (b - a) * t for t in np.linspace(0, 1, n_seg + 1)[1:]]

    for i in range(1, len(P) - 1):
        a, b, c = P[i - 1], P[i], P[i + 1]
        la, lc = np.linalg.norm(b - a), np.linalg.norm(c - b)
        d1, d2 = (b - a) / la, (c - b) / lc
        turn = np.arccos(np.clip(d1 @ d2, -1.0, 1.0))
        if turn < 1e-6:
            out += straight(out[-1], b)
            continue
        tl = min(radii[i - 1] * np.tan(turn / 2), 0.45 * la, 0.45 * lc)
        R = tl / np.tan(turn / 2)
        p1, p2 = b - d1 * tl, b + d2 * tl
        side = np.sign(d1[0] * d2[1] - d1[1] * d2[0])
        centre = p1 + R * side * np.array([-d1[1], d1[0]])
        a0 = np.arctan2(*(p1 - centre)[::-1])
        da = (np.arctan2(*(p2 - centre)[::-1]) - a0 + np.pi) % (2 * np.pi) - np.pi
        arc = [centre + R * np.array([np.cos(a0 + da * t), np.sin(a0 + da * t)]) for t in np.linspace(0, 1, n_arc)]
        out += straight(out[-1], p1) + arc[1:]
    out += straight(out[-1], P[-1])
    out = np.array(out)
    return np.stack([out[:, 0], np.zeros(len(out)), out[:, 1]], 1)


# ---------------------------------------------------------------------------------------------------------------
# Families and splits.
#
# Each category has two *split axes*, design parameters normalised to [0, 1]. The test instances come from one
# corner of that square (both axes within CORNER of their ends), the validation instances from another; the
# training instances from everywhere else, kept TEST_GAP (VAL_GAP) away from the test (validation) corner, so a
# test instance is farther from training than a validation one, and both farther than training instances are
# from each other. Every other parameter (and every profile / handle / shoulder type) is drawn from its full
# range in every split, so every type appears in training.
# ---------------------------------------------------------------------------------------------------------------

FAMILY_VERSION = "ndf-families-v2"
SPLIT_NAMES = ("train", "val", "test")
SPLIT_AXES = {"mug": ("aspect", "taper"), "bowl": ("depth", "squareness"), "bottle": ("width", "mouth")}
CORNERS = {  # +1: the axis's high end, -1: its low end
    "mug": {"test": (1, -1), "val": (-1, -1)},  # tall / squat bodies with narrow bottoms
    "bowl": {"test": (1, -1), "val": (1, 1)},  # deep basins, flared (conical) / straight-walled
    "bottle": {"test": (1, 1), "val": (1, -1)},  # wide bodies with wide mouths (jars) / with narrow necks (flasks)
}
CORNER, TEST_GAP, VAL_GAP = 0.2, 0.25, 0.05


def _in_corner(u, corner, t: float) -> bool:
    return all((x >= 1 - t) if s > 0 else (x <= t) for x, s in zip(u, corner))


def in_split(category: str, split: str, u) -> bool:
    """Whether split-axis values ``u`` (two numbers in [0, 1]) lie in ``split``'s region of ``category``."""
    c = CORNERS[category]
    if not all(0.0 <= x <= 1.0 for x in u):
        return False
    if split == "test":
        return _in_corner(u, c["test"], CORNER)
    if split == "val":
        return _in_corner(u, c["val"], CORNER)
    return not _in_corner(u, c["test"], CORNER + TEST_GAP) and not _in_corner(u, c["val"], CORNER + VAL_GAP)


def _draw_axes(category: str, split: str, rng: np.random.Generator) -> tuple[float, float]:
    if split in ("test", "val"):
        return tuple(float(rng.uniform(1 - CORNER, 1) if s > 0 else rng.uniform(0, CORNER))
                     for s in CORNERS[category][split])
    while True:
        u = tuple(float(x) for x in rng.uniform(0, 1, 2))
        if in_split(category, "train", u):
            return u


def _u(x: float, lo: float, hi: float) -> float:
    return (x - lo) / (hi - lo)


def _pick(rng, options):
    return options[int(rng.integers(len(options)))]


# Descriptors: dimensionless shape numbers with the category's full ranges (for neighbour distances).
MUG_ASPECT, MUG_TAPER = (0.55, 1.9), (0.72, 1.15)  # H / (2 r_top); r_bottom / r_top
MUG_BARREL = 0.35  # the share of barrel bodies (a bulge of 8–16 % of the radius at mid-height; else 0–3 %)
MUG_PROFILES = ("squat", "tall", "barrel", "tapered", "straight")  # named by the body's numbers (_mug_profile)
MUG_HANDLES = {  # inner opening: radial width w / r_top; vertical h / H (ear: h / w); centre-line corner radius
    "C": ((0.40, 0.90), (0.40, 0.62)),
    "D": ((0.35, 0.75), (0.52, 0.70)),
    "ear": ((0.28, 0.60), (1.0, 1.3)),
    "angular": ((0.40, 0.90), (0.42, 0.64)),
}
PEG_ROOM_MAX = 0.014  # the largest clearance (opening − peg) at the smallest scale; the smallest is PEG_MARGIN
DESCRIPTORS = {
    "mug": {"aspect": (0.55, 1.9), "taper": (0.72, 1.15), "bulge": (0.0, 0.16), "wall": (0.08, 0.14),
            "tube": (0.10, 0.20), "opening_w": (0.28, 0.90), "opening_h": (0.28, 0.8), "handle_z": (0.3, 0.8),
            "peg_room": (PEG_MARGIN, PEG_ROOM_MAX), "handle_height": (0.0, 1.0)},
    "bowl": {"depth": (0.42, 1.0), "squareness": (1.3, 4.0), "foot": (0.3, 0.55), "wall": (0.045, 0.075),
             "foot_height": (0.06, 0.14)},
    "bottle": {"slenderness": (4.7, 8.0), "mouth": (0.25, 0.8), "neck": (0.06, 0.28), "shoulder": (0.025, 0.38),
               "belly": (0.0, 0.08)},
}


def _mug_outer(r_top, H, taper, bulge):
    r_bot = taper * r_top
    return lambda z: r_bot + (r_top - r_bot) * z / H + bulge * r_top * np.sin(np.pi * np.clip(z / H, 0, 1))


def _mug_profile(aspect: float, taper: float, bulge: float) -> str:
    if aspect < 0.8:
        return "squat"
    if aspect > 1.4:
        return "tall"
    if bulge > 0.06:
        return "barrel"
    return "tapered" if abs(taper - 1) > 0.1 else "straight"


def mug(rng: np.random.Generator, split: str = "train") -> Shape:
    """A mug, its body squat, tall, barrel-shaped, tapered or straight, with a C-, D-, ear- or angular handle on
    +x (its opening facing ±y) at any height, from just fitting the 17 mm peg to roomy.

    Split axes: the body's aspect (height / rim diameter, 0.55 … 1.9) and taper (bottom / rim radius, 0.72 …
    1.15). Everything else, the handle type, height and peg room (the clearance, opening − peg, at the smallest
    per-trial scale: PEG_MARGIN … PEG_ROOM_MAX) included, is drawn from its full range in every split.
    """
    for _ in range(5000):
        a, b = _draw_axes("mug", split, rng)
        handle = _pick(rng, list(MUG_HANDLES))
        r_top = 0.05
        A = MUG_ASPECT[0] + a * (MUG_ASPECT[1] - MUG_ASPECT[0])
        taper = MUG_TAPER[0] + b * (MUG_TAPER[1] - MUG_TAPER[0])
        bulge = rng.uniform(0.08, 0.16) if rng.uniform() < MUG_BARREL else rng.uniform(0.0, 0.03)
        profile = _mug_profile(A, taper, bulge)
        H = 2 * A * r_top
        wall = r_top * rng.uniform(0.08, 0.14)
        rt = r_top * rng.uniform(0.10, 0.20)
        (w0, w1), (h0, h1) = MUG_HANDLES[handle]
        hq = rng.uniform(h0, h1)
        hz, room_u = rng.uniform(0, 1, 2)
        slant = rng.uniform(0.15, 0.3)
        r_out = _mug_outer(r_top, H, taper, bulge)
        r_max = max(r_out(z) for z in np.linspace(0, H, 33))
        room = PEG_MARGIN + room_u * (PEG_ROOM_MAX - PEG_MARGIN)
        w = w0 * r_top
        for _ in range(30):  # w / diag(w) · MIN_SCALE = peg + room (diag grows slowly with w: a contraction)
            h = hq * w if handle == "ear" else hq * H
            diag = np.sqrt((r_max + r_max + w + 2 * rt + 0.002) ** 2 + (2 * r_max) ** 2 + H ** 2)
            w = (PEG_DIAMETER + room) / MIN_SCALE["mug"] * diag
        if not w0 <= w / r_top <= w1:
            continue
        h = hq * w if handle == "ear" else hq * H
        z_lo, z_hi = 0.06 * H + h / 2 + rt, 0.96 * H - h / 2 - rt
        if z_hi - z_lo < 0.06 * H:
            continue
        zc = z_lo + hz * (z_hi - z_lo)
        zt, zb = zc + h / 2 + rt, zc - h / 2 - rt  # centre lines of the upper and lower bars
        band = np.linspace(zb - rt, zt + rt, 17)
        r_band = max(r_out(z) for z in band)
        uf = r_band + w + rt  # the far side's centre line
        xs_t, xs_b = r_out(zt) - wall / 2, r_out(zb) - wall / 2
        if handle == "angular":
            s = slant * h
            corners = [(xs_t, zt), (uf, zt), (uf, zb + s), (xs_b, zb)]
            radii = [1.1 * rt, 1.1 * rt]
            run = uf - xs_b
            bottom_inner = zb + s * (1 - rt / run) + rt * np.sqrt(1 + (s / run) ** 2)
            h_far = zt - rt - bottom_inner
            z_seat = (zt - rt + bottom_inner) / 2
        else:
            k = {"C": 0.5, "D": 0.22, "ear": 0.5}[handle]
            corners = [(xs_t, zt), (uf, zt), (uf, zb), (xs_b, zb)]
            radii = [k * w + rt] * 2
            h_far, z_seat = h, zc
        if h_far < 1.05 * w:  # the peg's seat is limited by the opening's width alone
            continue
        # the body: an open-top shell, flat bottom
        zs = np.linspace(0, H, 13)
        base = 1.2 * wall
        outer = np.stack([[r_out(z) for z in zs], zs], 1)
        inner = np.stack([[r_out(z) - wall for z in zs], zs], 1)
        rim_in = r_out(H) - wall
        keep = inner[:, 1] > base + 1e-9
        profile_rz = np.concatenate([[[0.0, 0.0]], outer, inner[keep][::-1],
                                     [[r_out(base) - wall, base], [0.0, base]]])
        shell = _revolve(profile_rz, 64)
        path = _fillet_path(corners, radii)
        tv, tf, tube_pieces = _tube(path, rt)
        verts, faces = _merge([shell, (tv, tf)])
        lo, hi = verts.min(0), verts.max(0)
        diag = float(np.linalg.norm(hi - lo))
        u_room = _u(w / diag * MIN_SCALE["mug"] - PEG_DIAMETER, PEG_MARGIN, PEG_ROOM_MAX)
        if not 0.0 <= u_room <= 1.0:
            continue
        k = np.arange(0, 13, 3)
        pieces = (_shell_pieces(outer[k], inner[k]) + [_disc(min(r_out(0), r_out(base)) - wall, 0.0, base)]
                  + tube_pieces)
        geometry = {
            "height": H, "rim_outer_radius": r_out(H), "rim_inner_radius": rim_in, "wall": wall,
            "bottom_radius": r_out(0), "handle_tube_radius": rt,
            "handle_opening": [w, h_far],  # inner opening at its seat: radial width, vertical height
            "handle_centre": [r_band + w / 2, 0.0, z_seat],  # the centre of the peg's seat (a circle of diameter w)
            "handle_normal": [0.0, 1.0, 0.0],  # axis through the opening
            "handle_far": [uf - rt, 0.0, z_seat],  # the opening's inner edge farthest from the body
            "family": {"profile": profile, "handle": handle},
            "split_axes": {"aspect": a, "taper": b},
            "descriptors": {"aspect": A, "taper": taper, "bulge": bulge, "wall": wall / r_top, "tube": rt / r_top,
                            "opening_w": w / r_top, "opening_h": h_far / H, "handle_z": z_seat / H,
                            "peg_room": w / diag * MIN_SCALE["mug"] - PEG_DIAMETER, "handle_height": hz},
        }
        return Shape(verts, faces, pieces, geometry)
    raise RuntimeError(f"no {split} mug parameters found")  # pragma: no cover


def _superellipse(x0, z0, x1, z1, n, k=13):
    """A quarter superellipse from (x0, z0) (horizontal there) to (x1, z1) (vertical there): n = 1 a straight
    line (a flared, conical wall), 2 a quarter ellipse (rounded), large n a box corner (straight walls)."""
    t = np.linspace(0, np.pi / 2, k)
    return np.stack([x0 + (x1 - x0) * np.sin(t) ** (2 / n), z0 + (z1 - z0) * (1 - np.cos(t) ** (2 / n))], 1)


BOWL_DEPTH, BOWL_SQUARENESS = (0.42, 1.0), (1.3, 4.0)
# the rim's top above the floor inside, at the smallest scale: the rim grasp's fingertips reach ~1 cm below the
# grasp point, so a shallower plate cannot be taken by its rim from above
BOWL_MIN_INNER_DEPTH = 0.015


def bowl(rng: np.random.Generator, split: str = "train") -> Shape:
    """A bowl on a foot ring, from shallow plates to deep basins, flared (conical) to straight-walled.

    Split axes: depth (rim height / rim radius, 0.42 a shallow plate … 1.0 a deep basin) and squareness (the
    wall's superellipse exponent, 1.3 flared … 4 straight-walled). The shallowest plates leave BOWL_MIN_INNER_DEPTH
    above their floor at the smallest scale (rejection-sampled), so the fingers of a rim grasp fit.
    """
    for _ in range(1000):
        a, b = _draw_axes("bowl", split, rng)
        R = 0.1
        d = BOWL_DEPTH[0] + a * (BOWL_DEPTH[1] - BOWL_DEPTH[0])
        n = BOWL_SQUARENESS[0] + b * (BOWL_SQUARENESS[1] - BOWL_SQUARENESS[0])
        H = d * R
        t = R * rng.uniform(0.045, 0.075)
        rf = R * rng.uniform(0.3, 0.55)  # foot ring outer radius
        fh = max(H * rng.uniform(0.06, 0.14), 0.015 * R)  # foot ring height
        diag = np.sqrt(8 * R ** 2 + H ** 2)
        if (H - fh - t) / diag * MIN_SCALE["bowl"] >= BOWL_MIN_INNER_DEPTH:
            break
    else:  # pragma: no cover
        raise RuntimeError(f"no {split} bowl parameters leave the fingers room")
    ft = 1.2 * t  # foot ring thickness
    outer = _superellipse(rf, fh, R, H, n)
    slope = np.arctan2(*(outer[-1] - outer[-2])[::-1])  # the rim's wall angle from horizontal
    t_rim = t / max(np.sin(slope), 0.5)
    inner = _superellipse(rf - t, fh + t, R - t_rim, H, n)
    profile = np.concatenate([[[0, fh], [rf - ft, fh], [rf - ft, 0], [rf, 0]], outer, inner[::-1], [[0, fh + t]]])
    verts, faces = _revolve(profile, 64)
    k = np.arange(0, len(outer), 2)
    pieces = _shell_pieces(outer[k], inner[k])
    pieces.append(_disc(rf - t + 1e-4, fh, fh + t))
    pieces += _shell_pieces(np.array([[rf, 0.0], [rf, fh]]), np.array([[rf - ft, 0.0], [rf - ft, fh]]), 16)
    family = {"profile": "flared" if n < 1.9 else "rounded" if n < 2.8 else "straight",
              "depth": "plate" if d < 0.55 else "bowl" if d < 0.8 else "basin"}
    geometry = {"height": H, "rim_outer_radius": R, "rim_inner_radius": R - t_rim, "wall": t, "foot_radius": rf,
                "inner_depth": H - fh - t,  # the rim's top above the floor inside (a plate's is small)
                "family": family, "split_axes": {"depth": a, "squareness": b},
                "descriptors": {"depth": d, "squareness": n, "foot": rf / R, "wall": t / R,
                                "foot_height": fh / H}}
    return Shape(verts, faces, pieces, geometry)


BOTTLE_SHOULDERS = {"round": (0.08, 0.16), "flat": (0.025, 0.05), "none": (0.22, 0.38)}  # height / H


def bottle(rng: np.random.Generator, split: str = "train", max_diameter: float = 0.9 * GRIPPER_OPENING) -> Shape:
    """A bottle: a body (cylindrical or bellied), a shoulder (round, flat, or none: a long smooth taper), a neck
    with a lip. From slender wine bottles to the widest jugs and jars whose body still fits the gripper.

    Split axes: width (the body's height-to-diameter ratio, 8 slender … 4.7 the widest whose body, at the
    largest per-trial scale, fits ``max_diameter``) and mouth (neck radius / body radius, 0.25 … 0.8).
    """
    for _ in range(1000):
        a, b = _draw_axes("bottle", split, rng)
        shoulder = _pick(rng, list(BOTTLE_SHOULDERS))
        H = 0.25
        k = 8.0 - a * (8.0 - 4.7)
        rb = H / (2 * k)
        m = 0.25 + b * (0.8 - 0.25)
        rn = m * rb
        ln = rng.uniform(0.06, 0.28)
        hs = H * rng.uniform(*BOTTLE_SHOULDERS[shoulder])
        belly = rng.uniform(0.0, 0.08)
        hb = H * (1 - ln) - hs
        if hb < 0.35 * H:
            continue
        r_body = lambda z: rb * (1 - belly * ((z / hb - 0.4) / 0.6) ** 2)  # noqa: E731
        ch = 0.1 * rb
        zs = np.linspace(ch, hb, 7)
        body = np.stack([[r_body(z) for z in zs], zs], 1)
        s = np.linspace(0, 1, 9)[1:]
        r_s = r_body(hb)
        if shoulder == "none":  # a smooth cosine taper, vertical at both ends
            sh = np.stack([rn + (r_s - rn) * (1 + np.cos(np.pi * s)) / 2, hb + hs * s], 1)
        else:
            sh = np.stack([rn + (r_s - rn) * np.cos(s * np.pi / 2), hb + hs * np.sin(s * np.pi / 2)], 1)
        lip = min(0.04 * H, 0.3 * (H - hb - hs))
        outer = np.concatenate([[[r_body(0) - ch, 0.0]], body, sh,
                                [[rn, H - lip], [rn * 1.12, H - lip], [rn * 1.12, H]]])
        verts, faces = _revolve(np.concatenate([[[0.0, 0.0]], outer, [[0.0, H]]]), 48)
        diag = float(np.linalg.norm(verts.max(0) - verts.min(0)))
        if 2 * rb / diag * MAX_SCALE["bottle"] > max_diameter:
            continue
        family = {"shoulder": shoulder, "body": "bellied" if belly > 0.04 else "cylindrical"}
        geometry = {"height": H, "body_radius": rb, "body_height": hb, "neck_radius": rn, "family": family,
                    "split_axes": {"width": a, "mouth": b},
                    "descriptors": {"slenderness": k, "mouth": m, "neck": ln, "shoulder": hs / H, "belly": belly}}
        return Shape(verts, faces, _solid_pieces(outer), geometry)
    raise RuntimeError(f"no {split} bottle parameters fit the gripper opening")  # pragma: no cover


MAKERS = {"mug": mug, "bowl": bowl, "bottle": bottle}
