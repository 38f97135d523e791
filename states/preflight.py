"""Preflight: everything a recipe implies, checked before the first motion.

A run that fails after the robot moved can leave a part in the air, a heater on or a half-built panel;
most of what makes it fail is known from the recipe and its cell profile alone. :func:`check_plan` works out
every pose the plan implies, with the same geometry the state routines use (:mod:`states.pick`,
:mod:`states.verify`, :mod:`states.place`, :mod:`states.inspect_placement`, :mod:`states.change_tool`,
:mod:`states.calibrate`, :mod:`states.print_`, :mod:`states.inspect_tape`, :mod:`states.inspect_fibre`),
and checks each with the tool's TCP against the workspace, the arm's reach (``robot.reach_mm``) and the speed
limit. It checks the geometry of the plan as well:

- **units**: a part under 1 mm, or a target that lands in the assembly area only when read as metres or
  micrometres, is named as a units mistake (the recipe's lengths are millimetres);
- **pickup zones**: every material of a task fits the zone it is picked from; no zone overlaps the print bed;
- **tools**: every suction cup of a task's tool lies on the top face of each material it picks;
- **targets**: every part's footprint lies in the assembly area; two parts planned in the same space
  (footprints that overlap in plan, at overlapping heights) are an error; a part planned above the table
  rests on parts planned before it (its centre over what they cover, at their top or one ``bed_joint_mm``
  above it), or it would fall.

Row filling (``fill_rows``) is checked at every place a module can go: the modules of each row of each
course filled all long and all short, at the row's start and end.

:func:`load_checked` is what ``cell validate`` and ``cell run`` both call: the recipe loaded
(:func:`recipes.loader.load_recipe`) and its plan checked, every problem at once, as
``file:line: tasks[i].targets[j]: ...``. :func:`check_profile` checks a cell profile alone.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from drivers.safety import workspace_problem
from recipes.errors import Problem, RecipeError
from recipes.loader import (
    LoadedRecipe,
    dotted,
    load_profile_with_lines,
    load_recipe,
    raise_problems,
    toolpath_of,
)
from recipes.schema import CameraSpec, CellProfile, FillRows, PickPlaceTask, task_camera
from recipes.yaml_lines import line_of
from states.context import CLEARANCE_MM, PRESS_MM, RowState
from states.inspect_tape import LEAD_MM
from states.targets import commit_row, course_height, fitting_modules, module_pose, total_rows
from states.verify import view_height_mm
from vision.calibration import load_calibration
from vision.errors import CellError, VisionError
from vision.materials import Material
from vision.poses import invert, pose_from_xyzrpy, yaw_deg
from vision.trajectory import scan_poses

#: Heights (mm) closer than this are the same height: a target resting on a part's top, or on the table.
HEIGHT_TOLERANCE_MM = 0.5
#: Footprints that share less than this area (mm^2) do not overlap (parts laid edge to edge).
OVERLAP_MM2 = 1.0
#: A footprint may stick out of the assembly area by this much (mm).
AREA_TOLERANCE_MM = 1.0
#: The smallest dimension of a part in mm; smaller is taken for a units mistake.
MIN_PART_MM = 1.0
#: How far above a pickup zone's table the highest part of a stack may be, in parts (the sim's piles).
STACK_PARTS = 5


@dataclass(frozen=True)
class Move:
    """A pose the plan implies: where it comes from (``source``: ``"recipe"`` or ``"profile"``, and the field
    ``loc``), what it is for, the TCP pose and the tool."""

    source: str
    loc: tuple
    what: str
    T_base_tcp: np.ndarray
    tool: str


class _Report:
    """Problems, at most one per field and kind, placed at their files' lines."""

    def __init__(self, loaded: LoadedRecipe | None, profile_path: Path, profile_lines: dict) -> None:
        self.loaded = loaded
        self.profile_path = profile_path
        self.profile_lines = profile_lines
        self.problems: list[Problem] = []
        self._seen: set[tuple] = set()

    def add(self, source: str, loc: tuple, message: str, kind: str = "") -> None:
        key = (source, loc, kind or message)
        if key in self._seen:
            return
        self._seen.add(key)
        if source == "recipe":
            assert self.loaded is not None
            file, lines = self.loaded.recipe_path, self.loaded.lines
        else:
            file, lines = self.profile_path, self.profile_lines
        self.problems.append(Problem(str(file), line_of(lines, loc), dotted(loc), message))


# ------------------------------------------------------------------------------------------------
# Entry points
# ------------------------------------------------------------------------------------------------
def load_checked(path: str | Path) -> LoadedRecipe:
    """The recipe at ``path`` loaded and its whole plan checked; raises :class:`RecipeError` with every
    problem (see the module docstring)."""
    loaded = load_recipe(path)
    raise_problems(check_plan(loaded))
    return loaded


def check_plan(loaded: LoadedRecipe) -> list[Problem]:
    """Every problem of the plan of ``loaded`` that can be known before the robot moves."""
    report = _Report(loaded, loaded.profile_path, loaded.profile_lines)
    profile = loaded.profile
    _check_profile_geometry(report, profile)
    _check_units(report, loaded)
    _check_zones(report, loaded)
    _check_cups(report, loaded)
    _check_targets(report, loaded)
    _check_speeds(report, loaded)
    flange_cams = _flange_cams(report, loaded.profile, loaded.profile_path)
    for move in recipe_moves(loaded, flange_cams):
        _check_move(report, profile, move)
    return report.problems


def check_profile(path: str | Path) -> CellProfile:
    """A cell profile loaded and checked alone (its poses and areas); raises :class:`RecipeError`."""
    path = Path(path)
    profile, lines = load_profile_with_lines(path)
    report = _Report(None, path, lines)
    _check_profile_geometry(report, profile)
    flange_cams = _flange_cams(report, profile, path)
    for move in profile_moves(profile, flange_cams, [t.name for t in profile.tools]):
        _check_move(report, profile, move)
    raise_problems(report.problems)
    return profile


# ------------------------------------------------------------------------------------------------
# The poses a plan implies
# ------------------------------------------------------------------------------------------------
def _flange_cams(report: _Report, profile: CellProfile, profile_path: Path) -> dict[str, np.ndarray | None]:
    """Each camera's nominal pose on the flange, by name (:func:`_flange_cam`)."""
    out = {}
    for i, cam in enumerate(profile.cameras):
        where = ("camera",) if profile.camera is not None else ("cameras", i)
        out[cam.name] = _flange_cam(report, profile, profile_path, cam, where)
    return out


def _flange_cam(
    report: _Report, profile: CellProfile, profile_path: Path, cam: CameraSpec, where: tuple
) -> np.ndarray | None:
    """The camera's nominal pose on the flange (the calibration file's, else ``T_tcp_cam``); None for a fixed
    camera or one without a mounting."""
    if cam.mounting == "fixed" or cam.tool is None:
        return None
    T_flange_tcp = pose_from_xyzrpy(profile.tool(cam.tool).tcp)
    if cam.calibration is not None:
        path = (Path(profile_path).parent / cam.calibration).resolve()
        if not path.exists():
            return None if cam.T_tcp_cam is None else T_flange_tcp @ pose_from_xyzrpy(cam.T_tcp_cam)
        try:
            # a profile without camera.serial learns it from the camera once connected (the run checks it then);
            # here the file's own serial stands in, so everything else of the file is checked before motion
            serial = cam.serial if cam.serial is not None else _file_serial(path)
            return T_flange_tcp @ load_calibration(path, camera_serial=serial, tool=cam.tool).T_tcp_cam
        except (CellError, OSError, ValueError) as exc:
            report.add("profile", (*where, "calibration"), f"calibration file {cam.calibration}: {exc}")
            return None
    return None if cam.T_tcp_cam is None else T_flange_tcp @ pose_from_xyzrpy(cam.T_tcp_cam)


def _task_camera(profile: CellProfile, task) -> CameraSpec | None:
    """The camera ``task`` uses; None if it uses none or names none the cell has (load_recipe names that)."""
    try:
        return task_camera(profile, task)
    except KeyError:
        return None


def _file_serial(path: Path) -> str:
    """The camera serial a calibration file says it was made for ("" when it says none)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return ""
    serial = data.get("camera_serial") if isinstance(data, dict) else None
    return serial if isinstance(serial, str) else ""


def _down(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """A TCP pose at (x, y, z), tool pointing down, its x axis along ``yaw``."""
    return pose_from_xyzrpy([x, y, z, 180.0, 0.0, yaw])


def _camera_tcps(
    flange_cam: np.ndarray, T_flange_tcp: np.ndarray, T_base_cam: np.ndarray, either_way: bool = False
) -> list[np.ndarray]:
    """The TCP pose that puts the camera at ``T_base_cam``; ``either_way``: and the one for the camera turned by
    180 degrees about its axis (for the views :meth:`states.context.RunContext.camera_over` takes, whichever
    turns the wrist less; a camera pose the recipe or profile gives is taken as given)."""
    T_cam_tcp = invert(invert(T_flange_tcp) @ flange_cam)
    if not either_way:
        return [T_base_cam @ T_cam_tcp]
    flip = pose_from_xyzrpy([0, 0, 0, 0, 0, 180.0])
    return [T_base_cam @ T_cam_tcp, T_base_cam @ flip @ T_cam_tcp]


def profile_moves(profile: CellProfile, flange_cams: dict[str, np.ndarray | None], tools: list[str]) -> Iterator[Move]:
    """The poses of the cell itself with each of ``tools``: home, the calibration view of each camera on the
    flange (``flange_cams``: their mountings by name), the tool rack."""
    for tool in tools:
        T_flange_tcp = pose_from_xyzrpy(profile.tool(tool).tcp)
        yield Move("profile", ("poses", "home"), f"home with tool {tool!r}", pose_from_xyzrpy(profile.poses.home), tool)
        for name, flange_cam in flange_cams.items():
            if flange_cam is None:
                continue
            which = f"camera {name!r}'s" if len(profile.cameras) > 1 else "the"
            for T in _camera_tcps(flange_cam, T_flange_tcp, pose_from_xyzrpy(profile.poses.calibration)):
                yield Move("profile", ("poses", "calibration"), f"{which} calibration view with tool {tool!r}", T, tool)
        spec = profile.tool(tool)
        if spec.rack_pose is not None:
            T = pose_from_xyzrpy(spec.rack_pose) @ T_flange_tcp
            above = T.copy()
            above[2, 3] += CLEARANCE_MM
            k = [t.name for t in profile.tools].index(tool)
            yield Move("profile", ("tools", k, "rack_pose"), f"tool {tool!r} in the rack", T, tool)
            yield Move("profile", ("tools", k, "rack_pose"), f"above tool {tool!r} in the rack", above, tool)


def recipe_moves(loaded: LoadedRecipe, flange_cams: dict[str, np.ndarray | None]) -> Iterator[Move]:
    """Every pose the recipe's tasks imply (see the module docstring), then the cell's with their tools;
    ``flange_cams``: the cameras' mountings on the flange by name (None: fixed, or no mounting)."""
    profile = loaded.profile
    tools = list(dict.fromkeys(t.tool for t in loaded.recipe.tasks if t.tool in {s.name for s in profile.tools}))
    used = set()
    for task in loaded.recipe.tasks:
        cam = _task_camera(profile, task)
        used |= set() if cam is None else {cam.name}
    calibrated = {n: m for n, m in flange_cams.items() if n in used and loaded.recipe.calibration.every != "never"}
    yield from profile_moves(profile, calibrated, tools)
    for i, task in enumerate(loaded.recipe.tasks):
        if task.tool not in {s.name for s in profile.tools}:
            continue  # named by load_recipe
        cam = _task_camera(profile, task)
        flange_cam = None if cam is None else flange_cams.get(cam.name)
        T_flange_tcp = pose_from_xyzrpy(profile.tool(task.tool).tcp)
        if task.kind == "pick_place":
            yield from _pick_moves(loaded, i, task, flange_cam, T_flange_tcp)
            yield from _place_moves(loaded, i, task, flange_cam, T_flange_tcp)
        elif task.kind == "print":
            yield from _print_moves(loaded, i, task)
        elif task.inspect == "tape":
            yield from _tape_moves(loaded, i, task)
        elif flange_cam is not None:
            for k, view in enumerate(task.views):
                for T in _camera_tcps(flange_cam, T_flange_tcp, pose_from_xyzrpy(view)):
                    yield Move("recipe", ("tasks", i, "views", k), f"view {k}", T, task.tool)


def _pick_moves(loaded: LoadedRecipe, i: int, task: PickPlaceTask, flange_cam, T_flange_tcp) -> Iterator[Move]:
    """Overview views of the zone; verification views, grasps and lifts at its corners, at any yaw."""
    profile = loaded.profile
    if task.zone not in {z.name for z in profile.pickup_zones}:
        return
    zone = profile.zone(task.zone)
    k = [z.name for z in profile.pickup_zones].index(zone.name)
    if flange_cam is not None:
        for j, view in enumerate(zone.overview):
            for T in _camera_tcps(flange_cam, T_flange_tcp, pose_from_xyzrpy(view)):
                yield Move(
                    "profile", ("pickup_zones", k, "overview", j), f"overview {j} of zone {zone.name!r}", T, task.tool
                )
    for name in task.materials:
        if name not in loaded.recipe.materials:
            continue
        m = loaded.material(name)
        inset = m.width_mm / 2.0  # the nearest a part's centre comes to the zone's edge
        x0, y0, x1, y1 = zone.area[0] + inset, zone.area[1] + inset, zone.area[2] - inset, zone.area[3] - inset
        for level in (1, STACK_PARTS):
            top = zone.z + level * m.thickness_mm
            for x, y in ((x0, y0), (x1, y0), (x0, y1), (x1, y1)):
                high = f"{level} parts high" if level > 1 else "on the table"
                where = f"a {name} {high} at ({x:g}, {y:g}) in zone {zone.name!r}"
                for yaw in (0.0, 90.0, 180.0, 270.0):
                    grasp = _down(x, y, top - PRESS_MM, yaw)
                    above = _down(x, y, top + CLEARANCE_MM, yaw)
                    yield Move("recipe", ("tasks", i, "zone"), f"the grasp of {where}", grasp, task.tool)
                    yield Move("recipe", ("tasks", i, "zone"), f"the lift of {where}", above, task.tool)
                    if flange_cam is not None:
                        cam = pose_from_xyzrpy([x, y, top + view_height_mm(m), 180.0, 0.0, yaw])
                        for T in _camera_tcps(flange_cam, T_flange_tcp, cam, either_way=True):
                            yield Move("recipe", ("tasks", i, "zone"), f"the close-up view of {where}", T, task.tool)


@dataclass(frozen=True)
class PlannedPart:
    """A part the plan places: its field, a description, the material, its bottom-face-centre pose, and for row
    filling its row within the course and the course."""

    loc: tuple
    what: str
    material: Material
    T_base_part: np.ndarray
    row: int | None = None
    course: int | None = None


def planned_parts(loaded: LoadedRecipe, i: int, task: PickPlaceTask) -> Iterator[PlannedPart]:
    """Every part the task plans: each fixed target with each of the task's materials, or each place a row
    module can go."""
    if task.targets is not None:
        for j, t in enumerate(task.targets):
            for name in task.materials:
                if name in loaded.recipe.materials:
                    yield PlannedPart(
                        ("tasks", i, "targets", j), f"target {j}", loaded.material(name), pose_from_xyzrpy(t)
                    )
        return
    fill = task.fill_rows
    assert fill is not None
    materials = {n: loaded.material(n) for n in fill.modules if n in loaded.recipe.materials}
    if len(materials) != len(fill.modules):
        return
    for row, name, start in row_places(fill, materials):
        T = module_pose(fill, row, start, materials[name], materials, task.bed_joint_mm)
        course, r = divmod(row, fill.rows)
        what = f"a {name} in row {r} of course {course}" if fill.courses > 1 else f"a {name} in row {r}"
        yield PlannedPart(("tasks", i, "fill_rows"), what, materials[name], T, r, course)


def row_places(fill: FillRows, materials: dict[str, Material]) -> list[tuple[int, str, float]]:
    """(row over all courses, module, start along the row, mm) of every module of each row filled with one
    module only, for each module: the places row filling can give, first and last of each row among them."""
    out = []
    for row in range(total_rows(fill)):
        for name in fill.modules:
            state = RowState(row=row)
            while name in fitting_modules(fill, state, materials):
                out.append((row, name, state.progress_mm))
                commit_row(fill, state, materials[name])
    return out


def _place_moves(loaded: LoadedRecipe, i: int, task: PickPlaceTask, flange_cam, T_flange_tcp) -> Iterator[Move]:
    """For every planned part: above the target, the place, and Inspect's view of it."""
    for part in planned_parts(loaded, i, task):
        loc, what, m, T_target = part.loc, part.what, part.material, part.T_base_part
        top = T_target @ pose_from_xyzrpy([0, 0, m.thickness_mm, 0, 0, 0])
        x, y, z = top[:3, 3]
        yaw = yaw_deg(T_target)
        place = _down(x, y, z - PRESS_MM, yaw)
        above = _down(x, y, z + CLEARANCE_MM, yaw)
        yield Move("recipe", loc, f"placing the {m.name} at {what}", place, task.tool)
        yield Move("recipe", loc, f"above {what}", above, task.tool)
        if flange_cam is not None:
            cam = pose_from_xyzrpy([x, y, z + view_height_mm(m), 180.0, 0.0, yaw])
            for T in _camera_tcps(flange_cam, T_flange_tcp, cam, either_way=True):
                yield Move("recipe", loc, f"inspecting {what}", T, task.tool)


def _print_moves(loaded: LoadedRecipe, i: int, task) -> Iterator[Move]:
    """The nozzle along the toolpath (the bed frame as the profile gives it), lifted for travel, pressed at
    crossings."""
    bed = loaded.profile.bed
    if bed is None:
        return
    try:
        polylines = toolpath_of(task, loaded.recipe_path)
    except RecipeError:
        return  # named by load_recipe
    T_bed = pose_from_xyzrpy(bed.pose)
    loc = ("tasks", i, "toolpath")
    for li, line in enumerate(polylines):
        for p in line:
            for dz, what in ((0.0, "on"), (task.travel_height_mm, "above"), (-task.press_depth_mm, "pressed into")):
                q = T_bed @ np.array([p[0], p[1], p[2] + dz, 1.0])
                yield Move(
                    "recipe",
                    loc,
                    f"the nozzle {what} point ({p[0]:g}, {p[1]:g}) of polyline {li}",
                    _down(*q[:3], 0.0),
                    task.tool,
                )


def _tape_moves(loaded: LoadedRecipe, i: int, task) -> Iterator[Move]:
    """The scan as :mod:`states.inspect_tape` moves it: the sensor ``standoff_mm`` above the path, and 50 mm
    above its ends."""
    spec = loaded.profile.profiler
    if spec is None:
        return
    T_sensor_tcp = invert(pose_from_xyzrpy(spec.T_tcp_sensor))
    try:
        poses = scan_poses(np.asarray(task.path, float), task.standoff_mm, lead_mm=LEAD_MM)
    except VisionError:
        return  # states.inspect_tape says so; the path's problem is the recipe's
    for k, T in enumerate(poses):
        yield Move("recipe", ("tasks", i, "path"), f"scan pose {k}", T @ T_sensor_tcp, task.tool)
    for T in (poses[0], poses[-1]):
        up = T.copy()
        up[2, 3] += 50.0
        yield Move("recipe", ("tasks", i, "path"), "above the scan's end", up @ T_sensor_tcp, task.tool)


# ------------------------------------------------------------------------------------------------
# Checks
# ------------------------------------------------------------------------------------------------
def _check_move(report: _Report, profile: CellProfile, move: Move) -> None:
    """The pose against the workspace and the arm's reach."""
    p = move.T_base_tcp[:3, 3]
    outside = workspace_problem(p, profile.workspace.min, profile.workspace.max)
    if outside is not None:
        report.add(
            move.source,
            move.loc,
            f"{move.what}: the TCP of tool {move.tool!r} at {_xyz(p)} leaves the workspace ({outside})",
            kind="workspace",
        )
        return
    reach = profile.robot.reach_mm
    if reach is not None:
        flange = (move.T_base_tcp @ invert(pose_from_xyzrpy(profile.tool(move.tool).tcp)))[:3, 3]
        d = float(np.linalg.norm(flange))
        if d > reach:
            report.add(
                move.source,
                move.loc,
                f"{move.what}: the flange at {_xyz(flange)} is {d:.0f} mm from the base, beyond "
                f"the arm's reach of {reach:g} mm (robot.reach_mm)",
                kind="reach",
            )


def _xyz(p) -> str:
    return "[" + ", ".join(f"{v:.1f}" for v in p) + "]"


def _check_speeds(report: _Report, loaded: LoadedRecipe) -> None:
    top = loaded.profile.speeds.max_mm_s
    for i, task in enumerate(loaded.recipe.tasks):
        if task.kind == "print" and task.speed_mm_s > top:
            report.add(
                "recipe",
                ("tasks", i, "speed_mm_s"),
                f"print speed {task.speed_mm_s:g} mm/s is above the cell's limit of {top:g} mm/s (speeds.max_mm_s)",
            )


def _check_profile_geometry(report: _Report, profile: CellProfile) -> None:
    """Areas of the profile: inside the workspace in plan; no pickup zone on the print bed."""
    lo, hi = profile.workspace.min, profile.workspace.max
    areas = [
        (("pickup_zones", k, "area"), f"pickup zone {z.name!r}", z.area) for k, z in enumerate(profile.pickup_zones)
    ]
    if profile.assembly is not None:
        areas.append((("assembly", "area"), "the assembly area", profile.assembly.area))
    for loc, name, (x0, y0, x1, y1) in areas:
        if x0 >= x1 or y0 >= y1:
            report.add("profile", loc, f"{name} [{x0:g}, {y0:g}, {x1:g}, {y1:g}]: give [x_min, y_min, x_max, y_max]")
        elif x0 < lo[0] or y0 < lo[1] or x1 > hi[0] or y1 > hi[1]:
            report.add(
                "profile",
                loc,
                f"{name} [{x0:g}, {y0:g}, {x1:g}, {y1:g}] is not inside the workspace in plan "
                f"(x {lo[0]:g}..{hi[0]:g}, y {lo[1]:g}..{hi[1]:g})",
            )
    if profile.bed is not None:
        bed = _bed_footprint(profile)
        for k, z in enumerate(profile.pickup_zones):
            if _overlap_area(bed, _area_rect(z.area)) > OVERLAP_MM2:
                report.add(
                    "profile",
                    ("pickup_zones", k, "area"),
                    f"pickup zone {z.name!r} overlaps the print bed: parts would be laid on what is printed",
                )


def _check_units(report: _Report, loaded: LoadedRecipe) -> None:
    for name, spec in loaded.recipe.materials.items():
        if min(spec.size) < MIN_PART_MM:
            report.add(
                "recipe",
                ("materials", name, "size"),
                f"{list(spec.size)}: a part under {MIN_PART_MM:g} mm; lengths are in millimetres (metres given?)",
            )
    assembly = loaded.profile.assembly
    if assembly is None:
        return
    x0, y0, x1, y1 = assembly.area
    for i, task in enumerate(loaded.recipe.tasks):
        if task.kind != "pick_place":
            continue
        origins = [(("tasks", i, "targets", j), t) for j, t in enumerate(task.targets or [])]
        if task.fill_rows is not None:
            origins.append((("tasks", i, "fill_rows", "origin"), task.fill_rows.origin))
        for loc, t in origins:
            x, y = t[0], t[1]
            if x0 <= x <= x1 and y0 <= y <= y1:
                continue
            for factor, unit in ((1000.0, "metres"), (1e-3, "micrometres")):
                if x0 <= x * factor <= x1 and y0 <= y * factor <= y1:
                    report.add(
                        "recipe",
                        loc,
                        f"[{x:g}, {y:g}, {t[2]:g}] is off the assembly area, and in it read as {unit}: lengths "
                        "are in millimetres",
                        kind="units",
                    )


def _check_cups(report: _Report, loaded: LoadedRecipe) -> None:
    """Every suction cup of a pick task's tool lies on the top face of each material it picks (the tool's x
    along the part's length, as Verify grips): a cup past the edge holds no vacuum."""
    tools = {t.name: t for t in loaded.profile.tools}
    for i, task in enumerate(loaded.recipe.tasks):
        if task.kind != "pick_place" or task.tool not in tools or tools[task.tool].kind != "vacuum":
            continue
        cups = np.asarray(tools[task.tool].cups_mm, float).reshape(-1, 2)
        for j, name in enumerate(task.materials):
            if name not in loaded.recipe.materials:
                continue
            m = loaded.material(name)
            off = np.abs(cups) > np.array([m.length_mm, m.width_mm]) / 2.0 + 1e-9
            if off.any():
                k = int(np.flatnonzero(off.any(axis=1))[0])
                report.add(
                    "recipe",
                    ("tasks", i, "materials", j),
                    f"tool {task.tool!r} cannot hold a {name} ({m.length_mm:g} x {m.width_mm:g} mm): its cup at "
                    f"{cups[k].tolist()} mm from the TCP lies past the part's edge (cups_mm in the cell profile)",
                )


def _check_zones(report: _Report, loaded: LoadedRecipe) -> None:
    """Each material of a pick task fits its pickup zone."""
    zones = {z.name: z for z in loaded.profile.pickup_zones}
    for i, task in enumerate(loaded.recipe.tasks):
        if task.kind != "pick_place" or task.zone not in zones:
            continue
        zone = zones[task.zone]
        w, h = zone.area[2] - zone.area[0], zone.area[3] - zone.area[1]
        for j, name in enumerate(task.materials):
            if name not in loaded.recipe.materials:
                continue
            m = loaded.material(name)
            if m.length_mm > max(w, h) or m.width_mm > min(w, h):
                report.add(
                    "recipe",
                    ("tasks", i, "materials", j),
                    f"a {name} ({m.length_mm:g} x {m.width_mm:g} mm) does not fit pickup zone {zone.name!r} "
                    f"({w:g} x {h:g} mm)",
                )


@dataclass
class _Planned:
    """A planned part's space: its footprint (an OpenCV rotated rectangle) from ``bottom`` to ``top``."""

    part: PlannedPart
    rect: tuple
    bottom: float
    top: float

    @property
    def loc(self) -> tuple:
        return self.part.loc

    @property
    def what(self) -> str:
        return self.part.what

    @property
    def material(self) -> Material:
        return self.part.material


def _check_targets(report: _Report, loaded: LoadedRecipe) -> None:
    """Footprints in the assembly area; no two parts in one space; every part above the table supported."""
    assembly = loaded.profile.assembly
    if assembly is None:
        return
    placed: list[_Planned] = []  # in plan order
    area = _area_rect(assembly.area)
    for i, task in enumerate(loaded.recipe.tasks):
        if task.kind != "pick_place":
            continue
        before = list(placed)  # what the parts of this task can rest on or collide with
        mine: list[_Planned] = []
        for planned in planned_parts(loaded, i, task):
            loc, what, m, T = planned.loc, planned.what, planned.material, planned.T_base_part
            c = T[:3, 3]
            rect = ((float(c[0]), float(c[1])), (m.length_mm, m.width_mm), yaw_deg(T))
            part = _Planned(planned, rect, float(c[2]), float(c[2]) + m.thickness_mm)
            if not _inside(rect, area, AREA_TOLERANCE_MM):
                report.add(
                    "recipe",
                    loc,
                    f"{what}: the {m.name}'s footprint is not inside the assembly area {list(assembly.area)}",
                    kind="area",
                )
            if part.bottom < assembly.z - HEIGHT_TOLERANCE_MM:
                report.add(
                    "recipe",
                    loc,
                    f"{what}: the {m.name}'s bottom at z = {part.bottom:g} is below the "
                    f"assembly table (z = {assembly.z:g})",
                    kind="area",
                )
            earlier = before + (mine if task.targets is not None else [])
            _check_clash(report, part, earlier)
            if planned.course is None or planned.course == 0:  # a course above the first rests on the one below
                _check_support(report, part, earlier, assembly.z, task.bed_joint_mm)
            mine.append(part)
        placed += _task_footprint(task, mine)


def _task_footprint(task: PickPlaceTask, parts: list[_Planned]) -> list[_Planned]:
    """What the task's parts occupy once placed: each target (one material per target: the first), or each
    row of each course as one strip (the modules of a row cover it but for the gaps)."""
    if task.targets is not None:
        seen, out = set(), []
        for p in parts:
            if p.loc not in seen:
                seen.add(p.loc)
                out.append(p)
        return out
    strips: dict[tuple, list[_Planned]] = {}
    for p in parts:
        strips.setdefault((p.part.row, p.part.course), []).append(p)
    out = []
    for (row, course), ps in strips.items():
        rect = cv2.minAreaRect(np.vstack([cv2.boxPoints(p.rect) for p in ps]).astype(np.float32))
        what = f"row {row} of course {course}" if task.fill_rows.courses > 1 else f"row {row}"
        strip = PlannedPart(ps[0].loc, what, ps[0].material, ps[0].part.T_base_part, row, course)
        out.append(_Planned(strip, rect, min(p.bottom for p in ps), max(p.top for p in ps)))
    return out


def _check_clash(report: _Report, part: _Planned, others: list[_Planned]) -> None:
    for o in others:
        if o.loc == part.loc:
            continue
        if min(part.top, o.top) - max(part.bottom, o.bottom) <= HEIGHT_TOLERANCE_MM:
            continue  # one above the other
        a = _overlap_area(part.rect, o.rect)
        if a > OVERLAP_MM2:
            same = np.hypot(part.rect[0][0] - o.rect[0][0], part.rect[0][1] - o.rect[0][1]) < 1.0
            how = (
                "the same place as"
                if same and abs(part.bottom - o.bottom) < HEIGHT_TOLERANCE_MM
                else f"{a:.0f} mm^2 of"
            )
            report.add(
                "recipe",
                part.loc,
                f"{part.what}: the {part.material.name} takes {how} {dotted(o.loc)} ({o.what}, planned before "
                f"it) at the same height",
                kind="clash",
            )
            return


def _check_support(report: _Report, part: _Planned, below: list[_Planned], table_z: float, joint: float) -> None:
    """A part above the table rests on parts planned before it: its centre over what they cover at its bottom
    (their top, or one bed joint above it)."""
    if abs(part.bottom - table_z) <= HEIGHT_TOLERANCE_MM:
        return
    below = [o for o in below if o.loc != part.loc]
    contact: list[np.ndarray] = []
    for o in below:
        if any(abs(part.bottom - (o.top + j)) <= HEIGHT_TOLERANCE_MM for j in {0.0, joint}):
            kind, region = cv2.rotatedRectangleIntersection(part.rect, o.rect)
            if kind != cv2.INTERSECT_NONE and region is not None and len(region) >= 3:
                contact.append(region.reshape(-1, 2))
    if contact:
        hull = cv2.convexHull(np.vstack(contact).astype(np.float32))
        if cv2.pointPolygonTest(hull, part.rect[0], False) >= 0:
            return
        report.add(
            "recipe",
            part.loc,
            f"{part.what}: the {part.material.name} at z = {part.bottom:g} rests on its edge only: its centre is "
            "not over the parts planned under it; it would tip",
            kind="support",
        )
        return
    tops = sorted({round(o.top, 1) for o in below if _overlap_area(part.rect, o.rect) > OVERLAP_MM2})
    under = (
        f"the parts planned under it reach z = {', '.join(f'{t:g}' for t in tops)}"
        if tops
        else "no part is planned under it"
    )
    report.add(
        "recipe",
        part.loc,
        f"{part.what}: nothing to rest on at z = {part.bottom:g} (the assembly table is at z = {table_z:g}, "
        f"{under}{'; bed_joint_mm ' + format(joint, 'g') if joint else ''}): it would fall; plan it on a part "
        "or the table, or declare the joint under it (bed_joint_mm)",
        kind="support",
    )


# -- footprints -------------------------------------------------------------------------------------
def _area_rect(area) -> tuple:
    x0, y0, x1, y1 = area
    return (((x0 + x1) / 2.0, (y0 + y1) / 2.0), (x1 - x0, y1 - y0), 0.0)


def _bed_footprint(profile: CellProfile) -> tuple:
    bed = profile.bed
    assert bed is not None
    T = pose_from_xyzrpy(bed.pose)
    w, h = bed.size
    c = T @ np.array([w / 2.0, h / 2.0, 0.0, 1.0])
    return ((float(c[0]), float(c[1])), (w, h), yaw_deg(T))


def _overlap_area(a: tuple, b: tuple) -> float:
    kind, region = cv2.rotatedRectangleIntersection(a, b)
    if kind == cv2.INTERSECT_NONE or region is None or len(region) < 3:
        return 0.0
    return float(cv2.contourArea(cv2.convexHull(region)))


def _inside(rect: tuple, area: tuple, tol: float) -> bool:
    (cx, cy), (w, h), _ = area
    pts = cv2.boxPoints(rect)
    return bool(
        np.all(pts[:, 0] >= cx - w / 2 - tol)
        and np.all(pts[:, 0] <= cx + w / 2 + tol)
        and np.all(pts[:, 1] >= cy - h / 2 - tol)
        and np.all(pts[:, 1] <= cy + h / 2 + tol)
    )


__all__ = ["Move", "check_plan", "check_profile", "course_height", "load_checked", "planned_parts", "recipe_moves"]
