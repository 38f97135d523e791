"""The simulated extruder board: the :class:`~drivers.protocols.Extruder` protocol over a :class:`PrintBed`.

The heater is first-order (with thermal runaway as a fault); the filament the host commands is deposited
while the robot moves (:meth:`SimExtruder.motion`, a motion listener of the sim robot). Its time is the
world's clock (a wait for the nozzle's temperature advances it); its lifecycle that of :mod:`drivers.lifecycle`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drivers.errors import DeviceHalted, DriverError, DriverTimeout
from drivers.lifecycle import Lifecycle
from drivers.world.bed import PrintBed
from drivers.world.world import SimWorld


@dataclass
class SimExtruder(Lifecycle):
    """The simulated extruder board: heater and feed, depositing on a :class:`PrintBed` as the robot moves.

    ``feed(e_mm, feedrate)`` queues filament; the next robot motion lays it along its path. Faults (of the
    ``world``'s plan): ``thermal_runaway`` (the heater halts the board), ``extruder_disconnect`` (the link
    drops), and ``under_extrusion`` (only a fraction of what is commanded comes out). ``safe_off()`` works at
    any time.
    """

    bed: PrintBed
    world: SimWorld  # its clock is the extruder's; heating advances it
    min_extrude_c: float = 170.0
    heat_tau_s: float = 20.0
    ambient_c: float = 22.0
    name: str = "sim-extruder"
    temperature_c: float = 22.0
    target_c: float = 0.0
    pending_mm: float = 0.0
    fed_mm: float = 0.0
    under_extrusion: float = 0.0  # fraction missing
    halted: str | None = None
    line: int = 0
    moves: int = 0  # extruding moves so far (faults count them)
    log: list[str] = field(default_factory=list)

    device_kind = "extruder"

    # -- the Extruder protocol ----------------------------------------------------------------------
    def set_temperature(self, target_c: float, wait: bool = False, timeout_s: float = 600.0, progress=None) -> None:
        self._require()
        self.target_c = float(target_c)
        self.log.append(f"target {target_c:g} C")
        if not wait:
            return
        waited_s = 0.0  # of the world's clock, in steps of 1 s
        while abs(self.temperature_c - self.target_c) > 1.0 and self.target_c > 0:
            if waited_s >= timeout_s:
                raise DriverTimeout(
                    f"nozzle at {self.temperature_c:.1f} C, target {self.target_c:.0f} C after {timeout_s:g} s",
                    self.name,
                )
            self.heat_for(1.0)
            waited_s += 1.0
            self.world.clock_s += 1.0
            if progress is not None:
                progress(self.temperature_c, self.target_c)
        self.temperature_c = self.target_c if self.target_c > 0 else self.temperature_c

    def temperature(self) -> tuple[float, float]:
        self._require()
        return self.temperature_c, self.target_c

    def feed(self, length_mm: float, feedrate_mm_s: float) -> None:
        self._require()
        if not (np.isfinite(length_mm) and length_mm >= 0 and feedrate_mm_s > 0):
            raise DriverError(f"feed of {length_mm} mm at {feedrate_mm_s} mm/s refused", self.name)
        if self.temperature_c < self.min_extrude_c:
            raise DriverError(
                f"cold extrusion prevented: the nozzle is at {self.temperature_c:.0f} C "
                f"(minimum {self.min_extrude_c:g} C)",
                self.name,
            )
        self.pending_mm += float(length_mm)

    def wait_idle(self, timeout_s: float = 120.0) -> None:
        self._require()

    def safe_off(self) -> None:
        self.target_c = 0.0
        self.pending_mm = 0.0
        self.log.append("safe off: heater off, feed stopped")

    def _faults(self) -> None:
        for f in self.world.faults.faults:
            if f.fired or f.at != self.moves:
                continue
            if f.name == "bed_shift":
                continue  # after the move's bead is laid: see motion()
            if f.name == "under_extrusion":
                f.fired = True
                self.under_extrusion = f.value
            elif f.name == "extruder_disconnect":
                f.fired = True
                self.connected = False
                self.pending_mm = 0.0
            elif f.name == "thermal_runaway":
                f.fired = True
                self.halted = "Thermal Runaway, system stopped! Heater_ID: 0"
                self.target_c = 0.0
                self.pending_mm = 0.0

    def _require(self) -> None:
        if self.halted:
            raise DeviceHalted(f"the extruder board halted: {self.halted}", self.name)
        super()._require()

    def heat_for(self, seconds: float) -> None:
        """Let ``seconds`` of simulated time pass for the heater."""
        goal = self.target_c if self.target_c > 0 else self.ambient_c
        self.temperature_c = goal + (self.temperature_c - goal) * float(np.exp(-seconds / self.heat_tau_s))

    def motion(self, p0_base: np.ndarray, p1_base: np.ndarray, duration_s: float) -> None:
        """The robot moved the nozzle from p0 to p1: lay what was queued (if hot enough)."""
        self.heat_for(duration_s)
        if self.pending_mm <= 0:
            return
        self.moves += 1
        self._faults()
        feed = self.pending_mm * (1.0 - self.under_extrusion)
        self.pending_mm = 0.0
        if self.temperature_c < self.min_extrude_c:
            self.log.append("cold extrusion prevented")
            return
        self.fed_mm += feed
        self.bed.deposit(np.asarray(p0_base, float), np.asarray(p1_base, float), feed, self.line, self.moves)
        for f in self.world.faults.faults:
            if f.name == "bed_shift" and not f.fired and f.at == self.moves:
                f.fired = True
                self.bed.shift(f.value)  # the bed, and everything on it, moves along base x
