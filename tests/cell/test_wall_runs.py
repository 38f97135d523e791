"""End to end: small walls dry-run in the simulated cell, their placements judged in 3D.

A wall planned with bed joints the sim does not fill ends in Fault naming the first brick out of tolerance, and
its course when it is filled course upon course (the sim's truth calls it low, not missing); a brick over a joint
the sim leaves empty on one side tips and faults on its tilt; a wall without joints ends Done with every error
within tolerance. A Fault of Inspect leaves the part placed: the resumed run does not place it again.
"""

import json
from pathlib import Path

import pytest

from cell.cli import main
from cell.run import resume_run


def _run(capsys, tmp_path: Path, recipe: str) -> tuple[int, dict]:
    capsys.readouterr()
    rc = main(["run", recipe, "--sim", "--seed", "1", "--json", "--frames", "none", "--runs", str(tmp_path)])
    return rc, json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _events(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_a_wall_with_bed_joints_the_sim_does_not_fill_faults_on_the_first_brick_of_the_second_course(tmp_path, capsys):
    rc, s = _run(capsys, tmp_path, "tests/data/wall_bed_joints.yaml")
    assert rc == 1 and s["state"] == "Fault"
    (fault,) = s["faults"]
    assert fault.startswith("RoutineError: task 0 'wall' target 2 (brick): top face 10.0 mm below plan"), fault
    truth = s["sim_truth"]
    assert truth["low"] == [{"target": "0:2", "below_mm": 10.0}]
    assert truth["missing"] == [] and truth["double_placed"] == [] and truth["collisions"] == 0
    assert s["placed"] == s["planned"] == 3  # the brick that faulted is placed: recorded before Inspect
    run_dir = Path(s["run_dir"])
    ckpt = json.loads((run_dir / "checkpoint.json").read_text())["progress"]
    assert ckpt["intent"] is None and ckpt["holding"] is None
    assert ckpt["placements"][2]["error_z_mm"] == pytest.approx(-10.0, abs=0.5)
    # resumed (the bed joint was seen to by hand, say): the part is not placed a second time
    r = resume_run(run_dir)
    assert r.state == "Done" and r.summary["placed"] == 3
    resumed = max(e["time"] for e in _events(run_dir) if e["event"] == "resume")
    assert not [e for e in _events(run_dir) if e["event"] in ("gripped", "placed") and e["time"] >= resumed]


@pytest.mark.slow
def test_a_wall_filled_course_upon_course_faults_naming_the_first_course_out_of_tolerance(tmp_path, capsys):
    rc, s = _run(capsys, tmp_path, "tests/data/wall_courses.yaml")
    assert rc == 1 and s["state"] == "Fault"
    (fault,) = s["faults"]
    assert "task 0 'wall' target 2 (brick, row 0, course 1): top face 10.0 mm below plan" in fault, fault
    assert s["sim_truth"]["low"] == [{"target": "0:2", "below_mm": 10.0}] and s["sim_truth"]["missing"] == []


@pytest.mark.slow
def test_a_brick_over_a_joint_left_empty_on_one_side_tips_and_faults_on_its_tilt(tmp_path, capsys):
    rc, s = _run(capsys, tmp_path, "tests/data/wall_uneven_joint.yaml")
    assert rc == 1 and s["state"] == "Fault"
    (fault,) = s["faults"]
    assert "task 2 'second course' target 0 (brick): tilted 5." in fault and "(tolerance 1 deg)" in fault, fault
    truth = s["sim_truth"]
    (tilted,) = truth["tilted"]
    assert tilted["target"] == "2:0" and tilted["tilt_deg"] == pytest.approx(5.1, abs=0.2)
    assert truth["missing"] == [] and truth["collisions"] == 0


@pytest.mark.slow
def test_a_wall_without_bed_joints_ends_done_with_every_error_within_tolerance(tmp_path, capsys):
    rc, s = _run(capsys, tmp_path, "tests/data/wall_stacked.yaml")
    assert rc == 0 and s["state"] == "Done" and s["faults"] == []
    assert s["placed"] == s["planned"] == 3 and s["inspect"]["measured"] == 3
    assert s["inspect"]["error_mm"]["max"] < 2.0 and s["inspect"]["yaw_error_deg"]["max"] < 1.0
    truth = s["sim_truth"]
    assert truth["low"] == truth["high"] == truth["tilted"] == truth["missing"] == []
    assert truth["height_error_mm"]["max"] < 2.0 and truth["tilt_deg"]["max"] < 1.0 and truth["collisions"] == 0
    run_dir = Path(s["run_dir"])
    inspected = [e for e in _events(run_dir) if e["event"] == "inspected"]
    assert len(inspected) == 3 and all(abs(e["z_err_mm"]) < 0.5 and e["tilt_deg"] < 0.3 for e in inspected)
