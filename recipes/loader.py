"""Loading YAML files against the schema, with every problem reported as ``file:line: path: message``.

Recipes and cell profiles are files people share, so what they make the cell read is limited:

- **Where.** Every file a recipe or a profile names (the recipe's ``cell``, a print's ``toolpath.csv``, the
  camera's ``calibration``) is resolved (symbolic links followed) relative to the file that names it and
  read only when it lies inside that file's folder or below it, inside a folder the cell profile lists in
  ``data_dirs`` (the recipe's files and the profile's own), or inside the bundled examples
  (:data:`BUNDLED`, this package's folder: its cells and toolpath). A cell profile is found in the
  recipe's folder or the bundled examples only (its ``data_dirs`` are not known before it is read).
  Below those folders, hidden files and folders (a name starting with ``.``) are refused. Anything else
  is refused with the file, line and column of the field that names it, and the path as written.
- **What.** Only regular files (not ``/dev/zero``, a FIFO, a socket, a folder), of at most
  :data:`MAX_FILE_BYTES` (YAML: :data:`MAX_YAML_BYTES`), of UTF-8 text without NUL bytes.
- **What a message says of them.** Nothing of a file's content, except that a CSV line that is not a
  point may be quoted (at most :data:`QUOTE_CHARS` printable characters of it) when the file is the
  recipe's own data: in the recipe's folder or the bundled examples (not in ``data_dirs``). YAML itself is
  parsed with the limits of :mod:`recipes.yaml_lines` (aliases, nesting, integers, finite numbers).
- **What it costs.** Meshes, maps, scans and camera images a recipe asks for are sized at load time
  against the limits of the code that would allocate them.
"""

from __future__ import annotations

import csv
import math
import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from recipes.errors import Problem, RecipeError
from recipes.files import (  # the loader's interface too: the ``as`` names are re-exported
    MAX_FILE_BYTES,
    FileRefused,
    dotted,
    load_with_lines,
    quote_text,
    raise_problems,
)
from recipes.files import MAX_PROBLEMS as MAX_PROBLEMS
from recipes.files import MAX_YAML_BYTES as MAX_YAML_BYTES
from recipes.files import QUOTE_CHARS as QUOTE_CHARS
from recipes.files import describe_read_error as describe_read_error
from recipes.files import load_materials as load_materials
from recipes.files import load_model as load_model
from recipes.files import read_text_file as read_text_file
from recipes.files import read_yaml as read_yaml
from recipes.schema import CameraSpec, CellProfile, PrintTask, Recipe, task_camera
from recipes.yaml_lines import column_of, line_of
from vision.frame import MAX_FRAME_PIXELS, file_kind
from vision.materials import Material
from vision.profiles import MAX_RECORDING_POINTS
from vision.surface import MAX_MESH_NODES, grid_nodes

#: The bundled examples (this package's folder: ``cells/``, the example recipes and toolpath), which any
#: recipe may name.
BUNDLED = Path(__file__).resolve().parent
#: At most this many points in one CSV file.
MAX_CSV_POINTS = 1_000_000
#: Folders a profile's ``data_dirs`` may not be, or be inside of.
SYSTEM_DIRS = tuple(Path(p) for p in ("/proc", "/sys", "/dev", "/etc", "/boot", "/run", "/var"))
#: The most cells a print's deposit map may have (the example: 0.56 million).
MAX_MAP_CELLS = 16_000_000
#: The most moves a print may take (the example: a few hundred).
MAX_PRINT_MOVES = 200_000
#: The most inner corners a side of a calibration chessboard (the examples: 9 x 6).
MAX_BOARD_CORNERS = 100


def is_inside(path: Path, root: Path) -> bool:
    """Whether the resolved ``path`` is ``root`` or below it, through no hidden file or folder below it."""
    try:
        rel = path.relative_to(root)
    except ValueError:
        return False
    return not any(part.startswith(".") for part in rel.parts)


def resolve_named_file(name: str, base: Path, roots: Sequence[Path]) -> Path:
    """The file ``name`` (as a recipe or profile writes it, relative to the folder ``base``), resolved, when
    it lies inside one of ``roots`` (see :func:`is_inside`); else :class:`FileRefused`."""
    if not isinstance(name, str) or not name or "\0" in name:
        raise FileRefused("not a file name")
    try:
        path = (base / name).resolve()
    except (OSError, RuntimeError, ValueError) as exc:  # a symbolic link loop, a name too long
        raise FileRefused(f"cannot be resolved ({type(exc).__name__})") from None
    if not any(is_inside(path, root) for root in roots):
        raise FileRefused("outside the folders a recipe may name files in")
    return path


def _roots_text(roots: Sequence[Path]) -> str:
    return ", ".join(str(r) for r in roots)


@dataclass
class LoadedRecipe:
    """A recipe with the cell profile it is written for, both checked against each other."""

    recipe: Recipe
    profile: CellProfile
    recipe_path: Path
    profile_path: Path
    #: where each field is in the recipe and in the profile (:func:`recipes.yaml_lines.line_of`)
    lines: dict = field(default_factory=dict, repr=False)
    profile_lines: dict = field(default_factory=dict, repr=False)

    @property
    def materials(self) -> list[Material]:
        return [spec.to_material(name) for name, spec in self.recipe.materials.items()]

    def material(self, name: str) -> Material:
        return self.recipe.materials[name].to_material(name)

    def place_tolerance(self, task: int, material: str) -> tuple[float, float]:
        """(mm, deg) a placement of ``material`` by pick-and-place task ``task`` may be off the plan: the
        material's ``place_tolerance_*``, else the task's ``tolerance_*``."""
        t = self.recipe.tasks[task]
        spec = self.recipe.materials[material]
        mm = spec.place_tolerance_mm if spec.place_tolerance_mm is not None else t.tolerance_mm
        deg = spec.place_tolerance_deg if spec.place_tolerance_deg is not None else t.tolerance_deg
        return float(mm), float(deg)


def load_profile(path: str | Path) -> CellProfile:
    """A cell profile file, checked: with its ``data_dirs`` and the files it names (see the module docstring)."""
    return load_profile_with_lines(path)[0]


def load_profile_with_lines(path: str | Path) -> tuple[CellProfile, dict]:
    """:func:`load_profile`, and where each field is in the file."""
    path = Path(path)
    profile, lines = load_with_lines(path, CellProfile)
    problems = [_problem(path, lines, loc, msg) for loc, msg in camera_problems(profile)]
    raise_problems(problems + _check_profile_files(profile, path, lines) + _profile_costs(profile, path, lines))
    return profile, lines


def camera_problems(profile: CellProfile) -> list[tuple[tuple, str]]:
    """The cameras' cross-references: unique names, tools of the cell, one default camera per task kind."""
    out: list[tuple[tuple, str]] = []
    tools = [t.name for t in profile.tools]
    seen: set[str] = set()
    for cam, where in _cameras_at(profile):
        if cam.name in seen:
            out.append(((*where, "name"), f"camera names must be unique: {cam.name!r} is used twice"))
        seen.add(cam.name)
        if cam.tool is not None and cam.tool not in tools:
            out.append(((*where, "tool"), f"camera {cam.name!r} is on tool {cam.tool!r}, not one of the tools {tools}"))
    for use in ("pick_place", "print", "inspect"):
        default = [(c, w) for c, w in _cameras_at(profile) if use in c.default_for]
        if len(default) > 1:
            names = [c.name for c, _ in default]
            out.append(
                (
                    (*default[1][1], "default_for"),
                    f"cameras {names} are all default_for {use}: one camera is the default for a kind",
                )
            )
    return out


def _problem(file: Path, lines: dict, loc: tuple, message: str) -> Problem:
    """A problem at the field ``loc`` of ``file``, with its line and column."""
    return Problem(str(file), line_of(lines, loc), dotted(loc), message, column_of(lines, loc))


def _check_profile_files(profile: CellProfile, path: Path, lines: dict) -> list[Problem]:
    """Resolve and check the profile's ``data_dirs`` (kept in ``profile._data_roots``) and its calibration
    file."""
    problems: list[Problem] = []
    base = path.resolve().parent
    roots: list[Path] = []
    for i, entry in enumerate(profile.data_dirs):
        loc = ("data_dirs", i)
        try:
            d = (base / entry).resolve() if entry and "\0" not in entry else None
        except (OSError, RuntimeError, ValueError):
            d = None
        if d is None or not d.is_dir():
            problems.append(_problem(path, lines, loc, f"data_dirs entry {quote_text(entry, 80)} is not a folder"))
        elif d == Path(d.anchor) or any(d == s or s in d.parents for s in SYSTEM_DIRS):
            problems.append(
                _problem(path, lines, loc, f"data_dirs entry {quote_text(entry, 80)}: refused, a system folder")
            )
        else:
            roots.append(d)
    profile._data_roots = roots
    for cam, where in _cameras_at(profile):
        if cam.calibration is None:
            continue
        loc = (*where, "calibration")
        allowed = [base, *roots, BUNDLED]
        try:
            file = resolve_named_file(cam.calibration, base, allowed)
            if file.exists():
                mode = os.stat(file).st_mode
                if not stat.S_ISREG(mode):
                    raise FileRefused(f"not a regular file ({file_kind(mode)})")
                if os.stat(file).st_size > MAX_FILE_BYTES:
                    raise FileRefused(f"more than the {MAX_FILE_BYTES} bytes a file may have")
        except OSError as exc:
            problems.append(
                _problem(
                    path,
                    lines,
                    loc,
                    f"calibration file {quote_text(cam.calibration, 80)}: {describe_read_error(exc)}"
                    + (f" (allowed: {_roots_text(allowed)})" if isinstance(exc, FileRefused) else ""),
                )
            )
    return problems


def _cameras_at(profile: CellProfile) -> list[tuple[CameraSpec, tuple]]:
    """The profile's cameras, each with where it is written (``camera`` or ``cameras[i]``)."""
    if profile.camera is not None:
        return [(profile.camera, ("camera",))]
    return [(c, ("cameras", i)) for i, c in enumerate(profile.cameras)]


def _profile_costs(profile: CellProfile, path: Path, lines: dict) -> list[Problem]:
    out = []
    for cam, where in _cameras_at(profile):
        if cam.width * cam.height > MAX_FRAME_PIXELS:
            out.append(
                _problem(
                    path,
                    lines,
                    (*where, "width"),
                    f"a {cam.width} x {cam.height} camera: more than the {MAX_FRAME_PIXELS} pixels of the largest "
                    "frame",
                )
            )
    if max(profile.chessboard.pattern) > MAX_BOARD_CORNERS:
        out.append(
            _problem(
                path,
                lines,
                ("chessboard", "pattern"),
                f"{list(profile.chessboard.pattern)}: more than {MAX_BOARD_CORNERS} inner corners a side",
            )
        )
    return out


def load_recipe(path: str | Path) -> LoadedRecipe:
    """A recipe and its cell profile; every problem of either, with lines, in one :class:`RecipeError`.

    The cell profile is found in the recipe's folder (or below) or the bundled examples; a print's toolpath
    CSV in the recipe's folder, the profile's ``data_dirs`` or the bundled examples, and is read and checked
    here (see the module docstring).
    """
    path = Path(path)
    recipe, lines = load_with_lines(path, Recipe)
    base = path.resolve().parent
    try:
        profile_path = resolve_named_file(recipe.cell, base, [base, BUNDLED])
    except FileRefused as exc:
        where = f"the recipe's folder and the bundled examples: {_roots_text([base, BUNDLED])}"
        raise RecipeError(
            [_problem(path, lines, ("cell",), f"cell profile {quote_text(recipe.cell, 80)}: refused: {exc} ({where})")]
        ) from None
    if not profile_path.exists():  # a special file is refused by load_profile
        raise RecipeError(
            [Problem(str(path), line_of(lines, ("cell",)), "cell", f"cell profile {profile_path} not found")]
        )
    profile, profile_lines = load_profile_with_lines(profile_path)
    problems = [
        Problem(str(path), line_of(lines, loc), dotted(loc), msg)
        for loc, msg in check_recipe_against_profile(recipe, profile)
    ]
    problems += _check_toolpaths(recipe, profile, path, lines)
    raise_problems(problems)
    return LoadedRecipe(recipe, profile, path, profile_path, lines, profile_lines)


def _check_toolpaths(recipe: Recipe, profile: CellProfile, path: Path, lines: dict) -> list[Problem]:
    """Resolve every print task's toolpath CSV (kept in ``toolpath._file``), read it, and size the print."""
    problems: list[Problem] = []
    base = path.resolve().parent
    allowed = [base, *profile._data_roots, BUNDLED]
    for i, task in enumerate(recipe.tasks):
        if task.kind != "print":
            continue
        if task.toolpath.csv is not None:
            loc = ("tasks", i, "toolpath", "csv")
            try:
                file = resolve_named_file(task.toolpath.csv, base, allowed)
            except FileRefused as exc:
                problems.append(
                    _problem(
                        path,
                        lines,
                        loc,
                        f"toolpath file {quote_text(task.toolpath.csv, 80)}: refused: {exc} "
                        f"(the recipe's folder, the cell's data_dirs and the bundled examples: {_roots_text(allowed)})",
                    )
                )
                continue
            task.toolpath._file = file
            task.toolpath._quote = is_inside(file, base) or is_inside(file, BUNDLED)
            try:
                polylines = toolpath_of(task, path)
            except RecipeError as exc:
                problems += [
                    (
                        Problem(q.file, q.line, dotted(loc), q.message, q.column)  # the CSV's line, the field naming it
                        if q.file == str(file) and q.line
                        else q
                        if q.file != str(file)
                        else _problem(path, lines, loc, f"{q.file}: {q.message}")
                    )
                    for q in exc.problems
                ]
                continue
        else:
            polylines = [np.asarray(p, float) for p in task.toolpath.polylines or []]
        length = sum(float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) for p in polylines)
        if length / task.move_mm > MAX_PRINT_MOVES:
            problems.append(
                _problem(
                    path,
                    lines,
                    ("tasks", i, "move_mm"),
                    f"{length:.0f} mm of toolpath in moves of {task.move_mm:g} mm: more than {MAX_PRINT_MOVES} moves",
                )
            )
    return problems


def check_recipe_against_profile(recipe: Recipe, profile: CellProfile) -> list[tuple[tuple, str]]:
    """Cross-references a schema cannot see: materials, tools and zones named, targets in reach."""
    out: list[tuple[tuple, str]] = []
    tools = {t.name: t for t in profile.tools}
    zones = [z.name for z in profile.pickup_zones or []]
    lo, hi = profile.workspace.min, profile.workspace.max
    for i, task in enumerate(recipe.tasks):
        try:
            cam = task_camera(profile, task)
        except KeyError as exc:
            out.append((("tasks", i, "camera") if getattr(task, "camera", None) else ("tasks", i), exc.args[0]))
        else:
            if cam is not None and cam.mounting == "fixed" and task.kind in ("pick_place", "print"):
                out.append(
                    (
                        ("tasks", i, "camera") if task.camera else ("tasks", i),
                        f"camera {cam.name!r} is fixed: a {task.kind} task takes its camera to where it looks "
                        "(an eye-in-hand one)",
                    )
                )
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
    if profile.bed is not None:
        w, h = profile.bed.size
        cells = math.ceil(w / task.map.cell_mm) * math.ceil(h / task.map.cell_mm)
        if cells > MAX_MAP_CELLS:
            out.append(
                (
                    ("tasks", i, "map", "cell_mm"),
                    f"cells of {task.map.cell_mm:g} mm over the {w:g} x {h:g} mm bed: {cells} cells, more than "
                    f"{MAX_MAP_CELLS}",
                )
            )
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


def read_points_csv(path: str | Path, polylines: bool = False, quote: bool = True) -> list[np.ndarray]:
    """Points ``x, y, z`` in mm from a CSV file, as polylines (N >= 2, 3) in file order.

    With ``polylines`` the file starts with the header ``polyline,x,y,z`` and each row's first column names
    the polyline it belongs to (a print's tool path); without, every row is ``x,y,z`` of one polyline (a
    planned path), after an optional first line naming the columns. Blank lines and lines starting with
    ``#`` are skipped.

    Raises :class:`RecipeError` naming the file and line of every problem (a polyline's number of points is
    checked only when none of its rows was refused; at most :data:`MAX_PROBLEMS` are listed), quoting a bad
    line (at most :data:`QUOTE_CHARS` printable characters of it) only with ``quote``; and ``OSError`` or
    ``UnicodeDecodeError`` when the file cannot be read (:func:`read_text_file`: a special, binary or too
    large file is a :class:`FileRefused`).
    """
    name = str(path)
    text = read_text_file(path, MAX_FILE_BYTES)
    problems: list[Problem] = []
    lines: dict[str, list[list[float]]] = {}
    refused: set[str] = set()
    header: list[str] | None = None
    count = 0
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            row = next(csv.reader([line]), [])
        except csv.Error:
            row = None
        if row is not None and all(not c.strip() for c in row):
            continue
        if polylines and header is None:
            if row is None or [h.strip().lower() for h in row] != ["polyline", "x", "y", "z"]:
                got = (
                    f", got {quote_text(line)}" if quote else " (the line is not quoted: the file is not the recipe's)"
                )
                raise RecipeError([Problem(name, n, "", f"expected the header polyline,x,y,z{got}")])
            header = row
            continue
        if row is None:
            problems.append(Problem(name, n, "", "not a CSV line"))
            refused.add("")
            continue
        key, cells = (row[0].strip(), row[1:]) if polylines else ("", row)
        if not polylines and header is None and not lines and not _numbers(cells):
            header = row  # the first line may name the columns
            continue
        problem = _row_problem(line.strip(), row, cells, polylines, quote)
        if problem is None:
            lines.setdefault(key, []).append([float(c) for c in cells])
            count += 1
            if count > MAX_CSV_POINTS:
                raise RecipeError([Problem(name, n, "", f"more than {MAX_CSV_POINTS} points")])
        else:
            problems.append(Problem(name, n, "", problem))
            refused.add(key)
    if polylines and header is None:
        raise RecipeError([Problem(name, 1, "", "expected the header polyline,x,y,z, got nothing")])
    for key, pts in lines.items():
        if key not in refused and len(pts) < 2:
            problems.append(Problem(name, None, "", _too_few(key, len(pts), polylines, quote)))
    if not lines and not refused:
        problems.append(Problem(name, None, "", "no points" if polylines else _too_few("", 0, polylines, quote)))
    raise_problems(problems)
    return [np.array(p) for p in lines.values()]


def _numbers(cells: list[str]) -> bool:
    try:
        [float(c) for c in cells]
    except ValueError:
        return False
    return True


def _row_problem(line: str, row: list[str], cells: list[str], polylines: bool, quote: bool = True) -> str | None:
    """What is wrong with a row of :func:`read_points_csv` (``line`` its text, ``cells`` its x, y, z), or None;
    the line is quoted (:func:`recipes.files.quote_text`) only with ``quote``."""
    got = f", got {quote_text(line)}" if quote else ""
    if polylines and len(row) != 4:
        return f"expected 4 columns, got {len(row)}"
    if not _numbers(cells):
        return f"x, y, z must be numbers{got}" if polylines else f"expected x,y,z numbers in mm{got}"
    finite = np.all(np.isfinite([float(c) for c in cells]))
    if polylines and not finite:
        return "x, y, z must be finite"
    if len(cells) != 3 or not finite:
        return f"expected three finite numbers x,y,z{got}"
    return None


def _too_few(key: str, n: int, polylines: bool, quote: bool = True) -> str:
    if polylines:
        return f"polyline {quote_text(key) if quote else 'of the file'} has {n} point; 2 or more needed"
    return f"a path needs at least two x,y,z points, found {n}"


def read_toolpath_csv(path: str | Path, quote: bool = True) -> list[np.ndarray]:
    """Polylines from a CSV file with the header ``polyline,x,y,z`` (mm, bed frame), points in file order
    (:func:`read_points_csv`).

    Raises :class:`RecipeError` naming the file and line of every problem.
    """
    try:
        return read_points_csv(path, polylines=True, quote=quote)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise RecipeError([Problem(str(path), None, "", describe_read_error(exc))]) from None


def toolpath_of(task: PrintTask, recipe_path: str | Path) -> list[np.ndarray]:
    """The task's polylines (N, 3) in the bed frame, mm: inline, or read from its CSV file.

    The CSV file is the one :func:`load_recipe` resolved and checked; for a task that did not come from it,
    the file is resolved relative to the recipe as the loader would (its folder or the bundled examples).
    """
    if task.toolpath.polylines is not None:
        return [np.array(line, float) for line in task.toolpath.polylines]
    file, quote = task.toolpath._file, task.toolpath._quote
    if file is None:
        base = Path(recipe_path).resolve().parent
        try:
            file = resolve_named_file(task.toolpath.csv, base, [base, BUNDLED])
        except FileRefused as exc:
            raise RecipeError(
                [Problem(str(recipe_path), None, "toolpath.csv", f"{quote_text(str(task.toolpath.csv), 80)}: {exc}")]
            ) from None
        quote = True
    return read_toolpath_csv(file, quote=quote)


def _check_inspect_task(i: int, task, profile: CellProfile) -> list[tuple[tuple, str]]:
    out: list[tuple[tuple, str]] = []
    tools = {t.name: t for t in profile.tools}
    lo, hi = profile.workspace.min, profile.workspace.max
    if task.tool not in tools:
        out.append(
            (("tasks", i, "tool"), f"tool {task.tool!r} is not a tool of cell {profile.name!r}: {sorted(tools)}")
        )
    if task.inspect == "fibre":
        lo_s, hi_s = task.space.min, task.space.max
        nodes = grid_nodes(hi_s[0] - lo_s[0], hi_s[1] - lo_s[1], task.element_mm)
        if nodes > MAX_MESH_NODES:
            out.append(
                (
                    ("tasks", i, "element_mm"),
                    f"elements of {task.element_mm:g} mm over the space: {nodes:.3g} mesh nodes, more than "
                    f"{MAX_MESH_NODES}",
                )
            )
        try:
            cam = task_camera(profile, task)
        except KeyError:
            return out  # reported with the task's camera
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
    if profile.profiler is not None:
        pts = np.asarray(task.path, float)
        length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        points = length / task.speed_mm_s * profile.profiler.rate_hz * profile.profiler.points
        if not points <= MAX_RECORDING_POINTS:
            out.append(
                (
                    ("tasks", i, "speed_mm_s"),
                    f"{length:.0f} mm at {task.speed_mm_s:g} mm/s, {profile.profiler.rate_hz:g} profiles a second of "
                    f"{profile.profiler.points} points: {points:.3g} points, more than {MAX_RECORDING_POINTS}",
                )
            )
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
