"""The safety guard: every motion is checked here before it reaches any robot driver.

:class:`GuardedRobot` wraps a :class:`~drivers.protocols.Robot` and refuses, with ``MotionRefused``
naming the limit, a move whose target leaves the cell's workspace box, whose speed is above the cell's
limit, or that assumes another tool (or another TCP) than the one declared on the flange. It scales
every speed by ``speed_scale`` (0-1, for first runs). The wrapped driver sees only checked commands.

The limits are plain values (the cell wires them from the cell profile), so the guard works the same
for the sim, an air run and a production run. The guard has the lifecycle of :mod:`drivers.lifecycle`
itself (its ``connect()`` / ``close()`` connect and close the driver): nothing reaches the driver before
``connect()`` or after ``close()``.
"""

from __future__ import annotations

import numpy as np

from drivers.errors import MotionRefused
from drivers.lifecycle import Lifecycle
from drivers.protocols import Robot
from vision.poses import is_rigid, pose_difference


def workspace_problem(p, lo, hi) -> str | None:
    """Where the point ``p`` (mm) leaves the box ``lo``..``hi`` (``"x = 705.0 mm is below the minimum 800"``, the
    first axis out), or None inside it. The one test of the workspace: the guard's before every move, and the
    preflight's (:mod:`states.preflight`) before a run starts."""
    for axis, v, a, b in zip("xyz", p, lo, hi, strict=True):
        if v < a - 1e-6 or v > b + 1e-6:
            side = f"below the minimum {a:g}" if v < a else f"above the maximum {b:g}"
            return f"{axis} = {v:.1f} mm is {side}"
    return None


class GuardedRobot(Lifecycle):
    """A robot whose every move is checked against the cell's limits first.

    Parameters
    ----------
    robot
        The driver.
    workspace_min, workspace_max
        The box (mm, base frame) the TCP must stay in.
    max_speed_mm_s
        No move is commanded faster (before scaling).
    speed_scale
        Factor in (0, 1] applied to every speed sent.
    tools
        Name -> ``T_flange_tcp`` of the cell's tools; ``set_tool`` of another tool, or of a known one
        with another TCP, is refused. ``None`` accepts any tool.
    """

    device_kind = "robot"

    def __init__(
        self,
        robot: Robot,
        workspace_min,
        workspace_max,
        max_speed_mm_s: float,
        speed_scale: float = 1.0,
        tools: dict[str, np.ndarray] | None = None,
    ) -> None:
        if not (0.0 < speed_scale <= 1.0):
            raise ValueError(f"speed scale {speed_scale} must be in (0, 1]")
        self.robot = robot
        self.name = robot.name
        self.lo = np.asarray(workspace_min, float)
        self.hi = np.asarray(workspace_max, float)
        self.max_speed_mm_s = float(max_speed_mm_s)
        self.speed_scale = float(speed_scale)
        self.tools = None if tools is None else {k: np.asarray(v, float) for k, v in tools.items()}
        self.active_tool: str | None = None
        self.T_flange_tcp: np.ndarray | None = None

    def __getattr__(self, attr: str):
        # driver extras (ping, unlock, joints_deg, has_digital_io...) pass through
        return getattr(self.robot, attr)

    # -- lifecycle: a new connection knows no tool until one is declared --------------------------
    def _connect(self) -> None:
        self.active_tool, self.T_flange_tcp = None, None
        self.robot.connect()

    def _close(self) -> None:
        self.robot.close()

    # -- checks -----------------------------------------------------------------------------------
    def check_move(self, T_base_tcp: np.ndarray, speed_mm_s: float, tool: str | None) -> np.ndarray:
        """The checked target; raises ``MotionRefused`` naming the limit it breaks."""
        self._require()
        T = np.asarray(T_base_tcp, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not is_rigid(T):
            raise MotionRefused("the target is not a rigid 4x4 pose", self.name, T if T.shape == (4, 4) else None)
        if not (np.isfinite(speed_mm_s) and speed_mm_s > 0):
            raise MotionRefused(f"speed {speed_mm_s} mm/s must be positive", self.name, T)
        if speed_mm_s > self.max_speed_mm_s + 1e-9:
            raise MotionRefused(
                f"speed {speed_mm_s:g} mm/s is above the cell's limit of {self.max_speed_mm_s:g} mm/s", self.name, T
            )
        p = T[:3, 3]
        outside = workspace_problem(p, self.lo, self.hi)
        if outside is not None:
            raise MotionRefused(f"TCP target {np.round(p, 1).tolist()} leaves the workspace: {outside}", self.name, T)
        if self.active_tool is None:
            raise MotionRefused("no tool declared on this connection: set_tool first (TCP unknown)", self.name, T)
        if tool is not None and tool != self.active_tool:
            raise MotionRefused(
                f"the move is for tool {tool!r} but {self.active_tool!r} is declared on the flange", self.name, T
            )
        return T

    # -- motion -----------------------------------------------------------------------------------
    def move_linear(self, T_base_tcp: np.ndarray, speed_mm_s: float, tool: str | None = None) -> None:
        T = self.check_move(T_base_tcp, speed_mm_s, tool)
        self.robot.move_linear(T, speed_mm_s * self.speed_scale, tool=tool)

    def move_joint(self, T_base_tcp: np.ndarray, speed_mm_s: float, tool: str | None = None) -> None:
        T = self.check_move(T_base_tcp, speed_mm_s, tool)
        self.robot.move_joint(T, speed_mm_s * self.speed_scale, tool=tool)

    def set_tool(self, name: str, T_flange_tcp: np.ndarray) -> None:
        self._require()
        T = np.asarray(T_flange_tcp, float)
        if self.tools is not None:
            if name not in self.tools:
                raise MotionRefused(f"tool {name!r} is not a tool of the cell ({sorted(self.tools)})", self.name)
            dist, angle = pose_difference(self.tools[name], T)
            if dist > 1e-3 or angle > 1e-3:
                raise MotionRefused(
                    f"the TCP given for tool {name!r} is {dist:.3f} mm / {angle:.3f} deg off the cell profile's",
                    self.name,
                )
        self.robot.set_tool(name, T)
        self.active_tool, self.T_flange_tcp = name, T.copy()

    def tcp_pose(self) -> np.ndarray:
        self._require()
        return self.robot.tcp_pose()

    def set_digital_output(self, channel: int, on: bool) -> None:
        self._require()
        self.robot.set_digital_output(channel, on)

    def digital_input(self, channel: int) -> bool:
        self._require()
        return self.robot.digital_input(channel)

    def stop(self) -> None:
        self.robot.stop()

    def time_s(self) -> float:
        return self.robot.time_s()
