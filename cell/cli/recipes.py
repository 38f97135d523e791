"""``cell validate`` (a recipe and its cell profile), ``cell schema`` and ``cell machine``."""

from __future__ import annotations

import argparse

import numpy as np


def register(sub) -> None:
    """Add ``validate`` and ``schema`` to the subcommands ``sub``."""
    v = sub.add_parser(
        "validate",
        help="check a recipe and its cell profile, everything the plan implies (every pose against the workspace "
        "and reach, every file, units, zones, targets), or a cell profile alone; exit 0 or 2",
    )
    v.add_argument("recipe", help="a recipe, or a cell profile")
    v.set_defaults(func=_cmd_validate)

    sc = sub.add_parser("schema", help="print the JSON Schema of recipes and cell profiles")
    sc.set_defaults(func=_cmd_schema)


def register_machine(sub) -> None:
    """Add ``machine`` to the subcommands ``sub`` (the last of ``cell --help``)."""
    m = sub.add_parser("machine", help="print the state diagram (Mermaid)")
    m.set_defaults(func=_cmd_machine)


def _is_profile(path: str) -> bool:
    """Whether the YAML file at ``path`` is a cell profile (a ``robot:`` and ``tools:``, no ``tasks:``)."""
    from recipes.errors import RecipeError
    from recipes.loader import read_yaml

    try:
        data, _ = read_yaml(path)
    except RecipeError:
        return False  # load_recipe says what is wrong with it
    return isinstance(data, dict) and "tasks" not in data and "robot" in data and "tools" in data


def _cmd_validate(args: argparse.Namespace) -> int:
    from recipes.loader import toolpath_of
    from states.preflight import check_profile, load_checked

    if _is_profile(args.recipe):
        profile = check_profile(args.recipe)
        kinds = [t.kind for t in profile.tools]
        cams = (
            f"camera {profile.camera.mounting}"
            if profile.camera is not None
            else "cameras " + ", ".join(f"{c.name} ({c.mounting})" for c in profile.cameras)
        )
        print(
            f"{args.recipe}: ok (cell profile {profile.name}: {len(kinds)} tools, "
            f"{len(profile.pickup_zones)} pickup zones, {cams}"
            f"{', bed' if profile.bed else ''}{', profiler' if profile.profiler else ''})"
        )
        return 0
    loaded = load_checked(args.recipe)
    tasks = loaded.recipe.tasks
    n = sum(len(t.targets or []) for t in tasks if t.kind == "pick_place")
    rows = sum(1 for t in tasks if t.kind == "pick_place" and t.fill_rows)
    prints = [t for t in tasks if t.kind == "print"]
    printed = ""
    if prints:
        lines = [toolpath_of(t, args.recipe) for t in prints]
        mm = sum(float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) for ls in lines for p in ls)
        printed = f", {len(prints)} prints of {sum(len(ls) for ls in lines)} polylines, {mm:.0f} mm"
    inspected = [t.inspect for t in tasks if t.kind == "inspect"]
    if inspected:
        kinds = ", ".join(f"{inspected.count(k)} {k}" for k in ("fibre", "tape") if k in inspected)
        printed += f", inspections: {kinds}"
    print(
        f"{args.recipe}: ok ({len(tasks)} tasks, {n} fixed targets, {rows} row fills{printed}; "
        f"cell {loaded.profile.name})"
    )
    return 0


def _cmd_schema(args: argparse.Namespace) -> int:
    from cell.runs import json_text
    from recipes.schema import CellProfile, Recipe

    print(json_text({"recipe": Recipe.model_json_schema(), "cell_profile": CellProfile.model_json_schema()}, indent=1))
    return 0


def _cmd_machine(args: argparse.Namespace) -> int:
    from cell.machine import mermaid

    print(mermaid())
    return 0
