"""The simulated cell's world: parts on tables, the chessboard, the robot's pose and the tool it holds.

Everything here is ground truth and stays in the sim. The controller sees it only through the sim
drivers (:mod:`drivers.sim.robot`, :mod:`drivers.sim.camera`), as it would see a real cell.

Physics is kept to what pick and place needs: a vacuum tool picks the highest part whose top face
lies under all its suction cups (within the tool's compliance), the part then moves rigidly with the
flange, and on release it settles onto whatever is below it (other parts or the table), keeping its
position and yaw, so a sloppy pick gives a sloppy place.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from drivers.world.bed import PrintBed
from drivers.world.faults import FaultPlan
from drivers.world.scene import Box, Chessboard, Scene
from drivers.world.tape import SimTape
from drivers.world.textile import TextileScene
from vision.poses import invert, pose_from_xyzrpy, transform_points, yaw_deg

#: How far (mm) a cup may be above a top face and still grip, and how far the tool's spring gives.
GRIP_ABOVE_MM = 1.5
GRIP_COMPLIANCE_MM = 8.0


@dataclass
class SimTool:
    """A tool as the sim knows it: its real TCP, cups and the I/O channels wired to it."""

    name: str
    T_flange_tcp: np.ndarray
    cups_mm: list[tuple[float, float]]
    vacuum_output: int | None
    vacuum_input: int | None


@dataclass
class Release:
    """A part released by the gripper: which, where it settled, at what sim time."""

    part: str
    T_base_part: np.ndarray
    time_s: float


@dataclass
class SimWorld:
    """The state of the simulated cell (see the module docstring)."""

    scene: Scene
    tools: dict[str, SimTool]
    T_flange_cam: np.ndarray  # the camera's real mounting on the flange
    T_base_flange: np.ndarray
    active_tool: str
    attached: int | None = None  # index into scene.boxes
    T_flange_part: np.ndarray | None = None
    clock_s: float = 0.0
    version: int = 0  # bumped whenever what the camera would see changes
    grasps: int = 0  # parts gripped so far
    releases: list[Release] = field(default_factory=list)
    faults: FaultPlan = field(default_factory=FaultPlan)
    log: list[str] = field(default_factory=list)
    bed: PrintBed | None = None  # a printing cell's bed, and what has been printed on it
    textile: TextileScene | None = None  # an inspection cell's draped parts
    tapes: list[SimTape] = field(default_factory=list)  # laid tapes a profiler scans

    # -- queries ----------------------------------------------------------------------------------
    @property
    def part_number(self) -> int:
        """1-based number of the part being worked on: the next to be gripped, or the one held."""
        return self.grasps + (0 if self.attached is not None else 1)

    def tool(self) -> SimTool:
        return self.tools[self.active_tool]

    def T_base_tcp(self) -> np.ndarray:
        return self.T_base_flange @ self.tool().T_flange_tcp

    def T_base_cam(self) -> np.ndarray:
        return self.T_base_flange @ self.T_flange_cam

    def parts(self) -> list[int]:
        """Indices of the boxes that are parts (not fixtures)."""
        return [i for i, b in enumerate(self.scene.boxes) if not b.name.startswith("fixture")]

    def box_pose(self, i: int) -> np.ndarray:
        if i == self.attached and self.T_flange_part is not None:
            return self.T_base_flange @ self.T_flange_part
        return self.scene.boxes[i].T_base_box

    # -- changes ----------------------------------------------------------------------------------
    def move_flange(self, T_base_flange: np.ndarray) -> None:
        self.T_base_flange = np.asarray(T_base_flange, float).copy()
        if self.attached is not None:
            self.scene.boxes[self.attached].T_base_box = self.T_base_flange @ self.T_flange_part
        self.version += 1

    def grip(self) -> bool:
        """Vacuum on: attach the highest part under every cup; returns whether one was gripped."""
        if self.attached is not None:
            return True
        fault = self.faults.pending("no_grip", self.part_number)
        if fault is not None:
            fault.value -= 1
            if fault.value <= 0:
                fault.fired = True
            self.log.append(f"fault no_grip: part {self.part_number} not gripped")
            return False
        T_tcp = self.T_base_tcp()
        cups = transform_points(T_tcp, np.array([[x, y, 0.0] for x, y in self.tool().cups_mm]))
        cup_z = float(T_tcp[2, 3])
        best, best_z = None, -np.inf
        for i in self.parts():
            b = self.scene.boxes[i]
            local = transform_points(invert(b.T_base_box), cups)
            L, W, _ = b.size
            top = float(b.top_center()[2])
            if not (top - GRIP_COMPLIANCE_MM <= cup_z <= top + GRIP_ABOVE_MM):
                continue
            if np.all(np.abs(local[:, 0]) <= L / 2) and np.all(np.abs(local[:, 1]) <= W / 2) and top > best_z:
                best, best_z = i, top
        if best is None:
            return False
        self.attached = best
        self.T_flange_part = invert(self.T_base_flange) @ self.scene.boxes[best].T_base_box
        self.grasps += 1
        self.version += 1
        return True

    def release(self) -> None:
        """Vacuum off: the held part settles onto what is below it."""
        if self.attached is None:
            return
        i = self.attached
        self.attached = None
        self.T_flange_part = None
        self._settle(i)
        self.releases.append(Release(self.scene.boxes[i].name, self.scene.boxes[i].T_base_box.copy(), self.clock_s))
        self.version += 1

    def drop(self) -> None:
        """The held part falls off the gripper (a fault): it lands below where it is."""
        if self.attached is not None:
            name = self.scene.boxes[self.attached].name
            self.release()
            self.releases.pop()
            self.log.append(f"fault drop_part: {name} dropped")

    def _settle(self, i: int) -> None:
        b = self.scene.boxes[i]
        T = b.T_base_box
        fp = b.footprint()
        support = self.scene.table_z
        for j, other in enumerate(self.scene.boxes):
            if j == i:
                continue
            top = float(other.top_center()[2])
            if top > T[2, 3] + b.size[2]:  # above this part's top: not under it
                continue
            kind, region = cv2.rotatedRectangleIntersection(fp, other.footprint())
            if kind != cv2.INTERSECT_NONE and region is not None and cv2.contourArea(region) > 1.0:
                support = max(support, top)
        b.T_base_box = pose_from_xyzrpy([T[0, 3], T[1, 3], support, 0.0, 0.0, yaw_deg(T)])

    # -- persistence (a resumed dry run continues in the same world) --------------------------------
    def to_json(self) -> dict:
        return {
            "boxes": [
                {
                    "name": b.name,
                    "material": b.material,
                    "size": list(b.size),
                    "T": b.T_base_box.tolist(),
                    "color": list(b.color),
                }
                for b in self.scene.boxes
            ],
            "table_z": self.scene.table_z,
            "chessboard": None
            if self.scene.chessboard is None
            else {
                "pattern": list(self.scene.chessboard.pattern),
                "square_mm": self.scene.chessboard.square_mm,
                "T": self.scene.chessboard.T_base_board.tolist(),
                "thickness_mm": self.scene.chessboard.thickness_mm,
                "margin_mm": self.scene.chessboard.margin_mm,
            },
            "tools": {
                n: {
                    "T_flange_tcp": t.T_flange_tcp.tolist(),
                    "cups_mm": [list(c) for c in t.cups_mm],
                    "vacuum_output": t.vacuum_output,
                    "vacuum_input": t.vacuum_input,
                }
                for n, t in self.tools.items()
            },
            "T_flange_cam": self.T_flange_cam.tolist(),
            "T_base_flange": self.T_base_flange.tolist(),
            "active_tool": self.active_tool,
            "attached": self.attached,
            "T_flange_part": None if self.T_flange_part is None else self.T_flange_part.tolist(),
            "clock_s": self.clock_s,
            "grasps": self.grasps,
            "releases": [{"part": r.part, "T": r.T_base_part.tolist(), "time_s": r.time_s} for r in self.releases],
            "faults": self.faults.to_json(),
            "bed": None if self.bed is None else self.bed.to_json(),
            "textile": None if self.textile is None else self.textile.to_json(),
            "tapes": [t.to_json() for t in self.tapes],
        }

    @classmethod
    def from_json(cls, d: dict) -> SimWorld:
        boxes = [
            Box(tuple(b["size"]), np.array(b["T"]), tuple(b["color"]), b["material"], b["name"]) for b in d["boxes"]
        ]
        cb = d.get("chessboard")
        board = (
            None
            if cb is None
            else Chessboard(
                tuple(cb["pattern"]), cb["square_mm"], np.array(cb["T"]), cb["margin_mm"], cb["thickness_mm"]
            )
        )
        tools = {
            n: SimTool(
                n, np.array(t["T_flange_tcp"]), [tuple(c) for c in t["cups_mm"]], t["vacuum_output"], t["vacuum_input"]
            )
            for n, t in d["tools"].items()
        }
        return cls(
            scene=Scene(boxes=boxes, chessboard=board, table_z=d["table_z"]),
            tools=tools,
            T_flange_cam=np.array(d["T_flange_cam"]),
            T_base_flange=np.array(d["T_base_flange"]),
            active_tool=d["active_tool"],
            attached=d["attached"],
            T_flange_part=None if d["T_flange_part"] is None else np.array(d["T_flange_part"]),
            clock_s=d["clock_s"],
            grasps=d["grasps"],
            releases=[Release(r["part"], np.array(r["T"]), r["time_s"]) for r in d["releases"]],
            faults=FaultPlan.from_json(d["faults"]),
            bed=None if d.get("bed") is None else PrintBed.from_json(d["bed"]),
            textile=None if d.get("textile") is None else TextileScene.from_json(d["textile"]),
            tapes=[SimTape.from_json(t) for t in d.get("tapes", [])],
        )
