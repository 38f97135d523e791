"""A yes/no field takes YAML's true and false only: not on/yes (which the loader keeps as strings), nor 1."""

import inspect
from pathlib import Path

import pydantic
import pytest

import recipes.schema as schema
from recipes.errors import RecipeError
from recipes.loader import load_profile, load_recipe

CELL = Path("recipes/cells/sim_abb_irb4600.yaml").resolve()
PRINT = Path("recipes/tensile_mesh_print.yaml").resolve()


def profile_with_filters(tmp_path, value: str) -> tuple[Path, int]:
    """The example cell profile with ``camera.filters.spatial: value``; the file and that line."""
    text = CELL.read_text()
    head = "camera:\n  kind: sim\n"
    assert head in text
    p = tmp_path / "cell.yaml"
    p.write_text(text.replace(head, head + f"  filters:\n    spatial: {value}\n"))
    line = 1 + p.read_text().splitlines().index(f"    spatial: {value}")
    return p, line


def print_recipe_with_survey(tmp_path, value: str) -> tuple[Path, int]:
    """The example print recipe (its cell and toolpath where they are) with ``map.survey: value``."""
    text = PRINT.read_text()
    cell, csv = "cell: cells/sim_ur10_print.yaml", "toolpath: {csv: tensile_mesh.csv}"
    assert cell in text and csv in text and "survey: true}" in text
    text = text.replace(cell, f"cell: {PRINT.parent / 'cells/sim_ur10_print.yaml'}")
    text = text.replace(csv, f"toolpath: {{csv: {PRINT.parent / 'tensile_mesh.csv'}}}")
    text = text.replace("survey: true}", f"survey: {value}}}")
    p = tmp_path / "print.yaml"
    p.write_text(text)
    line = 1 + next(i for i, row in enumerate(text.splitlines()) if f"survey: {value}" in row)
    return p, line


@pytest.mark.parametrize("value", ["on", '"yes"', "1", "off", "no", "0"])
def test_on_yes_and_1_are_not_booleans(tmp_path, value):
    p, line = profile_with_filters(tmp_path, value)
    with pytest.raises(RecipeError) as exc:
        load_profile(p)
    assert str(exc.value).splitlines() == [f"{p}:{line}: camera.filters.spatial: Input should be a valid boolean"]


@pytest.mark.parametrize("value", ["on", '"yes"', "1"])
def test_a_recipe_bool_is_strict_too(tmp_path, value):
    p, line = print_recipe_with_survey(tmp_path, value)
    with pytest.raises(RecipeError) as exc:
        load_recipe(p)
    assert str(exc.value).splitlines() == [f"{p}:{line}: tasks[0].map.survey: Input should be a valid boolean"]


@pytest.mark.parametrize(("value", "expected"), [("true", True), ("false", False)])
def test_true_and_false_are(tmp_path, value, expected):
    p, _ = profile_with_filters(tmp_path, value)
    assert load_profile(p).camera.filters.spatial is expected
    p, _ = print_recipe_with_survey(tmp_path, value)
    assert load_recipe(p).recipe.tasks[0].map.survey is expected


def test_every_bool_field_of_the_schema_is_strict():
    fields = []
    for name, model in vars(schema).items():
        if inspect.isclass(model) and issubclass(model, pydantic.BaseModel) and model.__module__ == schema.__name__:
            for field, info in model.model_fields.items():
                if "bool" in str(info.annotation):
                    fields.append(f"{name}.{field}")
                    assert info.annotation is bool, f"{name}.{field}: {info.annotation} (a bool in a union?)"
                    assert any(getattr(m, "strict", False) for m in info.metadata), f"{name}.{field} is a lax bool"
    assert fields  # spatial, temporal, survey at least
