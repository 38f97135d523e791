import pytest

from recipes.errors import RecipeError
from recipes.loader import load_materials
from recipes.yaml_lines import load_yaml_with_lines


def test_example_materials_file():
    mats = {m.name: m for m in load_materials("recipes/materials.yaml")}
    assert mats["cladding_long"].length_mm == 300 and mats["cladding_long"].tolerance_mm == 8
    assert mats["cladding_short"].width_mm == 100


def test_on_off_yes_no_stay_strings():
    data, _ = load_yaml_with_lines("a: on\nb: off\nc: yes\nd: no\ne: true\nf: False\n")
    assert data == {"a": "on", "b": "off", "c": "yes", "d": "no", "e": True, "f": False}


def test_every_problem_reported_with_its_line(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text(
        "materials:\n"
        "  good: {size: [300, 100, 20], tolerance: 8}\n"
        "  no:\n"
        "    size: [300, -1, 20]\n"
        "    tolerance: off\n"
        "  other: {size: [1, 2, 3], colour: red}\n"
    )
    with pytest.raises(RecipeError) as exc:
        load_materials(p)
    lines = str(exc.value).splitlines()
    assert f"{p}:4: materials.no.size[1]: Input should be greater than 0" in lines
    assert any(line.startswith(f"{p}:5: materials.no.tolerance:") for line in lines)
    assert any(line.startswith(f"{p}:6: materials.other.colour: unknown key 'colour'") for line in lines)
    assert len(exc.value.problems) == 3


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("materials: [1, 2\n", "not valid YAML"),
        ("- a\n- b\n", "expected a mapping at the top level"),
        ("boxes: []\n", "materials: Field required"),
        ("materials: {}\n", "the material dictionary is empty"),
    ],
)
def test_malformed_files(tmp_path, text, message):
    p = tmp_path / "m.yaml"
    p.write_text(text)
    with pytest.raises(RecipeError, match=message):
        load_materials(p)


def test_missing_file(tmp_path):
    with pytest.raises(RecipeError, match="no such file"):
        load_materials(tmp_path / "absent.yaml")
