"""The simulated cell's world: parts on tables, the chessboard, the robot's pose and the tool it holds.

Everything here is ground truth and stays in the sim. The controller sees it only through the sim
drivers (:mod:`drivers.sim.robot`, :mod:`drivers.sim.camera`), as it would see a real cell.

Physics is kept to what pick and place needs: a vacuum tool picks the highest part whose top face
lies under all its suction cups (within the tool's compliance), the part then moves rigidly with the
flange, and on release it settles onto whatever is below it, keeping its position and yaw, so a sloppy
pick gives a sloppy place. Settling (:meth:`SimWorld.release`), on the surfaces under the part's bottom
face (the table, the tops of the parts under its footprint, tilted or not, sampled every
:data:`SAMPLE_MM`):

- it drops straight down until its bottom face touches the highest of them; every surface within
  :data:`CONTACT_MM` of that height bears it, so a part bridging several parts of one height lies flat;
- when its centre of mass is not over the convex hull of what bears it (a gap under it, a support on one
  side only) it tips over the supporting edge, turning about it until its bottom face touches the surface
  below (one tipping: a simple model, not a rigid-body simulation);
- released where another part already is (its bottom face more than :data:`COLLISION_MM` below the top of
  a part it overlaps in plan by more than :data:`COLLISION_AREA_MM2`), it has collided with it: the
  collision is recorded (:attr:`SimWorld.collisions`) and the part comes to rest on top of the other. An
  overlap smaller than that is a graze: the part slides past the other's edge.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.transform import Rotation

from drivers.world.bed import PrintBed
from drivers.world.faults import FaultPlan
from drivers.world.scene import Box, Chessboard, Scene
from drivers.world.tape import SimTape
from drivers.world.textile import TextileScene
from vision.poses import invert, pose_from_xyzrpy, transform_points, yaw_deg

#: How far (mm) a cup may be above a top face and still grip, and how far the tool's spring gives.
GRIP_ABOVE_MM = 1.5
GRIP_COMPLIANCE_MM = 8.0
#: A released part's bottom face more than this below the top of a part it overlaps has collided with it, mm
#: (less is the tool's spring pressing the part down onto it) ...
COLLISION_MM = 3.0
#: ... when they overlap in plan by more than this, mm² (less: it grazes the other's edge and slides past).
COLLISION_AREA_MM2 = 100.0
#: Surfaces this close (mm) to the highest under a settling part all bear it.
CONTACT_MM = 0.5
#: Spacing (mm) of the points a settling part's bottom face is sampled at (at most MAX_SAMPLES a side) ...
SAMPLE_MM = 2.0
MAX_SAMPLES = 301
#: ... and of those the tipping is followed with.
TIP_SAMPLE_MM = 5.0
#: A part tips in steps of this (degrees) until its bottom face meets the surface below, then bisects.
TIP_STEP_DEG = 0.5
#: Above every surface of the world, mm: where the sim's vertical rays start.
_SKY_MM = 1.0e5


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
class Collision:
    """A part released into another part: both names, how deep its bottom face was in the other, over how much
    of its footprint, at what sim time."""

    part: str
    other: str
    depth_mm: float
    area_mm2: float
    time_s: float

    def to_json(self) -> dict:
        return {
            "part": self.part,
            "other": self.other,
            "depth_mm": round(self.depth_mm, 4),
            "area_mm2": round(self.area_mm2, 2),
            "time_s": self.time_s,
        }

    @classmethod
    def from_json(cls, d: dict) -> Collision:
        return cls(d["part"], d["other"], float(d["depth_mm"]), float(d["area_mm2"]), float(d["time_s"]))


@dataclass
class SimWorld:
    """The state of the simulated cell (see the module docstring)."""

    scene: Scene
    tools: dict[str, SimTool]
    T_flange_cam: np.ndarray  # the camera's real mounting on the flange (a cell of several: its first camera's)
    T_base_flange: np.ndarray
    active_tool: str
    attached: int | None = None  # index into scene.boxes
    T_flange_part: np.ndarray | None = None
    clock_s: float = 0.0
    version: int = 0  # bumped whenever what the camera would see changes
    grasps: int = 0  # parts gripped so far
    releases: list[Release] = field(default_factory=list)
    collisions: list[Collision] = field(default_factory=list)  # parts released into parts
    faults: FaultPlan = field(default_factory=FaultPlan)
    log: list[str] = field(default_factory=list)
    bed: PrintBed | None = None  # a printing cell's bed, and what has been printed on it
    textile: TextileScene | None = None  # an inspection cell's draped parts
    tapes: list[SimTape] = field(default_factory=list)  # laid tapes a profiler scans
    #: the real mountings on the flange of the cell's other cameras, by name (a fixed one: identity)
    cam_mounts: dict[str, np.ndarray] = field(default_factory=dict)

    # -- queries ----------------------------------------------------------------------------------
    @property
    def part_number(self) -> int:
        """1-based number of the part being worked on: the next to be gripped, or the one held."""
        return self.grasps + (0 if self.attached is not None else 1)

    def tool(self) -> SimTool:
        return self.tools[self.active_tool]

    def T_base_tcp(self) -> np.ndarray:
        return self.T_base_flange @ self.tool().T_flange_tcp

    def T_base_cam(self, camera: str | None = None) -> np.ndarray:
        """Where a camera on the flange is: the first (``camera`` None) or the one of ``cam_mounts`` named."""
        return self.T_base_flange @ (self.T_flange_cam if camera is None else self.cam_mounts[camera])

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
        """Part ``i``, let go, comes to rest on what is under it (see the module docstring)."""
        b = self.scene.boxes[i]
        T = b.T_base_box
        bottom = float(T[2, 3])
        flat = pose_from_xyzrpy([T[0, 3], T[1, 3], bottom, 0.0, 0.0, yaw_deg(T)])
        local = _face_samples(b.size, SAMPLE_MM)
        xy = transform_points(flat, local)[:, :2]
        outline = _outline(b.size, flat)
        support = np.full(len(xy), self.scene.table_z)
        for j in self._near(i, flat):
            other = self.scene.boxes[j]
            z = surface_heights(other, xy)
            into = z > bottom + COLLISION_MM  # NaN (not over it) compares False
            if not into.any():
                support = np.fmax(support, z)
                continue
            area = _overlap_mm2(outline, _outline(other.size, other.T_base_box))
            if area > COLLISION_AREA_MM2:
                depth = float(np.nanmax(z[into]) - bottom)
                self.collisions.append(Collision(b.name, other.name, depth, area, self.clock_s))
                self.log.append(f"collision: {b.name} released {depth:.1f} mm into {other.name}")
            else:
                z[into] = np.nan  # a graze: it slides past the other's edge
            support = np.fmax(support, z)
        rest = float(support.max())
        T_rest = flat.copy()
        T_rest[2, 3] = rest
        tip = _tipping_edge(T_rest[:2, 3], xy[support >= rest - CONTACT_MM])
        if tip is not None:
            pivot, out = tip
            # the samples' hull lies inside what bears the part by up to a sample: find the support's real edge
            steps = np.arange(0.0, 2.0 * SAMPLE_MM, 0.05)
            bears = self.surface_below(i, pivot + steps[:, None] * out, self._near(i, T_rest)) >= rest - CONTACT_MM
            if bears[0]:
                pivot = pivot + steps[len(steps) - 1 if bears.all() else int(np.argmin(bears)) - 1] * out
            T_rest = self._tip(i, T_rest, pivot, out)
        b.T_base_box = T_rest

    def _near(self, i: int, T: np.ndarray) -> list[int]:
        """The boxes other than ``i`` whose footprint may overlap that of box ``i`` at pose ``T``."""
        reach = np.linalg.norm(self.scene.boxes[i].size[:2]) / 2.0
        return [
            j
            for j, other in enumerate(self.scene.boxes)
            if j != i
            and np.linalg.norm(other.T_base_center[:2, 3] - T[:2, 3]) <= reach + np.linalg.norm(other.size) / 2.0 + 1.0
        ]

    def surface_below(self, i: int, xy: np.ndarray, near: list[int] | None = None) -> np.ndarray:
        """The height (N,) of the highest surface at base points ``xy`` (N, 2) other than box ``i``'s: the table,
        or a box's top (or side, for a tilted box) seen from above."""
        near = [j for j in range(len(self.scene.boxes)) if j != i] if near is None else near
        z = np.full(len(xy), self.scene.table_z)
        for j in near:
            z = np.fmax(z, surface_heights(self.scene.boxes[j], xy))
        return z

    def _tip(self, i: int, T_rest: np.ndarray, pivot: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Box ``i`` lying flat at ``T_rest``, its centre of mass beyond the supporting edge through ``pivot`` (2,)
        (``out`` (2,): the unit direction from the edge toward the centre of mass): its pose once turned about
        that edge until its bottom face meets the surface below."""
        b = self.scene.boxes[i]
        local = _face_samples(b.size, TIP_SAMPLE_MM)
        p = transform_points(T_rest, local)
        P = np.array([pivot[0], pivot[1], T_rest[2, 3]])
        near = self._near(i, T_rest)
        # the points beyond the edge, over nothing that bears the part
        free = self.surface_below(i, p[:, :2], near) < T_rest[2, 3] - CONTACT_MM
        beyond = p[((p[:, :2] - pivot) @ out > 1e-6) & free]
        axis = np.array([-out[1], out[0], 0.0])  # turning about it by a positive angle lowers the far side

        def turned(theta: float) -> np.ndarray:
            T = np.eye(4)
            T[:3, :3] = Rotation.from_rotvec(np.radians(theta) * axis).as_matrix()
            T[:3, 3] = P - T[:3, :3] @ P
            return T

        def gap(theta: float, pts: np.ndarray) -> float:
            q = transform_points(turned(theta), pts)
            return float(np.min(q[:, 2] - self.surface_below(i, q[:, :2], near)))

        lo, hi = 0.0, None
        for theta in np.arange(TIP_STEP_DEG, 90.0 + TIP_STEP_DEG / 2, TIP_STEP_DEG):
            if gap(float(theta), beyond) <= 0.0:
                hi = float(theta)
                break
            lo = float(theta)
        if hi is None:
            hi = 90.0
        else:
            for _ in range(14):
                mid = 0.5 * (lo + hi)
                lo, hi = (lo, mid) if gap(mid, beyond) <= 0.0 else (mid, hi)
        T = turned(hi) @ T_rest
        # resting on the surface it met (or, turned on its side without meeting one, on what is under it)
        T[2, 3] -= gap(0.0, transform_points(T, local))
        self.log.append(f"{b.name} tipped over the edge of its support by {hi:.1f} deg")
        return T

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
            "collisions": [c.to_json() for c in self.collisions],
            "faults": self.faults.to_json(),
            "bed": None if self.bed is None else self.bed.to_json(),
            "textile": None if self.textile is None else self.textile.to_json(),
            "tapes": [t.to_json() for t in self.tapes],
            "cam_mounts": {n: T.tolist() for n, T in self.cam_mounts.items()},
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
            collisions=[Collision.from_json(c) for c in d.get("collisions", [])],
            faults=FaultPlan.from_json(d["faults"]),
            bed=None if d.get("bed") is None else PrintBed.from_json(d["bed"]),
            textile=None if d.get("textile") is None else TextileScene.from_json(d["textile"]),
            tapes=[SimTape.from_json(t) for t in d.get("tapes", [])],
            cam_mounts={n: np.array(T) for n, T in d.get("cam_mounts", {}).items()},
        )


def surface_heights(box: Box, xy: np.ndarray) -> np.ndarray:
    """Where vertical lines through base points ``xy`` (N, 2) first meet ``box`` coming down: the height (N,) of
    its top (or, tilted, of whichever face is uppermost there), NaN where a line misses it (a slab test in the
    box's frame)."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    T_inv = invert(box.T_base_center)
    o = transform_points(T_inv, np.column_stack([xy, np.full(len(xy), _SKY_MM)]))
    d = T_inv[:3, :3] @ np.array([0.0, 0.0, -1.0])
    h = box.half_extents
    par = np.abs(d) < 1e-12  # axes the lines run along: inside that slab everywhere, or nowhere
    safe = np.where(par, 1.0, d)
    t1, t2 = (-h - o) / safe, (h - o) / safe
    enter, leave = np.minimum(t1, t2), np.maximum(t1, t2)
    inside = np.abs(o) <= h
    enter = np.where(par, np.where(inside, -np.inf, np.inf), enter).max(axis=1)
    leave = np.where(par, np.where(inside, np.inf, -np.inf), leave).min(axis=1)
    return np.where(enter <= leave, _SKY_MM - enter, np.nan)


def _outline(size: tuple[float, float, float], T_base_box: np.ndarray) -> np.ndarray:
    """A box's outline on the base x-y plane (its eight corners' convex hull), (M, 2) float32."""
    L, W, H = size
    corners = np.array([[sx * L / 2, sy * W / 2, z] for sx in (-1, 1) for sy in (-1, 1) for z in (0.0, H)])
    xy = transform_points(T_base_box, corners)[:, :2].astype(np.float32)
    return cv2.convexHull(xy).reshape(-1, 2)


def _overlap_mm2(a: np.ndarray, b: np.ndarray) -> float:
    """The area (mm²) two convex outlines (M, 2) on the x-y plane share."""
    area, _ = cv2.intersectConvexConvex(a, b)
    return max(float(area), 0.0)


def _face_samples(size: tuple[float, float, float], spacing_mm: float) -> np.ndarray:
    """Points (N, 3) on a box's bottom face in its own frame, a grid about ``spacing_mm`` apart with the face's
    edges on it."""
    L, W, _ = size
    nx = int(np.clip(np.ceil(L / spacing_mm) + 1, 3, MAX_SAMPLES))
    ny = int(np.clip(np.ceil(W / spacing_mm) + 1, 3, MAX_SAMPLES))
    gx, gy = np.meshgrid(np.linspace(-L / 2, L / 2, nx), np.linspace(-W / 2, W / 2, ny))
    return np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])


def _tipping_edge(com: np.ndarray, contacts: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Whether a part whose centre of mass lies over base x-y ``com`` (2,), borne at ``contacts`` (N, 2), tips:
    None when ``com`` is over their convex hull; else the point of the hull's boundary it tips over (the foot of
    ``com`` on the edge it lies furthest beyond) and the unit direction (2,) from there toward ``com``."""
    com = np.asarray(com, float)
    try:
        verts = contacts[ConvexHull(contacts).vertices]  # counter-clockwise
    except (QhullError, ValueError):  # fewer than three points, or all on a line
        verts = None
    if verts is not None:
        a, e = verts, np.roll(verts, -1, axis=0) - verts
        length = np.linalg.norm(e, axis=1)
        n = np.column_stack([e[:, 1], -e[:, 0]]) / np.maximum(length, 1e-12)[:, None]  # outward
        beyond = np.sum((com - a) * n, axis=1)
        k = int(np.argmax(beyond))
        if beyond[k] <= 1e-6:
            return None
        t = float(np.clip((com - a[k]) @ e[k] / max(length[k] ** 2, 1e-12), 0.0, 1.0))
        foot = a[k] + t * e[k]
        return foot, n[k]
    # a line of contacts (or one point): the segment between its ends
    c = contacts.mean(axis=0)
    u = np.linalg.svd(contacts - c, full_matrices=False)[2][0] if len(contacts) > 1 else np.array([1.0, 0.0])
    s = (contacts - c) @ u
    t = float(np.clip((com - c) @ u, s.min(), s.max()))
    foot = c + t * u
    v = com - foot
    dist = float(np.linalg.norm(v))
    if dist <= 1e-6:
        return None  # balanced right over it
    return foot, v / dist
