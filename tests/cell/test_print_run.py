"""Dry runs of a small tensile mesh: the map against the sim's truth, crossings, width, and the faults."""

import json
from pathlib import Path

import pytest
import yaml

from cell.run import run_recipe

MINI_PRINT = "tests/data/mini_print.yaml"
ALIGNMENT_KEYS = {
    "offset_mm",
    "offset_xy_mm",
    "rotation_deg",
    "action",
    "checks",
    "detected_at_move",
    "happened_after_move",
    "corrected",
}

pytestmark = pytest.mark.slow  # every test here is, or reads, a whole dry run


def _events(run_dir) -> list[dict]:
    return [json.loads(line) for line in (Path(run_dir) / "events.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def dry_run(tmp_path_factory):
    return run_recipe(MINI_PRINT, sim=True, seed=0, runs_root=tmp_path_factory.mktemp("runs"), frames="none")


def test_a_dry_run_maps_the_print_against_truth_and_finds_the_crossings(dry_run):
    s = dry_run.summary
    assert s["state"] == "Done", s["faults"]
    p, truth = s["print"], s["sim_truth"]["print"]
    m = truth["map"]
    assert m["sensitivity"] >= 0.95 and m["specificity"] >= 0.99 and m["accuracy"] >= 0.98, m
    x = p["intersections"]
    assert x["planned"] == 16 and x["in_view"] >= 14
    # 16 crossings: one may miss by a hair (the example's 121 are measured by bench/print_dry_run.py)
    assert x["within_1mm"] >= x["in_view"] - 1
    assert truth["crossing_error_mm"]["mean"] < 0.3
    assert abs(p["line_width_mm"]["measured_mean"] - truth["line_width_mm_mean"]) <= 0.1
    a = p["alignment"]
    assert set(a) == ALIGNMENT_KEYS
    assert a["action"] == "none" and a["offset_mm"] <= 0.3 and a["checks"] > 20
    assert a["detected_at_move"] is None and a["happened_after_move"] is None and a["corrected"] is None
    run_dir = Path(s["run_dir"])
    assert (run_dir / "maps" / "final.npy").is_file() and (run_dir / "maps" / "final.png").is_file()
    ev = _events(run_dir)
    names = [e["event"] for e in ev]
    assert "surveyed" in names and "heated" in names and names.count("extruder_off") == 1
    survey = next(e for e in ev if e["event"] == "surveyed")
    assert survey["pre_existing_mm2"] > 0  # the leftover strands of earlier prints were found first


def _variant(tmp_path, **misalignment) -> str:
    data = yaml.safe_load(Path(MINI_PRINT).read_text())
    data["cell"] = str(Path("recipes/cells/sim_ur10_print.yaml").resolve())
    data["tasks"][0]["misalignment"].update(misalignment)
    p = tmp_path / "variant.yaml"
    p.write_text(yaml.safe_dump(data))
    return str(p)


def test_a_3mm_bed_shift_aborts_to_fault_naming_the_offset(tmp_path):
    r = run_recipe(MINI_PRINT, sim=True, seed=0, faults=["bed_shift=3@60"], runs_root=tmp_path, frames="none")
    assert r.state == "Fault"
    reason = r.summary["faults"][0]
    assert "misaligned" in reason and "check that the bed" in reason
    ev = _events(r.summary["run_dir"])
    mis = next(e for e in ev if e["event"] == "misaligned")
    assert mis["dx_mm"] == pytest.approx(3.0, abs=0.5) and abs(mis["dy_mm"]) < 0.5
    assert any(e["event"] == "extruder_off" for e in ev)
    # the summary says what was measured, though the print stopped before its inspection
    a = r.summary["print"]["alignment"]
    assert set(a) == ALIGNMENT_KEYS
    assert a["action"] == "abort" and a["offset_mm"] == pytest.approx(3.0, abs=0.5) and a["corrected"] is None
    assert a["offset_xy_mm"][0] == pytest.approx(3.0, abs=0.5) and abs(a["offset_xy_mm"][1]) < 0.5
    # the bed moves after move 60's bead is laid, before its image: move 60 may see it already
    assert a["happened_after_move"] <= 60 <= a["detected_at_move"] <= mis["move"]


def test_a_shift_along_the_first_line_is_caught_where_its_start_comes_into_view(tmp_path):
    """The bed moves along the first line while it is printed: all the camera sees of it for a while is a line
    that pins nothing along itself, and the material laid since agrees with the plan; its start, seen again from
    the line back, shows the shift."""
    r = run_recipe(MINI_PRINT, sim=True, seed=1, faults=["bed_shift=3@5"], runs_root=tmp_path, frames="none")
    assert r.state == "Fault", r.summary["print"]["alignment"]
    a = r.summary["print"]["alignment"]
    assert a["action"] == "abort" and a["offset_xy_mm"][0] == pytest.approx(3.0, abs=0.5)
    assert abs(a["offset_xy_mm"][1]) < 0.5 and abs(a["rotation_deg"]) < 0.5
    assert a["happened_after_move"] < 5 < a["detected_at_move"]  # nothing older is in view before the line back


def test_a_turn_of_the_bed_is_caught(tmp_path):
    """2 deg about the bed's centre (200, 150): around this small print, 80 to 110 mm from it, that moves the
    material about 3 mm, which the views it is seen in show as an offset (the turn itself is measured where a long
    line is in view; bench/print_dry_run.py measures it on the example)."""
    r = run_recipe(MINI_PRINT, sim=True, seed=0, faults=["bed_shift=0,0,2@20"], runs_root=tmp_path, frames="none")
    assert r.state == "Fault"
    a = r.summary["print"]["alignment"]
    assert a["action"] == "abort" and (a["offset_mm"] > 1.5 or abs(a["rotation_deg"]) > 1.0)
    assert a["happened_after_move"] <= 20 <= a["detected_at_move"]


def test_a_3mm_bed_shift_is_corrected_and_the_rest_prints_where_it_belongs(tmp_path):
    recipe = _variant(tmp_path, action="correct")
    r = run_recipe(recipe, sim=True, seed=0, faults=["bed_shift=3@60"], runs_root=tmp_path, frames="none")
    assert r.state == "Done", r.summary["faults"]
    a = r.summary["print"]["alignment"]
    assert set(a) == ALIGNMENT_KEYS
    assert a["action"] == "correct" and a["corrected"][0] == pytest.approx(3.0, abs=0.5)
    assert a["offset_mm"] == pytest.approx(3.0, abs=0.5) and a["happened_after_move"] <= 60 <= a["detected_at_move"]
    truth = r.summary["sim_truth"]["print"]
    after = truth["after_correction_error_mm"]
    assert after["beads"] > 10 and after["max"] < 0.5
    # the line printed after the correction meets the lines laid before where they now lie
    assert truth["crossing_error_mm"]["mean"] <= 0.5


@pytest.mark.parametrize(
    ("fault", "error"), [("thermal_runaway@20", "DeviceHalted"), ("extruder_disconnect@20", "ConnectionLost")]
)
def test_extruder_faults_end_in_fault_with_the_heater_off(tmp_path, fault, error):
    r = run_recipe(MINI_PRINT, sim=True, seed=0, faults=[fault], runs_root=tmp_path, frames="none")
    assert r.state == "Fault"
    assert r.summary["faults"][0].startswith(error)
    fault_event = next(e for e in _events(r.summary["run_dir"]) if e["event"] == "fault")
    assert any("heater off" in x or "extruder" in x for x in fault_event["safe"])


def test_under_extrusion_shows_in_the_measured_width(tmp_path):
    r = run_recipe(MINI_PRINT, sim=True, seed=0, faults=["under_extrusion=0.5@1"], runs_root=tmp_path, frames="none")
    assert r.state == "Done"
    w = r.summary["print"]["line_width_mm"]
    assert w["measured_mean"] < 0.7 * w["expected"]
    assert w["measured_mean"] == pytest.approx(r.summary["sim_truth"]["print"]["line_width_mm_mean"], abs=0.15)


def test_a_real_extruder_board_feeds_a_simulated_world(tmp_path):
    """--extruder: the Marlin driver drives the firmware emulator on a pty; the sim deposits what it commanded."""
    from drivers.emulators.marlin_firmware import MarlinEmulator

    with MarlinEmulator(time_scale=0.0, residency_s=0.0, banner=False) as board:
        r = run_recipe(MINI_PRINT, sim=True, seed=0, runs_root=tmp_path, frames="none", extruder=board.device)
        assert r.state == "Done", r.summary["faults"]
        extruded = r.summary["print"]["extruded_mm"]
        assert board.feed_mm_total == pytest.approx(extruded, abs=0.05)
        assert any(line.startswith("M109") or " M109" in line for line in board.executed)
        assert board.target_c == 0.0  # the heater was switched off at the end
        assert r.summary["sim_truth"]["map"]["sensitivity"] >= 0.95


def test_a_print_stopped_in_fault_is_not_resumed_half_way(tmp_path):
    from cell.run import RunError, resume_run

    r = run_recipe(MINI_PRINT, sim=True, seed=0, faults=["thermal_runaway@20"], runs_root=tmp_path, frames="none")
    assert r.state == "Fault"
    with pytest.raises(RunError, match="a print cannot be continued from a checkpoint"):
        resume_run(r.summary["run_dir"])
