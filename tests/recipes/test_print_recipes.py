"""Print tasks in recipes: the example, toolpaths from CSV files, and the cross-checks against the cell."""

import numpy as np
import pytest

from recipes.errors import RecipeError
from recipes.loader import load_recipe, read_points_csv, read_toolpath_csv, toolpath_of
from recipes.tensile_mesh import crossings, tensile_mesh

EXAMPLE = "recipes/tensile_mesh_print.yaml"


def test_the_example_mesh_has_more_than_100_crossings_and_its_csv_is_the_generated_one():
    loaded = load_recipe(EXAMPLE)
    task = loaded.recipe.tasks[0]
    assert task.kind == "print" and loaded.profile.bed is not None
    lines = toolpath_of(task, EXAMPLE)
    assert len(crossings(lines)) == 121
    for got, want in zip(lines, tensile_mesh(), strict=True):
        assert np.allclose(got, want)
    w, h = loaded.profile.bed.size
    pts = np.vstack(lines)
    assert pts[:, 0].min() >= 0 and pts[:, 0].max() <= w and pts[:, 1].min() >= 0 and pts[:, 1].max() <= h


def test_a_broken_toolpath_csv_names_every_bad_line(tmp_path):
    p = tmp_path / "path.csv"
    p.write_text("polyline,x,y,z\nA,0,0,1\nA,10,0\nA,x,0,1\nB,5,5,1\n")
    with pytest.raises(RecipeError) as err:
        read_toolpath_csv(p)
    text = str(err.value)
    assert f"{p}:3: expected 4 columns" in text
    assert f"{p}:4: x, y, z must be numbers" in text
    assert "polyline 'B' has 1 point" in text
    p.write_text("line,x,y\n")
    with pytest.raises(RecipeError, match="expected the header polyline,x,y,z"):
        read_toolpath_csv(p)


def test_a_toolpath_csv_may_hold_comments_and_blank_lines(tmp_path):
    p = tmp_path / "path.csv"
    p.write_text("# a mesh\npolyline,x,y,z\nA,0,0,1\n\n# the second line\nB,5,5,1\nA,10,0,1\nB,5,15,1\n")
    a, b = read_toolpath_csv(p)
    assert a.tolist() == [[0, 0, 1], [10, 0, 1]] and b.tolist() == [[5, 5, 1], [5, 15, 1]]
    with pytest.raises(RecipeError, match="no such file"):
        read_toolpath_csv(tmp_path / "none.csv")


def test_a_path_csv_is_x_y_z_rows_with_an_optional_header(tmp_path):
    p = tmp_path / "path.csv"
    for text in ("x,y,z\n300,0,0\n900,0,0\n", "# plan\n300, 0, 0\n\n900,0,0\n"):
        p.write_text(text)
        (path,) = read_points_csv(p)
        assert path.tolist() == [[300, 0, 0], [900, 0, 0]]
    p.write_text("x,y,z\n300,0\n900,0,0\nfoo,1,2\n1,2,inf\n")
    with pytest.raises(RecipeError) as err:
        read_points_csv(p)
    assert err.value.problems[0].line == 2
    assert [str(q) for q in err.value.problems] == [
        f"{p}:2: expected three finite numbers x,y,z, got '300,0'",
        f"{p}:4: expected x,y,z numbers in mm, got 'foo,1,2'",
        f"{p}:5: expected three finite numbers x,y,z, got '1,2,inf'",
    ]  # and no word on the number of points: the refused rows may be the missing ones
    p.write_text("x,y,z\n300,0,0\n")
    with pytest.raises(RecipeError, match="a path needs at least two x,y,z points, found 1"):
        read_points_csv(p)
    with pytest.raises(FileNotFoundError):
        read_points_csv(tmp_path / "none.csv")


def _recipe(tmp_path, task: str) -> str:
    import pathlib

    r = tmp_path / "r.yaml"
    profile = pathlib.Path("recipes/cells/sim_ur10_print.yaml").resolve()
    r.write_text(f"name: t\ncell: {profile}\ntasks:\n{task}")
    return str(r)


def test_a_print_task_is_checked_against_the_cell(tmp_path):
    task = (
        "  - kind: print\n"
        "    tool: gripper\n"
        "    toolpath: {polylines: [[[10, 10, 1], [450, 10, 1]]]}\n"
        "    bead_width_mm: 2\n"
        "    speed_mm_s: 20\n"
        "    nozzle_temperature_c: 210\n"
        "    flow: 0.8\n"
    )
    with pytest.raises(RecipeError) as err:
        load_recipe(_recipe(tmp_path, task))
    text = str(err.value)
    assert "tasks[0].tool: tool 'gripper' is not a tool of cell" in text
    assert "tasks[0].toolpath.polylines[0][1]: point (450.0, 10.0) is off the 400.0 x 300.0 mm bed" in text
    bad_temp = task.replace("tool: gripper", "tool: extruder").replace("210", "400")
    with pytest.raises(RecipeError, match="nozzle_temperature_c"):
        load_recipe(_recipe(tmp_path, bad_temp))
