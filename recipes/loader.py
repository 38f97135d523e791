"""Loading YAML files against the schema, with every problem reported as ``file:line: path: message``."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np
import yaml
from pydantic import BaseModel, ValidationError

from recipes.errors import Problem, RecipeError
from recipes.schema import CellProfile, MaterialsBlock, PrintTask, Recipe
from recipes.yaml_lines import line_of, load_yaml_with_lines
from vision.materials import Material

M = TypeVar("M", bound=BaseModel)


def _dotted(loc: tuple[object, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def _data_path(data: object, loc: tuple, kind: str = "") -> tuple:
    """The error location as a path in the data: without the tags pydantic adds for unions.

    A last part that is not in the data is kept for a missing or an extra key (that key is the point).
    """
    out: list = []
    node = data
    for i, part in enumerate(loc):
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list) and isinstance(part, int) and 0 <= part < len(node):
            node = node[part]
        elif i < len(loc) - 1 or kind not in ("missing", "extra_forbidden"):
            continue  # a union tag ('pick_place') or a model name: not in the file
        out.append(part)
    return tuple(out)


def load_model(path: str | Path, model: type[M]) -> M:
    """Read ``path`` and validate it as ``model``; raise :class:`RecipeError` listing every problem."""
    return _load_with_lines(path, model)[0]


def _load_with_lines(path: str | Path, model: type[M]) -> tuple[M, dict]:
    path = Path(path)
    name = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RecipeError([Problem(name, None, "", "no such file")]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RecipeError([Problem(name, None, "", f"cannot read ({exc})")]) from None
    try:
        data, lines = load_yaml_with_lines(text, name)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        msg = getattr(exc, "problem", None) or str(exc)
        raise RecipeError([Problem(name, line, "", f"not valid YAML: {msg}")]) from None
    if not isinstance(data, dict):
        raise RecipeError([Problem(name, 1, "", f"expected a mapping at the top level, got {type(data).__name__}")])
    try:
        return model.model_validate(data), lines
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            loc = _data_path(data, tuple(err["loc"]), err["type"])
            msg = err["msg"].removeprefix("Value error, ")
            if err["type"] == "union_tag_invalid" and "_task_tag()" in msg:
                tag = err["ctx"]["tag"]
                msg = (
                    "an inspect task needs inspect: fibre or tape"
                    if tag.startswith("inspect/")
                    else f"unknown task kind {tag!r}: a task's kind is pick_place, print, or inspect "
                    "with inspect: fibre or tape"
                )
            problems.append(Problem(name, line_of(lines, loc), _dotted(loc), msg))
        raise RecipeError(problems) from None


def load_materials(path: str | Path) -> list[Material]:
    """The material dictionary from the ``materials:`` block of a YAML file (a recipe, a scene, ...)."""
    return load_model(path, MaterialsBlock).to_materials()


@dataclass
class LoadedRecipe:
    """A recipe with the cell profile it is written for, both checked against each other."""

    recipe: Recipe
    profile: CellProfile
    recipe_path: Path
    profile_path: Path

    @property
    def materials(self) -> list[Material]:
        return [spec.to_material(name) for name, spec in self.recipe.materials.items()]

    def material(self, name: str) -> Material:
        return self.recipe.materials[name].to_material(name)


def load_profile(path: str | Path) -> CellProfile:
    """A cell profile file, checked."""
    return load_model(path, CellProfile)


def load_recipe(path: str | Path) -> LoadedRecipe:
    """A recipe and its cell profile; every problem of either, with lines, in one :class:`RecipeError`."""
    path = Path(path)
    recipe, lines = _load_with_lines(path, Recipe)
    profile_path = (path.parent / recipe.cell).resolve()
    if not profile_path.is_file():
        raise RecipeError(
            [Problem(str(path), line_of(lines, ("cell",)), "cell", f"cell profile {profile_path} not found")]
        )
    profile = load_profile(profile_path)
    problems = [
        Problem(str(path), line_of(lines, loc), _dotted(loc), msg)
        for loc, msg in check_recipe_against_profile(recipe, profile)
    ]
    if problems:
        raise RecipeError(problems)
    return LoadedRecipe(recipe, profile, path, profile_path)


def check_recipe_against_profile(recipe: Recipe, profile: CellProfile) -> list[tuple[tuple, str]]:
    """Cross-references a schema cannot see: materials, tools and zones named, targets in reach."""
    out: list[tuple[tuple, str]] = []
    tools = {t.name: t for t in profile.tools}
    zones = [z.name for z in profile.pickup_zones or []]
    lo, hi = profile.workspace.min, profile.workspace.max
    for i, task in enumerate(recipe.tasks):
        if task.kind == "print":
            out += _check_print_task(i, task, profile)
            continue
        if task.kind == "inspect":
            out += _check_inspect_task(i, task, profile)
            continue
        if not profile.pickup_zones or profile.assembly is None:
            out.append((("tasks", i), f"a pick_place task needs pickup_zones and assembly in cell {profile.name!r}"))
            continue
        for j, m in enumerate(task.materials):
            if m not in recipe.materials:
                out.append(
                    (("tasks", i, "materials", j), f"material {m!r} is not in materials: {sorted(recipe.materials)}")
                )
        if task.tool not in tools:
            out.append(
                (("tasks", i, "tool"), f"tool {task.tool!r} is not a tool of cell {profile.name!r}: {sorted(tools)}")
            )
        elif tools[task.tool].kind != "vacuum":
            out.append(
                (
                    ("tasks", i, "tool"),
                    f"tool {task.tool!r} is a {tools[task.tool].kind}, pick_place needs a vacuum tool",
                )
            )
        if task.zone not in zones:
            out.append(
                (("tasks", i, "zone"), f"zone {task.zone!r} is not a pickup zone of cell {profile.name!r}: {zones}")
            )
        if task.fill_rows is not None:
            for j, m in enumerate(task.fill_rows.modules):
                if m not in recipe.materials:
                    out.append(
                        (
                            ("tasks", i, "fill_rows", "modules", j),
                            f"material {m!r} is not in materials: {sorted(recipe.materials)}",
                        )
                    )
                elif m not in task.materials:
                    out.append(
                        (("tasks", i, "fill_rows", "modules", j), f"module {m!r} is not one of the task's materials")
                    )
        for j, t in enumerate(task.targets or []):
            if not all(a <= v <= b for v, a, b in zip(t[:3], lo, hi, strict=True)):
                out.append(
                    (
                        ("tasks", i, "targets", j),
                        f"target {list(t[:3])} is outside the workspace {list(lo)}..{list(hi)}",
                    )
                )
    return out


def _check_print_task(i: int, task: PrintTask, profile: CellProfile) -> list[tuple[tuple, str]]:
    out: list[tuple[tuple, str]] = []
    tools = {t.name: t for t in profile.tools}
    if task.tool not in tools:
        out.append(
            (("tasks", i, "tool"), f"tool {task.tool!r} is not a tool of cell {profile.name!r}: {sorted(tools)}")
        )
    elif tools[task.tool].kind != "extruder":
        out.append((("tasks", i, "tool"), f"tool {task.tool!r} is a {tools[task.tool].kind}, print needs an extruder"))
    if profile.bed is None:
        out.append((("tasks", i), f"a print task needs a bed: in cell {profile.name!r}"))
    if profile.extruder is None:
        out.append((("tasks", i), f"a print task needs an extruder: in cell {profile.name!r}"))
    if task.toolpath.polylines is not None and profile.bed is not None:
        w, h = profile.bed.size
        for j, line in enumerate(task.toolpath.polylines):
            for k, (x, y, _z) in enumerate(line):
                if not (0 <= x <= w and 0 <= y <= h):
                    out.append(
                        (("tasks", i, "toolpath", "polylines", j, k), f"point ({x}, {y}) is off the {w} x {h} mm bed")
                    )
                    break
    return out


def read_points_csv(path: str | Path, polylines: bool = False) -> list[np.ndarray]:
    """Points ``x, y, z`` in mm from a CSV file, as polylines (N >= 2, 3) in file order.

    With ``polylines`` the file starts with the header ``polyline,x,y,z`` and each row's first column names
    the polyline it belongs to (a print's tool path); without, every row is ``x,y,z`` of one polyline (a
    planned path), after an optional first line naming the columns. Blank lines and lines starting with
    ``#`` are skipped.

    Raises :class:`RecipeError` naming the file and line of every problem (a polyline's number of points is
    checked only when none of its rows was refused), and ``OSError`` or ``UnicodeDecodeError`` when the file
    cannot be read.
    """
    name = str(path)
    text = Path(path).read_text(encoding="utf-8")
    problems: list[Problem] = []
    lines: dict[str, list[list[float]]] = {}
    refused: set[str] = set()
    header: list[str] | None = None
    for n, line in enumerate(text.splitlines(), 1):
        row = next(csv.reader([line]), [])
        if not line.strip() or line.lstrip().startswith("#") or all(not c.strip() for c in row):
            continue
        if polylines and header is None:
            header = row
            if [h.strip().lower() for h in header] != ["polyline", "x", "y", "z"]:
                raise RecipeError([Problem(name, n, "", f"expected the header polyline,x,y,z, got {header}")])
            continue
        key, cells = (row[0].strip(), row[1:]) if polylines else ("", row)
        if not polylines and header is None and not lines and not _numbers(cells):
            header = row  # the first line may name the columns
            continue
        problem = _row_problem(line.strip(), row, cells, polylines)
        if problem is None:
            lines.setdefault(key, []).append([float(c) for c in cells])
        else:
            problems.append(Problem(name, n, "", problem))
            refused.add(key)
    if polylines and header is None:
        raise RecipeError([Problem(name, 1, "", "expected the header polyline,x,y,z, got None")])
    for key, pts in lines.items():
        if key not in refused and len(pts) < 2:
            problems.append(Problem(name, None, "", _too_few(key, len(pts), polylines)))
    if not lines and not refused:
        problems.append(Problem(name, None, "", "no points" if polylines else _too_few("", 0, polylines)))
    if problems:
        raise RecipeError(problems)
    return [np.array(p) for p in lines.values()]


def _numbers(cells: list[str]) -> bool:
    try:
        [float(c) for c in cells]
    except ValueError:
        return False
    return True


def _row_problem(line: str, row: list[str], cells: list[str], polylines: bool) -> str | None:
    """What is wrong with a row of :func:`read_points_csv` (``line`` its text, ``cells`` its x, y, z), or None."""
    if polylines and len(row) != 4:
        return f"expected 4 columns, got {len(row)}"
    if not _numbers(cells):
        return f"x, y, z must be numbers, got {cells}" if polylines else f"expected x,y,z numbers in mm, got {line!r}"
    finite = np.all(np.isfinite([float(c) for c in cells]))
    if polylines and not finite:
        return "x, y, z must be finite"
    if len(cells) != 3 or not finite:
        return f"expected three finite numbers x,y,z, got {line!r}"
    return None


def _too_few(key: str, n: int, polylines: bool) -> str:
    if polylines:
        return f"polyline {key!r} has {n} point; 2 or more needed"
    return f"a path needs at least two x,y,z points, found {n}"


def read_toolpath_csv(path: str | Path) -> list[np.ndarray]:
    """Polylines from a CSV file with the header ``polyline,x,y,z`` (mm, bed frame), points in file order
    (:func:`read_points_csv`).

    Raises :class:`RecipeError` naming the file and line of every problem.
    """
    try:
        return read_points_csv(path, polylines=True)
    except FileNotFoundError:
        raise RecipeError([Problem(str(path), None, "", "no such file")]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RecipeError([Problem(str(path), None, "", f"cannot read: {exc}")]) from None


def toolpath_of(task: PrintTask, recipe_path: str | Path) -> list[np.ndarray]:
    """The task's polylines (N, 3) in the bed frame, mm: inline, or read from its CSV file."""
    if task.toolpath.polylines is not None:
        return [np.array(line, float) for line in task.toolpath.polylines]
    return read_toolpath_csv(Path(recipe_path).parent / task.toolpath.csv)


def _check_inspect_task(i: int, task, profile: CellProfile) -> list[tuple[tuple, str]]:
    out: list[tuple[tuple, str]] = []
    tools = {t.name: t for t in profile.tools}
    lo, hi = profile.workspace.min, profile.workspace.max
    if task.tool not in tools:
        out.append(
            (("tasks", i, "tool"), f"tool {task.tool!r} is not a tool of cell {profile.name!r}: {sorted(tools)}")
        )
    if task.inspect == "fibre":
        cam = profile.camera
        if cam.mounting == "eye_in_hand":
            if not task.views:
                out.append((("tasks", i, "views"), "an eye-in-hand camera needs views: camera poses to capture from"))
            if task.tool in tools and cam.tool != task.tool:
                out.append(
                    (("tasks", i, "tool"), f"the camera is on tool {cam.tool!r}, not {task.tool!r}: inspect with it")
                )
        elif task.views:
            out.append((("tasks", i, "views"), "the camera is fixed (mounting: fixed): it has one view, give no views"))
        return out
    if profile.profiler is None:
        out.append((("tasks", i), f"a tape inspection needs a profiler in cell {profile.name!r}"))
    elif task.tool in tools and profile.profiler.tool != task.tool:
        out.append((("tasks", i, "tool"), f"the profiler is on tool {profile.profiler.tool!r}, not {task.tool!r}"))
    for j, q in enumerate(task.path):
        above = (q[0], q[1], q[2] + task.standoff_mm)
        if not all(a <= v <= b for v, a, b in zip(above, lo, hi, strict=True)):
            out.append(
                (
                    ("tasks", i, "path", j),
                    f"{task.standoff_mm:g} mm above {list(q)} is outside the workspace {list(lo)}..{list(hi)}",
                )
            )
    return out
