"""From one scene cloud to the action's and the anchor's clouds, as a depth camera on a real robot gives them.

The paper's real-world setup (App. G.2.3) had no masks: it split action from anchor by a threshold on one
coordinate, cleaned the clouds statistically and went on. :func:`segment_scene` does that and the usual
tabletop pipeline around it, in this order:

1. **crop** to a box (``crop``), dropping far points (the floor, the walls, the robot's base);
2. **support plane**: RANSAC (:func:`ransac_plane`, seeded) finds the largest plane; its normal is turned toward
   ``up``; points within ``plane_distance`` of it, or below it, are dropped. A plane more than 30° from ``up`` is
   refused (it is a wall, or the crop kept too much);
3. **statistical outlier removal** (open3d's ``remove_statistical_outlier``): flying pixels and speckle;
4. **clusters**: DBSCAN (open3d's ``cluster_dbscan``) on a voxel grid of the remaining points; every point takes
   its voxel's cluster, and clusters of fewer than ``min_cluster`` points are dropped as noise. Clusters are
   numbered by size, the largest first. With ``split_axis`` the points are instead cut in two at the widest
   empty gap along that axis (or at ``split_at``), as the paper did, and the two sides are the clusters;
5. **selection** (:class:`Selection`): the action cluster by a rule (nearest a point, smallest, largest), the
   anchor as the rest, the largest remaining cluster, the one nearest a point, or named clusters.

Ambiguous scenes are refused, not guessed: two clusters about equally near the given point, or two equally
small (or large) ones. Every refusal is a :class:`~taxpose_cli.errors.TaxposeError` naming the scene.
Per input point, :attr:`Segmentation.labels` records what became of it (a cluster index, or why it was
dropped), so a caller with ground-truth masks can score the segmentation (:func:`precision_recall`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from taxpose_cli.errors import TaxposeError

# labels of dropped points (cluster indices are >= 0)
CROPPED, PLANE, OUTLIER, NOISE = -1, -2, -3, -4
DROPPED = {CROPPED: "cropped", PLANE: "plane", OUTLIER: "outlier", NOISE: "noise"}
ACTION_RULES = ("near", "smallest", "largest")
ANCHOR_RULES = ("rest", "largest", "near", "clusters")
MAX_PLANE_TILT_DEG = 30.0
RANSAC_SAMPLE = 100_000  # RANSAC fits the plane on at most this many points, then all are tested against it


@dataclass(frozen=True)
class SegmentSettings:
    """How the scene is cleaned and clustered (module doc). Lengths in metres."""

    crop: tuple | None = None  # ((xmin, ymin, zmin), (xmax, ymax, zmax)), or None: keep everything
    up: tuple = (0.0, 0.0, 1.0)  # the support plane's normal is turned toward this
    plane: bool = True  # remove the support plane (and everything below it)
    plane_distance: float = 0.005
    plane_iterations: int = 500
    outlier_neighbours: int = 20
    outlier_std: float = 3.0  # 0 turns the statistical outlier removal off (2.0 drops 6 % of a mug, its handle first)
    voxel: float = 0.004
    eps: float = 0.02  # DBSCAN's neighbourhood radius (on voxel centres)
    min_points: int = 5  # DBSCAN's core-point count (voxels)
    min_cluster: int = 50  # clusters with fewer points are noise
    split_axis: int | None = None  # 0, 1, 2: cut at the widest gap along x, y or z instead of clustering
    split_at: float | None = None  # with split_axis: cut here instead of at the widest gap
    gap: float = 0.01  # with split_axis: the widest gap must be at least this wide
    seed: int = 0

    def __post_init__(self):
        if self.split_at is not None and self.split_axis is None:
            raise ValueError("split_at needs split_axis")
        for name in ("plane_distance", "voxel", "eps", "gap"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class Selection:
    """Which cluster is the action and which the anchor (module doc)."""

    action: str = "near"  # ACTION_RULES
    action_point: tuple | None = None  # for "near"
    anchor: str = "rest"  # ANCHOR_RULES
    anchor_point: tuple | None = None  # for anchor "near"
    anchor_clusters: tuple = ()  # for anchor "clusters": indices as numbered in the report
    ambiguity: float = 0.01  # m: two clusters whose distances to a point differ by less are equally near
    size_ambiguity: float = 0.1  # two clusters whose point counts differ by less than this fraction are equal

    def __post_init__(self):
        if self.action not in ACTION_RULES:
            raise ValueError(f"action rule {self.action!r}; expected one of {', '.join(ACTION_RULES)}")
        if self.anchor not in ANCHOR_RULES:
            raise ValueError(f"anchor rule {self.anchor!r}; expected one of {', '.join(ANCHOR_RULES)}")
        if self.action == "near" and self.action_point is None:
            raise ValueError("the action rule 'near' needs a point")
        if self.anchor == "near" and self.anchor_point is None:
            raise ValueError("the anchor rule 'near' needs a point")
        if self.anchor == "clusters" and not self.anchor_clusters:
            raise ValueError("the anchor rule 'clusters' needs cluster indices")


@dataclass
class Segmentation:
    labels: np.ndarray  # (K,) int: the cluster of each input point, or CROPPED/PLANE/OUTLIER/NOISE
    action: np.ndarray  # (K,) bool
    anchor: np.ndarray  # (K,) bool
    report: dict = field(default_factory=dict)


def _o3d():
    from taxpose_cli.native import import_native

    return import_native("open3d", "taxpose segment")


def _cloud(points):
    o3d = _o3d()
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def ransac_plane(points: np.ndarray, distance: float, iterations: int, rng: np.random.Generator,
                 facing: tuple[np.ndarray, float] | None = None) -> tuple[np.ndarray, float, np.ndarray]:
    """RANSAC's largest plane through ``points`` (K, 3): ``iterations`` planes through 3 points drawn from
    ``rng``, the one with the most points within ``distance`` kept (the first on a tie) and refitted to them by
    least squares. With ``facing`` (a unit direction, a cosine), only planes whose normal lies within that
    angle of the direction, either way, are candidates (the refit may then turn further). Returns (unit n, d,
    inlier mask) with n · p + d = 0; ValueError where no candidate is a plane. Ours, not open3d's
    ``segment_plane``: that one's multithreaded sampling gives other planes from the same seed (Open3D issue
    #7270), and the segmentation must repeat exactly."""
    P = np.asarray(points, dtype=np.float64)
    idx = rng.integers(0, len(P), (iterations, 3))
    a, b, c = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    valid = norms > 1e-12  # three points on a line (or repeated) make no plane
    normals[valid] /= norms[valid, None]
    if facing is not None:
        direction, cosine = facing
        valid &= np.abs(normals @ np.asarray(direction, dtype=np.float64)) >= cosine
    if not valid.any():
        raise ValueError("no plane through three of the points" + (" faces the direction" if facing is not None
                                                                   else ""))
    offsets = -np.einsum("ij,ij->i", normals, a)
    best, best_count = 0, -1
    for start in range(0, iterations, 25):
        part = slice(start, start + 25)
        counts = (np.abs(P @ normals[part].T + offsets[part]) <= distance).sum(0)
        counts[~valid[part]] = -1
        j = int(np.argmax(counts))
        if counts[j] > best_count:
            best, best_count = start + j, int(counts[j])
    inliers = np.abs(P @ normals[best] + offsets[best]) <= distance
    Q = P[inliers]
    centre = Q.mean(0)
    n = np.linalg.svd(Q - centre, full_matrices=False)[2][2]
    return n, float(-n @ centre), inliers


def _fit_plane(points: np.ndarray, s: SegmentSettings, where) -> tuple[np.ndarray, float]:
    """The largest plane (n, d) with n · p + d = 0, n a unit normal turned toward ``s.up``."""
    rng = np.random.default_rng(s.seed)
    sample = points if len(points) <= RANSAC_SAMPLE else points[rng.choice(len(points), RANSAC_SAMPLE, replace=False)]
    try:
        n, d, inliers = ransac_plane(sample, s.plane_distance, s.plane_iterations, rng)
    except ValueError:
        raise TaxposeError(where, f"no plane through the {len(sample)} points: they lie on a line") from None
    up = np.asarray(s.up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    if n @ up < 0:
        n, d = -n, -d
    tilt = float(np.degrees(np.arccos(np.clip(n @ up, -1.0, 1.0))))
    if tilt > MAX_PLANE_TILT_DEG:
        raise TaxposeError(where, f"the largest plane ({int(inliers.sum())} of {len(sample)} points) is {tilt:.0f}° "
                                  f"from the up direction {tuple(s.up)}: crop the scene (--crop) or give --up")
    return n, d


def _statistical_outliers(points: np.ndarray, s: SegmentSettings) -> np.ndarray:
    """(K,) bool: True where a point is a statistical outlier."""
    out = np.zeros(len(points), dtype=bool)
    if s.outlier_std <= 0 or len(points) <= s.outlier_neighbours:
        return out
    _, keep = _cloud(points).remove_statistical_outlier(s.outlier_neighbours, s.outlier_std)
    out[:] = True
    out[np.asarray(keep, dtype=np.int64)] = False
    return out


def _dbscan(points: np.ndarray, s: SegmentSettings) -> np.ndarray:
    """(K,) int: DBSCAN's cluster of each point's voxel, or -1 (noise)."""
    keys = np.floor(points / s.voxel).astype(np.int64)
    _, voxel_of, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    voxel_of = voxel_of.reshape(-1)
    centres = np.zeros((len(counts), 3))
    np.add.at(centres, voxel_of, points)
    centres /= counts[:, None]
    labels = np.asarray(_cloud(centres).cluster_dbscan(s.eps, s.min_points, print_progress=False), dtype=np.int64)
    return labels[voxel_of]


def _split(points: np.ndarray, s: SegmentSettings, where) -> np.ndarray:
    """(K,) int in {0, 1}: the two sides of the cut along ``s.split_axis`` (0: below the cut)."""
    x = points[:, s.split_axis]
    if s.split_at is not None:
        cut = float(s.split_at)
    else:
        xs = np.sort(x)
        gaps = np.diff(xs)
        if not len(gaps):
            raise TaxposeError(where, "one point left: nothing to split")
        i = int(np.argmax(gaps))
        if gaps[i] < s.gap:
            raise TaxposeError(where, f"the widest empty gap along {'xyz'[s.split_axis]} is {gaps[i] * 1000:.1f} mm, "
                                      f"narrower than --gap {s.gap * 1000:.1f} mm: the objects touch along that "
                                      f"axis; give --split-at or cluster instead")
        cut = float((xs[i] + xs[i + 1]) / 2)
    side = (x > cut).astype(np.int64)
    if side.min() == side.max():
        raise TaxposeError(where, f"every point lies on one side of the cut at {'xyz'[s.split_axis]} = {cut:.3f}")
    return side


def _relabel_by_size(raw: np.ndarray, min_cluster: int) -> np.ndarray:
    """Raw cluster ids (-1 noise) → indices by size (0 the largest); clusters under ``min_cluster`` → NOISE."""
    out = np.full(len(raw), NOISE, dtype=np.int64)
    ids, counts = np.unique(raw[raw >= 0], return_counts=True)
    keep = [(c, i) for i, c in zip(ids, counts) if c >= min_cluster]
    for new, (_, old) in enumerate(sorted(keep, key=lambda ci: (-ci[0], ci[1]))):
        out[raw == old] = new
    return out


def _distance(points: np.ndarray, point) -> float:
    return float(np.min(np.linalg.norm(points - np.asarray(point, dtype=np.float64), axis=1)))


def _nearest(points, labels, candidates, point, ambiguity: float, where, what: str) -> int:
    d = sorted((_distance(points[labels == c], point), c) for c in candidates)
    if len(d) > 1 and d[1][0] - d[0][0] < ambiguity:
        raise TaxposeError(where, f"{what}: clusters {d[0][1]} and {d[1][1]} are equally near the point "
                                  f"{tuple(point)} ({d[0][0]:.3f} m and {d[1][0]:.3f} m): move the point, or crop")
    return d[0][1]


def _by_size(labels, candidates, rule: str, ambiguity: float, where, what: str) -> int:
    sizes = sorted(((int((labels == c).sum()), c) for c in candidates), reverse=(rule == "largest"))
    if len(sizes) > 1 and abs(sizes[0][0] - sizes[1][0]) < ambiguity * max(sizes[0][0], sizes[1][0]):
        raise TaxposeError(where, f"{what}: clusters {sizes[0][1]} and {sizes[1][1]} have about the same size "
                                  f"({sizes[0][0]} and {sizes[1][0]} points), so '{rule}' is ambiguous: name a point")
    return sizes[0][1]


def _choose(points, labels, sel: Selection, where) -> tuple[int, list[int]]:
    clusters = sorted(int(c) for c in np.unique(labels[labels >= 0]))
    if len(clusters) < 2:
        found = f"{len(clusters)} cluster" + ("" if len(clusters) == 1 else "s")
        raise TaxposeError(where, f"found {found} above the support plane, need at least 2 (an action and an "
                                  f"anchor): check --crop, --eps and the plane")
    if sel.action == "near":
        action = _nearest(points, labels, clusters, sel.action_point, sel.ambiguity, where, "--action-near")
    else:
        action = _by_size(labels, clusters, sel.action, sel.size_ambiguity, where, f"--action {sel.action}")
    rest = [c for c in clusters if c != action]
    if sel.anchor == "rest":
        anchor = rest
    elif sel.anchor == "largest":
        anchor = [_by_size(labels, rest, "largest", sel.size_ambiguity, where, "--anchor largest")]
    elif sel.anchor == "near":
        anchor = [_nearest(points, labels, rest, sel.anchor_point, sel.ambiguity, where, "--anchor-near")]
    else:
        bad = [c for c in sel.anchor_clusters if c not in clusters]
        if bad:
            raise TaxposeError(where, f"--anchor-clusters: no cluster {bad[0]} (clusters: "
                                      f"{', '.join(map(str, clusters))})")
        if action in sel.anchor_clusters:
            raise TaxposeError(where, f"--anchor-clusters: cluster {action} is the action")
        anchor = sorted(set(int(c) for c in sel.anchor_clusters))
    return action, anchor


def segment_scene(points: np.ndarray, settings: SegmentSettings = SegmentSettings(),
                  selection: Selection = Selection(action="largest"), where=None) -> Segmentation:
    """Split a scene cloud (K, 3) into action and anchor (module doc). ``where`` names the scene in errors."""
    s = settings
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or not len(P):
        raise TaxposeError(where, f"expected a non-empty (K, 3) scene cloud, got shape {P.shape}")
    labels = np.full(len(P), CROPPED, dtype=np.int64)
    live = np.ones(len(P), dtype=bool)
    if s.crop is not None:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in s.crop)
        live = np.all((P >= lo) & (P <= hi), axis=1)
        if not live.any():
            raise TaxposeError(where, f"no points inside the crop box {tuple(lo)}–{tuple(hi)}")
    report = {"points": len(P), "cropped": int((~live).sum()), "plane": None}
    idx = np.flatnonzero(live)
    if s.plane:
        if len(idx) < 3:
            raise TaxposeError(where, f"{len(idx)} points: too few to find a support plane")
        n, d = _fit_plane(P[idx], s, where)
        dist = P[idx] @ n + d
        on = dist <= s.plane_distance
        labels[idx[on]] = PLANE
        report["plane"] = {"normal": n.tolist(), "offset": d, "removed": int(on.sum()),
                           "below": int((dist < -s.plane_distance).sum())}
        idx = idx[~on]
        if not len(idx):
            raise TaxposeError(where, "nothing above the support plane: an empty scene")
    out = _statistical_outliers(P[idx], s)
    labels[idx[out]] = OUTLIER
    report["outliers"] = int(out.sum())
    idx = idx[~out]
    if not len(idx):
        raise TaxposeError(where, "every point above the plane was an outlier: an empty scene")
    raw = _split(P[idx], s, where) if s.split_axis is not None else _dbscan(P[idx], s)
    labels[idx] = _relabel_by_size(raw, 1 if s.split_axis is not None else s.min_cluster)
    report["noise"] = int((labels == NOISE).sum())
    action, anchor = _choose(P, labels, selection, where)
    is_action, is_anchor = labels == action, np.isin(labels, anchor)
    report["clusters"] = [
        {"index": int(c), "points": int((labels == c).sum()), "centroid": P[labels == c].mean(0).tolist(),
         "lo": P[labels == c].min(0).tolist(), "hi": P[labels == c].max(0).tolist(),
         "role": "action" if c == action else ("anchor" if c in anchor else "dropped")}
        for c in sorted(int(c) for c in np.unique(labels[labels >= 0]))]
    report.update(action={"cluster": int(action), "points": int(is_action.sum())},
                  anchor={"clusters": [int(c) for c in anchor], "points": int(is_anchor.sum())},
                  settings=asdict(s), selection=asdict(selection))
    return Segmentation(labels, is_action, is_anchor, _jsonable(report))


def statistical_inliers(points: np.ndarray, neighbours: int = 20, std: float = 3.0) -> np.ndarray:
    """(K,) bool: the points that statistical outlier removal keeps (step 3 of the module doc, on its own)."""
    return ~_statistical_outliers(np.asarray(points, dtype=np.float64),
                                  SegmentSettings(outlier_neighbours=neighbours, outlier_std=std))


def precision_recall(predicted: np.ndarray, truth: np.ndarray) -> dict:
    """Point precision and recall of a boolean mask against the true one (both (K,) bool)."""
    tp = int((predicted & truth).sum())
    return {"precision": tp / max(int(predicted.sum()), 1), "recall": tp / max(int(truth.sum()), 1),
            "predicted": int(predicted.sum()), "true": int(truth.sum())}


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    return obj
