"""Loading YAML files against the schema, with every problem reported as ``file:line: path: message``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from recipes.errors import Problem, RecipeError
from recipes.schema import CellProfile, MaterialsBlock, Recipe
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
    zones = [z.name for z in profile.pickup_zones]
    lo, hi = profile.workspace.min, profile.workspace.max
    for i, task in enumerate(recipe.tasks):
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
