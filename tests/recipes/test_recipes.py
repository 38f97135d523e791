"""Recipes and cell profiles: the examples, and every kind of mistake reported with its line."""

import json

import pytest

from cell.cli import main
from recipes.errors import RecipeError
from recipes.loader import load_recipe
from states.context import RowState
from states.targets import commit_row, fitting_modules

GOOD = """name: t
cell: {cell}
materials:
  a: {{size: [300, 100, 20], tolerance: 8}}
tasks:
  - kind: pick_place
    materials: [a]
    tool: cladding_tool
    zone: cladding
    targets:
      - [700, 0, 0, 0, 0, 0]
"""


def write(tmp_path, text):
    from pathlib import Path

    cell = Path("recipes/cells/sim_abb_irb4600.yaml").resolve()
    p = tmp_path / "r.yaml"
    p.write_text(text.format(cell=cell))
    return p


def test_the_example_recipe_has_at_least_30_parts():
    loaded = load_recipe("recipes/spandrel_panel.yaml")
    fixed = sum(len(t.targets or []) for t in loaded.recipe.tasks)
    rows = next(t.fill_rows for t in loaded.recipe.tasks if t.fill_rows)
    mats = {m.name: m for m in loaded.materials}

    def fewest(state: RowState) -> int:  # over every order the vision may pick modules in
        fits = fitting_modules(rows, state, mats)
        if not fits:
            return 0
        best = None
        for m in fits:
            s = RowState(state.row, state.progress_mm)
            commit_row(rows, s, mats[m])
            n = 1 + fewest(s)
            best = n if best is None else min(best, n)
        return best

    assert fewest(RowState()) == 4  # e.g. long, long, long, short
    assert fixed + rows.rows * fewest(RowState()) >= 30
    assert {t.tool for t in loaded.recipe.tasks} == {"panel_gripper", "cladding_tool"}
    assert rows.gap_mm == 5.25


def test_a_good_recipe_loads(tmp_path):
    loaded = load_recipe(write(tmp_path, GOOD))
    assert loaded.recipe.tasks[0].targets[0][0] == 700


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        (("tool: cladding_tool", "tool: hammer"), ":8: tasks[0].tool: tool 'hammer' is not a tool of cell"),
        (("zone: cladding", "zone: garden"), ":9: tasks[0].zone: zone 'garden' is not a pickup zone"),
        (("materials: [a]", "materials: [b]"), ":7: tasks[0].materials[0]: material 'b' is not in materials"),
        (("      - [700, 0, 0, 0, 0, 0]", "      - [9000, 0, 0, 0, 0, 0]"), ":11: tasks[0].targets[0]: target [9000.0"),
        (("kind: pick_place", "kind: weld"), ":6: tasks[0]: unknown task kind 'weld': a task's kind is pick_place"),
        (("    targets:\n      - [700, 0, 0, 0, 0, 0]\n", ""), ":6: tasks[0]: give either targets: or fill_rows:"),
        (("name: t", "name: t\ncolour: on"), ":2: colour: unknown key 'colour'"),
        (("tolerance: 8", "tolerance: off"), ":4: materials.a.tolerance: Input should be a valid number"),
    ],
)
def test_mistakes_are_reported_with_file_line_and_path(tmp_path, change, expected):
    p = write(tmp_path, GOOD.replace(*change))
    with pytest.raises(RecipeError) as exc:
        load_recipe(p)
    assert any(line.startswith(str(p)) and expected in line for line in str(exc.value).splitlines()), str(exc.value)


def test_every_problem_at_once(tmp_path):
    p = write(tmp_path, GOOD.replace("tool: cladding_tool", "tool: hammer").replace("zone: cladding", "zone: x"))
    with pytest.raises(RecipeError) as exc:
        load_recipe(p)
    assert len(exc.value.problems) == 2


def test_validate_and_schema_commands(tmp_path, capsys):
    assert main(["validate", "recipes/spandrel_panel.yaml"]) == 0
    assert main(["validate", str(write(tmp_path, GOOD.replace("tool: cladding_tool", "tool: x")))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("RecipeError: ")
    assert main(["schema"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert schema["recipe"]["title"] == "Recipe" and "pickup_zones" in schema["cell_profile"]["properties"]
    # every field says what it is
    for model in schema["cell_profile"]["$defs"].values():
        for name, field in model.get("properties", {}).items():
            assert "description" in field or "$ref" in field or "allOf" in field, (model["title"], name)
