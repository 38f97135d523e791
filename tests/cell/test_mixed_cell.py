"""A cell that does every kind of task: the mixed-cell example dry-runs to Done with every task's figures, and a
run stopped in Fault after the print resumes to Done with its summary whole (the print's block carried over, the
state and faults the resumed attempt's, the run folder absolute); what a checkpoint carries is checked."""

import json
import shutil
from pathlib import Path

import pytest
from helpers import sim_cell

from cell.cli import main
from cell.report import Resumed, summarise
from cell.run import restore_carried, run_recipe
from cell.runs import RunError
from recipes.loader import load_recipe
from states.context import Progress

DEMO = str(Path(__file__).resolve().parents[2] / "recipes" / "mixed_cell_demo.yaml")  # the tests change folder


def run_cli(capsys, *argv) -> tuple[int, dict]:
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    out = capsys.readouterr().out.strip().splitlines()
    return rc, json.loads(out[-1])


@pytest.fixture(scope="module")
def dry_run(tmp_path_factory):
    return run_recipe(DEMO, sim=True, seed=1, runs_root=tmp_path_factory.mktemp("runs"), frames="none")


def _assert_every_block(s: dict) -> None:
    """The summary has every task's figures: the placement, the print and the tape, each near the truth."""
    tolerance = load_recipe(DEMO).recipe.tasks[0].tolerance_mm
    assert s["placed"] == s["planned"] == 1
    assert s["inspect"]["measured"] == 1 and s["inspect"]["error_mm"]["max"] < tolerance
    truth = s["sim_truth"]
    assert truth["missing"] == [] and truth["double_placed"] == []
    assert truth["placement_error_mm"]["max"] < tolerance
    p = s["print"]
    assert p["moves"] >= 45 and p["extruded_mm"] > 400
    x = p["intersections"]
    assert x["planned"] == 4 and x["in_view"] >= 3 and x["found"] >= x["in_view"] - 1
    assert x["within_1mm"] >= x["found"] - 1
    assert p["alignment"]["action"] == "none" and p["alignment"]["offset_mm"] < 1.0
    assert abs(p["line_width_mm"]["measured_mean"] - truth["line_width_mm_mean"]) < 0.35
    m = truth["map"]
    assert m["sensitivity"] >= 0.9 and m["specificity"] >= 0.99 and m["accuracy"] >= 0.99, m
    (tape,) = s["inspections"]
    assert tape["task"] == 2 and tape["inspect"] == "tape" and tape["window_count"] >= 3
    assert tape["width_mm"] == pytest.approx(25.4, abs=0.05) and tape["width_out_of_tolerance_at_s"] == []
    assert tape["lateral_offset_mm"] == pytest.approx(0.3, abs=0.05)  # the sim lays it 0.3 mm off the plan
    tape_truth = truth["inspections"]["2"]
    assert tape_truth["width_error_um_max"] < 20 and tape_truth["defects_found"] == 1  # the 8 mm gap


@pytest.mark.slow
def test_the_mixed_cell_demo_dry_runs_to_done_with_every_tasks_figures(dry_run):
    s = dry_run.summary
    assert dry_run.state == "Done" and s["faults"] == [], s["faults"]
    assert s["camera"] == "sim-cell-camera" and "resumed" not in s
    assert Path(s["run_dir"]).is_absolute()
    _assert_every_block(s)
    run = Path(s["run_dir"])
    assert (run / "maps" / "final.npy").is_file() and (run / "tape" / "task2.npz").is_file()
    ckpt = json.loads((run / "checkpoint.json").read_text())
    assert ckpt["state"] == "Done" and ckpt["carried"]["print"] == s["print"]


@pytest.mark.slow
def test_a_disconnect_after_the_print_resumes_to_done_with_every_block(dry_run, tmp_path, capsys, monkeypatch):
    # motion 97 is the travel to the tape (the AFP head is on): after the print and its inspection
    rc, s = run_cli(
        capsys, "run", DEMO, "--sim", "--seed", 1, "--json", "--fault", "robot_disconnect@97", "--runs", tmp_path
    )
    assert rc == 1 and s["state"] == "Fault" and len(s["faults"]) == 1 and "motion 97" in s["faults"][0]
    assert "print" in s and "inspections" not in s  # it stopped between the print and the tape's report
    run = Path(s["run_dir"])
    assert run.is_absolute()
    monkeypatch.chdir(tmp_path)  # resumed by a relative path, as an operator in the runs folder would
    rc, r = run_cli(capsys, "resume", run.name, "--json")
    assert rc == 0 and r["state"] == "Done"
    assert r["faults"] == [] and r["resumed"] == {"from_state": "Fault", "earlier_faults": s["faults"]}
    assert r["run_dir"] == str(run)
    _assert_every_block(r)
    # the print was made before the fault: its report and its truth are the undisturbed run's, carried over whole
    assert r["print"] == dry_run.summary["print"]
    for key in ("print", "map", "line_width_mm_mean"):
        assert r["sim_truth"][key] == dry_run.summary["sim_truth"][key]
    on_disk = json.loads((run / "summary.json").read_text())
    assert on_disk["state"] == "Done" and on_disk["faults"] == [] and on_disk["run_dir"] == str(run)
    assert on_disk["print"] == r["print"] and on_disk["inspections"] == r["inspections"]


def test_a_resumed_summary_is_this_attempts_state_and_faults_with_the_earlier_blocks(tmp_path):
    ctx, world, _ = sim_cell(tmp_path, recipe=DEMO, seed=1)
    old = "ConnectionLost: sim-robot: connection to the robot dropped (motion 97)"
    ctx.progress.faults = [old]
    ctx.progress.printed_tasks = [1]
    carried_print = {"moves": 53, "intersections": {"planned": 4, "in_view": 4, "found": 4}}
    ctx.print_report = carried_print
    earlier_truth = {"print": {"found_within_1mm": 4}, "map": {"sensitivity": 0.99}, "line_width_mm_mean": 2.5}
    resumed = Resumed("Fault", faults=1, print_report=carried_print, sim_truth=earlier_truth)
    s = summarise(ctx, world, "Done", 12.0, "/runs/20260101-000000-mixed_cell_demo", resumed)
    assert s["state"] == "Done" and s["faults"] == []
    assert s["resumed"] == {"from_state": "Fault", "earlier_faults": [old]}
    assert s["print"] == carried_print
    assert {k: s["sim_truth"][k] for k in earlier_truth} == earlier_truth
    # a run that was never resumed says so by saying nothing, and keeps its faults
    s = summarise(ctx, world, "Fault", 12.0, "/runs/x")
    assert s["faults"] == [old] and "resumed" not in s


def _tape_report(task: int = 2) -> dict:
    return {
        "task": task,
        "inspect": "tape",
        "window_count": 4,
        "width_mm": 25.4,
        "thickness_mm": 0.18,
        "lateral_offset_mm": 0.3,
        "defects": [{"kind": "gap", "x": 804.0, "y": 250.0}],
    }


def _tape_truth() -> dict:
    return {
        "width_error_um_max": 3.9,
        "thickness_error_um_max": 0.02,
        "lateral_error_um_max": 2.6,
        "defects_found": 1,
        "defects": [],
    }


def test_what_a_checkpoint_carries_comes_back_for_the_tasks_done():
    loaded = load_recipe(DEMO)
    progress = Progress(task=2, printed_tasks=[1], inspected_tasks=[2], faults=["old"])
    data = {
        "print": {"moves": 53},
        "inspections": [_tape_report()],
        "sim_truth": {"line_width_mm_mean": 2.5, "inspections": {"2": _tape_truth()}},
    }
    r = restore_carried(Path("/runs/x"), data, progress, loaded)
    assert r.faults == 1 and r.print_report == {"moves": 53} and r.inspection_reports == [_tape_report()]
    assert r.sim_truth["inspections"]["2"]["defects_found"] == 1
    empty = restore_carried(Path("/runs/x"), None, progress, loaded)  # an older run's checkpoint carries nothing
    assert empty.print_report is None and empty.inspection_reports == [] and empty.sim_truth == {}


@pytest.mark.parametrize(
    ("case", "data"),
    [
        ("a list", []),
        ("an unknown key", {"colour": "red"}),
        ("a print not done", {"print": {"moves": 1}}),
        ("a print report a list", {"print": [1]}),
        ("an inspection not done", {"inspections": [_tape_report(task=0)]}),
        ("an inspection twice", {"inspections": [_tape_report(), _tape_report()]}),
        ("a report of the wrong kind", {"inspections": [dict(_tape_report(), inspect="fibre")]}),
        ("a width as text", {"inspections": [dict(_tape_report(), width_mm="wide")]}),
        ("a window count as true", {"inspections": [dict(_tape_report(), window_count=True)]}),
        ("a defect without its kind", {"inspections": [dict(_tape_report(), defects=[{}])]}),
        ("truth of no task", {"sim_truth": {"inspections": {"7": _tape_truth()}}}),
        ("truth of the wrong shape", {"sim_truth": {"inspections": {"2": {"defects_found": "one"}}}}),
        ("an unknown truth", {"sim_truth": {"secret": 1}}),
        ("a line width as text", {"sim_truth": {"line_width_mm_mean": "2.5"}}),
    ],
)
def test_a_damaged_carried_record_is_refused_naming_it(case, data):
    progress = Progress(task=2, printed_tasks=[] if case == "a print not done" else [1], inspected_tasks=[2])
    with pytest.raises(RunError, match=r"damaged checkpoint \(carried"):
        restore_carried(Path("/runs/x"), data, progress, load_recipe(DEMO))


@pytest.fixture(scope="module")
def stopped_in_the_prints_inspection(tmp_path_factory) -> dict:
    """The summary of one run of the demo stopped by a disconnect at motion 88, in the print's Inspect (its last
    survey): the print made, its inspection not reported. Each test resumes a copy of its folder."""
    runs = tmp_path_factory.mktemp("runs")
    r = run_recipe(DEMO, sim=True, seed=1, faults=["robot_disconnect@88"], runs_root=runs, rrd=True)
    assert r.state == "Fault"
    return r.summary


def _copy_of(summary: dict, tmp_path: Path) -> Path:
    return Path(shutil.copytree(summary["run_dir"], tmp_path / Path(summary["run_dir"]).name))


@pytest.mark.slow
def test_a_disconnect_in_the_prints_inspection_resumes_to_done_and_inspects_the_print(
    dry_run, stopped_in_the_prints_inspection, tmp_path, capsys, monkeypatch
):
    s = stopped_in_the_prints_inspection
    assert s["state"] == "Fault" and "motion 88" in s["faults"][0]
    assert "intersections" not in s["print"]  # stopped before the print's inspection reported
    run = _copy_of(s, tmp_path)
    assert (run / "print" / "task1.npz").is_file()  # the finished print's state, kept
    rc, r = run_cli(capsys, "resume", str(run), "--json")
    assert rc == 0 and r["state"] == "Done" and r["faults"] == []
    _assert_every_block(r)  # the print inspected after the resume, then the tape
    # the same print, inspected from the state it was left in: the crossings and the alignment as undisturbed
    assert r["print"]["intersections"] == dry_run.summary["print"]["intersections"]
    assert r["print"]["moves"] == dry_run.summary["print"]["moves"]
    assert r["print"]["alignment"]["checks"] == dry_run.summary["print"]["alignment"]["checks"]
    events = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]
    assert [e["event"] for e in events].count("print_restored") == 1
    assert [e["event"] for e in events].count("printed") == 1  # printed once, never again


@pytest.mark.slow
def test_a_print_whose_kept_state_is_damaged_or_gone_is_said_so_on_resume(
    stopped_in_the_prints_inspection, tmp_path, capsys
):
    run = _copy_of(stopped_in_the_prints_inspection, tmp_path)
    kept = run / "print" / "task1.npz"
    good = kept.read_bytes()
    kept.write_bytes(good[: len(good) // 2])  # cut short
    rc, r = run_cli(capsys, "resume", str(run), "--json")
    assert rc == 1 and r["state"] == "Fault"
    assert "task1.npz: the finished print's state cannot be read" in r["faults"][0]
    kept.unlink()  # a run of before prints kept their state
    capsys.readouterr()
    assert main(["resume", str(run), "--json"]) == 0
    out = capsys.readouterr()
    assert "the print's state was not kept (an older run): not inspected" in out.err
    r = json.loads(out.out.strip().splitlines()[-1])
    assert r["state"] == "Done" and [i["inspect"] for i in r["inspections"]] == ["tape"]
