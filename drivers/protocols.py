"""The small protocols every device family implements; states only ever see these.

Poses are 4x4 float64 transforms in mm (``T_base_tcp``: the tool centre point in the robot base
frame). Commands are idempotent (``set_digital_output(ch, True)`` twice is the same as once).

Every device has a ``name`` (what its errors and the run's events call it) and one lifecycle: ``connect()``,
then use, then ``close()``. Used while not connected (never, the link dropped, or closed) it raises
``ConnectionLost`` naming itself, except the calls meant for any time (``Robot.stop``, ``Robot.time_s``,
``Extruder.safe_off``); ``connect()`` after ``close()`` raises ``ConnectionLost`` (make a
new driver); ``close()`` twice is the same as once. The simulated drivers and the wrappers share it
(:mod:`drivers.lifecycle`); ``tests/drivers/test_protocols.py`` checks every driver against its protocol.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from vision.frame import Frame
from vision.profiles import ProfileBatch


@runtime_checkable
class Robot(Protocol):
    """An arm that moves its TCP, carries one tool and has digital I/O."""

    name: str

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def move_linear(self, T_base_tcp: np.ndarray, speed_mm_s: float, tool: str | None = None) -> None:
        """Move the TCP in a straight line to ``T_base_tcp``; returns when the robot is there.

        ``tool`` names the tool whose TCP ``T_base_tcp`` is meant for; the safety guard
        (:mod:`drivers.safety`) refuses the move when another tool is active.
        """

    def move_joint(self, T_base_tcp: np.ndarray, speed_mm_s: float, tool: str | None = None) -> None:
        """Move in joint space to the TCP pose ``T_base_tcp`` (the path need not be a line)."""

    def tcp_pose(self) -> np.ndarray:
        """The TCP pose the controller reports now."""

    def set_tool(self, name: str, T_flange_tcp: np.ndarray) -> None:
        """Declare the tool now on the flange and its TCP."""

    def set_digital_output(self, channel: int, on: bool) -> None: ...

    def digital_input(self, channel: int) -> bool: ...

    def stop(self) -> None:
        """Stop any motion now (safe to call at any time, also when not moving)."""

    def time_s(self) -> float:
        """The robot's clock: wall time on a real robot, simulated time in the sim."""


@runtime_checkable
class Camera(Protocol):
    """An RGB-D camera. ``capture`` leaves ``T_base_cam`` as identity: the caller knows the pose.

    ``K``, ``width`` and ``height`` describe the frames ``capture`` returns (depth aligned to colour): a
    camera that reads them from the device (the RealSense) knows them once connected, and has ``None``
    before; a simulated camera knows them from the start.
    """

    name: str
    #: the device's serial number ("" while a real camera asked for "any one" is not connected yet)
    serial: str
    #: 3x3 intrinsics of the colour stream, px
    K: np.ndarray | None
    #: image size, px
    width: int | None
    height: int | None

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def capture(self) -> Frame: ...


@runtime_checkable
class Extruder(Protocol):
    """A filament extruder: a heated nozzle and a filament feed, relative extrusion in mm of filament."""

    name: str

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def set_temperature(
        self,
        target_c: float,
        wait: bool = False,
        timeout_s: float = 600.0,
        progress: Callable[[float, float], None] | None = None,
    ) -> None:
        """Set the nozzle's target; with ``wait``, return once it is reached (``progress(current, target)``
        on every report), or raise ``DriverTimeout`` after ``timeout_s``."""

    def temperature(self) -> tuple[float, float]:
        """(current, target) nozzle temperature, degrees C."""

    def feed(self, length_mm: float, feedrate_mm_s: float) -> None:
        """Queue ``length_mm`` of filament at ``feedrate_mm_s`` (relative); returns once it is queued."""

    def wait_idle(self, timeout_s: float = 120.0) -> None:
        """Return once everything queued has been fed (``M400``): the sync point with the robot."""

    def safe_off(self) -> None:
        """Heater off and feed stopped; safe to call at any time (the Fault path, Ctrl-C, end of a run)."""


@runtime_checkable
class Profiler(Protocol):
    """A laser line profiler: profiles of ``points_per_profile`` points in its own frame, timestamped.

    The laser line lies along the sensor's x axis and the range along its z axis (mm), so a profile is
    ``(P, 2)`` points ``(x, z)``, NaN where the sensor saw nothing; each profile's timestamp is in the
    robot's clock (:meth:`Robot.time_s`), so it can be placed with the robot's poses
    (:func:`vision.trajectory.profiles_to_base`).
    """

    name: str
    points_per_profile: int

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def start(self) -> None:
        """Begin buffering profiles (already started: keep going)."""

    def stop(self) -> ProfileBatch:
        """Stop buffering and hand over every profile measured since :meth:`start`."""


@runtime_checkable
class PoseStream(Protocol):
    """The robot's TCP poses sampled with timestamps in the robot's clock (50 Hz in the paper).

    On an ABB this is the logger port, on a UR the RTDE receive stream; the sim's follows its motions.
    """

    name: str

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def start(self) -> None:
        """Begin recording poses (already started: keep going)."""

    def stop(self) -> tuple[np.ndarray, np.ndarray]:
        """Stop and hand over ``(t (M,) s, T_base_tcp (M, 4, 4) mm)`` recorded since :meth:`start`."""
