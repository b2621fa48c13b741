"""A depth sensor's errors, applied to a simulated depth image (metres along the optical axis).

Structured-light and stereo depth cameras (the RealSense family) err in three ways that a rendered depth
image does not (:class:`DepthNoise`):

- **depth noise** grows with the square of the depth: per pixel, Gaussian with standard deviation
  ``sigma · (z / 1 m)²`` (``sigma`` is the error at 1 m);
- **dropped pixels**: a fraction ``dropout`` of the valid pixels returns no depth;
- **flying pixels** at depth edges: where a pixel's depth differs from a 4-neighbour's by more than ``edge``, it
  takes, with probability ``flying``, a depth between its own and that neighbour's, uniformly at random: the
  streaks of points hanging in the air between an object and what lies behind it. Only neighbours that hit
  something count (a pixel with no return has no depth to blend).

The errors are drawn in the order above from the generator given, so one seed gives one noisy image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DepthNoise:
    sigma: float = 0.0  # m: the depth noise's standard deviation at 1 m (it grows with z²)
    dropout: float = 0.0  # fraction of valid pixels dropped
    flying: float = 0.0  # probability that a depth-edge pixel becomes a flying pixel
    edge: float = 0.02  # m: a depth jump above this between 4-neighbours marks an edge

    def __post_init__(self):
        if self.sigma < 0:
            raise ValueError(f"depth noise sigma must be >= 0, got {self.sigma}")
        for name in ("dropout", "flying"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        if self.edge <= 0:
            raise ValueError(f"edge must be > 0, got {self.edge}")

    @property
    def active(self) -> bool:
        return self.sigma > 0 or self.dropout > 0 or self.flying > 0

    def apply(self, depth: np.ndarray, valid: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """The noisy image: (depth (H, W) float64, valid (H, W) bool). ``valid`` marks pixels that hit something;
        the input arrays are not changed."""
        z = np.asarray(depth, dtype=np.float64).copy()
        ok = np.asarray(valid, dtype=bool).copy()
        H, W = z.shape
        if self.flying > 0:
            best = np.zeros_like(z)  # the neighbour's depth across the largest edge, where there is one
            jump = np.zeros_like(z)
            for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
                nb = np.full_like(z, np.nan)
                nb_ok = np.zeros_like(ok)
                ys, yd = slice(max(dy, 0), H + min(dy, 0)), slice(max(-dy, 0), H + min(-dy, 0))
                xs, xd = slice(max(dx, 0), W + min(dx, 0)), slice(max(-dx, 0), W + min(-dx, 0))
                nb[yd, xd], nb_ok[yd, xd] = z[ys, xs], ok[ys, xs]
                d = np.where(ok & nb_ok, np.abs(nb - z), 0.0)
                better = d > jump
                best[better], jump[better] = nb[better], d[better]
            edge = jump > self.edge
            fly = edge & (rng.random(z.shape) < self.flying)
            u = rng.random(z.shape)
            z[fly] = z[fly] + u[fly] * (best[fly] - z[fly])
        if self.sigma > 0:
            z = z + rng.standard_normal(z.shape) * self.sigma * z ** 2
        if self.dropout > 0:
            ok &= rng.random(z.shape) >= self.dropout
        return z, ok


def linear_depth(buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """An OpenGL depth buffer in [0, 1] → depth along the optical axis (m)."""
    b = np.asarray(buffer, dtype=np.float64)
    return far * near / (far - (far - near) * b)


def depth_buffer(z: np.ndarray, near: float, far: float) -> np.ndarray:
    """Depth along the optical axis (m) → the OpenGL depth buffer value (the inverse of :func:`linear_depth`)."""
    z = np.asarray(z, dtype=np.float64)
    return (far - far * near / z) / (far - near)
