"""The simulated laser line profiler and pose stream, scanning the simulated tapes of the world.

Ground truth stays in the world (:mod:`drivers.world.tape`); the controller sees a tape only through the
profiles.

- :class:`SimProfiler`: the :class:`~drivers.protocols.Profiler` protocol. While started it follows
  the sim robot's motions (``SimRobot.motion_listeners``) and measures a profile every ``1 / rate_hz`` s
  of the sim clock from the sensor's TRUE pose: the TCP pose along the move (position linear, rotation
  slerped, at constant speed between the robot's start and stop settling, :func:`motion_pose`), the
  mounting ``T_tcp_sensor``, and a mechanical vibration the robot does not report (band-limited random,
  ``vibration_um`` RMS along the sensor's z, by default a tenth of that along x and y, no rotation:
  ``vibration_axes``). Each of the ``points_per_profile`` points along the ``fov_mm`` line casts a ray
  along the sensor's z against the surface's ``height(x, y)`` (directly below when the sensor looks
  straight down; else a 3-step fixed-point march, exact enough for tilts of a few degrees over a gently
  varying surface); the range gets Gaussian noise (``noise_um``) and is NaN outside ``range_mm``.
- :class:`SimPoseStream`: the :class:`~drivers.protocols.PoseStream` protocol: the robot's REPORTED TCP
  pose (no vibration) every ``1 / rate_hz`` s along the same motions.

Both have the lifecycle of :mod:`drivers.lifecycle` (``start()``/``stop()`` need a connection) and both
sample on a fixed grid of the world's clock from the sim time they were started at, through motions and pauses
alike (a real profiler and logger keep running while the arm stands), so a profiler and a pose stream
started together share their sample times at every other profile (100 Hz and 50 Hz).
Every motion of the sim robot is treated as a straight line in TCP space (the sim moves joint moves
that way too).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from drivers.errors import DriverError
from drivers.lifecycle import Lifecycle
from drivers.sim.robot import SETTLE_S, SimRobot
from vision.poses import pose_from_xyzrpy
from vision.profiles import ProfileBatch
from vision.trajectory import interpolate_poses

#: the profiler's mounting on the AFP head's TCP (the roller; TCP z down, x the direction of travel):
#: 80 mm behind the roller and 65 mm above it, the laser line across the tape (sensor x = TCP -y)
DEFAULT_T_TCP_SENSOR = pose_from_xyzrpy([-80.0, 0.0, -65.0, 0.0, 0.0, -90.0])


class Surface(Protocol):
    """What the profiler's laser lands on: a height ``z = height(x, y)`` (mm, base frame), vectorised."""

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray: ...


# -- following the robot -------------------------------------------------------------------------------
def motion_pose(T0: np.ndarray, T1: np.ndarray, duration_s: float, since_start_s: np.ndarray) -> np.ndarray:
    """The sim robot's TCP poses (n, 4, 4) ``since_start_s`` into a motion from ``T0`` to ``T1``.

    The sim robot spends ``SETTLE_S`` of every motion starting and stopping: here half of it standing at
    the start, half at the end, and between them the TCP moves at constant speed (position linear,
    rotation slerped, both on the same fraction of the way).
    """
    travel = max(duration_s - SETTLE_S, 1e-9)
    f = np.clip((np.asarray(since_start_s, float) - SETTLE_S / 2.0) / travel, 0.0, 1.0)
    return interpolate_poses(np.array([0.0, 1.0]), np.stack([T0, T1]), f)


class _Follower:
    """Samples the sim robot's true TCP pose every ``1 / rate_hz`` s of sim time while started, and hands
    each run of samples to ``sink(t (n,), T_base_tcp (n, 4, 4))``."""

    def __init__(self, robot: SimRobot, rate_hz: float, sink: Callable[[np.ndarray, np.ndarray], None]) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.robot = robot
        self.rate_hz = float(rate_hz)
        self.sink = sink
        self.running = False
        self._t0 = 0.0
        self._k = 0
        self._T = np.eye(4)

    def start(self) -> None:
        if self.running:
            return
        w = self.robot.world
        self._t0 = w.clock_s
        self._k = 0
        self._T = w.T_base_tcp()
        self.robot.motion_listeners.append(self._motion)
        self.running = True

    def stop(self) -> None:
        if not self.running:
            return
        self._emit(self.robot.world.clock_s, lambda t: np.repeat(self._T[None], len(t), axis=0))
        self.robot.motion_listeners.remove(self._motion)
        self.running = False

    def _motion(self, p0: np.ndarray, p1: np.ndarray, duration_s: float) -> None:
        w = self.robot.world
        t1 = w.clock_s
        ts = t1 - duration_s
        T0 = self._T.copy()
        T0[:3, 3] = p0  # the TCP's rotation before the move is the one after the last (tools do not change here)
        T1 = w.T_base_tcp()
        self._emit(ts, lambda t: np.repeat(T0[None], len(t), axis=0))  # standing before the move
        self._emit(t1, lambda t: motion_pose(T0, T1, duration_s, t - ts))
        self._T = T1

    def _emit(self, until_s: float, poses: Callable[[np.ndarray], np.ndarray]) -> None:
        last = int(np.floor((until_s - self._t0) * self.rate_hz + 1e-6))
        if last < self._k:
            return
        k = np.arange(self._k, last + 1)
        self._k = last + 1
        t = self._t0 + k / self.rate_hz
        for a in range(0, len(t), 256):  # bounded memory for long moves
            self.sink(t[a : a + 256], poses(t[a : a + 256]))


class _Vibration:
    """A band-limited random displacement of the sensor (mm, sensor frame) as a function of time: per axis
    a sum of sinusoids at random frequencies in ``band_hz`` with random phases."""

    def __init__(
        self, rms_mm: float, rng: np.random.Generator, band_hz=(5.0, 40.0), axes=(0.1, 0.1, 1.0), terms: int = 12
    ) -> None:
        self.freq = rng.uniform(band_hz[0], band_hz[1], (3, terms))
        self.phase = rng.uniform(0.0, 2.0 * np.pi, (3, terms))
        # n sinusoids of amplitude a have an RMS of a sqrt(n / 2); each axis gets its share of the RMS
        self.amp = rms_mm * np.sqrt(2.0 / terms) * np.asarray(axes, float)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        arg = 2.0 * np.pi * self.freq[None] * np.asarray(t, float)[:, None, None] + self.phase[None]
        return (self.amp[None, :, None] * np.sin(arg)).sum(axis=2)  # (n, 3)


# -- the devices -----------------------------------------------------------------------------------
class SimProfiler(Lifecycle):
    """A simulated laser line profiler on the sim robot, scanning a simulated tape (module docstring).

    ``tape`` is anything with a vectorised ``height(x, y) -> z`` (:class:`Surface`: a
    :class:`~drivers.world.tape.SimTape`, or a :class:`~drivers.world.tape.TapeLayup` of several, laid one
    over another; a surface with ``lay_for(x, y)`` is told where each scan starts, so a layup lays the
    courses up to the one scanned). ``T_tcp_sensor`` is the sensor's
    TRUE mounting on the robot's TCP (the controller has its own, nominal, copy). ``range_mm``: the measuring
    range along the sensor's z; ``dropout``: the fraction of points lost at random (NaN). The vibration is
    ``vibration_um`` RMS times ``vibration_axes`` along the sensor's x, y and z, over ``vibration_band_hz``;
    it is a displacement only (no rotation).
    """

    name = "sim-profiler"
    device_kind = "profiler"

    def __init__(
        self,
        robot: SimRobot,
        tape: Surface,
        T_tcp_sensor: np.ndarray = DEFAULT_T_TCP_SENSOR,
        rate_hz: float = 100.0,
        points_per_profile: int = 1280,
        fov_mm: float = 40.0,
        range_mm: tuple[float, float] = (40.0, 90.0),
        noise_um: float = 2.0,
        vibration_um: float = 30.0,
        vibration_band_hz: tuple[float, float] = (5.0, 40.0),
        vibration_axes: tuple[float, float, float] = (0.1, 0.1, 1.0),
        dropout: float = 0.0,
        seed: int = 0,
    ) -> None:
        self.robot = robot
        self.tape = tape
        self.T_tcp_sensor = np.asarray(T_tcp_sensor, dtype=float).copy()
        self.rate_hz = float(rate_hz)
        self.points_per_profile = int(points_per_profile)
        self.fov_mm = float(fov_mm)
        self.range_mm = (float(range_mm[0]), float(range_mm[1]))
        self.noise_um = float(noise_um)
        self.vibration_um = float(vibration_um)
        self.dropout = float(dropout)
        self.x_mm = np.linspace(-self.fov_mm / 2.0, self.fov_mm / 2.0, self.points_per_profile)
        self._rng = np.random.default_rng([seed, 67])
        self.vibration = _Vibration(
            self.vibration_um / 1000.0, np.random.default_rng([seed, 71]), vibration_band_hz, vibration_axes
        )
        self._follow = _Follower(robot, self.rate_hz, self._measure)
        self._t: list[np.ndarray] = []
        self._xz: list[np.ndarray] = []
        self.log: list[str] = []

    # -- lifecycle ---------------------------------------------------------------------------------
    def _connect(self) -> None:
        self.log.append("connect")

    def _close(self) -> None:
        if self._follow.running:
            self._follow.stop()
        self.log.append("close")

    def start(self) -> None:
        self._require()
        if self._follow.running:
            return
        self._t, self._xz = [], []
        lay_for = getattr(self.tape, "lay_for", None)
        if lay_for is not None:  # several courses: those up to the one scanned are laid (it just was)
            T = self.robot.world.T_base_tcp() @ self.T_tcp_sensor
            lay_for(float(T[0, 3]), float(T[1, 3]))
        self._follow.start()
        self.log.append(f"start t={self.robot.world.clock_s:.3f}")

    def stop(self) -> ProfileBatch:
        self._require()
        if not self._follow.running:
            raise DriverError("stop() without start()", self.name)
        self._follow.stop()
        p = self.points_per_profile
        t = np.concatenate(self._t) if self._t else np.empty(0)
        xz = np.concatenate(self._xz) if self._xz else np.empty((0, p, 2))
        self._t, self._xz = [], []
        self.log.append(f"stop t={self.robot.world.clock_s:.3f} profiles={len(t)}")
        return ProfileBatch(t, xz)

    # -- measuring ---------------------------------------------------------------------------------
    def true_sensor_poses(self, t: np.ndarray, T_base_tcp: np.ndarray) -> np.ndarray:
        """Where the sensor really is (n, 4, 4): the TCP poses, the true mounting, and the vibration."""
        T = np.asarray(T_base_tcp, float) @ self.T_tcp_sensor
        T[:, :3, 3] += np.einsum("nij,nj->ni", T[:, :3, :3], self.vibration(t))
        return T

    def profiles(self, T_base_sensor: np.ndarray) -> np.ndarray:
        """The profiles (n, P, 2) the sensor measures from the poses ``T_base_sensor`` (n, 4, 4), with noise."""
        T = np.asarray(T_base_sensor, float)
        n, p = len(T), self.points_per_profile
        o = T[:, None, :3, 3] + self.x_mm[None, :, None] * T[:, None, :3, 0]  # (n, P, 3) on the laser line
        d = T[:, :3, 2]  # (n, 3) the rays, along the sensor's z
        dz = d[:, 2:3]
        down = dz[:, 0] < -1e-6
        dzs = np.where(down[:, None], dz, -1.0)
        r = (self.tape.height(o[..., 0], o[..., 1]) - o[..., 2]) / dzs  # straight below the line point
        if np.any(np.abs(d[:, :2]) > 1e-9):
            for _ in range(3):  # march along the tilted ray to where it meets the surface
                q = o + r[..., None] * d[:, None, :]
                r = (self.tape.height(q[..., 0], q[..., 1]) - o[..., 2]) / dzs
        z = r + self._rng.normal(0.0, self.noise_um / 1000.0, (n, p))
        seen = down[:, None] & (r >= self.range_mm[0]) & (r <= self.range_mm[1])
        if self.dropout > 0:
            seen &= self._rng.random((n, p)) >= self.dropout
        xz = np.empty((n, p, 2))
        xz[..., 0] = np.where(seen, self.x_mm[None], np.nan)
        xz[..., 1] = np.where(seen, z, np.nan)
        return xz

    def _measure(self, t: np.ndarray, T_base_tcp: np.ndarray) -> None:
        self._t.append(t)
        self._xz.append(self.profiles(self.true_sensor_poses(t, T_base_tcp)))


class SimPoseStream(Lifecycle):
    """The sim robot's reported TCP poses at ``rate_hz`` along its motions (no vibration: the robot does
    not see it); the :class:`~drivers.protocols.PoseStream` protocol."""

    name = "sim-pose-stream"
    device_kind = "pose stream"

    def __init__(self, robot: SimRobot, rate_hz: float = 50.0) -> None:
        self.robot = robot
        self.rate_hz = float(rate_hz)
        self._follow = _Follower(robot, self.rate_hz, self._record)
        self._t: list[np.ndarray] = []
        self._T: list[np.ndarray] = []

    def _close(self) -> None:
        if self._follow.running:
            self._follow.stop()

    def start(self) -> None:
        self._require()
        if self._follow.running:
            return
        self._t, self._T = [], []
        self._follow.start()

    def stop(self) -> tuple[np.ndarray, np.ndarray]:
        self._require()
        if not self._follow.running:
            raise DriverError("stop() without start()", self.name)
        self._follow.stop()
        t = np.concatenate(self._t) if self._t else np.empty(0)
        T = np.concatenate(self._T) if self._T else np.empty((0, 4, 4))
        self._t, self._T = [], []
        return t, T

    def _record(self, t: np.ndarray, T_base_tcp: np.ndarray) -> None:
        self._t.append(t)
        self._T.append(T_base_tcp.copy())
