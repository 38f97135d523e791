"""Loading YAML files against the schema, with every problem reported as ``file:line: path: message``."""

from __future__ import annotations

from pathlib import Path
from typing import TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from recipes.errors import Problem, RecipeError
from recipes.schema import MaterialsBlock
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


def load_model(path: str | Path, model: type[M]) -> M:
    """Read ``path`` and validate it as ``model``; raise :class:`RecipeError` listing every problem."""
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
        return model.model_validate(data)
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            loc = tuple(err["loc"])
            problems.append(Problem(name, line_of(lines, loc), _dotted(loc), err["msg"]))
        raise RecipeError(problems) from None


def load_materials(path: str | Path) -> list[Material]:
    """The material dictionary from the ``materials:`` block of a YAML file (a recipe, a scene, ...)."""
    return load_model(path, MaterialsBlock).to_materials()
