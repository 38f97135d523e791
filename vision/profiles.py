"""Laser line profiles: a profiler's batch in its own frame, and the recording file in the base frame.

A laser line profiler (the paper's scanCONTROL on the AFP head) measures one *profile* at a time: the
laser line lies along the sensor's x axis and the range is measured along its z axis, so a profile is
``P`` points ``(x, z)`` in mm in the SENSOR frame, NaN where the sensor saw nothing. Every profile has a
timestamp in the robot's clock (seconds), so it can be placed with the robot's poses
(:mod:`vision.trajectory`). :class:`ProfileBatch` is what a profiler hands over
(:class:`drivers.protocols.Profiler`).

Recording file format (a public contract, like :mod:`vision.frame`'s): a NumPy ``.npz`` with the keys

=================  =====================  =========================================================
key                dtype, shape           meaning
=================  =====================  =========================================================
``t``              float64 (N,)           profile timestamps, s, finite and strictly increasing
``points``         float (N, P, 3)        every profile point in the robot base frame, mm;
                                          NaN (all three coordinates) where nothing was seen
=================  =====================  =========================================================

and optionally, stored beside them:

=================  =====================  =========================================================
``xz``             float (N, P, 2)        the profiles as the sensor gave them, sensor frame, mm
``T_base_sensor``  float (N, 4, 4)        the sensor pose each profile was placed with, mm
=================  =====================  =========================================================

Other keys are kept in :attr:`ProfileRecording.extra` and written back unchanged. ``N >= 1`` and
``P >= 1``; infinite values are refused (NaN means "nothing seen"). Arrays are read as float64. A file
holds at most :data:`MAX_RECORDING_POINTS` points (``N * P``); the arrays' shapes are checked against
each other from their headers before any is inflated (:func:`vision.frame.read_npz`).

>>> import numpy as np
>>> [(s.start, s.stop) for s in windows(np.arange(450) / 100.0)]  # 4.5 s at 100 Hz: a 0.5 s tail joins
[(0, 200), (200, 450)]
>>> [(s.start, s.stop) for s in windows(np.arange(520) / 100.0)]  # a 1.2 s tail stands alone
[(0, 200), (200, 400), (400, 520)]
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vision.errors import FileContractError, VisionError
from vision.frame import Header, read_npz, write_npz

REQUIRED_KEYS = ("t", "points")
OPTIONAL_KEYS = ("xz", "T_base_sensor")
#: The most profile points (``N * P``) a recording file may hold: 12 500 profiles of 1280 points, two minutes
#: at 100 Hz (as float64: 384 MB of points).
MAX_RECORDING_POINTS = 16_000_000
#: The most profiles (``N``) a recording file may hold.
MAX_RECORDING_PROFILES = 4_000_000
#: how far (s) a timestamp may fall short of a window boundary and still count as on it (float rounding)
BOUNDARY_TOLERANCE_S = 1e-6


class ProfileFileError(FileContractError):
    """A profile recording (file or arrays) does not follow the recording contract."""


@dataclass
class ProfileBatch:
    """The profiles a profiler measured between ``start()`` and ``stop()``, in the sensor frame.

    Attributes
    ----------
    t:
        float64 (N,), timestamps in the robot's clock, s (non-decreasing; N may be 0).
    xz:
        float64 (N, P, 2), each profile's points ``(x, z)`` in mm in the sensor frame (x along the laser
        line, z the range), NaN where nothing was seen.
    """

    t: np.ndarray
    xz: np.ndarray

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=np.float64)
        self.xz = np.asarray(self.xz, dtype=np.float64)
        if self.t.ndim != 1:
            raise VisionError(f"profile batch: t must be (N,), got shape {self.t.shape}")
        if self.xz.ndim != 3 or self.xz.shape[2] != 2 or self.xz.shape[0] != len(self.t):
            raise VisionError(f"profile batch: xz must be ({len(self.t)}, P, 2) to match t, got shape {self.xz.shape}")

    def __len__(self) -> int:
        return len(self.t)

    @property
    def points_per_profile(self) -> int:
        return int(self.xz.shape[1])

    def between(self, t0: float, t1: float) -> ProfileBatch:
        """The profiles with ``t0 <= t <= t1``."""
        keep = (self.t >= t0) & (self.t <= t1)
        return ProfileBatch(self.t[keep], self.xz[keep])


@dataclass
class ProfileRecording:
    """Profiles placed in the robot base frame (see the module docstring for the file format).

    Attributes
    ----------
    t:
        float64 (N,), timestamps, s, finite and strictly increasing.
    points:
        float64 (N, P, 3), profile points in the base frame, mm, NaN where nothing was seen.
    xz:
        float64 (N, P, 2) sensor-frame profiles, or None.
    T_base_sensor:
        float64 (N, 4, 4) sensor poses the profiles were placed with, or None.
    extra:
        Any further arrays read from or to be written to the file.
    """

    t: np.ndarray
    points: np.ndarray
    xz: np.ndarray | None = None
    T_base_sensor: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.t, self.points, self.xz, self.T_base_sensor = validate_recording(
            self.t, self.points, self.xz, self.T_base_sensor
        )

    def __len__(self) -> int:
        return len(self.t)

    @property
    def points_per_profile(self) -> int:
        return int(self.points.shape[1])

    def windows(self, seconds: float = 2.0) -> list[slice]:
        """This recording's windows (see :func:`windows`)."""
        return windows(self.t, seconds)

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the recording as an ``.npz`` (atomically: a temporary file, then a rename)."""
        path = Path(path)
        arrays: dict[str, Any] = dict(self.extra)
        arrays.update(t=self.t, points=self.points)
        if self.xz is not None:
            arrays["xz"] = self.xz
        if self.T_base_sensor is not None:
            arrays["T_base_sensor"] = self.T_base_sensor
        return write_npz(path, arrays)  # noisy floats barely compress, NaN runs (nothing seen) do

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ProfileRecording:
        """Read and check a recording; any deviation from the contract raises :class:`ProfileFileError`."""
        name = str(path)
        arrays = read_npz(
            path,
            ProfileFileError,
            "profile recording",
            REQUIRED_KEYS,
            max_elements={
                "t": MAX_RECORDING_PROFILES,
                "points": 3 * MAX_RECORDING_POINTS,
                "xz": 2 * MAX_RECORDING_POINTS,
                "T_base_sensor": 16 * MAX_RECORDING_PROFILES,
            },
            default_max_elements=3 * MAX_RECORDING_POINTS,
            check_headers=_recording_headers,
            max_bytes=2**30 + 2**29,
        )
        try:
            return cls(
                t=arrays["t"],
                points=arrays["points"],
                xz=arrays.get("xz"),
                T_base_sensor=arrays.get("T_base_sensor"),
                extra={k: v for k, v in arrays.items() if k not in (*REQUIRED_KEYS, *OPTIONAL_KEYS)},
            )
        except ProfileFileError as exc:
            raise ProfileFileError(str(exc), name) from None


def _recording_headers(headers: dict[str, Header]) -> str | None:
    """What is wrong with a recording file's array shapes, from their headers (before they are inflated), in
    the words of :func:`validate_recording`."""
    t_shape, t_dtype = headers["t"]
    if len(t_shape) != 1:
        return f"t must be float64 of shape (N,), got {t_dtype} of shape {t_shape}"
    (n,) = t_shape
    shape = headers["points"][0]
    if len(shape) != 3 or shape[0] != n or shape[2] != 3 or shape[1] < 1:
        return f"points must be float of shape ({n}, P, 3) to match t, got shape {shape}"
    if n * shape[1] > MAX_RECORDING_POINTS:
        return f"points holds {n} x {shape[1]} points: more than {MAX_RECORDING_POINTS}"
    p = shape[1]
    if "xz" in headers and headers["xz"][0] != (n, p, 2):
        return f"xz must be float of shape ({n}, {p}, 2) to match points, got shape {headers['xz'][0]}"
    if "T_base_sensor" in headers and headers["T_base_sensor"][0] != (n, 4, 4):
        return f"T_base_sensor must be float of shape ({n}, 4, 4), got shape {headers['T_base_sensor'][0]}"
    return None


def validate_recording(t, points, xz=None, T_base_sensor=None):
    """Check a recording's arrays against the contract; return them as float64, or raise
    :class:`ProfileFileError` naming the problem."""
    t = np.asarray(t)
    if t.dtype != np.float64:  # float32 seconds lose microseconds within minutes of the clock's start
        raise ProfileFileError(f"t must be float64 of shape (N,), got {t.dtype} of shape {t.shape}")
    if t.ndim != 1:
        raise ProfileFileError(f"t must be float64 of shape (N,), got shape {t.shape}")
    if len(t) < 1:
        raise ProfileFileError("t holds no profiles (N = 0)")
    if not np.all(np.isfinite(t)):
        raise ProfileFileError(f"t holds {int(np.sum(~np.isfinite(t)))} NaN or infinite timestamps")
    steps = np.diff(t)
    if np.any(steps <= 0):
        i = int(np.flatnonzero(steps <= 0)[0])
        raise ProfileFileError(
            f"t is not strictly increasing: t[{i}] = {float(t[i])!r}, t[{i + 1}] = {float(t[i + 1])!r}"
        )
    n = len(t)
    points = _floats("points", points)
    if points.ndim != 3 or points.shape[0] != n or points.shape[2] != 3 or points.shape[1] < 1:
        raise ProfileFileError(f"points must be float of shape ({n}, P, 3) to match t, got shape {points.shape}")
    if np.any(np.isinf(points)):
        raise ProfileFileError("points hold infinite values (use NaN for nothing seen)")
    p = points.shape[1]
    if xz is not None:
        xz = _floats("xz", xz)
        if xz.shape != (n, p, 2):
            raise ProfileFileError(f"xz must be float of shape ({n}, {p}, 2) to match points, got shape {xz.shape}")
        if np.any(np.isinf(xz)):
            raise ProfileFileError("xz holds infinite values (use NaN for nothing seen)")
    if T_base_sensor is not None:
        T_base_sensor = _floats("T_base_sensor", T_base_sensor)
        if T_base_sensor.shape != (n, 4, 4):
            raise ProfileFileError(f"T_base_sensor must be float of shape ({n}, 4, 4), got shape {T_base_sensor.shape}")
        bad = ~rigid_mask(T_base_sensor)
        if bad.any():
            raise ProfileFileError(
                f"T_base_sensor[{int(np.flatnonzero(bad)[0])}] is not a rigid transform "
                f"({int(bad.sum())} of {n} are not: rotation not orthonormal, non-finite, or last row not 0 0 0 1)"
            )
    return t, points, xz, T_base_sensor


def rigid_mask(T: np.ndarray, tol: float = 1e-3) -> np.ndarray:
    """Which of the transforms ``T`` (M, 4, 4) are rigid (finite, orthonormal rotation with det +1, last row
    0 0 0 1), as a boolean (M,)."""
    T = np.asarray(T, dtype=float)
    finite = np.all(np.isfinite(T), axis=(1, 2))
    Tf = np.where(finite[:, None, None], T, np.eye(4))
    R = Tf[:, :3, :3]
    ortho = np.all(np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)) < tol, axis=(1, 2))
    det = np.abs(np.linalg.det(R) - 1.0) < tol
    last = np.all(np.abs(Tf[:, 3] - [0.0, 0.0, 0.0, 1.0]) < tol, axis=1)
    return finite & ortho & det & last


def windows(t: np.ndarray, seconds: float = 2.0, min_tail: float = 0.5) -> list[slice]:
    """Split a recording's timestamps into consecutive windows of ``seconds`` (the paper analyses 2 s).

    Window k holds the profiles with ``t[0] + k s <= t < t[0] + (k + 1) s`` (a timestamp within
    :data:`BOUNDARY_TOLERANCE_S` below a boundary counts as on it, so 100 Hz gives 200 profiles a
    window despite float rounding). Windows without profiles (the sensor paused) are left out.
    The last window may be shorter; a tail with fewer than ``min_tail`` times the profiles of the
    window before it is joined to that window, so no window is a sliver the analysis cannot segment:
    the last window then holds up to ``1 + min_tail`` windows' worth (at 100 Hz and 2 s: a tail of
    100 to 199 profiles stands alone, one of 1 to 99 makes the last window 201 to 299 profiles).

    Returns slices into ``t`` (and so into the recording's ``points``), in order.
    """
    t = np.asarray(t, dtype=float)
    if t.ndim != 1:
        raise VisionError(f"windows: t must be (N,), got shape {t.shape}")
    if seconds <= 0:
        raise VisionError(f"windows: seconds must be > 0, got {seconds}")
    if len(t) == 0:
        return []
    rel = t - t[0]
    k = np.floor((rel + BOUNDARY_TOLERANCE_S) / seconds).astype(np.int64)
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    stops = np.r_[starts[1:], len(t)]
    out = [slice(int(a), int(b)) for a, b in zip(starts, stops, strict=True)]
    if len(out) > 1:
        prev, last = out[-2], out[-1]
        if last.stop - last.start < min_tail * (prev.stop - prev.start):
            out[-2:] = [slice(prev.start, last.stop)]
    return out


def _floats(key: str, a: object) -> np.ndarray:
    if not isinstance(a, np.ndarray):
        a = np.asarray(a)
    if not np.issubdtype(a.dtype, np.floating):
        raise ProfileFileError(f"{key} must be a float array, got {a.dtype} of shape {a.shape}")
    return a.astype(np.float64, copy=False)
