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
PEG_MARGIN = 0.004  # the smallest clearance around the peg, at the smallest scale (2 mm a side)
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


def mug(rng: np.random.Generator) -> Shape:
    """A mug: open-top tapered shell with a flat bottom, and a C-shaped handle tube on +x.

    Rejection-sampled so that the handle's inner opening, at the smallest per-trial scale, is at least
    the peg's diameter plus ``PEG_MARGIN``.
    """
    for _ in range(1000):
        r_top = rng.uniform(0.055, 0.080)
        H = rng.uniform(0.12, 0.18)
        r_bot = r_top * rng.uniform(0.85, 1.15)
        wall = rng.uniform(0.006, 0.010)
        rt = rng.uniform(0.007, 0.012)  # handle tube radius
        w = rng.uniform(0.028, 0.045)  # inner opening, radial
        h = min(rng.uniform(0.05, 0.10), 0.72 * H - 2 * rt)  # inner opening, vertical
        r_max = max(r_top, r_bot)
        diag = np.sqrt((r_max + 0.5 * (r_top + r_bot) + w + 2 * rt) ** 2 + (2 * r_max) ** 2 + H ** 2)
        if min(w, h) * MIN_SCALE["mug"] / diag >= PEG_DIAMETER + PEG_MARGIN:
            break
    else:  # pragma: no cover
        raise RuntimeError("no mug parameters give the peg room")
    base = 1.2 * wall
    r_out = lambda z: r_bot + (r_top - r_bot) * z / H  # noqa: E731
    profile = np.array([[0, 0], [r_bot, 0], [r_top, H], [r_top - wall, H],
                        [r_out(base) - wall, base], [0, base]])
    shell = _revolve(profile, 64)
    zc = 0.525 * H
    z_top, z_bot = zc + h / 2 + rt, zc - h / 2 - rt
    u_far = r_out(zc) + w + rt
    Rc = 0.5 * w + rt  # centre-line corner radius (inner corner radius w / 2)
    path = np.concatenate([
        np.stack([np.linspace(r_out(z_top) - wall / 2, u_far - Rc, 4), np.zeros(4), np.full(4, z_top)], 1)[:-1],
        _arc((u_far - Rc, z_top - Rc), Rc, np.pi / 2, 0, 7)[:-1],
        np.stack([np.full(4, u_far), np.zeros(4), np.linspace(z_top - Rc, z_bot + Rc, 4)], 1)[:-1],
        _arc((u_far - Rc, z_bot + Rc), Rc, 0, -np.pi / 2, 7)[:-1],
        np.stack([np.linspace(u_far - Rc, r_out(z_bot) - wall / 2, 4), np.zeros(4), np.full(4, z_bot)], 1)])
    tv, tf, tube_pieces = _tube(path, rt)
    verts, faces = _merge([shell, (tv, tf)])
    outer = np.array([[r_bot, 0.0], [r_top, H]])
    inner = np.array([[r_bot - wall, 0.0], [r_top - wall, H]])
    pieces = _shell_pieces(outer, inner) + [_disc(r_bot - wall, 0.0, base)] + tube_pieces
    geometry = {
        "height": H, "rim_outer_radius": r_top, "rim_inner_radius": r_top - wall, "wall": wall,
        "bottom_radius": r_bot, "handle_tube_radius": rt,
        "handle_opening": [w, h],  # inner opening: radial width, vertical height
        "handle_centre": [r_out(zc) + w / 2, 0.0, zc],  # centre of the inner opening
        "handle_normal": [0.0, 1.0, 0.0],  # axis through the opening
        "handle_far": [u_far - rt, 0.0, zc],  # the opening's inner edge farthest from the body
    }
    return Shape(verts, faces, pieces, geometry)


def bowl(rng: np.random.Generator) -> Shape:
    """A bowl: a curved shell (horizontal at the foot, vertical at the rim) on a foot ring."""
    R = rng.uniform(0.07, 0.11)
    H = rng.uniform(0.045, 0.085)
    t = rng.uniform(0.005, 0.008)
    rf = R * rng.uniform(0.38, 0.5)  # foot ring outer radius
    fh = rng.uniform(0.006, 0.010)  # foot ring height
    ft = 1.2 * t  # foot ring thickness
    s = np.linspace(0, 1, 9)
    outer = np.stack([rf + (R - rf) * np.sin(s * np.pi / 2), fh + (H - fh) * (1 - np.cos(s * np.pi / 2))], 1)
    ri0 = rf - t
    inner = np.stack([ri0 + (R - t - ri0) * np.sin(s * np.pi / 2),
                      fh + t + (H - fh - t) * (1 - np.cos(s * np.pi / 2))], 1)
    inner[-1, 1] = H
    profile = np.concatenate([[[0, fh], [rf - ft, fh], [rf - ft, 0], [rf, 0]], outer,
                              inner[::-1], [[0, fh + t]]])
    # counter-clockwise in (r, z): out along the bottom, up the outside, down the inside to the axis
    verts, faces = _revolve(profile, 64)
    k = np.linspace(0, len(s) - 1, 6).round().astype(int)
    pieces = _shell_pieces(outer[k], inner[k])
    pieces.append(_disc(ri0 + 1e-4, fh, fh + t))
    pieces += _shell_pieces(np.array([[rf, 0.0], [rf, fh]]), np.array([[rf - ft, 0.0], [rf - ft, fh]]), 16)
    geometry = {"height": H, "rim_outer_radius": R, "rim_inner_radius": R - t, "wall": t,
                "foot_radius": rf}
    return Shape(verts, faces, pieces, geometry)


def bottle(rng: np.random.Generator, max_diameter: float = 0.9 * GRIPPER_OPENING) -> Shape:
    """A bottle: a cylindrical body, a rounded shoulder, a neck with a lip.

    Rejection-sampled so that the body, at the largest per-trial scale, fits the gripper's opening
    with a margin (``max_diameter``).
    """
    for _ in range(1000):
        rb, H = rng.uniform(0.022, 0.034), rng.uniform(0.16, 0.28)
        diag = np.sqrt(2 * (2 * rb) ** 2 + H ** 2)
        if 2 * rb / diag * MAX_SCALE["bottle"] <= max_diameter:
            break
    else:  # pragma: no cover - the acceptance rate is about 25 %
        raise RuntimeError("no bottle parameters fit the gripper opening")
    rn = rb * rng.uniform(0.35, 0.5)
    hb = H * rng.uniform(0.55, 0.68)  # body height
    hs = H * rng.uniform(0.12, 0.18)  # shoulder height
    ch = 0.1 * rb  # bottom chamfer
    s = np.linspace(0, 1, 7)[1:]
    shoulder = np.stack([rn + (rb - rn) * np.cos(s * np.pi / 2), hb + hs * np.sin(s * np.pi / 2)], 1)
    lip = min(0.012, 0.3 * (H - hb - hs))
    outer = np.concatenate([[[rb - ch, 0.0], [rb, ch], [rb, hb]], shoulder,
                            [[rn, H - lip], [rn * 1.15, H - lip], [rn * 1.15, H]]])
    verts, faces = _revolve(np.concatenate([[[0.0, 0.0]], outer, [[0.0, H]]]), 48)
    geometry = {"height": H, "body_radius": rb, "body_height": hb, "neck_radius": rn}
    return Shape(verts, faces, _solid_pieces(outer), geometry)


MAKERS = {"mug": mug, "bowl": bowl, "bottle": bottle}
