"""Robot poses between their samples, and laser profiles placed in the base frame with them.

The robot reports its TCP pose at its own rate (50 Hz in the paper: KUKA RSI; an ABB logger port, a UR's
RTDE stream), the profiler measures at another (100 Hz), both stamped in the robot's clock. A profile is
placed with the TCP pose interpolated to its timestamp — linear in position, spherical-linear (slerp,
:class:`scipy.spatial.transform.Slerp`) in rotation — and the sensor's mounting ``T_tcp_sensor``.

A profile point ``(x, z)`` is the sensor-frame point ``(x, 0, z)``: the laser line lies along the sensor's
x axis, the range along its z axis.

>>> import numpy as np
>>> from vision.poses import pose_from_xyzrpy
>>> T = np.stack([pose_from_xyzrpy([0, 0, 100, 0, 0, 0]), pose_from_xyzrpy([10, 0, 100, 0, 0, 90])])
>>> np.round(interpolate_poses(np.array([0.0, 1.0]), T, np.array([0.5]))[0], 4) + 0.0
array([[  0.7071,  -0.7071,   0.    ,   5.    ],
       [  0.7071,   0.7071,   0.    ,   0.    ],
       [  0.    ,   0.    ,   1.    , 100.    ],
       [  0.    ,   0.    ,   0.    ,   1.    ]])
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from vision.errors import VisionError
from vision.poses import make_pose
from vision.profiles import ProfileBatch, ProfileRecording, rigid_mask

#: How far (s) a query may lie outside the sampled span and still be answered, with the end pose held.
#: One millisecond: the two devices' timestamps in one clock differ by rounding and transport jitter,
#: not by whole samples; at 100 mm/s holding the end pose for 1 ms is at most 0.1 mm along the path.
#: Anything further out is a profile the poses do not cover, and is refused (trim it, or record longer).
SPAN_TOLERANCE_S = 1e-3


def interpolate_poses(
    t_samples: np.ndarray, T_samples: np.ndarray, t_query: np.ndarray, tolerance_s: float = SPAN_TOLERANCE_S
) -> np.ndarray:
    """Poses at ``t_query`` from timestamped pose samples.

    Parameters
    ----------
    t_samples:
        (M,) sample times, s, finite and strictly increasing (M >= 1).
    T_samples:
        (M, 4, 4) rigid transforms (mm), e.g. ``T_base_tcp``.
    t_query:
        (N,) times, s, each within ``[t_samples[0] - tolerance_s, t_samples[-1] + tolerance_s]``;
        queries in the tolerance beyond either end get that end's pose (never extrapolated).

    Returns
    -------
    (N, 4, 4) float64: position linear between the two samples around each query, rotation slerped.

    Raises
    ------
    VisionError
        Samples of the wrong shape, non-finite or not rigid, times not strictly increasing, or a query
        outside the sampled span by more than ``tolerance_s``.
    """
    ts = np.asarray(t_samples, dtype=float)
    T = np.asarray(T_samples, dtype=float)
    tq = np.asarray(t_query, dtype=float)
    if ts.ndim != 1 or len(ts) < 1:
        raise VisionError(f"interpolate_poses: t_samples must be (M,) with M >= 1, got shape {ts.shape}")
    if T.shape != (len(ts), 4, 4):
        raise VisionError(f"interpolate_poses: T_samples must be ({len(ts)}, 4, 4) to match t_samples, got {T.shape}")
    if tq.ndim != 1:
        raise VisionError(f"interpolate_poses: t_query must be (N,), got shape {tq.shape}")
    if not np.all(np.isfinite(ts)) or not np.all(np.isfinite(tq)):
        raise VisionError("interpolate_poses: the sample or query times hold NaN or infinite values")
    steps = np.diff(ts)
    if np.any(steps <= 0):
        i = int(np.flatnonzero(steps <= 0)[0])
        raise VisionError(
            f"interpolate_poses: sample times are not strictly increasing (t[{i}] = {float(ts[i])!r}, "
            f"t[{i + 1}] = {float(ts[i + 1])!r})"
        )
    bad = ~rigid_mask(T)
    if bad.any():
        raise VisionError(f"interpolate_poses: sample {int(np.flatnonzero(bad)[0])} is not a rigid transform")
    if len(tq) == 0:
        return np.empty((0, 4, 4))
    lo, hi = ts[0] - tolerance_s, ts[-1] + tolerance_s
    outside = (tq < lo) | (tq > hi)
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        raise VisionError(
            f"interpolate_poses: {int(outside.sum())} query time(s) lie outside the sampled span "
            f"[{ts[0]:.6f}, {ts[-1]:.6f}] s by more than {tolerance_s * 1e3:g} ms (first: t = {tq[i]:.6f} s)"
        )
    tc = np.clip(tq, ts[0], ts[-1])
    out = np.zeros((len(tq), 4, 4))
    out[:, 3, 3] = 1.0
    if len(ts) == 1:
        out[:] = T[0]
        return out
    j = np.clip(np.searchsorted(ts, tc, side="right") - 1, 0, len(ts) - 2)
    f = (tc - ts[j]) / (ts[j + 1] - ts[j])
    out[:, :3, 3] = T[j, :3, 3] + f[:, None] * (T[j + 1, :3, 3] - T[j, :3, 3])
    out[:, :3, :3] = Slerp(ts, Rotation.from_matrix(T[:, :3, :3]))(tc).as_matrix()
    return out


def sensor_poses(
    t: np.ndarray, t_pose: np.ndarray, T_pose: np.ndarray, T_tcp_sensor: np.ndarray, **kwargs
) -> np.ndarray:
    """``T_base_sensor`` (N, 4, 4) at the times ``t``: the TCP poses interpolated, then the mounting.

    ``kwargs`` go to :func:`interpolate_poses` (``tolerance_s``).
    """
    T_tcp_sensor = np.asarray(T_tcp_sensor, dtype=float)
    if T_tcp_sensor.shape != (4, 4) or not rigid_mask(T_tcp_sensor[None])[0]:
        raise VisionError("T_tcp_sensor must be a rigid 4x4 transform")
    return interpolate_poses(t_pose, T_pose, t, **kwargs) @ T_tcp_sensor


def place_profiles(xz: np.ndarray, T_base_sensor: np.ndarray) -> np.ndarray:
    """Sensor-frame profiles ``xz`` (N, P, 2) to base-frame points (N, P, 3) with the poses (N, 4, 4).

    A point is NaN (all three coordinates) where its x or z is NaN.
    """
    xz = np.asarray(xz, dtype=float)
    T = np.asarray(T_base_sensor, dtype=float)
    if xz.ndim != 3 or xz.shape[2] != 2 or T.shape != (len(xz), 4, 4):
        raise VisionError(f"place_profiles: need xz (N, P, 2) and T (N, 4, 4), got {xz.shape} and {T.shape}")
    x, z = xz[..., 0:1], xz[..., 1:2]
    pts = x * T[:, None, :3, 0] + z * T[:, None, :3, 2] + T[:, None, :3, 3]
    pts[~np.all(np.isfinite(xz), axis=2)] = np.nan
    return pts


def profiles_to_base(
    batch: ProfileBatch, t_pose: np.ndarray, T_pose: np.ndarray, T_tcp_sensor: np.ndarray, **kwargs
) -> np.ndarray:
    """Every profile point of ``batch`` in the base frame, (N, P, 3) mm, NaN where nothing was seen.

    ``t_pose`` (M,) and ``T_pose`` (M, 4, 4) are the robot's TCP pose samples (``T_base_tcp``), in the
    same clock as the profiles; ``T_tcp_sensor`` is the profiler's mounting on the TCP.
    """
    return place_profiles(batch.xz, sensor_poses(batch.t, t_pose, T_pose, T_tcp_sensor, **kwargs))


def profile_recording(
    batch: ProfileBatch, t_pose: np.ndarray, T_pose: np.ndarray, T_tcp_sensor: np.ndarray, **kwargs
) -> ProfileRecording:
    """The base-frame :class:`~vision.profiles.ProfileRecording` of a batch, with the sensor-frame profiles
    and the sensor poses kept beside the points."""
    T = sensor_poses(batch.t, t_pose, T_pose, T_tcp_sensor, **kwargs)
    return ProfileRecording(t=batch.t, points=place_profiles(batch.xz, T), xz=batch.xz, T_base_sensor=T)


def scan_poses(
    path_xyz: np.ndarray,
    standoff_mm: float,
    surface_z: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    step_mm: float | None = None,
    s_range: tuple[float, float] | None = None,
    lead_mm: float = 0.0,
) -> list[np.ndarray]:
    """Sensor poses ``T_base_sensor`` to scan along a path: the polyline ``path_xyz`` (K >= 2, 2 or 3) mm in
    the base frame, from arc length (in x-y) ``s_range[0]`` to ``s_range[1]`` (default: all of it).

    Each pose looks straight down from ``standoff_mm`` above the surface, the laser line (sensor x) across
    the path pointing left, sensor y along it. The surface is ``surface_z(x, y)`` (mm) where given (the tool
    the tape lies on), else the path's own z, linear between its points. The poses are at the range's ends
    and at the path's points within it; interior points take the mean direction of their two segments.
    Every stretch between them is cut into pieces of at most ``step_mm`` (default: not cut), so that the
    standoff follows a curved surface. The first and last poses are then led ``lead_mm`` further, along the
    path's direction there, at the same height (so that a scan sees the tape's ends).

    Raises :class:`VisionError` for a path with a repeated point or a range outside it.
    """
    p = np.asarray(path_xyz, float)
    if p.ndim != 2 or p.shape[1] not in (2, 3) or len(p) < 2:
        raise VisionError(f"scan_poses: the path must be (K >= 2, 2 or 3) points, got shape {p.shape}")
    seg = np.diff(p[:, :2], axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    if np.any(lengths < 1e-6):
        raise VisionError("the tape path has a repeated point")
    d = seg / lengths[:, None]
    length = float(lengths.sum())
    knots = np.r_[0.0, np.cumsum(lengths)[:-1], length]  # arc length at each point of the path
    lo, hi = (0.0, length) if s_range is None else (float(s_range[0]), float(s_range[1]))
    if not 0.0 <= lo < hi <= length:
        raise VisionError(f"scan range {lo}..{hi} mm is not within the path's 0..{length:g} mm")
    s_all = _stations(knots, lo, hi, np.inf if step_mm is None else float(step_mm))
    out = []
    for i, s in enumerate(s_all):
        k = int(np.clip(np.searchsorted(knots, s, side="right") - 1, 0, len(d) - 1))  # the segment s is on
        xy = p[-1, :2] if s >= length else p[k, :2] + (s - knots[k]) * d[k]
        z = np.interp(s, knots, p[:, 2]) if p.shape[1] == 3 else 0.0
        at_knot = np.isclose(s, knots)
        j = int(np.argmax(at_knot))
        if at_knot.any() and 0 < i < len(s_all) - 1 and 0 < j < len(knots) - 1:
            u = (d[j - 1] + d[j]) / np.linalg.norm(d[j - 1] + d[j])
        else:
            u = d[int(np.clip(np.searchsorted(knots, min(s, length - 1e-9), side="right") - 1, 0, len(d) - 1))]
        if lead_mm and i in (0, len(s_all) - 1):
            xy = xy - lead_mm * u if i == 0 else xy + lead_mm * u
        if surface_z is not None:
            z = surface_z(xy[0], xy[1])
        R = np.column_stack([[-u[1], u[0], 0.0], [u[0], u[1], 0.0], [0.0, 0.0, -1.0]])
        out.append(make_pose(R, np.array([xy[0], xy[1], z]) + np.array([0.0, 0.0, standoff_mm])))
    return out


def _stations(knots: np.ndarray, lo: float, hi: float, step: float) -> list[float]:
    """Arc lengths from ``lo`` to ``hi``: both, the ``knots`` strictly between them and within the path's
    ends, and points cutting each stretch between those into pieces of at most ``step``."""
    inner = knots[(knots > max(lo, knots[0])) & (knots < min(hi, knots[-1]))]
    s_all = [lo]
    for a, b in zip([lo, *inner], [*inner, hi], strict=True):
        n = max(1, int(np.ceil((b - a) / step))) if np.isfinite(step) else 1
        s_all += [float(v) for v in np.linspace(a, b, n + 1)[1:]]
    return s_all
