"""Downsampling and occlusion augmentation of point clouds (numpy in, numpy/torch out).

Order per training sample, as the authors train: occlude, then downsample, then transform.
"""

from __future__ import annotations

import numpy as np


def farthest_point_sample(clouds: list[np.ndarray], n: int, rng: np.random.Generator,
                          start: np.ndarray | None = None) -> np.ndarray:
    """Farthest-point sample ``n`` points from each cloud, batched: list of (K_i, 3) -> (B, n, 3) float32.

    Clouds of different sizes are padded by repeating their first point (a duplicate is at distance 0
    from a chosen point, so it is never picked while other points remain). A cloud with fewer than
    ``n`` points keeps all its points and is padded by repeating randomly chosen ones. The start point
    is random (an index drawn from ``rng``), or ``start`` (B,) indices when given. Vectorised over the
    batch in numpy on separate x, y, z planes (far faster than torch for this loop of small steps).

    The choice is translation-invariant: distances are computed in float32 on each cloud centred on its
    float64 mean, so a cloud moved by any vector picks the same points (by index) in the same order.
    """
    B = len(clouds)
    sizes = np.array([len(c) for c in clouds])
    K = int(sizes.max())
    padded = np.empty((B, K, 3), dtype=np.float32)
    centred = np.empty((B, K, 3), dtype=np.float32)
    for i, c in enumerate(clouds):
        padded[i, : len(c)] = c
        padded[i, len(c):] = c[0]
        c64 = np.asarray(c, dtype=np.float64)
        centred[i, : len(c)] = c64 - c64.mean(axis=0)
        centred[i, len(c):] = centred[i, 0]
    m = min(n, K)
    x, y, z = (np.ascontiguousarray(centred[..., d]) for d in range(3))  # (B, K) each
    ar = np.arange(B)
    dist = np.full((B, K), np.inf, dtype=np.float32)
    chosen = np.empty((B, m), dtype=np.int64)
    cur = rng.integers(0, sizes) if start is None else np.asarray(start, dtype=np.int64) % sizes
    for j in range(m):
        chosen[:, j] = cur
        cx, cy, cz = x[ar, cur][:, None], y[ar, cur][:, None], z[ar, cur][:, None]
        np.minimum(dist, (x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2, out=dist)
        cur = dist.argmax(axis=1)
    out = padded[ar[:, None], chosen]  # (B, m, 3)
    result = np.empty((B, n, 3), dtype=np.float32)
    for i in range(B):
        k_i = min(sizes[i], n)
        # rows past a small cloud's own size are duplicates of its points: keep the first k_i distinct
        result[i, :k_i] = out[i, :k_i] if sizes[i] >= n else clouds[i]
        if k_i < n:
            result[i, k_i:] = result[i, rng.integers(0, k_i, size=n - k_i)]
    return result


def random_sample(clouds: list[np.ndarray], n: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform random subsample (with replacement only when a cloud has fewer than n points)."""
    return np.stack([c[rng.choice(len(c), n, replace=len(c) < n)] for c in clouds]).astype(np.float32)


def downsample(clouds: list[np.ndarray], n: int, method: str, rng: np.random.Generator) -> np.ndarray:
    if method == "fps":
        return farthest_point_sample(clouds, n, rng)
    if method == "random":
        return random_sample(clouds, n, rng)
    raise ValueError(f"unknown sampling method {method!r}")


def ball_occlusion(points: np.ndarray, radius: float, rng: np.random.Generator) -> np.ndarray:
    """Remove the points within ``radius`` of a random point of the cloud."""
    centre = points[rng.integers(len(points))]
    return points[np.linalg.norm(points - centre, axis=1) > radius]


def plane_occlusion(points: np.ndarray, depth: float, rng: np.random.Generator) -> np.ndarray:
    """Cut with a plane ``depth`` inside a random surface point, its normal pointing from the centroid
    to that point; the points beyond the plane are removed."""
    centroid = points.mean(axis=0)
    p = points[rng.integers(len(points))]
    normal = p - centroid
    normal /= max(np.linalg.norm(normal), 1e-9)
    return points[(points - (p - depth * normal)) @ normal < 0]


def occlude(points: np.ndarray, cfg, min_points: int, rng: np.random.Generator) -> np.ndarray:
    """Occlusion augmentation with the probabilities of ``cfg`` (a SampleConfig); an occlusion that
    would leave fewer than ``min_points`` points is skipped."""
    if rng.random() < cfg.ball_prob:
        cut = ball_occlusion(points, cfg.ball_radius, rng)
        points = cut if len(cut) >= min_points else points
    if rng.random() < cfg.plane_prob:
        cut = plane_occlusion(points, cfg.plane_depth, rng)
        points = cut if len(cut) >= min_points else points
    return points
