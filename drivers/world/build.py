"""Building the simulated world a recipe needs, from its cell profile and tasks.

The sim lays out on each pickup zone enough parts for any order of picks (row filling can take every
module short or every module long), in piles of one material; its camera is mounted a little off the
cell profile's nominal mounting (a seeded error of about 1.5 mm and 0.5 degrees), as real mountings
are, so the run must calibrate to place well. A printing cell gets its bed (with leftover strands of
earlier prints); an inspection cell the tapes of its tape tasks and the draped parts of its fibre tasks.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from drivers.world.bed import PrintBed
from drivers.world.faults import FaultPlan
from drivers.world.layout import ZoneStock, pickup_piles
from drivers.world.scene import Chessboard, Scene
from drivers.world.tape import SimTape, TapeDefect
from drivers.world.textile import TextilePart, TextileScene, TextileSpec
from drivers.world.world import SimTool, SimWorld
from recipes.loader import LoadedRecipe
from recipes.schema import FibreInspectTask, TapeInspectTask
from vision.poses import invert, pose_from_xyzrpy

SPARE_PARTS = 1


def stock(loaded: LoadedRecipe) -> list[ZoneStock]:
    """Parts per zone and material the recipe may need, plus a spare of each."""
    need: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    mats = {m.name: m for m in loaded.materials}
    for task in loaded.recipe.tasks:
        if task.kind != "pick_place":
            continue
        if task.fill_rows is not None:
            f = task.fill_rows
            for m in f.modules:
                per_row = math.floor((f.row_length_mm + f.gap_mm) / (mats[m].length_mm + f.gap_mm))
                need[task.zone][m] += per_row * f.rows
        else:
            for m in task.materials:
                need[task.zone][m] += len(task.targets or [])
    out = []
    for zone in loaded.profile.pickup_zones:
        if zone.name not in need:
            continue
        parts = {
            m: ((mats[m].length_mm, mats[m].width_mm, mats[m].thickness_mm), n + SPARE_PARTS)
            for m, n in sorted(need[zone.name].items())
        }
        big = max(size[0] for size, _ in parts.values()) > 400  # boards lie on pallets, square to the zone
        out.append(
            ZoneStock(area=tuple(zone.area), z=zone.z, parts=parts, max_stack=5, yaw_range_deg=4.0 if big else 90.0)
        )
    return out


def mounting_error(seed: int) -> np.ndarray:
    """The sim camera's mounting error: a seeded pose of about 1.5 mm and 0.5 degrees."""
    rng = np.random.default_rng([seed, 7])
    t = rng.normal(0.0, 1.0, 3)
    t *= 1.5 / np.linalg.norm(t)
    r = rng.normal(0.0, 1.0, 3)
    r *= 0.5 / np.linalg.norm(r)
    return pose_from_xyzrpy([*t, *r])


def build_sim(loaded: LoadedRecipe, seed: int, faults: FaultPlan) -> SimWorld:
    """The simulated world of a recipe's cell, laid out for its tasks (``seed``: layout, mounting error, noise)."""
    p = loaded.profile
    tools = {
        t.name: SimTool(t.name, pose_from_xyzrpy(t.tcp), [tuple(c) for c in t.cups_mm], t.vacuum_output, t.vacuum_input)
        for t in p.tools
    }
    if p.camera.mounting == "fixed":
        T_flange_cam = np.eye(4)  # not on the robot: the sim camera renders from the profile's T_base_cam
    else:
        if p.camera.T_tcp_cam is None:
            raise ValueError("the simulated cell needs camera.T_tcp_cam (the nominal mounting) in the cell profile")
        cam_tool = tools[p.camera.tool]
        T_flange_cam = cam_tool.T_flange_tcp @ pose_from_xyzrpy(p.camera.T_tcp_cam) @ mounting_error(seed)
    board = Chessboard(tuple(p.chessboard.pattern), p.chessboard.square_mm, pose_from_xyzrpy(p.chessboard.pose))
    inspections = [t for t in loaded.recipe.tasks if t.kind == "inspect"]
    parts = stock(loaded) if p.bed is None and not inspections else []
    first = tools[p.tools[0].name]
    world = SimWorld(
        scene=Scene(boxes=pickup_piles(parts, seed), chessboard=board, table_z=_table_z(loaded)),
        tools=tools,
        T_flange_cam=np.asarray(T_flange_cam, float),
        T_base_flange=pose_from_xyzrpy(p.poses.home) @ invert(first.T_flange_tcp),
        active_tool=first.name,
        faults=faults,
    )
    if p.bed is not None:  # a printing cell: the bed, with leftover strands of earlier prints
        world.bed = PrintBed(pose_from_xyzrpy(p.bed.pose), size_mm=tuple(p.bed.size), seed=seed)
        world.bed.add_leftovers(6)
    elif inspections:
        _lay_inspections(world, loaded, seed)
    return world


def _table_z(loaded: LoadedRecipe) -> float:
    """The height of the table the world stands on: the print bed's, the lowest tape path's, or the lowest
    pickup zone's."""
    p = loaded.profile
    if p.bed is not None:
        return float(pose_from_xyzrpy(p.bed.pose)[2, 3])
    inspections = [t for t in loaded.recipe.tasks if t.kind == "inspect"]
    if inspections:
        tapes = [t for t in inspections if t.inspect == "tape"]
        return min((min(q[2] for q in t.path) for t in tapes), default=0.0)
    return min((z.z for z in p.pickup_zones), default=0.0)


def _lay_inspections(world: SimWorld, loaded: LoadedRecipe, seed: int) -> None:
    """Lay the recipe's inspected things in the world: a tape per tape inspection, the draped parts of the
    fibre inspections."""
    tasks = [t for t in loaded.recipe.tasks if t.kind == "inspect"]
    world.tapes = [sim_tape(t, seed + k) for k, t in enumerate(t for t in tasks if t.inspect == "tape")]
    parts = [textile_part(t) for t in tasks if t.inspect == "fibre" and t.sim is not None]
    if parts:
        world.textile = TextileScene(parts, table_z_mm=world.scene.table_z)


def sim_tape(task: TapeInspectTask, seed: int) -> SimTape:
    """The tape the sim lays for a tape inspection: along the planned path, as the task's ``sim:`` says."""
    path = np.asarray(task.path, float)
    s = task.sim
    return SimTape(
        path=path,
        width_mm=task.width_mm,
        thickness_mm=task.thickness_mm,
        offset_mm=s.offset_mm,
        tool_z=float(path[:, 2].mean()),
        edge_waviness_mm=s.waviness_mm,
        waviness_wavelength_mm=s.waviness_wavelength_mm,
        defects=[TapeDefect(d.kind, d.at_mm, d.length_mm, d.size_mm) for d in s.defects],
        seed=seed,
    )


def textile_part(task: FibreInspectTask) -> TextilePart:
    """The draped part the sim lays for a fibre inspection, from the task's ``sim:`` and ``textile:``."""
    s = task.sim
    spec = TextileSpec(
        weave=task.textile.weave, yarns_per_cm=task.textile.yarns_per_cm, angle_deg=s.angle_deg, shear_deg=s.shear_deg
    )
    return TextilePart(
        s.shape, pose_from_xyzrpy(s.pose), tuple(s.size_mm), spec, radius_mm=s.radius_mm, height_mm=s.height_mm
    )
