"""Rigid transforms in the monogram notation (see docs/conventions.md).

``X_AB`` is a 4x4 float64 homogeneous matrix: the pose of frame B in frame A, so
``p_AQ = X_AB @ p_BQ``. Quaternions are wxyz, unit norm. Angles in radians.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

Mat4 = NDArray[np.float64]


def make_pose(R: ArrayLike | None = None, p: ArrayLike | None = None) -> Mat4:
    """Build ``X`` from a 3x3 rotation ``R`` and a translation ``p`` (m)."""
    X = np.eye(4)
    if R is not None:
        X[:3, :3] = np.asarray(R, dtype=np.float64)
    if p is not None:
        X[:3, 3] = np.asarray(p, dtype=np.float64)
    return X


def invert(X_AB: ArrayLike) -> Mat4:
    """Return ``X_BA`` for a rigid ``X_AB`` (no general matrix inverse)."""
    X = np.asarray(X_AB, dtype=np.float64)
    R = X[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ X[:3, 3]
    return out


def transform_points(X_AB: ArrayLike, p_BQ: ArrayLike) -> NDArray[np.float64]:
    """Apply ``X_AB`` to an (N, 3) array of points in B, giving points in A."""
    X = np.asarray(X_AB, dtype=np.float64)
    p = np.asarray(p_BQ, dtype=np.float64)
    return p @ X[:3, :3].T + X[:3, 3]


def rot_x(angle_rad: float) -> NDArray[np.float64]:
    """Rotation matrix about x."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def rot_y(angle_rad: float) -> NDArray[np.float64]:
    """Rotation matrix about y."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def rot_z(angle_rad: float) -> NDArray[np.float64]:
    """Rotation matrix about z."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def quat_wxyz_to_matrix(q_wxyz: ArrayLike) -> NDArray[np.float64]:
    """3x3 rotation from a wxyz quaternion."""
    w, x, y, z = np.asarray(q_wxyz, dtype=np.float64)
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def matrix_to_quat_wxyz(R: ArrayLike) -> NDArray[np.float64]:
    """wxyz quaternion (w >= 0) from a 3x3 rotation."""
    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def pose_error(X_A: ArrayLike, X_B: ArrayLike) -> tuple[float, float]:
    """Translation (m) and rotation (rad) distance between two poses."""
    A = np.asarray(X_A, dtype=np.float64)
    B = np.asarray(X_B, dtype=np.float64)
    dt = float(np.linalg.norm(A[:3, 3] - B[:3, 3]))
    R = A[:3, :3].T @ B[:3, :3]
    angle = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    return dt, angle


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> Mat4:
    """Camera pose ``X_WC`` (OpenCV: x right, y down, z forward) looking from ``eye`` at ``target``."""
    eye_v = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye_v
    z /= np.linalg.norm(z)
    up_v = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up_v)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], axis=1), eye_v)
