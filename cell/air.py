"""Air runs: a real device acting in the simulated world (the real arm moves, the world stays simulated).

:class:`AirRobot` moves the real robot and has the simulated flange follow the pose it reports, so the sim
camera renders from where the real arm is; :class:`AirExtruder` commands the real board and has the sim
deposit what it was commanded to feed. Both connect and close their two halves together, with the one
lifecycle of :mod:`drivers.lifecycle`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from drivers.lifecycle import Lifecycle
from drivers.protocols import Extruder, Robot
from drivers.sim.extruder import SimExtruder
from drivers.sim.robot import SimRobot
from vision.poses import invert


class _Mirrored(Lifecycle):
    """A real device and its simulated twin, connected and closed together (the real one first)."""

    def __init__(self, real, sim, name: str) -> None:
        self.real, self.sim, self.name = real, sim, name

    def _connect(self) -> None:
        self.real.connect()
        self.sim.connect()

    def _close(self) -> None:
        try:
            self.real.close()
        finally:
            self.sim.close()


class AirRobot(_Mirrored):
    """A real robot moving through a simulated world (an air run).

    Motion, tool and pose go to the real robot; after each motion the simulated world follows the pose
    the real robot reports, so the sim camera renders from where the real arm is. Digital I/O (the
    vacuum) stays in the sim: nothing is gripped on the real cell. ``connect()`` / ``close()`` connect and
    close both; ``stop()`` and ``time_s()`` (the sim's clock) work at any time.
    """

    device_kind = "robot"

    def __init__(self, real: Robot, sim: SimRobot) -> None:
        super().__init__(real, sim, f"{real.name} (air run)")

    def __getattr__(self, attr: str):
        return getattr(self.real, attr)

    def follow(self) -> np.ndarray:
        """Put the simulated flange where the real robot's is; returns the real TCP pose."""
        self._require()
        T = self.real.tcp_pose()
        w = self.sim.world
        w.move_flange(T @ invert(w.tool().T_flange_tcp))
        return T

    def move_linear(self, T_base_tcp: np.ndarray, speed_mm_s: float, tool: str | None = None) -> None:
        self._require()
        self.real.move_linear(T_base_tcp, speed_mm_s, tool=tool)
        self.sim.move_linear(self.real.tcp_pose(), speed_mm_s, tool=tool)

    def move_joint(self, T_base_tcp: np.ndarray, speed_mm_s: float, tool: str | None = None) -> None:
        self._require()
        self.real.move_joint(T_base_tcp, speed_mm_s, tool=tool)
        self.sim.move_joint(self.real.tcp_pose(), speed_mm_s, tool=tool)

    def tcp_pose(self) -> np.ndarray:
        self._require()
        return self.real.tcp_pose()

    def set_tool(self, name: str, T_flange_tcp: np.ndarray) -> None:
        self._require()
        self.real.set_tool(name, T_flange_tcp)
        self.sim.set_tool(name, T_flange_tcp)

    def set_digital_output(self, channel: int, on: bool) -> None:
        self._require()
        self.sim.set_digital_output(channel, on)

    def digital_input(self, channel: int) -> bool:
        self._require()
        return self.sim.digital_input(channel)

    def stop(self) -> None:
        try:
            self.real.stop()
        finally:
            self.sim.stop()

    def time_s(self) -> float:
        return self.sim.time_s()


class AirExtruder(_Mirrored):
    """A real extruder board feeding into a simulated world: the real board is commanded, and the sim
    deposits what it was commanded to feed (so the map sees the commanded print). ``connect()`` / ``close()``
    connect and close both; ``safe_off()`` works at any time."""

    device_kind = "extruder"

    def __init__(self, real: Extruder, sim: SimExtruder) -> None:
        super().__init__(real, sim, f"{real.name} (sim world)")

    def set_temperature(
        self,
        target_c: float,
        wait: bool = False,
        timeout_s: float = 600.0,
        progress: Callable[[float, float], None] | None = None,
    ) -> None:
        self._require()
        self.real.set_temperature(target_c, wait=wait, timeout_s=timeout_s, progress=progress)
        self.sim.target_c = self.sim.temperature_c = float(target_c)

    def temperature(self) -> tuple[float, float]:
        self._require()
        return self.real.temperature()

    def feed(self, length_mm: float, feedrate_mm_s: float) -> None:
        self._require()
        self.real.feed(length_mm, feedrate_mm_s)
        self.sim.pending_mm += float(length_mm)

    def wait_idle(self, timeout_s: float = 120.0) -> None:
        self._require()
        self.real.wait_idle(timeout_s)

    def safe_off(self) -> None:
        try:
            self.real.safe_off()
        finally:
            self.sim.safe_off()
