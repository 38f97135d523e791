"""Rigid transforms as 4x4 float64 arrays, and the person-facing ``[x, y, z, roll, pitch, yaw]`` form.

A pose ``T_a_b`` is the pose of frame b expressed in frame a, so ``p_a = T_a_b @ p_b`` and
``T_a_c = T_a_b @ T_b_c``. Lengths in mm. The six-number form a person writes is fixed-axis XYZ
(roll about x, then pitch about y, then yaw about z, all about the fixed axes, as in ROS), in degrees:

>>> import numpy as np
>>> T = pose_from_xyzrpy([100, 0, 500, 180, 0, 90])
>>> np.round(T @ [0, 0, 1, 1], 6) + 0.0
array([100.,   0., 499.,   1.])
>>> np.round(pose_to_xyzrpy(T), 6) + 0.0
array([100.,   0., 500., 180.,   0.,  90.])
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation

# SciPy's rotations are imported where they are used, not here: every command imports this module, and
# ``scipy.spatial`` costs a third of a second of start-up (``cell detect`` uses no rotation at all).


def make_pose(R: np.ndarray | Rotation, t: Sequence[float] | np.ndarray) -> np.ndarray:
    """Build a 4x4 transform from a rotation (3x3 matrix or ``Rotation``) and a translation (mm)."""
    T = np.eye(4)
    T[:3, :3] = R.as_matrix() if hasattr(R, "as_matrix") else np.asarray(R, dtype=float)
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def pose_from_xyzrpy(values: Sequence[float] | np.ndarray) -> np.ndarray:
    """``[x, y, z, roll, pitch, yaw]`` (mm, degrees, fixed-axis XYZ) -> 4x4 transform."""
    from scipy.spatial.transform import Rotation

    v = np.asarray(values, dtype=float).reshape(6)
    return make_pose(Rotation.from_euler("xyz", v[3:], degrees=True), v[:3])


def pose_to_xyzrpy(T: np.ndarray) -> np.ndarray:
    """4x4 transform -> ``[x, y, z, roll, pitch, yaw]`` (mm, degrees, fixed-axis XYZ)."""
    from scipy.spatial.transform import Rotation

    T = np.asarray(T, dtype=float)
    rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)
    return np.concatenate([T[:3, 3], rpy])


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (uses the transpose, not a general matrix inverse)."""
    T = np.asarray(T, dtype=float)
    R = T[:3, :3]
    return make_pose(R.T, -R.T @ T[:3, 3])


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points of shape ``(..., 3)``; returns the same shape."""
    points = np.asarray(points, dtype=float)
    return points @ T[:3, :3].T + T[:3, 3]


def pose_difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Translation (mm) and rotation angle (degrees) between two poses of the same frame."""
    from scipy.spatial.transform import Rotation

    dT = invert(T_a) @ np.asarray(T_b, dtype=float)
    angle = Rotation.from_matrix(dT[:3, :3]).magnitude()
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])), float(np.degrees(angle))


def is_rigid(T: np.ndarray, tol: float = 1e-4) -> bool:
    """True when ``T`` is a 4x4 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    T = np.asarray(T)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(
        np.allclose(R @ R.T, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) < tol
        and np.allclose(T[3], [0, 0, 0, 1], atol=tol)
    )


def yaw_deg(T: np.ndarray) -> float:
    """Heading (degrees) of the frame's x axis about the base z axis, projected on the x-y plane."""
    return float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))


def circular_axis_mean_deg(angles_deg: Sequence[float] | np.ndarray) -> float:
    """Mean of axis angles (period 180 degrees), in (-90, 90].

    >>> round(circular_axis_mean_deg([89.0, -89.0]), 6)
    90.0
    """
    a = np.radians(np.asarray(angles_deg, float) * 2.0)
    m = np.degrees(np.arctan2(np.sin(a).mean(), np.cos(a).mean())) / 2.0
    return float(m if m > -90.0 else m + 180.0)


def wrap_axis_angle_deg(angle_deg: float | np.ndarray) -> float | np.ndarray:
    """Wrap the angle of an axis (a direction without sign) into (-90, 90] degrees."""
    a = np.mod(np.asarray(angle_deg, dtype=float) + 90.0, 180.0) - 90.0
    a = np.where(a == -90.0, 90.0, a)
    return float(a) if np.ndim(a) == 0 else a


def axis_angle_difference_deg(a_deg: float | np.ndarray, b_deg: float | np.ndarray) -> float | np.ndarray:
    """Smallest absolute difference between two axis angles (period 180 degrees)."""
    d = np.mod(np.asarray(a_deg, dtype=float) - np.asarray(b_deg, dtype=float) + 90.0, 180.0) - 90.0
    d = np.abs(d)
    return float(d) if np.ndim(d) == 0 else d
