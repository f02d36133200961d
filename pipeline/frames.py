"""Frame conventions and rigid-transform helpers.

Conventions (used everywhere in citrusmap)
-----------------------------------------
* Units: metres and radians.
* Camera frames are OpenCV optical frames: x right, y down, z forward.
* A transform is named for the frames it connects: ``a_T_b`` is a 4×4 homogeneous matrix
  that maps coordinates expressed in frame ``b`` into frame ``a``:
  ``p_a = a_T_b @ [p_b, 1]``.  So ``world_T_left`` maps left-camera coordinates into the
  world, and ``world_T_left @ left_T_right == world_T_right``.
* The stereo calibration stores ``R, T`` with ``X_right = R · X_left + T`` (OpenCV's
  ``stereoCalibrate``), i.e. ``right_T_left = [[R, T], [0, 1]]``.
* Quaternions are ``(w, x, y, z)``, unit norm, Hamilton convention.
* The world frame is any fixed right-handed frame (for a harvester, the robot base).
  The simulator uses z up.
"""
from __future__ import annotations

import numpy as np


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Build a 4×4 transform from a 3×3 rotation and a (3,) translation (metres)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(rotation, dtype=float).reshape(3, 3)
    T[:3, 3] = np.asarray(translation, dtype=float).reshape(3)
    return T


def invert_transform(a_T_b: np.ndarray) -> np.ndarray:
    """Return ``b_T_a`` for a rigid 4×4 ``a_T_b``."""
    R = a_T_b[:3, :3]
    t = a_T_b[:3, 3]
    return make_transform(R.T, -R.T @ t)


def transform_points(a_T_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map points (N,3) or (3,) from frame b into frame a."""
    p = np.asarray(points_b, dtype=float)
    return p @ a_T_b[:3, :3].T + a_T_b[:3, 3]


def rotation_angle(R: np.ndarray) -> float:
    """Angle of a 3×3 rotation, radians in [0, π] (of ``a_R_b.T @ a_R_c``: how far two frames are turned)."""
    return float(np.arccos(np.clip((np.trace(np.asarray(R, float)[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))


def rotate_covariance(a_T_b: np.ndarray, cov_b: np.ndarray) -> np.ndarray:
    """Express a 3×3 position covariance given in frame b in frame a."""
    R = a_T_b[:3, :3]
    return R @ cov_b @ R.T


def quaternion_to_matrix(q_wxyz) -> np.ndarray:
    """3×3 rotation matrix of a unit quaternion (w, x, y, z).

    Raises ValueError if the quaternion's norm is not 1 within 1e-6.
    """
    q = np.asarray(q_wxyz, dtype=float).reshape(4)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or abs(n - 1.0) > 1e-6:
        raise ValueError(f"quaternion {q.tolist()} is not unit length (norm {n:.9g})")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w ≥ 0 of a 3×3 rotation matrix."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``world_T_cam`` of an optical-frame camera at ``eye`` looking at ``target``.

    The camera's z axis points at the target, its y axis (image down) is as close to
    ``-up`` as possible.
    """
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, float)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.column_stack([x, y, z]), eye)
