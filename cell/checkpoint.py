"""A run folder's records read back for a resume, and checked before anything is done with them.

``run.json`` (what was run), ``checkpoint.json`` (the state, the progress and, in a dry run, the sim world)
are the cell's own files, but a folder may have been damaged, truncated, edited or sent from elsewhere:
:func:`read_run_file` reads one as :func:`recipes.loader.read_text_file` reads (a regular file of at most
:data:`MAX_RUN_FILE_BYTES`) and as JSON (NaN and infinities read as None); :func:`check_run_info`,
:func:`restore_progress` (with :func:`progress_problem` against the recipe) and :func:`restore_world` turn
every way the records can be wrong into a :class:`~cell.runs.RunError` naming the folder and what is wrong,
never a traceback, and never a crash later in the resumed run.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path

import numpy as np
from pydantic import TypeAdapter, ValidationError

from cell.runs import FRAME_POLICIES, RunError
from drivers.world.build import build_sim
from drivers.world.faults import FaultPlan
from drivers.world.scene import SceneError
from drivers.world.world import SimWorld
from recipes.loader import LoadedRecipe, describe_read_error, read_text_file
from states.context import Progress
from vision.poses import is_rigid

#: The largest ``run.json`` or ``checkpoint.json`` a resume reads, bytes.
MAX_RUN_FILE_BYTES = 64 * 2**20
#: What ``run.json`` holds: each key's JSON types (a missing key takes the run's default).
_RUN_INFO_TYPES = {
    "recipe": (str,),
    "sim": (bool,),
    "robot": (str,),
    "camera": (str, type(None)),
    "speed_scale": (int, float),
    "seed": (int,),
    "faults": (list,),
    "frames": (str,),
    "wall_seconds": (int, float),
}


def read_run_file(run_dir: Path, name: str) -> object:
    """A run folder's JSON file (``run.json``, ``checkpoint.json``) as data (NaN and infinities read as None);
    a missing, special, too large, binary or malformed one is a :class:`RunError` naming it, never quoting it."""
    try:
        text = read_text_file(run_dir / name, MAX_RUN_FILE_BYTES)
    except FileNotFoundError:
        raise RunError(f"{run_dir}: not a run folder (no {name})") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise RunError(f"{run_dir}: damaged run files ({name}: {describe_read_error(exc)})") from None
    try:
        return json.loads(text, parse_constant=lambda _name: None)
    except json.JSONDecodeError as exc:
        raise RunError(
            f"{run_dir}: damaged run files ({name} is not JSON: {exc.msg} at line {exc.lineno} column {exc.colno})"
        ) from None
    except (ValueError, RecursionError) as exc:  # a number of thousands of digits, nesting thousands deep
        raise RunError(
            f"{run_dir}: damaged run files ({name}: JSON the cell does not read, {type(exc).__name__})"
        ) from None


def check_run_info(run_dir: Path, info: object) -> None:
    """``run.json`` is a run's record: the keys a run writes, of their types and ranges; else :class:`RunError`."""

    def bad(what: str) -> RunError:
        return RunError(f"{run_dir}: damaged run files (run.json: {what})")

    if not isinstance(info, dict):
        raise RunError(f"{run_dir}: damaged run files (run.json or checkpoint.json is not a run's record)")
    if info.get("command") == "calibrate":
        raise RunError(f"{run_dir}: a calibration's run folder: continue it with 'cell calibrate --resume {run_dir}'")
    if not isinstance(info.get("recipe"), str) or not info["recipe"]:
        raise bad("it names no recipe")
    for key, kinds in _RUN_INFO_TYPES.items():
        v = info.get(key)
        if key in info and (not isinstance(v, kinds) or (bool not in kinds and isinstance(v, bool))):
            raise bad(f"{key} is not a {' or '.join(t.__name__ for t in kinds)}")
    if "speed_scale" in info and not 0.0 < info["speed_scale"] <= 1.0:
        raise bad("speed_scale is not in (0, 1]")
    if "seed" in info and not 0 <= info["seed"] < 2**32:
        raise bad("seed is not in 0 .. 2**32 - 1")
    if not all(isinstance(f, str) for f in info.get("faults", [])):
        raise bad("faults are not texts")
    if info.get("frames", "decisions") not in FRAME_POLICIES:
        raise bad(f"frames is not one of {', '.join(FRAME_POLICIES)}")
    if "wall_seconds" in info and not info["wall_seconds"] >= 0:
        raise bad("wall_seconds is negative")


def restore_progress(run_dir: Path, data: dict) -> Progress:
    """The checkpoint's progress, its types checked against :class:`~states.context.Progress` (strictly, as
    JSON), then built by ``Progress.from_json``; else :class:`RunError`."""
    try:
        TypeAdapter(Progress).validate_json(json.dumps(data), strict=True)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(part) for part in err["loc"] if part != "[key]")
        raise RunError(f"{run_dir}: damaged checkpoint (progress.{where[:80]}: {err['msg']})") from None
    except (ValueError, RecursionError) as exc:
        raise RunError(f"{run_dir}: damaged checkpoint (progress: {type(exc).__name__})") from None
    try:
        return Progress.from_json(data)
    except Exception as exc:  # whatever a malformed record makes the constructor raise
        raise RunError(f"{run_dir}: damaged checkpoint (progress: {type(exc).__name__})") from None


def _pose_ok(T: object) -> bool:
    """A 4x4 rigid transform within a kilometre, as JSON lists."""
    try:
        a = np.array(T, dtype=float)
    except (TypeError, ValueError):
        return False
    return a.shape == (4, 4) and is_rigid(a, tol=1e-3) and bool(np.abs(a[:3, 3]).max() <= 1e6)


def _finite(values: object, n: int | None = None) -> bool:
    try:
        a = np.array(values, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return False
    return (n is None or a.size == n) and bool(np.all(np.isfinite(a)))


def progress_problem(progress: Progress, loaded: LoadedRecipe) -> str | None:
    """What in a checkpoint's progress does not fit the recipe and its cell (task numbers, tools, materials,
    poses), or None."""
    n = len(loaded.recipe.tasks)
    tools = {t.name for t in loaded.profile.tools}
    materials = set(loaded.recipe.materials)
    if not 0 <= progress.task <= n:
        return f"task: {progress.task} is not a task of the recipe (0 .. {n})"
    if progress.active_tool is not None and progress.active_tool not in tools:
        return "active_tool: not a tool of the cell"
    if progress.holding is not None and progress.holding not in materials:
        return "holding: not a material of the recipe"
    if progress.T_tcp_part is not None and not _pose_ok(progress.T_tcp_part):
        return "T_tcp_part: not a rigid 4x4 pose"
    cameras = {c.name for c in loaded.profile.cameras}
    for name, cal in progress.calibrations.items():
        if name not in cameras:
            return f"calibrations.{name[:40]}: not a camera of the cell"
        if not _pose_ok(cal.T_flange_cam):
            return f"calibrations.{name}.T_flange_cam: not a rigid 4x4 pose"
        if cal.picks < 0 or not 0 <= cal.task <= n:
            return f"calibrations.{name}: not a task and placement count of the recipe"
    for key in ("retries", "inspect_unseen"):
        if (getattr(progress, key) or 0) < 0:
            return f"{key}: negative"
    for key in ("printed_tasks", "inspected_tasks"):
        if not all(0 <= i < n for i in getattr(progress, key)):
            return f"{key}: not tasks of the recipe"
    for i, p in enumerate(progress.placements):
        if not (0 <= p.task < n and p.target >= 0 and (p.row is None or p.row >= 0)):
            return f"placements[{i}]: not a target of the recipe"
        if p.material not in materials:
            return f"placements[{i}].material: not a material of the recipe"
        targets = getattr(loaded.recipe.tasks[p.task], "targets", None)
        if targets is not None and p.target >= len(targets):
            return f"placements[{i}].target: not a target of the recipe"
        if not _finite(p.planned, 6) or (p.measured is not None and not _finite(p.measured, 3)):
            return f"placements[{i}]: not a pose of six finite numbers"
        errors = (p.error_mm, p.error_deg, p.error_z_mm, p.tilt_deg, p.measured_top_z)
        if not _finite([v for v in errors if v is not None]):
            return f"placements[{i}]: errors not finite"
    for k, r in progress.rows.items():
        if not 0 <= k < n or r.row < 0 or not _finite([r.progress_mm, r.offset_mm]):
            return f"rows.{k}: not a row of the recipe"
    return None


def restore_world(run_dir: Path, data: dict, loaded: LoadedRecipe, info: dict) -> SimWorld:
    """A dry run's world from its checkpoint: first checked to have the shape of the world the recipe builds
    (the same keys, the same kinds of values, vectors and matrices of the same sizes), then built; else
    :class:`RunError`."""
    try:
        ref = build_sim(loaded, int(info.get("seed", 0)), FaultPlan.parse(info.get("faults") or [])).to_json()
    except (ValueError, KeyError, SceneError) as exc:
        raise RunError(f"{run_dir}: the recipe's sim world cannot be built ({type(exc).__name__}: {exc})") from None
    if isinstance(data, dict) and "cam_mounts" not in data and ref["cam_mounts"] == {}:
        data = {**data, "cam_mounts": {}}  # a world of one camera checkpointed before cells had several
    problem = _shape_problem(data, ref, "world")
    if problem:
        raise RunError(f"{run_dir}: damaged checkpoint: its sim world ({problem[:200]})")
    try:
        world = SimWorld.from_json(data)
    except Exception as exc:  # whatever a malformed record makes the constructors raise
        raise RunError(
            f"{run_dir}: damaged checkpoint: its sim world ({type(exc).__name__}: {str(exc)[:120]})"
        ) from None
    problem = _typed_problem(world, SimWorld, "world")
    names = {b.name for b in world.scene.boxes}
    if problem is None and world.attached is not None and not 0 <= world.attached < len(world.scene.boxes):
        problem = "world.attached: not one of its parts"
    if problem is None and any(r.part not in names for r in world.releases):
        problem = "world.releases: a part that is not one of its parts"
    if problem is None and world.active_tool not in world.tools:
        problem = "world.active_tool: not one of its tools"
    if problem:
        raise RunError(f"{run_dir}: damaged checkpoint: its sim world ({problem[:200]})")
    return world


def _hints(cls: type) -> dict[str, object]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # a hint that does not resolve at run time: that class is not checked
        return {}


def _typed_problem(value: object, hint: object, where: str, depth: int = 0) -> str | None:
    """Where ``value`` (a world built from a checkpoint) is not of its declared type ``hint``: dataclasses field
    by field, lists, tuples and mappings item by item, numbers finite, arrays numeric and finite; or None.
    Types it does not know are taken as they are."""
    if depth > 24 or hint is typing.Any:
        return None
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if any(_typed_problem(value, a, where, depth + 1) is None for a in args):
            return None
        return f"{where}: not of the type a world has there"
    if hint is type(None):
        return None if value is None else f"{where}: expected nothing"
    if hint is np.ndarray:
        if not isinstance(value, np.ndarray) or value.dtype.kind not in "fiub":
            return f"{where}: expected numbers"
        if where.rsplit(".", 1)[-1].startswith("T_") and not _pose_ok(value):  # T_a_b: a pose, by the convention
            return f"{where}: not a rigid 4x4 pose"
        return None if value.dtype.kind != "f" or np.all(np.isfinite(value)) else f"{where}: numbers not finite"
    if hint is bool:
        return None if isinstance(value, (bool, np.bool_)) else f"{where}: expected true or false"
    if hint is int:
        ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
        return None if ok else f"{where}: expected an integer"
    if hint is float:
        ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
        return None if ok and np.isfinite(value) else f"{where}: expected a finite number"
    if hint is str:
        return None if isinstance(value, str) else f"{where}: expected a text"
    if origin is list:
        if not isinstance(value, list):
            return f"{where}: expected a list"
        return next(
            (p for i, v in enumerate(value) if (p := _typed_problem(v, args[0], f"{where}[{i}]", depth + 1))), None
        )
    if origin is tuple:
        if not isinstance(value, (tuple, list)):
            return f"{where}: expected a list"
        items = args[:1] * len(value) if len(args) == 2 and args[1] is Ellipsis else args
        if len(items) != len(value):
            return f"{where}: {len(value)} values, expected {len(items)}"
        return next(
            (
                p
                for i, (v, a) in enumerate(zip(value, items, strict=True))
                if (p := _typed_problem(v, a, f"{where}[{i}]", depth + 1))
            ),
            None,
        )
    if origin is dict:
        if not isinstance(value, dict):
            return f"{where}: expected a mapping"
        for k, v in value.items():
            p = _typed_problem(k, args[0], f"{where} key", depth + 1) or _typed_problem(
                v, args[1], f"{where}.{str(k)[:40]}", depth + 1
            )
            if p:
                return p
        return None
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if not isinstance(value, hint):
            return f"{where}: expected a {hint.__name__}"
        hints = _hints(hint)
        for f in dataclasses.fields(hint):
            if f.name in hints:
                p = _typed_problem(getattr(value, f.name, None), hints[f.name], f"{where}.{f.name}", depth + 1)
                if p:
                    return p
    return None


def _shape_problem(got: object, ref: object, where: str) -> str | None:
    """Where ``got`` (JSON data) has not the shape of ``ref`` (the same kind of data freshly made), or None.

    Mappings have the same keys; numbers, texts and booleans stay so (a ``None`` in ``ref`` takes anything);
    a list of numbers or of lists (a vector, a matrix, a path) has the same length; the items of another
    list (parts, releases, beads: their number changes as the run goes) each have the shape of ``ref``'s first.
    """
    if ref is None:
        return None
    if isinstance(ref, bool):
        return None if isinstance(got, bool) else f"{where}: expected true or false"
    if isinstance(ref, (int, float)):
        ok = isinstance(got, (int, float)) and not isinstance(got, bool)
        return None if ok else f"{where}: expected a number"
    if isinstance(ref, str):
        return None if isinstance(got, str) else f"{where}: expected a text"
    if isinstance(ref, dict):
        if not isinstance(got, dict):
            return f"{where}: expected an object"
        if set(got) != set(ref):
            odd = sorted(str(k)[:40] for k in set(got) ^ set(ref))[:3]
            return f"{where}: other keys than a world's ({', '.join(odd)})"
        return next((p for k in ref if (p := _shape_problem(got[k], ref[k], f"{where}.{k}"))), None)
    if isinstance(ref, list):
        if not isinstance(got, list):
            return f"{where}: expected a list"
        if not ref:
            return None
        fixed = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in ref) or all(
            isinstance(x, list) for x in ref
        )
        if fixed:
            if len(got) != len(ref):
                return f"{where}: {len(got)} values, expected {len(ref)}"
            return next(
                (
                    p
                    for i, (g, r) in enumerate(zip(got, ref, strict=True))
                    if (p := _shape_problem(g, r, f"{where}[{i}]"))
                ),
                None,
            )
        return next((p for i, g in enumerate(got) if (p := _shape_problem(g, ref[0], f"{where}[{i}]"))), None)
    return None
