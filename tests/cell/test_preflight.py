"""Everything checkable is checked before the first motion, by ``cell validate`` and ``cell run`` alike.

Each mistake a new user made is written as a recipe; both commands exit 2 with ``file:line: field: ...``,
``cell run`` leaves no run folder, and an air run against the RAPID emulator sends the robot nothing.
"""

from pathlib import Path

import pytest

from cell.cli import main
from drivers.emulators.rapid_server import RapidServer
from states.preflight import check_plan, load_checked

REPO = Path(__file__).resolve().parents[2]
ABB = REPO / "recipes/cells/sim_abb_irb4600.yaml"
PRINT = REPO / "recipes/cells/sim_ur10_print.yaml"

WALL = f"""\
name: wall
cell: {ABB}
materials:
  brick: {{size: [200, 100, 50], tolerance: 5}}
tasks:
  - kind: pick_place
    name: wall
    materials: [brick]
    tool: cladding_tool
    zone: cladding
    targets:
      - [700, 0, 0, 0, 0, 0]
      - [905, 0, 0, 0, 0, 0]
      - [802, 0, 50, 0, 0, 0]
"""
TARGET_LINE = {0: 12, 1: 13, 2: 14}


def _write(tmp_path: Path, text: str, name: str = "r.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _refused(tmp_path: Path, capsys, path: Path, where: str, words: list[str]) -> str:
    """``cell validate`` and ``cell run --sim`` both exit 2 naming ``where`` (``file:line: field``) and
    ``words``; the run leaves no run folder."""
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}:{where}" in err, err
    for w in words:
        assert w in err, err
    runs = tmp_path / "runs"
    assert main(["run", str(path), "--sim", "--runs", str(runs)]) == 2
    err_run = capsys.readouterr().err
    assert f"{path}:{where}" in err_run and all(w in err_run for w in words)
    assert not runs.exists()  # nothing was started, so nothing moved
    return err


def test_the_example_wall_passes(tmp_path, capsys):
    path = _write(tmp_path, WALL)
    assert main(["validate", str(path)]) == 0
    assert "ok (1 tasks, 3 fixed targets" in capsys.readouterr().out
    assert check_plan(load_checked(path)) == []


def test_a_target_whose_inspection_view_leaves_the_workspace_is_refused_naming_the_target(tmp_path, capsys):
    # the part's bottom is inside the workspace; the camera view Inspect takes of it is not
    path = _write(tmp_path, WALL.replace("[802, 0, 50, 0, 0, 0]", "[802, 0, 1250, 0, 0, 0]"))
    err = _refused(tmp_path, capsys, path, "14: tasks[0].targets[2]", ["inspecting target 2", "z = 1630.0 mm is above"])
    assert "nothing to rest on at z = 1250" in err


def test_a_target_above_a_gap_would_fall(tmp_path, capsys):
    path = _write(tmp_path, WALL.replace("[802, 0, 50,", "[802, 0, 60,"))
    _refused(tmp_path, capsys, path, "14: tasks[0].targets[2]", ["nothing to rest on at z = 60", "reach z = 50"])


def test_a_declared_bed_joint_supports_the_course_above(tmp_path, capsys):
    text = WALL.replace("[802, 0, 50,", "[802, 0, 60,").replace(
        "    zone: cladding\n", "    zone: cladding\n    bed_joint_mm: 10\n"
    )
    assert main(["validate", str(_write(tmp_path, text))]) == 0


def test_a_part_on_its_edge_would_tip(tmp_path, capsys):
    path = _write(tmp_path, WALL.replace("[802, 0, 50,", "[880, 0, 50,").replace("[905, 0, 0,", "[1200, 0, 0,"))
    _refused(tmp_path, capsys, path, "14: tasks[0].targets[2]", ["rests on its edge only", "it would tip"])


def test_a_duplicated_target_is_refused(tmp_path, capsys):
    path = _write(tmp_path, WALL.replace("[905, 0, 0,", "[700, 0, 0,"))
    _refused(tmp_path, capsys, path, "13: tasks[0].targets[1]", ["takes the same place as tasks[0].targets[0]"])


def test_overlapping_targets_are_refused(tmp_path, capsys):
    path = _write(tmp_path, WALL.replace("[905, 0, 0,", "[850, 0, 0,"))
    _refused(tmp_path, capsys, path, "13: tasks[0].targets[1]", ["takes 5000 mm^2 of tasks[0].targets[0]"])


def test_a_target_off_the_assembly_table_is_refused(tmp_path, capsys):
    path = _write(tmp_path, WALL.replace("[802, 0, 50, 0, 0, 0]", "[1650, 440, 0, 0, 0, 0]"))
    _refused(tmp_path, capsys, path, "14: tasks[0].targets[2]", ["footprint is not inside the assembly area"])


def test_metres_for_millimetres_are_named_a_units_mistake(tmp_path, capsys):
    text = WALL.replace("[200, 100, 50]", "[0.2, 0.1, 0.05]").replace("[700, 0, 0,", "[0.7, 0.0, 0,")
    path = _write(tmp_path, text)
    err = _refused(tmp_path, capsys, path, "4: materials.brick.size", ["a part under 1 mm", "metres given?"])
    assert f"{path}:12: tasks[0].targets[0]: [0.7, 0, 0] is off the assembly area, and in it read as metres" in err


def test_a_material_larger_than_its_pickup_zone_is_named_with_the_zone(tmp_path, capsys):
    path = _write(tmp_path, WALL.replace("[200, 100, 50]", "[1400, 300, 50]"))
    _refused(
        tmp_path, capsys, path, "8: tasks[0].materials[0]", ["(1400 x 300 mm) does not fit pickup zone 'cladding'"]
    )


def test_a_bad_row_of_a_toolpath_csv_stops_the_run_before_it_starts(tmp_path, capsys):
    (tmp_path / "path.csv").write_text("polyline,x,y,z\n0,10,10,0\n0,50,10,0\n1,abc,20,0\n1,30,40,0\n")
    text = (REPO / "recipes/tensile_mesh_print.yaml").read_text()
    text = text.replace("cells/sim_ur10_print.yaml", str(PRINT))
    text = "\n".join(
        "    toolpath: {csv: path.csv}" if line.strip().startswith("toolpath:") else line for line in text.splitlines()
    )
    path = _write(tmp_path, text)
    assert main(["validate", str(path)]) == 2
    assert f"{tmp_path / 'path.csv'}:4: tasks[0].toolpath.csv: x, y, z must be numbers" in capsys.readouterr().err
    assert main(["run", str(path), "--sim", "--runs", str(tmp_path / "runs")]) == 2
    assert "path.csv:4: tasks[0].toolpath.csv: x, y, z must be numbers" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_a_print_faster_than_the_cell_allows_is_refused(tmp_path, capsys):
    (tmp_path / "tensile_mesh.csv").write_text((REPO / "recipes/tensile_mesh.csv").read_text())
    text = (REPO / "recipes/tensile_mesh_print.yaml").read_text().replace("cells/sim_ur10_print.yaml", str(PRINT))
    text = text.replace("speed_mm_s: 20", "speed_mm_s: 400")
    path = _write(tmp_path, text)
    assert main(["validate", str(path)]) == 2
    assert "tasks[0].speed_mm_s: print speed 400 mm/s is above the cell's limit of 250 mm/s" in capsys.readouterr().err


def test_rows_that_run_off_the_assembly_area_are_refused_naming_the_row(tmp_path, capsys):
    text = (REPO / "recipes/spandrel_panel.yaml").read_text().replace("cells/sim_abb_irb4600.yaml", str(ABB))
    text = text.replace("rows: 6", "rows: 9")
    path = _write(tmp_path, text)
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    # rows 0-6 lie on the cement boards (row 6 overhangs their edge, its centre over them); row 7 is off both
    assert "tasks[2].fill_rows: a cladding_long in row 7: the cladding_long's footprint is not inside" in err
    assert "a cladding_long in row 7: nothing to rest on at z = 62 (the assembly table is at z = 0, no part" in err
    assert "row 6" not in err


def test_rows_along_minus_x_are_checked_where_they_really_go(tmp_path, capsys):
    text = (REPO / "recipes/spandrel_panel.yaml").read_text().replace("cells/sim_abb_irb4600.yaml", str(ABB))
    # the same rows, run from the other end: along -x from x = 1570
    text = text.replace("origin: [450, -313, 62, 0, 0, 0]", 'origin: [1570, -313, 62, 0, 0, 0]\n      along: "-x"')
    assert main(["validate", str(_write(tmp_path, text))]) == 0
    bad = text.replace("origin: [1570,", "origin: [1000,")
    assert main(["validate", str(_write(tmp_path, bad, "bad.yaml"))]) == 2
    assert "not inside the assembly area" in capsys.readouterr().err


def test_an_unknown_key_gets_a_did_you_mean(tmp_path, capsys):
    path = _write(tmp_path, WALL.replace("tolerance: 5", "tolerence: 5").replace("    targets:", "    target:"))
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}:4: materials.brick.tolerence: unknown key 'tolerence': did you mean 'tolerance'?" in err
    assert f"{path}:11: tasks[0].target: unknown key 'target': did you mean 'targets'?" in err


def test_validate_takes_a_cell_profile_alone(tmp_path, capsys):
    assert main(["validate", str(ABB)]) == 0
    assert "ok (cell profile sim_abb_irb4600: 2 tools, 3 pickup zones" in capsys.readouterr().out
    text = ABB.read_text().replace("home: [900, 0, 700, 180, 0, 0]", "home: [900, 0, 1700, 180, 0, 0]")
    path = _write(tmp_path, text, "cell.yaml")
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    line = 1 + text.splitlines().index(next(t for t in text.splitlines() if "home: [900" in t))
    assert f"{path}:{line}: poses.home: home with tool 'panel_gripper'" in err and "leaves the workspace" in err


def test_a_pickup_zone_on_the_print_bed_is_refused(tmp_path, capsys):
    text = PRINT.read_text() + (
        "pickup_zones:\n  - {name: tray, area: [500, -100, 700, 100], z: 0, overview: [[600, 0, 700, 180, 0, 0]]}\n"
    )
    path = _write(tmp_path, text, "cell.yaml")
    assert main(["validate", str(path)]) == 2
    assert "pickup_zones[0].area: pickup zone 'tray' overlaps the print bed" in capsys.readouterr().err


def test_poses_beyond_the_arms_reach_are_refused(tmp_path, capsys):
    profile = _write(tmp_path, ABB.read_text().replace("reach_mm: 2550", "reach_mm: 1500"), "c.yaml")
    path = _write(tmp_path, WALL.replace(str(ABB), str(profile)))
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert "beyond the arm's reach of 1500 mm (robot.reach_mm)" in err
    assert "zone 'cladding'" in err  # the far corner of the cladding zone


@pytest.fixture
def server():
    with RapidServer(accept_delay_s=0.01, time_scale=0.0, logger_wait_s=0.02) as s:
        yield s


def test_an_air_run_of_a_refused_recipe_sends_the_robot_nothing(tmp_path, capsys, server):
    path = _write(tmp_path, WALL.replace("[802, 0, 50, 0, 0, 0]", "[802, 0, 1250, 0, 0, 0]"))
    url = f"abb://127.0.0.1:{server.port}"
    assert main(["run", str(path), "--sim", "--robot", url, "--yes", "--runs", str(tmp_path / "runs")]) == 2
    assert "tasks[0].targets[2]" in capsys.readouterr().err
    assert server.requests == [] and server.moves == []


def test_a_part_too_small_for_the_tools_cups_is_refused(tmp_path, capsys):
    # the cladding tool's cups are 150 mm apart: a 100 mm tile leaves both past its edges, no vacuum would hold
    path = _write(tmp_path, WALL.replace("[200, 100, 50]", "[100, 100, 10]"))
    _refused(
        tmp_path,
        capsys,
        path,
        "8: tasks[0].materials[0]",
        ["tool 'cladding_tool' cannot hold a brick (100 x 100 mm): its cup at [-75.0, 0.0] mm"],
    )


def test_a_profile_naming_a_calibration_file_validates_without_a_serial_and_is_checked_for_its_tool(tmp_path, capsys):
    import numpy as np

    from vision.calibration import SingleShotCalibration, save_calibration

    result = SingleShotCalibration(np.eye(4), np.eye(4), 0.01, 0.02, 54, "pnp")
    for tool in ("cladding_tool", "panel_gripper"):
        save_calibration(tmp_path / f"{tool}.json", result, camera_serial="SIM-D435-0001", tool=tool, date="2026-12-18")
    text = ABB.read_text().replace("T_tcp_cam: [0, 60, -120, 0, 0, 90]", "calibration: cladding_tool.json")
    assert "calibration: cladding_tool.json" in text
    profile = _write(tmp_path, text, "cell.yaml")
    assert main(["validate", str(profile)]) == 0  # no camera.serial: the file's own stands in until connect
    assert main(["validate", str(_write(tmp_path, WALL.replace(str(ABB), str(profile))))]) == 0
    capsys.readouterr()
    wrong = _write(tmp_path, text.replace("cladding_tool.json", "panel_gripper.json"), "wrong.yaml")
    assert main(["validate", str(wrong)]) == 2
    assert "camera.calibration: calibration file panel_gripper.json" in capsys.readouterr().err
