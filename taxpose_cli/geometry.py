"""Rigid-transform geometry on numpy arrays, in one place (the torch versions are in :mod:`taxpose_cli.se3`).

Conventions as everywhere in taxpose: points are row arrays (N, 3) (or (..., N, 3)); a transform is a 4×4
homogeneous matrix acting on column vectors, ``p' = R p + t``, which on a row array is ``P @ R.T + t``.
"""

from __future__ import annotations

import numpy as np


def apply_transform(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Row-array points P (..., N, 3) moved by T (4, 4) (or (..., 4, 4), broadcast): ``P @ R.T + t``."""
    T, P = np.asarray(T), np.asarray(P)
    return P @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]


def rotation_angle(A: np.ndarray, B: np.ndarray) -> float | np.ndarray:
    """The angle (radians, in [0, π]) of the rotation between rotation matrices A and B (..., 3, 3).

    atan2 of the relative rotation's sine and cosine, accurate for tiny angles (where arccos of the trace
    loses half the digits) and near π."""
    M = np.swapaxes(np.asarray(A, dtype=np.float64), -1, -2) @ np.asarray(B, dtype=np.float64)
    cos = (np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = M - np.swapaxes(M, -1, -2)
    sin = np.linalg.norm(np.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1), axis=-1) / 2.0
    angle = np.arctan2(sin, cos)
    return float(angle) if np.ndim(angle) == 0 else angle


def pose(R: np.ndarray, t) -> np.ndarray:
    """The 4×4 transform of rotation R (3, 3) and translation t (3,)."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def quat_of(R: np.ndarray) -> list[float]:
    """Rotation matrix (3, 3) -> unit quaternion [x, y, z, w] (PyBullet's order)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat().tolist()


def matrix_of(quat) -> np.ndarray:
    """Unit quaternion [x, y, z, w] (PyBullet's order) -> rotation matrix (3, 3)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(quat).as_matrix()
