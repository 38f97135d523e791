"""A cell of several cameras: each task takes the camera it names or the cell's default for its kind; each
eye-in-hand camera is calibrated on its own and its mounting checkpointed; the sim renders each from where it
is; a cell of several cameras is checked before anything moves (names, defaults, a fixed camera for a task that
moves it, two live cameras that would open the same device)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers import sim_cell

from cell.cli import main
from cell.devices import DeviceError, camera_choices, make_cameras
from cell.run import resume_run, run_recipe
from drivers.world.build import build_sim
from drivers.world.faults import FaultPlan
from drivers.world.world import SimWorld
from recipes.errors import RecipeError
from recipes.loader import load_profile, load_recipe
from recipes.schema import task_camera
from states.context import CameraCalibration, Progress
from states.guards import calibration_due
from vision.frame import Frame
from vision.poses import pose_difference, pose_from_xyzrpy

DATA = Path(__file__).resolve().parents[1] / "data"
CELL = DATA / "three_cameras_cell.yaml"
RECIPE = DATA / "three_cameras.yaml"


def _write(tmp_path: Path, cell_edit=None, recipe_edit=None) -> Path:
    """The three-camera recipe and cell copied into ``tmp_path``, each changed by its edit first."""
    cell = yaml.safe_load(CELL.read_text())
    recipe = yaml.safe_load(RECIPE.read_text())
    if cell_edit:
        cell_edit(cell)
    if recipe_edit:
        recipe_edit(recipe)
    (tmp_path / "three_cameras_cell.yaml").write_text(yaml.safe_dump(cell, sort_keys=False))
    path = tmp_path / "three_cameras.yaml"
    path.write_text(yaml.safe_dump(recipe, sort_keys=False))
    return path


def _validate(capsys, path: Path) -> tuple[int, str]:
    capsys.readouterr()
    rc = main(["validate", str(path)])
    return rc, capsys.readouterr().err


# -- the profile and the recipe ------------------------------------------------------------------------------
def test_each_task_takes_its_kinds_default_camera_or_the_one_it_names():
    loaded = load_recipe(RECIPE)
    p = loaded.profile
    assert p.camera is None and [c.name for c in p.cameras] == ["d435", "print_cam", "overhead"]
    assert [task_camera(p, t).name for t in loaded.recipe.tasks] == ["d435", "print_cam", "overhead"]
    assert p.camera_for("pick_place").name == "d435" and p.camera_for("print").name == "print_cam"
    assert p.camera_for("inspect").name == "overhead"
    assert p.camera_for("print", "d435").name == "d435"  # a task may name another
    single = load_profile("recipes/cells/sim_mixed_cell.yaml")
    assert [c.name for c in single.cameras] == ["camera"] and single.cameras[0] is single.camera
    assert single.camera_for("inspect").name == "camera"  # a cell of one camera uses it for everything


@pytest.mark.parametrize(
    ("cell_edit", "recipe_edit", "where", "says"),
    [
        (None, lambda r: r["tasks"][1].update(camera="webcam"), "tasks[1].camera", "no camera 'webcam'"),
        (
            lambda c: c["cameras"][1].update(default_for=[]),
            None,
            "tasks[1]",
            "none is default_for print: name the one this task uses",
        ),
        (None, lambda r: r["tasks"][0].update(camera="overhead"), "tasks[0].camera", "camera 'overhead' is fixed"),
        (lambda c: c["cameras"][1].update(name="d435"), None, "cameras[1].name", "camera names must be unique"),
        (
            lambda c: c["cameras"][2].update(default_for=["print"]),
            None,
            "cameras[2].default_for",
            "['print_cam', 'overhead'] are all default_for print",
        ),
        (lambda c: c.update(camera=c["cameras"][0]), None, "three_cameras_cell.yaml", "not both"),
        (lambda c: c["cameras"][0].update(tool="gripper"), None, "cameras[0].tool", "on tool 'gripper', not one of"),
        (
            lambda c: c["cameras"][1].update(default_for=["printing"]),
            None,
            "cameras[1].default_for[0]",
            "should be 'pick_place', 'print' or 'inspect'",
        ),
    ],
)
def test_a_cell_of_several_cameras_is_checked_before_anything_moves(
    tmp_path, capsys, cell_edit, recipe_edit, where, says
):
    path = _write(tmp_path, cell_edit, recipe_edit)
    rc, err = _validate(capsys, path)
    assert rc == 2 and says in err and where in err, err
    assert ".yaml:" in err  # file:line
    with pytest.raises(RecipeError, match=re.escape(says)):
        run_recipe(path, sim=True, runs_root=tmp_path / "runs", frames="none")
    assert not (tmp_path / "runs").exists()  # refused before a run folder, a device or a motion


def test_every_camera_on_the_robot_has_its_calibration_view_checked(tmp_path, capsys):
    # the print camera mounted far out along the flange: its TCP for the calibration view is below the table
    path = _write(tmp_path, lambda c: c["cameras"][1].update(T_tcp_cam=[-43, -72, -800, 0, 0, 0]))
    rc, err = _validate(capsys, path)
    assert rc == 2 and "poses.calibration" in err and "camera 'print_cam'" in err, err


# -- the run context: the camera in use, calibrated each on its own -------------------------------------------
def test_the_camera_in_use_follows_the_task_and_each_is_calibrated_on_its_own(tmp_path):
    ctx, world, _ = sim_cell(tmp_path, recipe=str(RECIPE), seed=2)
    assert ctx.camera_spec.name == "d435" and ctx.camera is ctx.cameras["d435"]
    assert calibration_due(ctx)  # every: once, and the D435 never was
    ctx.progress.calibrations["d435"] = CameraCalibration(np.eye(4).tolist(), picks=0, task=0)
    assert not calibration_due(ctx)
    ctx.progress.task = 1  # the print: its camera is the print camera, not yet calibrated
    assert ctx.camera_spec.name == "print_cam" and calibration_due(ctx)
    # where the camera in use is: the print camera's nominal mounting (off by the sim's mounting error)
    T_true = world.cam_mounts["print_cam"]
    moved_mm, _ = pose_difference(ctx.T_flange_cam(), T_true)
    assert 0.5 < moved_mm < 3.0
    ctx.progress.task = 2  # the fibre inspection: the fixed camera, never hand-eye calibrated
    assert ctx.camera_spec.name == "overhead" and not calibration_due(ctx)
    frame = ctx.capture("fibre")
    assert np.allclose(frame.T_base_cam, pose_from_xyzrpy([1150, 300, 425, 180, 0, 0]))


def test_the_sim_renders_each_camera_from_where_it_is_mounted(tmp_path):
    ctx, world, _ = sim_cell(tmp_path, recipe=str(RECIPE), seed=2)
    d435, printer = ctx.cameras["d435"], ctx.cameras["print_cam"]
    assert d435.serial != printer.serial and d435.name != printer.name
    world.move_flange(pose_from_xyzrpy([800, 950, 800, 180, 0, 0]) @ np.linalg.inv(world.T_flange_cam))
    a, b = d435.capture(), printer.capture()
    # the same flange pose, two mountings about 100 mm apart: the part stack is seen at different pixels
    moved_mm, _ = pose_difference(world.T_base_cam(), world.T_base_cam("print_cam"))
    assert moved_mm > 50.0
    assert not np.array_equal(a.depth_mm, b.depth_mm)
    again = SimWorld.from_json(json.loads(json.dumps(world.to_json())))  # the checkpoint keeps every mounting
    assert set(again.cam_mounts) == {"print_cam", "overhead"}
    assert np.allclose(again.cam_mounts["print_cam"], world.cam_mounts["print_cam"])


def test_a_checkpoint_written_before_cameras_keeps_its_calibration():
    T = pose_from_xyzrpy([1, 2, 3, 0, 0, 10]).tolist()
    p = Progress.from_json({"task": 1, "T_flange_cam": T, "calibrated_picks": 4, "calibrated_task": 1})
    assert p.calibrations == {"camera": CameraCalibration(T, picks=4, task=1)}
    assert "T_flange_cam" not in p.to_json() and p.to_json()["calibrations"]["camera"]["picks"] == 4
    assert Progress.from_json(p.to_json()) == p


# -- a production run's cameras --------------------------------------------------------------------------------
def test_live_cameras_are_chosen_by_name_and_two_that_would_open_one_device_are_refused(tmp_path):
    profile = load_profile(CELL)
    assert camera_choices(None, profile) == {"d435": None, "print_cam": None, "overhead": None}
    assert camera_choices("print_cam=rec.db3", profile)["print_cam"] == "rec.db3"
    with pytest.raises(DeviceError, match="no camera 'top'"):
        camera_choices("top=realsense", profile)
    with pytest.raises(DeviceError, match="NAME=CHOICE"):
        camera_choices("realsense", profile)
    data = yaml.safe_load(CELL.read_text())
    for c in data["cameras"]:
        c["kind"] = "realsense"
    live = tmp_path / "live.yaml"
    live.write_text(yaml.safe_dump(data))
    without = r"\['d435', 'print_cam', 'overhead'\] are RealSense cameras without a serial"
    with pytest.raises(DeviceError, match=without):
        make_cameras(None, load_profile(live))
    one = load_profile("recipes/cells/sim_mixed_cell.yaml")
    assert camera_choices("realsense:123", one) == {"camera": "realsense:123"}
    assert camera_choices("camera=realsense:123", one) == {"camera": "realsense:123"}


# -- cell calibrate: one camera at a time ----------------------------------------------------------------------
def test_calibrate_asks_which_camera_of_several_and_refuses_a_fixed_one(tmp_path, capsys):
    capsys.readouterr()
    assert main(["calibrate", str(CELL), "--sim", "--runs", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "2 of them on the robot: --which NAME" in err
    assert main(["calibrate", str(CELL), "--sim", "--which", "overhead", "--runs", str(tmp_path)]) == 2
    assert "camera 'overhead' is fixed" in capsys.readouterr().err
    assert main(["calibrate", str(CELL), "--sim", "--which", "lens", "--runs", str(tmp_path)]) == 2
    assert "no camera 'lens'" in capsys.readouterr().err


@pytest.mark.slow
def test_calibrate_one_camera_of_several_finds_its_mounting(tmp_path, capsys):
    out = tmp_path / "print_cam.json"
    capsys.readouterr()
    rc = main(
        ["calibrate", str(CELL), "--sim", "--which", "print_cam", "--runs", str(tmp_path), "--out", str(out), "--json"]
    )
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and s["state"] == "solved" and s["tool"] == "extruder"
    assert s["sim_truth"]["error_mm"] < 0.2 and out.is_file()
    assert s["profile_update"]["camera"]["name"] == "print_cam"
    text = (Path(s["run_dir"]) / "profile_update.yaml").read_text()
    assert "cameras:" in text and "- name: print_cam" in text


# -- whole dry runs --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def three_camera_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    return run_recipe(RECIPE, sim=True, seed=1, runs_root=root, frames="decisions", record=root / "rec.db3")


def _serials(run_dir: Path) -> dict[str, str]:
    return {f.stem: Frame.load(f).serial for f in sorted((run_dir / "frames").glob("*.npz"))}


@pytest.mark.slow
def test_a_three_camera_cell_dry_runs_each_task_on_its_camera(three_camera_run):
    r = three_camera_run
    s = r.summary
    assert r.state == "Done" and s["faults"] == []
    cams = s["cameras"]
    assert set(cams) == {"d435", "print_cam", "overhead"} and len(set(cams.values())) == 3
    frames = _serials(Path(s["run_dir"]))
    by = {k: v.rsplit("-", 1)[-1] for k, v in frames.items()}
    assert by["calibrate_d435_000"] == "D435" and by["calibrate_print_cam_001"] == "PRINT_CAM"
    assert {by[k] for k in frames if k.startswith(("pick_", "verify_", "inspect_0"))} == {"D435"}
    assert {by[k] for k in frames if k.startswith(("survey_", "inspect_print"))} == {"PRINT_CAM"}
    assert {by[k] for k in frames if k.startswith("fibre")} == {"OVERHEAD"}
    # each eye-in-hand camera calibrated once (every: once), the fixed one never
    events = [json.loads(x) for x in (Path(s["run_dir"]) / "events.jsonl").read_text().splitlines()]
    assert [e["camera"] for e in events if e["event"] == "calibrated"] == ["d435", "print_cam"]
    ckpt = json.loads((Path(s["run_dir"]) / "checkpoint.json").read_text())
    assert set(ckpt["progress"]["calibrations"]) == {"d435", "print_cam"}
    # every task's figures
    assert s["inspect"]["measured"] == 1 and s["sim_truth"]["placement_error_mm"]["max"] < 2.0
    assert s["print"]["intersections"]["found"] >= 3 and s["sim_truth"]["map"]["sensitivity"] > 0.9
    (fibre,) = s["inspections"]
    assert fibre["inspect"] == "fibre" and fibre["expected_systems_fraction"] > 0.9
    assert s["sim_truth"]["inspections"]["2"]["angle_error_deg"]["mean"] < 1.5
    # --record: one recording a camera, named after it
    root = Path(s["run_dir"]).parent
    assert sorted(p.name for p in root.glob("rec.*.db3")) == ["rec.d435.db3", "rec.overhead.db3", "rec.print_cam.db3"]


@pytest.mark.slow
def test_a_three_camera_run_stopped_after_the_print_resumes_without_recalibrating(tmp_path):
    r = run_recipe(RECIPE, sim=True, seed=1, runs_root=tmp_path, frames="none", faults=["robot_disconnect@95"])
    # motion 95: after the print, before the fibre inspection
    assert r.state == "Fault" and "print" in r.summary and "inspections" not in r.summary
    run = Path(r.summary["run_dir"])
    ckpt = json.loads((run / "checkpoint.json").read_text())
    before = ckpt["progress"]["calibrations"]
    assert "d435" in before
    again = resume_run(run)
    assert again.state == "Done" and again.summary["faults"] == []
    assert [i["inspect"] for i in again.summary["inspections"]] == ["fibre"]  # on the fixed camera, after resume
    assert again.summary["print"]["intersections"] == r.summary["print"]["intersections"]
    events = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]
    calibrated = [e["camera"] for e in events if e["event"] == "calibrated"]
    assert calibrated.count("d435") == 1 and calibrated.count("print_cam") == 1  # each once, over both attempts
    after = json.loads((run / "checkpoint.json").read_text())["progress"]["calibrations"]
    assert after["d435"] == before["d435"]


def test_the_world_has_a_mounting_for_each_camera_on_the_robot():
    loaded = load_recipe(RECIPE)
    w1, w2 = build_sim(loaded, 1, FaultPlan()), build_sim(loaded, 2, FaultPlan())
    assert set(w1.cam_mounts) == {"print_cam", "overhead"} and np.allclose(w1.cam_mounts["overhead"], np.eye(4))
    nominal = pose_from_xyzrpy(loaded.profile.tool("extruder").tcp) @ pose_from_xyzrpy([-43, -72, -187, 0, 0, 0])
    for w in (w1, w2):  # each mounting off its nominal one by the sim's seeded error, each camera its own
        moved, turned = pose_difference(w.cam_mounts["print_cam"], nominal)
        assert moved == pytest.approx(1.5, abs=1e-6) and turned == pytest.approx(0.5, abs=1e-3)
    assert not np.allclose(w1.cam_mounts["print_cam"], w2.cam_mounts["print_cam"])


@pytest.mark.slow
def test_a_run_checkpointed_before_cameras_resumes_with_its_calibration(tmp_path):
    r = run_recipe(DATA / "mini_panel.yaml", sim=True, seed=3, runs_root=tmp_path, faults=["robot_disconnect@12"])
    assert r.state == "Fault"
    run = Path(r.summary["run_dir"])
    ckpt = json.loads((run / "checkpoint.json").read_text())
    cal = ckpt["progress"].pop("calibrations")["camera"]
    # as the checkpoint of a cell of one camera was written before cells could have several
    ckpt["progress"] |= {"T_flange_cam": cal["T_flange_cam"], "calibrated_picks": cal["picks"], "calibrated_task": 0}
    del ckpt["world"]["cam_mounts"]
    (run / "checkpoint.json").write_text(json.dumps(ckpt))
    again = resume_run(run)
    assert again.state == "Done" and again.summary["sim_truth"]["missing"] == []
    events = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]
    # task 0 was calibrated before the fault: the resumed attempt calibrates only for task 1 (every: task)
    assert len([e for e in events if e["event"] == "calibrated"]) == 2
    after = json.loads((run / "checkpoint.json").read_text())["progress"]["calibrations"]
    assert set(after) == {"camera"} and after["camera"]["task"] == 1
