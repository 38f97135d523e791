"""Building the simulated world a recipe needs, from its cell profile and tasks.

One world for any mix of tasks: the sim lays out on each pickup zone a pick task uses enough parts for any
order of picks (row filling can take every module short or every module long), in piles of one material;
a cell with a bed gets its bed (with leftover strands of earlier prints); tape tasks get their tapes and
fibre tasks their draped parts, whatever else the cell has. Its camera is mounted a little off the cell
profile's nominal mounting (a seeded error of about 1.5 mm and 0.5 degrees), as real mountings are, so the
run must calibrate to place well.

Each thing lies on its own surface: the table is the lowest of them (:func:`table_height`), a pickup zone
or the assembly table above it stands on a fixture (a box named ``fixture_...``, never a part) whose top is
its height, the bed is drawn at its own pose. The bed and the pickup zones are kept apart: a zone over the
bed is refused (:class:`~drivers.world.scene.SceneError` naming both), never a pile laid on the bed.
"""

from __future__ import annotations

import math
from collections import defaultdict

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from drivers.world.bed import PrintBed
from drivers.world.faults import FaultPlan
from drivers.world.layout import ZoneStock, pickup_piles
from drivers.world.scene import Box, Chessboard, Scene, SceneError
from drivers.world.tape import SimTape, TapeDefect
from drivers.world.textile import TextilePart, TextileScene, TextileSpec
from drivers.world.world import SimTool, SimWorld
from recipes.loader import LoadedRecipe
from recipes.schema import CellProfile, FibreInspectTask, TapeInspectTask
from vision.poses import invert, pose_from_xyzrpy, transform_points

SPARE_PARTS = 1
#: The colour of the fixtures the zones and the assembly table stand on (the table's, a shade lighter).
STAND_RGB = (104, 106, 112)


def stock(loaded: LoadedRecipe) -> list[ZoneStock]:
    """Parts per zone and material the recipe's pick tasks may need, plus a spare of each (rows filled course
    upon course: every course's)."""
    need: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    mats = {m.name: m for m in loaded.materials}
    for task in loaded.recipe.tasks:
        if task.kind != "pick_place":
            continue
        if task.fill_rows is not None:
            f = task.fill_rows
            for m in f.modules:
                per_row = math.floor((f.row_length_mm + f.gap_mm) / (mats[m].length_mm + f.gap_mm))
                need[task.zone][m] += per_row * f.rows * f.courses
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
            ZoneStock(
                area=tuple(zone.area),
                z=zone.z,
                parts=parts,
                max_stack=5,
                yaw_range_deg=4.0 if big else 90.0,
                name=zone.name,
            )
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


def _real_mounting(c, tools: dict[str, SimTool], seed: int, i: int) -> np.ndarray:
    """Where the profile's camera ``c`` (the ``i``-th) really is on the flange: its nominal mounting off by a
    seeded error (the first camera's as it always was, each other its own); identity for a fixed camera (not on
    the robot: the sim camera renders from the profile's T_base_cam)."""
    if c.mounting == "fixed":
        return np.eye(4)
    if c.T_tcp_cam is None:
        raise ValueError(
            f"the simulated cell needs camera {c.name!r}'s T_tcp_cam (the nominal mounting) in the cell profile"
        )
    error = mounting_error(seed if i == 0 else seed * 101 + 7919 * i)
    return np.asarray(tools[c.tool].T_flange_tcp @ pose_from_xyzrpy(c.T_tcp_cam) @ error, float)


def build_sim(loaded: LoadedRecipe, seed: int, faults: FaultPlan) -> SimWorld:
    """The simulated world of a recipe's cell, laid out for all its tasks (``seed``: layout, mounting error,
    noise); a layout that cannot be made (a material larger than its zone, a zone over the bed) raises
    :class:`~drivers.world.scene.SceneError` naming what."""
    p = loaded.profile
    tools = {
        t.name: SimTool(t.name, pose_from_xyzrpy(t.tcp), [tuple(c) for c in t.cups_mm], t.vacuum_output, t.vacuum_input)
        for t in p.tools
    }
    mounts = {c.name: _real_mounting(c, tools, seed, i) for i, c in enumerate(p.cameras)}
    T_flange_cam = mounts.pop(p.cameras[0].name)
    board = Chessboard(tuple(p.chessboard.pattern), p.chessboard.square_mm, pose_from_xyzrpy(p.chessboard.pose))
    bed = None
    if p.bed is not None:  # a printing cell: the bed, with leftover strands of earlier prints
        bed = PrintBed(pose_from_xyzrpy(p.bed.pose), size_mm=tuple(p.bed.size), seed=seed)
        keep_apart(bed, p)
        bed.add_leftovers(6)
    table_z = table_height(loaded)
    boxes = pickup_piles(stock(loaded), seed) + stands(p, table_z)
    first = tools[p.tools[0].name]
    world = SimWorld(
        scene=Scene(boxes=boxes, chessboard=board, table_z=table_z),
        tools=tools,
        T_flange_cam=T_flange_cam,
        T_base_flange=pose_from_xyzrpy(p.poses.home) @ invert(first.T_flange_tcp),
        active_tool=first.name,
        faults=faults,
        cam_mounts=mounts,
    )
    world.bed = bed
    _lay_inspections(world, loaded, seed)
    return world


def table_height(loaded: LoadedRecipe) -> float:
    """The height of the table the world stands on: the lowest surface anything of the cell lies on (its pickup
    zones, its assembly table, the print bed, the tool under each tape a task scans); 0 when there is none.

    A cell of one kind keeps the table it always had: a printing cell's is its bed's, a tape cell's its lowest
    tape path's, a pick-and-place cell's its lowest pickup zone's (its assembly table being as high or higher).
    """
    p = loaded.profile
    heights = [z.z for z in p.pickup_zones]
    if p.assembly is not None:
        heights.append(p.assembly.z)
    if p.bed is not None:
        heights.append(float(pose_from_xyzrpy(p.bed.pose)[2, 3]))
    for t in loaded.recipe.tasks:
        if t.kind == "inspect" and t.inspect == "tape":
            heights.append(min(q[2] for q in t.path))
    return float(min(heights, default=0.0))


def stands(profile: CellProfile, table_z: float) -> list[Box]:
    """Fixtures under the pickup zones and the assembly table that are higher than the table: a box over each
    one's area from the table up to its height (named ``fixture_zone_<name>``, ``fixture_assembly``: fixtures are
    never parts), so what lies there, and what is released there, rests at its height."""
    surfaces = [(f"fixture_zone_{z.name}", z.area, z.z) for z in profile.pickup_zones]
    if profile.assembly is not None:
        surfaces.append(("fixture_assembly", profile.assembly.area, profile.assembly.z))
    out = []
    for name, (x0, y0, x1, y1), z in surfaces:
        if z - table_z < 0.5 or x1 <= x0 or y1 <= y0:
            continue
        pose = pose_from_xyzrpy([(x0 + x1) / 2, (y0 + y1) / 2, table_z, 0.0, 0.0, 0.0])
        out.append(Box((x1 - x0, y1 - y0, z - table_z), pose, STAND_RGB, None, name))
    return out


def keep_apart(bed: PrintBed, profile: CellProfile) -> None:
    """Refuse a pickup zone whose area overlaps the bed's footprint (:class:`~drivers.world.scene.SceneError`
    naming both): the sim never lays parts on the bed."""
    w, h = bed.size_mm
    corners = transform_points(bed.T_base_bed, np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], float))
    footprint = np.ascontiguousarray(corners[:, :2], np.float32)
    for zone in profile.pickup_zones:
        x0, y0, x1, y1 = zone.area
        area = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float32)
        overlap, _ = cv2.intersectConvexConvex(area, footprint)
        if overlap > 1.0:  # mm^2: touching edges are apart
            raise SceneError(
                f"pickup zone {zone.name!r} (area {list(zone.area)}) overlaps the print bed (its footprint "
                f"{np.round(footprint, 1).tolist()}, {overlap:.0f} mm^2 shared): keep the zones off the bed"
            )


def _lay_inspections(world: SimWorld, loaded: LoadedRecipe, seed: int) -> None:
    """Lay the recipe's inspected things in the world, whatever else it holds: a tape per tape inspection, the
    draped parts of the fibre inspections."""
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


def offset_pose(rng: np.random.Generator, mm: float, deg: float) -> np.ndarray:
    """A pose ``mm`` from the identity along a random direction, turned ``deg`` about a random axis (both drawn
    from ``rng``): an error of exactly that size."""
    t = rng.normal(0.0, 1.0, 3)
    t *= mm / max(float(np.linalg.norm(t)), 1e-12)
    r = rng.normal(0.0, 1.0, 3)
    r *= np.radians(deg) / max(float(np.linalg.norm(r)), 1e-12)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(r).as_matrix()
    T[:3, 3] = t
    return T


def build_calibration_sim(
    profile: CellProfile,
    seed: int,
    mounting_mm: float = 20.0,
    mounting_deg: float = 5.0,
    board_mm: float = 50.0,
    board_deg: float = 10.0,
    tool: str | None = None,
    T_tcp_cam: np.ndarray | None = None,
) -> SimWorld:
    """The simulated world of a cell's camera calibration, from its profile alone (no recipe): the profile's
    tools, ``tool`` on the flange (default the camera's), the flange at the home pose, and the chessboard on a
    bare table.

    What the profile only roughly knows is off, by exactly the sizes given, in seeded directions: the camera is
    mounted ``mounting_mm`` and ``mounting_deg`` (about a random axis) off its nominal mounting (``T_tcp_cam``
    for the camera's tool: the profile's ``camera.T_tcp_cam`` unless given), and the board lies ``board_mm`` from
    the profile's ``chessboard.pose`` (its centre, in its own plane), turned ``board_deg`` about its normal through
    its centre (it still lies on the table). The truth is the world's ``T_flange_cam`` and
    ``scene.chessboard.T_base_board``.

    Raises
    ------
    ValueError
        A fixed camera, a tool the profile does not have, or no nominal mounting.
    """
    cam = profile.cameras[0]  # cell calibrate narrows a profile of several cameras to the one calibrated
    if cam.mounting == "fixed" or cam.tool is None:
        raise ValueError("a fixed camera is not calibrated on the robot: the calibration sim needs an eye-in-hand one")
    names = [t.name for t in profile.tools]
    tool = tool or cam.tool
    if tool not in names:
        raise ValueError(f"tool {tool!r} is not a tool of the cell {names}")
    if T_tcp_cam is None:
        if cam.T_tcp_cam is None:
            raise ValueError("the calibration sim needs the nominal mounting: camera.T_tcp_cam in the cell profile")
        T_tcp_cam = pose_from_xyzrpy(cam.T_tcp_cam)
    tools = {
        t.name: SimTool(t.name, pose_from_xyzrpy(t.tcp), [tuple(c) for c in t.cups_mm], t.vacuum_output, t.vacuum_input)
        for t in profile.tools
    }
    rng = np.random.default_rng([seed, 16])
    mounting = offset_pose(rng, mounting_mm, mounting_deg)
    T_flange_cam = tools[cam.tool].T_flange_tcp @ np.asarray(T_tcp_cam, float) @ mounting
    a = rng.uniform(0.0, 2.0 * np.pi)
    turn = board_deg if rng.uniform() < 0.5 else -board_deg
    shift = pose_from_xyzrpy([board_mm * np.cos(a), board_mm * np.sin(a), 0.0, 0.0, 0.0, turn])
    cols, rows = profile.chessboard.pattern
    s = profile.chessboard.square_mm
    centre = pose_from_xyzrpy([(cols - 1) * s / 2.0, (rows - 1) * s / 2.0, 0.0, 0.0, 0.0, 0.0])
    T_board = pose_from_xyzrpy(profile.chessboard.pose) @ centre @ shift @ invert(centre)  # turned about its centre
    board = Chessboard(tuple(profile.chessboard.pattern), profile.chessboard.square_mm, T_board)
    T_plate, half = board.plate_box()
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    table_z = float(transform_points(T_plate, signs * half)[:, 2].min())
    return SimWorld(
        scene=Scene(boxes=[], chessboard=board, table_z=table_z),
        tools=tools,
        T_flange_cam=T_flange_cam,
        T_base_flange=pose_from_xyzrpy(profile.poses.home) @ invert(tools[tool].T_flange_tcp),
        active_tool=tool,
    )
