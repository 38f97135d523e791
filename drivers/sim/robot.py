"""The simulated robot: the :class:`~drivers.protocols.Robot` protocol over a :class:`SimWorld`.

It refuses TCP poses outside the workspace box and speeds above the limit, keeps simulated time from
distances and speeds (as fast as it computes; with ``time_scale`` > 0 each motion also takes that many
wall seconds a simulated second, through an injectable ``sleep``), drives the vacuum of the tool it
carries through its digital outputs, and can be told to fail (``robot_disconnect``, ``drop_part``). It
keeps a log of what it was told, like a real controller's.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from drivers.errors import ConnectionLost, MotionRefused
from drivers.lifecycle import Lifecycle
from drivers.world.world import SimWorld
from vision.poses import invert, pose_difference

ROTATION_DEG_S = 90.0  # the wrist turns this fast while the TCP moves
SETTLE_S = 0.05  # per motion, to start and stop


class SimRobot(Lifecycle):
    """A simulated arm. ``workspace`` is ``(min_xyz, max_xyz)`` in mm for the TCP.

    The lifecycle of :mod:`drivers.lifecycle`; ``stop()`` and ``time_s()`` (the world's clock) work at any time.
    """

    name = "sim-robot"
    device_kind = "robot"

    def __init__(
        self,
        world: SimWorld,
        workspace: tuple,
        max_speed_mm_s: float = 500.0,
        time_scale: float = 0.0,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not time_scale >= 0.0:
            raise ValueError(f"time_scale must be 0 or more (wall seconds a simulated second), got {time_scale}")
        self.world = world
        self.time_scale = float(time_scale)
        self._sleep = sleep
        self.lo = np.asarray(workspace[0], float)
        self.hi = np.asarray(workspace[1], float)
        self.max_speed_mm_s = float(max_speed_mm_s)
        self.moves = 0
        self.stopped = False
        self.outputs: dict[int, bool] = {}
        self.log: list[str] = []
        #: called after every motion with (TCP position before, after, duration s): the sim extruder lays its bead
        self.motion_listeners: list = []

    # -- lifecycle -------------------------------------------------------------------------------
    def _connect(self) -> None:
        self.log.append("connect")

    def _close(self) -> None:
        self.log.append("close")

    # -- motion ----------------------------------------------------------------------------------
    def move_linear(self, T_base_tcp: np.ndarray, speed_mm_s: float, tool: str | None = None) -> None:
        self._move(T_base_tcp, speed_mm_s, "movel", tool)

    def move_joint(self, T_base_tcp: np.ndarray, speed_mm_s: float, tool: str | None = None) -> None:
        self._move(T_base_tcp, speed_mm_s, "movej", tool)

    def _move(self, T_base_tcp: np.ndarray, speed_mm_s: float, kind: str, tool: str | None) -> None:
        self._require()
        if tool is not None and tool != self.world.active_tool:
            raise MotionRefused(
                f"the move is for tool {tool!r} but {self.world.active_tool!r} is on the flange", self.name, T_base_tcp
            )
        T = np.asarray(T_base_tcp, float)
        self.moves += 1
        fault = self.world.faults.pending("robot_disconnect", self.moves)
        if fault is not None:
            fault.fired = True
            self.connected = False
            self.log.append(f"fault robot_disconnect at motion {self.moves}")
            raise ConnectionLost(f"connection to the robot dropped (motion {self.moves})", self.name)
        if not (0 < speed_mm_s <= self.max_speed_mm_s):
            raise MotionRefused(f"speed {speed_mm_s} mm/s is outside (0, {self.max_speed_mm_s}]", self.name, T)
        p = T[:3, 3]
        if np.any(p < self.lo - 1e-6) or np.any(p > self.hi + 1e-6):
            raise MotionRefused(
                f"TCP target {np.round(p, 1).tolist()} is outside the workspace {self.lo.tolist()}..{self.hi.tolist()}",
                self.name,
                T,
            )
        self.stopped = False
        here = self.world.T_base_tcp()
        dist, angle = pose_difference(here, T)
        duration = SETTLE_S + max(dist / speed_mm_s, angle / ROTATION_DEG_S)
        if self.time_scale > 0.0:
            self._sleep(duration * self.time_scale)  # interrupted (a stop), the arm has not left
        self.world.clock_s += duration
        self._maybe_drop(here, T)
        self.world.move_flange(T @ invert(self.world.tool().T_flange_tcp))
        for listener in self.motion_listeners:
            listener(here[:3, 3].copy(), T[:3, 3].copy(), duration)
        self.log.append(f"{kind} {np.round(p, 2).tolist()} v={speed_mm_s:g}")

    def _maybe_drop(self, here: np.ndarray, there: np.ndarray) -> None:
        """The ``drop_part`` fault: the part falls off halfway along a transfer move (> 100 mm)."""
        w = self.world
        if w.attached is None:
            return
        fault = w.faults.pending("drop_part", w.part_number)
        if fault is not None and np.linalg.norm(there[:2, 3] - here[:2, 3]) > 100.0:
            fault.fired = True
            half = there.copy()
            half[:3, 3] = (here[:3, 3] + there[:3, 3]) / 2
            w.move_flange(half @ invert(w.tool().T_flange_tcp))
            w.drop()

    def tcp_pose(self) -> np.ndarray:
        self._require()
        return self.world.T_base_tcp()

    def set_tool(self, name: str, T_flange_tcp: np.ndarray) -> None:
        """Declare the tool; in the sim this also puts that tool on the flange (a tool change)."""
        self._require()
        if name not in self.world.tools:
            raise MotionRefused(f"no tool {name!r} in the cell (tools: {sorted(self.world.tools)})", self.name)
        if self.world.attached is not None and name != self.world.active_tool:
            raise MotionRefused("cannot change tools while holding a part", self.name)
        self.world.active_tool = name
        self.world.version += 1
        self.log.append(f"tool {name}")

    # -- I/O -------------------------------------------------------------------------------------
    def set_digital_output(self, channel: int, on: bool) -> None:
        self._require()
        self.outputs[channel] = bool(on)
        tool = self.world.tool()
        if channel == tool.vacuum_output:
            if on:
                self.world.grip()
            else:
                self.world.release()
        self.world.clock_s += 0.02
        self.log.append(f"do {channel}={int(bool(on))}")

    def digital_input(self, channel: int) -> bool:
        self._require()
        tool = self.world.tool()
        if channel == tool.vacuum_input:
            return self.world.attached is not None
        return False

    def stop(self) -> None:
        # motions here finish before they return, so there is never one to interrupt
        self.stopped = True
        self.log.append("stop")

    def time_s(self) -> float:
        return self.world.clock_s
