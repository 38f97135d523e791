"""Dry runs of the inspection tasks: a tape scanned with the sim profiler, a preform under a fixed camera;
their artifacts read back by the offline commands; a scan interrupted and resumed; what is refused."""

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest

from cell.cli import main
from cell.run import RunError, resume_run, run_recipe
from vision.frame import Frame
from vision.profiles import ProfileRecording

TAPE = "recipes/afp_tape_inspection.yaml"
PREFORM = "tests/data/mini_preform.yaml"


@pytest.fixture(scope="module")
def tape_run(tmp_path_factory):
    return run_recipe(TAPE, sim=True, seed=0, runs_root=tmp_path_factory.mktemp("runs"), frames="none")


@pytest.fixture(scope="module")
def preform_run(tmp_path_factory):
    return run_recipe(PREFORM, sim=True, seed=0, runs_root=tmp_path_factory.mktemp("runs"), frames="decisions")


def test_a_tape_scan_measures_width_thickness_and_offset_and_finds_the_defects(tape_run):
    s = tape_run.summary
    assert s["state"] == "Done", s["faults"]
    report = s["inspections"][0]  # course_1 (course_2 beside it and course_3 over both: the next test)
    assert len(s["inspections"]) == 3
    assert report["inspect"] == "tape" and report["window_count"] == 6
    assert report["width_mm"] == pytest.approx(25.4, abs=0.03)
    assert report["thickness_mm"] == pytest.approx(0.18, abs=0.01)
    assert report["lateral_offset_mm"] == pytest.approx(0.3, abs=0.05)  # laid 0.3 mm left of the plan
    truth = s["sim_truth"]["inspections"]["0"]
    assert truth["width_error_um_max"] <= 30 and truth["thickness_error_um_max"] <= 10
    assert truth["lateral_error_um_max"] <= 50
    assert [d["kind"] for d in truth["defects"]] == ["gap", "in_plane_buckle", "out_of_plane_buckle"]
    assert all(d["found"] for d in truth["defects"]), truth["defects"]
    rec = ProfileRecording.load(Path(s["run_dir"]) / report["files"]["profiles"])
    assert rec.points.shape[1:] == (1280, 3) and np.all(np.diff(rec.t) > 0)
    assert rec.T_base_sensor is not None and rec.xz is not None


def test_the_course_beside_reports_its_overlap_and_the_gap_past_the_limit_where_it_is(tape_run):
    """course_2 is laid 0.3 mm over course_1 (to its right, looking along the scan), except where an in-plane
    buckle takes it about 0.9 mm clear (400-460 mm along it, x 700-760 mm); the ply over both at 90 degrees is
    measured against what is under it, with no course beside it."""
    _, beside, over = tape_run.summary["inspections"]
    overlaps = [d for w in beside["windows"] for d in w["defects"] if d["kind"] == "course_overlap"]
    gaps = [d for w in beside["windows"] for d in w["defects"] if d["kind"] == "course_gap"]
    assert beside["course_overlaps"] == len(overlaps) >= 5 and beside["course_gaps"] == len(gaps) == 1
    # 0.3 mm, give or take course_1's edge waviness (0.05 mm) and more where course_1's own buckle bends its way
    sizes = [d["size_mm"] for d in overlaps]
    assert all(d["side"] == "right" for d in overlaps) and 0.25 <= min(sizes) and max(sizes) <= 0.45
    assert float(np.median(sizes)) == pytest.approx(0.3, abs=0.03)
    assert gaps[0]["side"] == "right" and 0.76 < gaps[0]["size_mm"] < 1.2 and 700 <= gaps[0]["x"] <= 760
    assert all(w["gap_left_mm"] is None for w in beside["windows"])  # nothing laid on its left
    assert beside["width_mm"] == pytest.approx(25.4, abs=0.03) and beside["thickness_mm"] == pytest.approx(
        0.18, abs=0.01
    )
    assert over["window_count"] == 2 and over["course_gaps"] == over["course_overlaps"] == 0
    assert over["width_mm"] == pytest.approx(25.4, abs=0.03) and over["thickness_mm"] == pytest.approx(0.18, abs=0.01)


def test_cell_inspect_tape_reads_the_runs_recording_offline(tape_run, tmp_path, capsys):
    s = tape_run.summary
    npz = str(Path(s["run_dir"]) / s["inspections"][0]["files"]["profiles"])
    path = tmp_path / "path.csv"
    path.write_text("x,y,z\n300,0,0\n900,0,0\n")
    assert main(["inspect", "tape", npz, "--path", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [w["width_mm"] for w in doc["windows"]] == [w["width_mm"] for w in s["inspections"][0]["windows"]]
    assert doc["windows"][0]["lateral_offset_mm"] == pytest.approx(0.3, abs=0.05)
    # without the plan: against the tape's own line, so about 0
    assert main(["inspect", "tape", npz, "--json"]) == 0
    own = json.loads(capsys.readouterr().out)
    assert abs(own["windows"][0]["lateral_offset_mm"]) < 0.05
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y,z\n300,0\n")
    assert main(["inspect", "tape", npz, "--path", str(bad)]) == 2
    assert "bad.csv:2: expected three finite numbers" in capsys.readouterr().err
    assert main(["inspect", "tape", str(tmp_path / "none.npz")]) == 2


@pytest.mark.slow
def test_a_scan_interrupted_by_a_disconnect_is_redone_on_resume(tmp_path):
    r = run_recipe(TAPE, sim=True, seed=0, faults=["robot_disconnect@4"], runs_root=tmp_path, frames="none")
    assert r.state == "Fault" and "ConnectionLost" in r.summary["faults"][0]
    assert "inspections" not in r.summary
    done = resume_run(r.summary["run_dir"])
    assert done.state == "Done"
    assert done.summary["inspections"][0]["width_mm"] == pytest.approx(25.4, abs=0.03)


def test_a_tape_scan_needs_the_sim_profiler_until_a_real_one_has_a_driver(tmp_path):
    with pytest.raises(RunError, match="no driver for a real laser profiler"):
        run_recipe(TAPE, sim=False, robot_url="abb://127.0.0.1:1", runs_root=tmp_path)


@pytest.mark.slow
def test_a_preform_under_a_fixed_camera_is_read_against_the_known_field(preform_run):
    s = preform_run.summary
    assert s["state"] == "Done", s["faults"]
    (report,) = s["inspections"]
    assert report["views"] == 1 and report["expected_systems"] == 2
    assert report["ranks"]["good"] >= 250
    truth = s["sim_truth"]["inspections"]["0"]
    assert truth["systems_right_fraction"] >= 0.98
    assert truth["angle_error_deg"]["mean"] <= 1.0
    run = Path(s["run_dir"])
    rows = list(csv.DictReader(io.StringIO((run / report["files"]["csv"]).read_text())))
    assert len(rows) == report["elements"]
    good = [r for r in rows if r["rank"] == "good"]
    # a panel tilted 20 degrees about x: its normal, and fibres at 30 and -60 degrees in its plane
    assert float(good[0]["nz"]) == pytest.approx(np.cos(np.radians(20)), abs=0.01)
    angles = np.array([sorted(float(g[k]) for k in ("angle_1_deg", "angle_2_deg")) for g in good])
    assert np.median(angles, axis=0) == pytest.approx([-60.0, 30.0], abs=0.5)  # in the panel's own plane
    assert np.mean(np.all(np.abs(angles - [-60.0, 30.0]) <= 2.0, axis=1)) >= 0.98
    assert (run / report["files"]["vtk"]).read_text().startswith("# vtk DataFile Version 3.0")
    assert "*DISTRIBUTION" in (run / report["files"]["abaqus"]).read_text()
    assert (run / report["files"]["overlay_0"]).is_file()


@pytest.mark.slow
def test_cell_inspect_fibre_reads_the_runs_frame_offline(preform_run, tmp_path, capsys):
    run = Path(preform_run.summary["run_dir"])
    frames = sorted((run / "frames").glob("fibre0_000*.npz"))
    assert frames
    out = tmp_path / "out"
    args = ["inspect", "fibre", str(frames[0]), "--space", "400", "-80", "5", "600", "80", "90", "-o", str(out)]
    assert main([*args, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["elements"] == preform_run.summary["inspections"][0]["elements"]
    assert doc["evaluated"] == preform_run.summary["inspections"][0]["evaluated"]
    for name in ("elements.csv", "elements.json", "surface.vtk", "orientations.inp", "overlay_000.png"):
        assert (out / name).is_file(), name
    assert main(["inspect", "fibre", str(frames[0]), "-o", str(out), "--space", "1", "1", "1", "0", "0", "0"]) == 2
    assert "--space" in capsys.readouterr().err
    f = Frame.load(frames[0])
    Frame(np.zeros_like(f.depth_mm), f.color, f.K, f.T_base_cam).save(tmp_path / "no_depth.npz")
    assert main(["inspect", "fibre", str(tmp_path / "no_depth.npz"), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("NoValidDepth: ") and "no_depth.npz: the frame has no valid depth" in err


@pytest.mark.slow
def test_the_example_preform_dome_is_read_from_four_views_against_the_known_field(tmp_path):
    r = run_recipe("recipes/preform_inspection.yaml", sim=True, seed=0, runs_root=tmp_path, frames="none")
    assert r.state == "Done", r.summary["faults"]
    (report,) = r.summary["inspections"]
    assert report["views"] == 4 and report["evaluated"] >= 450
    assert report["expected_systems_fraction"] >= 0.98
    truth = r.summary["sim_truth"]["inspections"]["0"]
    assert truth["systems_right_fraction"] >= 0.98 and truth["angle_error_deg"]["mean"] <= 1.0
