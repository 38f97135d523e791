"""``cell calibrate``: a new cell's camera brought up with the robot, in the simulated cell (the camera mounted
20 mm and 5 deg off nominal, the board 50 mm and 10 deg from where the profile says), in an air run against the
RAPID server emulator, stopped and resumed, checked, and refused with one line on bad input.

The mechanics run on a copy of the example cell whose calibration view is 750 mm above the board (the sim renders
a small board fast) with few views; the whole default calibration and the example recipe run with its result are
marked slow (``bench/calibrate.py`` measures the same over five seeds)."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers import MINI

from cell.calibrate import Options, prepare, read_poses_file
from cell.cli import main
from cell.runs import RunError
from drivers.emulators.rapid_server import RapidServer
from drivers.world.faults import FaultPlan
from vision.calibration import load_calibration
from vision.calibration_poses import look_frame, view_pose, view_specs
from vision.frame import Frame
from vision.poses import invert, pose_difference, pose_from_xyzrpy, pose_to_xyzrpy

PROFILE = Path("recipes/cells/sim_abb_irb4600.yaml")
SERIAL = "SIM-D435-0001"
KEYS = {"views", "used", "method", "residual", "T_tcp_cam", "board_pose", "file", "run_dir", "sim_truth"}


def _write_profile(folder: Path, **changes) -> Path:
    """A copy of the example cell in ``folder`` with ``changes`` (dotted keys) made; its calibration view 750 mm up."""
    data = yaml.safe_load(PROFILE.read_text())
    data["poses"]["calibration"] = [80, 2.5, 754, 180, 0, 0]
    for key, value in changes.items():
        *path, last = key.split(".")
        d = data
        for k in path:
            d = d[k]
        if value is None:
            d.pop(last, None)
        else:
            d[last] = value
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / "cell.yaml"
    out.write_text(yaml.safe_dump(data, default_flow_style=None, sort_keys=False))
    return out


@pytest.fixture
def far_profile(tmp_path) -> Path:
    return _write_profile(tmp_path / "cell")


def _json(capsys) -> dict:
    out = capsys.readouterr().out.strip().splitlines()
    return json.loads(out[-1])


def _one_line(capsys) -> str:
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    return lines[0]


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory) -> tuple[dict, Path]:
    """One dry-run calibration of five views (seed 2): its JSON summary and its cell profile."""
    folder = tmp_path_factory.mktemp("calibrated")
    profile = _write_profile(folder / "cell")
    argv = ["calibrate", str(profile), "--sim", "--seed", "2", "--poses", "5", "--json", "--runs", str(folder / "runs")]
    assert main(argv) == 0
    (run,) = (folder / "runs").iterdir()
    return json.loads((run / "summary.json").read_text()), profile


# -- a dry run ------------------------------------------------------------------------------------------
def test_a_dry_run_finds_the_mounting_and_the_board_and_writes_the_file_and_the_run_folder(calibrated):
    s, profile = calibrated
    assert KEYS <= set(s) and s["state"] == "solved" and s["mode"] == "dry run"
    assert s["views"] == s["used"] == 5 and s["skipped"] == []
    assert set(s["residual"]) >= {"mm", "deg", "px"} and s["residual"]["kind"] == "hold-out"
    assert s["residual"]["mm"] < 0.5 and s["residual"]["px"] < 0.5
    assert set(s["methods"]) == {"TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS", "SHAH", "LI"}
    assert s["conditioning"]["rotation_spread_deg"] > 30 and s["conditioning"]["axis_angle_deg"] > 30
    # the sim mounted the camera 20 mm and 5 deg off nominal and laid the board 50 mm and 10 deg off
    nominal = pose_from_xyzrpy(yaml.safe_load(PROFILE.read_text())["camera"]["T_tcp_cam"])
    truth = pose_from_xyzrpy(s["sim_truth"]["T_tcp_cam"])
    assert pose_difference(nominal, truth) == pytest.approx((20.0, 5.0), abs=1e-3)
    t = s["sim_truth"]
    assert t["error_mm"] < 0.5 and t["error_deg"] < 0.1
    assert t["board_error_mm"] < 1.0 and t["board_error_deg"] < 0.2
    assert pose_difference(pose_from_xyzrpy(s["T_tcp_cam"]), truth)[0] == pytest.approx(t["error_mm"], abs=1e-3)
    # the file: versioned, for this camera and the camera's tool, in the run folder (a dry run's camera is the sim's)
    run = Path(s["run_dir"])
    assert Path(s["file"]) == run / "calibration.json"
    rec = load_calibration(s["file"], camera_serial=SERIAL, tool="cladding_tool")
    assert rec.method == s["method"] and pose_difference(rec.T_tcp_cam, pose_from_xyzrpy(s["T_tcp_cam"]))[0] < 1e-3
    data = json.loads(Path(s["file"]).read_text())
    assert data["residuals"]["kind"] == "hand_eye" and data["residuals"]["n_views"] == 5
    assert np.allclose(pose_from_xyzrpy(s["board_pose"]), np.array(data["T_base_board"]), atol=1e-3)
    assert not (profile.parent / "calibration").exists()  # nothing beside the profile
    # the run folder: every view's frame with the tool pose, an overlay per view and the residuals' picture
    for k in range(5):
        f = Frame.load(run / "frames" / f"view_{k:02d}.npz")
        assert f.extra["T_base_tcp"].shape == (4, 4) and f.color.shape == (720, 1280, 3)
        assert (run / "overlays" / f"view_{k:02d}.png").stat().st_size > 10_000
    assert (run / "overlays" / "residuals.png").exists()
    ckpt = json.loads((run / "checkpoint.json").read_text())
    assert ckpt["state"] == "solved" and len(ckpt["views"]) == 5
    events = [json.loads(line)["event"] for line in (run / "events.jsonl").read_text().splitlines()]
    assert events[0] == "calibrate_start" and events.count("view") == 5 and "written" in events
    # what to put in the profile: the file, the serial, the board as found, a calibration view over it
    update = yaml.safe_load((run / "profile_update.yaml").read_text())
    assert update["camera"] == {"serial": SERIAL}  # the file is outside the profile's folder: to be copied
    assert update["chessboard"]["pose"] == pytest.approx(s["board_pose"], abs=2e-3)
    centre = pose_from_xyzrpy(s["board_pose"]) @ [100.0, 62.5, 0.0, 1.0]
    assert update["poses"]["calibration"][:2] == pytest.approx(centre[:2], abs=0.01)


def test_the_file_goes_where_out_says(far_profile, tmp_path, capsys):
    out = tmp_path / "mine" / "cam.json"
    argv = ["calibrate", str(far_profile), "--sim", "--poses", "4", "--json", "--runs", str(tmp_path / "r")]
    assert main([*argv, "--out", str(out), "--sim-mounting", "5", "1", "--sim-board", "10", "2"]) == 0
    s = _json(capsys)
    assert s["file"] == str(out.resolve()) and load_calibration(out, camera_serial=SERIAL, tool="cladding_tool")
    assert s["sim_truth"]["error_mm"] < 0.5


def test_a_view_that_does_not_see_the_whole_board_is_skipped_and_named_and_the_run_goes_on(
    far_profile, tmp_path, capsys
):
    nominal = pose_from_xyzrpy(yaml.safe_load(far_profile.read_text())["camera"]["T_tcp_cam"])
    look = look_frame(pose_from_xyzrpy([-20, -60, 4, 0, 0, 0]), _board(), pose_from_xyzrpy([80, 2.5, 754, 180, 0, 0]))
    poses = [view_pose(look, spec) @ invert(nominal) for spec in view_specs(5, 750.0)]
    away = poses[1].copy()
    away[0, 3] += 700.0  # looks at the bare table
    poses.insert(2, away)
    entries = [
        dict(zip(("x", "y", "z", "roll", "pitch", "yaw"), map(float, pose_to_xyzrpy(T)), strict=True)) for T in poses
    ]
    file = tmp_path / "poses.yaml"
    file.write_text(yaml.safe_dump(entries))
    argv = ["calibrate", str(far_profile), "--sim", "--poses-file", str(file), "--json", "--runs", str(tmp_path / "r")]
    assert main(argv) == 0
    s = _json(capsys)
    assert s["views"] == 6 and s["used"] == 5
    assert [k["view"] for k in s["skipped"]] == ["view_02"]
    assert "the whole board is not seen" in s["skipped"][0]["reason"]
    assert s["sim_truth"]["error_mm"] < 0.5


def test_a_board_far_from_where_the_profile_says_is_found_from_center_with_another_tool_on_the_flange(
    far_profile, tmp_path, capsys
):
    from drivers.world.build import build_calibration_sim
    from recipes.loader import load_profile

    argv = ["calibrate", str(far_profile), "--sim", "--seed", "8", "--poses", "4", "--json", "--sim-board", "400", "5"]
    argv += ["--tool", "panel_gripper", "--runs", str(tmp_path / "runs")]
    assert main(argv) == 1  # the calibration view does not see it
    assert "give --center X Y Z" in capsys.readouterr().err
    world = build_calibration_sim(load_profile(far_profile), 8, 20.0, 5.0, 400.0, 5.0, tool="panel_gripper")
    centre = world.scene.chessboard.T_base_board @ [100.0, 62.5, 0.0, 1.0]  # where the operator jogged to
    center = ["--center", *(f"{v:.1f}" for v in centre[:3])]
    assert main([*argv, *center]) == 0
    s = _json(capsys)
    assert s["tool"] == "cladding_tool" and s["calibrated_with_tool"] == "panel_gripper"
    # four views from 750 mm are a rough calibration, but one of the camera's tool: the same as made with that tool
    assert s["sim_truth"]["error_mm"] < 2.0 and s["sim_truth"]["board_error_mm"] < 2.0
    rec = load_calibration(s["file"], camera_serial=SERIAL, tool="cladding_tool")
    assert main([*argv[: argv.index("--tool")], "--runs", str(tmp_path / "runs"), *center]) == 0
    same = _json(capsys)
    assert same["calibrated_with_tool"] == "cladding_tool"
    d_mm, d_deg = pose_difference(rec.T_tcp_cam, pose_from_xyzrpy(same["T_tcp_cam"]))
    assert d_mm < 0.01 and d_deg < 0.001


def _board():
    from vision.calibration import BoardSpec

    return BoardSpec((9, 6), 25.0)


def test_a_poses_file_is_yaml_or_csv_of_tcp_poses_and_a_bad_one_is_named(tmp_path):
    rows = [[900 + k, 0, 600, 180, 0, 10 * k] for k in range(4)]
    csv_file = tmp_path / "p.csv"
    csv_file.write_text("x,y,z,roll,pitch,yaw\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")
    yaml_file = tmp_path / "p.yaml"
    yaml_file.write_text(yaml.safe_dump({"poses": rows}))
    for f in (csv_file, yaml_file):
        poses = read_poses_file(f)
        assert len(poses) == 4 and np.allclose(poses[3], pose_from_xyzrpy(rows[3]))
    bad = {
        "a.csv": "x,y,z\n1,2,3\n",
        "b.csv": "x,y,z,roll,pitch,yaw\n" + "1,2,3,4,5,6\n" * 3 + "1,2,oops,4,5,6\n",
        "c.yaml": "[[1, 2, 3]]",
        "d.yaml": yaml.safe_dump([[1, 2, 3, 0, 0, 0]] * 3 + [{"x": 1}]),
        "e.yaml": yaml.safe_dump([[1, 2, 3, 0, 0, 0]] * 2),
        "f.txt": "1,2,3,4,5,6",
        "g.yaml": yaml.safe_dump([[1, 2, 3, 0, 0, 0]] * 3 + [[1e9, 0, 0, 0, 0, 0]]),
    }
    for name, text in bad.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(RunError, match=str(tmp_path / name)):
            read_poses_file(tmp_path / name)


# -- bad input: one line, exit 2 (before anything moves) or 1, nothing written -------------------------------
@pytest.mark.parametrize(
    ("changes", "args", "status", "words"),
    [
        ({"chessboard": None}, [], 2, "chessboard: Field required"),
        ({"camera": None}, [], 2, "the cell has no camera: give camera: (one) or cameras:"),
        ({}, ["--poses", "2"], 2, "--poses 2: a hand-eye calibration takes 4 to 60 views"),
        ({"robot.reach_mm": 1000}, [], 2, "home with tool 'cladding_tool': the flange at"),
        ({"workspace.min": [60, -1500, 0]}, [], 2, "leaves the workspace (x = "),
        ({}, ["--sim-board", "400", "0"], 1, "the chessboard is not seen from the calibration view"),
        ({}, ["--tool", "hammer"], 2, "--tool hammer: not a tool of the cell"),
        ({}, ["--poses-file", "nope.yaml"], 2, "nope.yaml: no such file"),
    ],
)
def test_bad_input_is_one_line_naming_the_problem_and_nothing_is_written(
    tmp_path, capsys, changes, args, status, words
):
    profile = _write_profile(tmp_path / "cell", **changes)
    runs = tmp_path / "runs"
    assert main(["calibrate", str(profile), "--sim", "--runs", str(runs), *args]) == status
    captured = capsys.readouterr()
    err = [line for line in captured.err.splitlines() if line.strip() and not line.startswith("view_")]
    assert len(err) == 1 and words in err[0], err
    assert sorted(p.name for p in profile.parent.iterdir()) == ["cell.yaml"]
    if status == 2:
        assert not runs.exists() and captured.out == ""
    else:  # the views it took are kept for a look at why, but no calibration
        (run,) = runs.iterdir()
        assert not (run / "calibration.json").exists() and (run / "frames" / "view_00.npz").exists()
        assert json.loads((run / "summary.json").read_text())["refused"]


def test_a_fixed_camera_or_a_wrong_command_line_is_refused(tmp_path, capsys):
    assert main(["calibrate", "tests/data/fixed_camera_cell.yaml", "--sim", "--runs", str(tmp_path)]) == 2
    assert "the camera is fixed" in _one_line(capsys)
    assert main(["calibrate", str(PROFILE), "--sim-board", "1", "1", "--runs", str(tmp_path)]) == 2
    assert "need --sim" in _one_line(capsys)
    assert main(["calibrate", "--resume", str(tmp_path), str(PROFILE)]) == 2
    assert "--resume goes on with the options" in _one_line(capsys)
    assert main(["calibrate", "--resume", str(tmp_path)]) == 2
    assert "not a run folder" in _one_line(capsys)
    assert main(["calibrate"]) == 2
    assert "give the cell profile" in _one_line(capsys)
    assert main(["calibrate", str(PROFILE), "--sim", "--robot", "abb://127.0.0.1:1", "--runs", str(tmp_path)]) == 2
    assert "pass --yes" in _one_line(capsys)  # a real robot never moves unasked
    assert not any(tmp_path.iterdir())


# -- stopped, faulted, resumed --------------------------------------------------------------------------
@pytest.fixture
def restore_sigint():
    yield
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, signal.default_int_handler if s == signal.SIGINT else signal.SIG_DFL)


def test_ctrl_c_stops_the_arm_keeps_the_views_and_resume_finishes(far_profile, tmp_path, capsys, restore_sigint):
    job = prepare(Options(far_profile, sim=True, seed=5, poses=5, runs_root=tmp_path))
    seen: list[str] = []

    def live(text: str) -> None:
        seen.append(text)
        if len(seen) == 2:
            os.kill(os.getpid(), signal.SIGINT)

    outcome = job.run(live)
    assert outcome.status == 130 and "continue with: cell calibrate --resume" in outcome.message
    run = Path(outcome.summary["run_dir"])
    assert job.devices.robot.robot.stopped  # the arm was told to stop
    ckpt = json.loads((run / "checkpoint.json").read_text())
    assert ckpt["state"] == "stopped" and len(ckpt["views"]) == 2
    assert json.loads((run / "summary.json").read_text())["stopped_by"] == "SIGINT"
    assert not (run / "calibration.json").exists()
    kept = [v["T_base_tcp"] for v in ckpt["views"]]
    assert main(["calibrate", "--resume", str(run), "--json"]) == 0
    s = _json(capsys)
    assert s["views"] == s["used"] == 5 and s["sim_truth"]["error_mm"] < 0.5
    ckpt = json.loads((run / "checkpoint.json").read_text())
    assert [v["T_base_tcp"] for v in ckpt["views"][:2]] == kept  # the views taken were kept, not taken again
    assert (run / "calibration.json").exists()
    assert main(["calibrate", "--resume", str(run)]) == 2
    assert "the calibration is over" in _one_line(capsys)


def test_a_robot_that_drops_the_connection_ends_with_the_views_kept_and_resume_continues(far_profile, tmp_path, capsys):
    job = prepare(Options(far_profile, sim=True, seed=6, poses=5, runs_root=tmp_path))
    job.devices.world.faults = FaultPlan.parse(["robot_disconnect@5"])  # home, then the fourth view
    outcome = job.run()
    assert outcome.status == 1 and "ConnectionLost" in outcome.message
    run = Path(outcome.summary["run_dir"])
    assert json.loads((run / "checkpoint.json").read_text())["state"] == "fault"
    assert main(["resume", str(run)]) == 2  # a recipe's resume points to the command that continues it
    assert f"continue it with 'cell calibrate --resume {run}'" in capsys.readouterr().err
    assert main(["calibrate", "--resume", str(run), "--json"]) == 0
    s = _json(capsys)
    assert s["views"] == 5 and s["sim_truth"]["error_mm"] < 0.5


def test_a_damaged_or_foreign_run_folder_is_refused_in_one_line(far_profile, tmp_path, capsys):
    job = prepare(Options(far_profile, sim=True, seed=5, poses=4, runs_root=tmp_path / "runs"))
    job.devices.world.faults = FaultPlan.parse(["robot_disconnect@4"])
    run = Path(job.run().summary["run_dir"])
    good = json.loads((run / "checkpoint.json").read_text())
    view = good["views"][0]
    for damage, words in (
        ({"views": "x"}, "damaged checkpoint (no views)"),
        ({"views": [view | {"frame": "../../secret.npz"}]}, "is not its own"),
        ({"views": [view | {"T_base_tcp": [[1, 0], [0, 1]]}]}, "T_base_tcp is not a 4x4"),
        ({"views": [view | {"corners_px": [[0, 0]] * 3}]}, "corners_px is not a 54x2"),
        ({"next": 99}, "its counts do not add up"),
        ({"pool": None}, "neither generated views nor poses"),
    ):
        (run / "checkpoint.json").write_text(json.dumps(good | damage))
        assert main(["calibrate", "--resume", str(run)]) == 2
        assert words in _one_line(capsys)
    (run / "checkpoint.json").write_text(json.dumps(good))
    (run / "run.json").write_text(json.dumps({"recipe": "x.yaml", "sim": True}))  # a recipe's run
    assert main(["calibrate", "--resume", str(run)]) == 2
    assert "not the run folder of a calibration" in _one_line(capsys)


# -- an air run ---------------------------------------------------------------------------------------------
def test_an_air_run_moves_the_real_arm_only_to_checked_poses_and_writes_the_same_file(far_profile, tmp_path, capsys):
    with RapidServer(accept_delay_s=0.01, time_scale=0.0, logger_wait_s=0.02) as server:
        url = f"abb://127.0.0.1:{server.port}"
        argv = ["calibrate", str(far_profile), "--sim", "--seed", "3", "--poses", "5", "--json", "--settle-s", "0"]
        assert main([*argv, "--robot", url, "--runs", str(tmp_path / "air")]) == 2  # not without confirmation
        assert "pass --yes" in capsys.readouterr().err and server.moves == []
        assert main([*argv, "--robot", url, "--yes", "--runs", str(tmp_path / "air")]) == 0
        air = _json(capsys)
        moves = list(server.moves)
        codes = [b.split(b" ")[0].decode() for b in server.requests]
    assert air["mode"] == "air run" and air["robot"] == url and air["used"] == 5
    profile = yaml.safe_load(far_profile.read_text())
    lo, hi = np.array(profile["workspace"]["min"]), np.array(profile["workspace"]["max"])
    ckpt = json.loads((Path(air["run_dir"]) / "checkpoint.json").read_text())
    checked = [np.array(v["T_base_tcp"])[:3, 3] for v in ckpt["views"]] + [np.array(profile["poses"]["home"][:3])]
    assert len(moves) == 7  # home, five views, home
    for _, target, _ in moves:
        p = np.array(target[:3])
        assert np.all(p >= lo) and np.all(p <= hi)
        assert min(np.linalg.norm(p - q) for q in checked) < 0.5  # a pose that was checked, no other
    assert "97" not in codes  # no output was switched
    assert main([*argv, "--runs", str(tmp_path / "dry")]) == 0
    dry = _json(capsys)
    # the same cell, the same file: its keys, its camera and tool, the mounting within the calibration's accuracy
    # (the real arm reports its poses rounded, so the sim renders from poses a little off the dry run's)
    a, d = pose_from_xyzrpy(air["T_tcp_cam"]), pose_from_xyzrpy(dry["T_tcp_cam"])
    assert pose_difference(a, d)[0] < 0.3 and pose_difference(a, d)[1] < 0.05
    for s in (air, dry):
        assert s["sim_truth"]["error_mm"] < 0.5 and s["sim_truth"]["error_deg"] < 0.1
    rec = load_calibration(air["file"], camera_serial=SERIAL, tool="cladding_tool")
    assert set(json.loads(Path(air["file"]).read_text())) == set(json.loads(Path(dry["file"]).read_text()))
    assert pose_difference(rec.T_tcp_cam, a)[0] < 1e-3


# -- checking ------------------------------------------------------------------------------------------------
def test_check_says_how_far_the_mounting_moved_and_writes_nothing(calibrated, tmp_path, capsys):
    s, profile = calibrated
    before = sorted(p.name for p in Path(s["run_dir"]).parent.iterdir())
    argv = ["calibrate", "--check", str(profile), "--sim", "--seed", "2", "--out", s["file"], "--json"]
    assert main([*argv, "--runs", str(tmp_path)]) == 0
    c = _json(capsys)
    assert c["check"] and c["views"] == c["used"] == 3 and c["within_limits"]
    assert c["moved_mm"] < 0.5 and c["moved_deg"] < 0.1
    # knocked: the same cell with the camera mounted 4 mm and 1 deg further off
    assert main([*argv, "--sim-mounting", "24", "6", "--runs", str(tmp_path)]) == 1
    captured = capsys.readouterr()
    k = json.loads(captured.out.strip().splitlines()[-1])
    assert not k["within_limits"] and k["moved_mm"] == pytest.approx(4.0, abs=0.5)
    assert "MountingMoved: the camera mounting moved" in captured.err
    assert not any(tmp_path.iterdir())  # no run folder
    assert sorted(p.name for p in Path(s["run_dir"]).parent.iterdir()) == before


# -- the whole of it -----------------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_default_calibration_is_accurate_and_a_recipe_runs_with_what_it_wrote(tmp_path, capsys):
    import shutil

    argv = ["calibrate", str(PROFILE), "--sim", "--seed", "4", "--json", "--runs", str(tmp_path / "runs")]
    assert main(argv) == 0
    s = _json(capsys)
    assert s["views"] == s["used"] == 15
    t = s["sim_truth"]
    assert t["error_mm"] < 0.5 and t["error_deg"] < 0.1 and t["board_error_mm"] < 1.0 and t["board_error_deg"] < 0.2
    # the profile with what the calibration offers merged in, the file beside it, and the mini panel for it
    data = yaml.safe_load(PROFILE.read_text())
    cells = tmp_path / "cells"
    cells.mkdir()
    shutil.copy(s["file"], cells / "calibration.json")
    update = s["profile_update"]
    data["camera"] |= {"calibration": "calibration.json", "serial": update["camera"]["serial"]}
    data["chessboard"], data["poses"]["calibration"] = update["chessboard"], update["poses"]["calibration"]
    (cells / "cell.yaml").write_text(yaml.safe_dump(data, default_flow_style=None))
    recipe = yaml.safe_load(Path(MINI).read_text()) | {"cell": "cells/cell.yaml"}
    (tmp_path / "mini.yaml").write_text(yaml.safe_dump(recipe, default_flow_style=None))
    assert main(["validate", str(tmp_path / "mini.yaml")]) == 0
    capsys.readouterr()
    with_file = _run_in_the_found_world(tmp_path / "mini.yaml", s["sim_truth"], tmp_path / "runs", file=True)
    with_truth = _run_in_the_found_world(tmp_path / "mini.yaml", s["sim_truth"], tmp_path / "runs", file=False)
    for r in (with_file, with_truth):
        assert r["state"] == "Done" and r["placed"] == r["planned"] >= 4
    # as accurate as with the truth itself (the runs differ by the parts the vision happens to pick first)
    a, b = with_file["sim_truth"]["placement_error_mm"], with_truth["sim_truth"]["placement_error_mm"]
    assert a["mean"] < 0.5 and a["max"] < 1.0 and b["mean"] < 0.5 and b["max"] < 1.0
    assert abs(a["mean"] - b["mean"]) < 0.25


def _run_in_the_found_world(recipe: Path, truth: dict, runs: Path, file: bool) -> dict:
    """The recipe's dry run in the world the calibration found (the sim's true mounting and board), the controller
    believing the calibration file and the board as found (``file``), or being told the truth (the file replaced by
    one of the true mounting, the board's pose by the true one)."""
    from cell.devices import RobotURL, build_devices, start_devices
    from cell.run import _execute
    from cell.runs import RunStore, write_json_atomic
    from cell.stopping import stop_signals
    from drivers.world.build import build_sim
    from states.context import Progress
    from states.preflight import load_checked

    loaded = load_checked(recipe)
    world = build_sim(loaded, 4, FaultPlan())
    F = pose_from_xyzrpy(loaded.profile.tool("cladding_tool").tcp)
    world.T_flange_cam = F @ pose_from_xyzrpy(truth["T_tcp_cam"])
    world.scene.chessboard.T_base_board = pose_from_xyzrpy(truth["board_pose"])
    if not file:
        cam = loaded.profile.camera
        loaded.profile.camera = cam.model_copy(update={"calibration": None, "T_tcp_cam": tuple(truth["T_tcp_cam"])})
        loaded.profile.cameras = [loaded.profile.camera]
        loaded.profile.chessboard = loaded.profile.chessboard.model_copy(update={"pose": tuple(truth["board_pose"])})
    with stop_signals() as stops:
        devices = build_devices(loaded, RobotURL("sim"), world, 4, 1.0)
        progress = Progress(active_tool=world.active_tool)
        start_devices(devices, loaded, progress)
        store = RunStore.create(runs, loaded.recipe.name, frames="none")
        write_json_atomic(store.path / "run.json", {"recipe": str(recipe), "sim": True, "seed": 4})
        return _execute(loaded, store, devices, progress, None, stops).summary


@pytest.mark.slow
def test_a_production_calibration_writes_beside_the_profile_and_keeps_the_file_it_replaces(tmp_path, capsys):
    """The real ABB driver against the emulator and the RealSense driver playing a recording of what a camera
    mounted at a known pose sees from the operator's poses (a poses file: the views do not depend on the frames)."""
    from drivers.realsense import RecordingWriter
    from drivers.world.render import Renderer
    from drivers.world.scene import Chessboard, Scene

    profile = _write_profile(tmp_path / "cell")
    nominal = pose_from_xyzrpy(yaml.safe_load(profile.read_text())["camera"]["T_tcp_cam"])
    X = nominal @ pose_from_xyzrpy([6.0, -4.0, 3.0, 1.0, -0.5, 1.5])  # the camera as it is really mounted
    T_board = pose_from_xyzrpy([-10, -70, 4, 0, 0, 3])
    look = look_frame(T_board, _board(), pose_from_xyzrpy([80, 2.5, 754, 180, 0, 0]))
    cams = [view_pose(look, spec) for spec in view_specs(8, 750.0)]
    keys = ("x", "y", "z", "roll", "pitch", "yaw")
    poses = [dict(zip(keys, map(float, pose_to_xyzrpy(T @ invert(X))), strict=True)) for T in cams]
    (tmp_path / "poses.yaml").write_text(yaml.safe_dump(poses))
    renderer = Renderer(Scene(chessboard=Chessboard((9, 6), 25.0, T_board)))
    recording = tmp_path / "cam.db3"
    writer = RecordingWriter(recording, serial="838212070001")
    for k, T in enumerate(cams):
        frame = renderer.render(T, seed=k).frame
        for _ in range(3):  # each view averages three frames
            writer.add(frame)
    writer.close()
    file = profile.parent / "calibration" / "838212070001_cladding_tool.json"
    with RapidServer(accept_delay_s=0.01, time_scale=0.0, logger_wait_s=0.02) as server:
        argv = ["calibrate", str(profile), "--robot", f"abb://127.0.0.1:{server.port}", "--camera", str(recording)]
        argv += ["--poses-file", str(tmp_path / "poses.yaml"), "--yes", "--json", "--settle-s", "0"]
        assert main([*argv, "--runs", str(tmp_path / "runs")]) == 0
        s = _json(capsys)
        assert s["mode"] == "production" and "sim_truth" not in s and s["camera_serial"] == "838212070001"
        assert Path(s["file"]) == file.resolve()
        rec = load_calibration(file, camera_serial="838212070001", tool="cladding_tool")
        assert pose_difference(rec.T_tcp_cam, X)[0] < 0.5 and pose_difference(rec.T_tcp_cam, X)[1] < 0.1
        assert pose_difference(pose_from_xyzrpy(s["board_pose"]), T_board)[0] < 1.0
        update = s["profile_update"]["camera"]
        assert update == {"calibration": "calibration/838212070001_cladding_tool.json", "serial": "838212070001"}
        # named in the profile, calibrated again: the file is replaced, the one it replaces kept in the run folder
        data = yaml.safe_load(profile.read_text())
        data["camera"] |= update
        profile.write_text(yaml.safe_dump(data, default_flow_style=None, sort_keys=False))
        first = file.read_text()
        assert main([*argv, "--runs", str(tmp_path / "runs")]) == 0
        again = _json(capsys)
    assert Path(again["file"]) == file.resolve()
    assert (Path(again["run_dir"]) / "previous_calibration.json").read_text() == first
