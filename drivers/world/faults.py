"""Faults injected into the simulated cell, for tests and rehearsals.

Written on the command line as ``--fault NAME[=VALUE][@N]`` (repeatable). ``@N`` is the N-th part
(1-based: the part whose grasp is attempted N-th) or, for ``robot_disconnect``, the N-th motion:

- ``missed_detection[=COUNT][@N]``: while part N is looked for, COUNT captures (default 99) see no parts
  (captures that would see parts: a view of the chessboard alone is not one of them);
- ``no_grip[=COUNT][@N]``: COUNT grasp attempts of part N (default 2) get no vacuum;
- ``drop_part[@N]``: part N drops from the gripper on its way to the assembly;
- ``robot_disconnect[@N]``: the connection to the robot drops at motion N (default 10).

In a printing cell ``@N`` is the N-th extruding move (default 100):

- ``bed_shift[=MM][@N]``: the bed, and everything on it, moves MM (default 3) along base x after move N;
  ``bed_shift=DX,DY,DEG[@N]``: it moves DX, DY (mm, base x and y) and turns DEG (degrees, counter-clockwise
  about base z through the bed's centre) after move N;
- ``under_extrusion[=FRACTION][@N]``: from move N on, FRACTION (default 0.5) of the filament fed is missing;
- ``extruder_disconnect[@N]``: the link to the extruder board drops at move N;
- ``thermal_runaway[@N]``: the board halts with a thermal runaway at move N.

A fault fires once. A run resumed from its checkpoint is the recovery: no injected fault fires in it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from vision.errors import CellError

KNOWN = {
    "missed_detection": 99,
    "no_grip": 2,
    "drop_part": 1,
    "robot_disconnect": 1,
    "bed_shift": 3,
    "under_extrusion": 0.5,
    "extruder_disconnect": 1,
    "thermal_runaway": 1,
}
DEFAULT_AT = {
    "missed_detection": 1,
    "no_grip": 1,
    "drop_part": 1,
    "robot_disconnect": 10,
    "bed_shift": 100,
    "under_extrusion": 100,
    "extruder_disconnect": 100,
    "thermal_runaway": 100,
}
#: The faults whose VALUE is a COUNT (of captures, of grasp attempts): a whole number from 1.
COUNTED = ("missed_detection", "no_grip")
_RX = re.compile(r"^(?P<name>[a-z_]+)(?:=(?P<value>[0-9]+(?:\.[0-9]+)?))?(?:@(?P<at>[0-9]+))?$")
_NUM = r"[+-]?[0-9]+(?:\.[0-9]+)?"
#: ``bed_shift=DX,DY,DEG[@N]``: a move and a turn of the bed
_RX_BED = re.compile(rf"^bed_shift=(?P<dx>{_NUM}),(?P<dy>{_NUM}),(?P<deg>{_NUM})(?:@(?P<at>[0-9]+))?$")


class FaultSpecError(CellError):
    """A ``--fault`` that cannot be parsed."""


@dataclass
class Fault:
    """One fault; ``value`` is a number, or for ``bed_shift=DX,DY,DEG`` the tuple (dx mm, dy mm, deg)."""

    name: str
    value: float | tuple[float, float, float]
    at: int
    fired: bool = False

    def spec(self) -> str:
        if isinstance(self.value, tuple):
            return f"{self.name}={','.join(f'{v:g}' for v in self.value)}@{self.at}"
        return f"{self.name}={self.value:g}@{self.at}"


@dataclass
class FaultPlan:
    """The faults of a run, and what has fired so far."""

    faults: list[Fault] = field(default_factory=list)

    @classmethod
    def parse(cls, specs: list[str] | None) -> FaultPlan:
        out = []
        for spec in specs or []:
            mb = _RX_BED.match(spec.strip())
            if mb:
                at = int(mb["at"]) if mb["at"] else DEFAULT_AT["bed_shift"]
                if at < 1:
                    raise FaultSpecError(f"--fault {spec!r}: @N counts from 1")
                out.append(Fault("bed_shift", (float(mb["dx"]), float(mb["dy"]), float(mb["deg"])), at))
                continue
            m = _RX.match(spec.strip())
            if not m or m["name"] not in KNOWN:
                raise FaultSpecError(
                    f"--fault {spec!r}: expected NAME[=VALUE][@N] with NAME one of {', '.join(sorted(KNOWN))}"
                )
            name = m["name"]
            value = float(m["value"]) if m["value"] else KNOWN[name]
            if name in COUNTED and (value < 1 or value != int(value)):
                raise FaultSpecError(f"--fault {spec!r}: {name}'s COUNT is a whole number from 1")
            if name == "under_extrusion" and not 0 < value < 1:
                raise FaultSpecError(f"--fault {spec!r}: under_extrusion is the FRACTION missing, between 0 and 1")
            at = int(m["at"]) if m["at"] else DEFAULT_AT[name]
            if at < 1:
                raise FaultSpecError(f"--fault {spec!r}: @N counts from 1")
            out.append(Fault(name, value, at))
        return cls(out)

    def pending(self, name: str, at: int) -> Fault | None:
        for f in self.faults:
            if f.name == name and f.at == at and not f.fired:
                return f
        return None

    def to_json(self) -> list[dict]:
        def value(v):
            return list(v) if isinstance(v, tuple) else v

        return [{"name": f.name, "value": value(f.value), "at": f.at, "fired": f.fired} for f in self.faults]

    @classmethod
    def from_json(cls, data: list[dict]) -> FaultPlan:
        def value(v):
            return tuple(float(x) for x in v) if isinstance(v, list | tuple) else float(v)

        return cls([Fault(d["name"], value(d["value"]), int(d["at"]), bool(d["fired"])) for d in data])
