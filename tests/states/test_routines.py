"""Each routine against the simulated cell (the sim is the fake; nothing of ours is mocked)."""

import numpy as np
import pytest
from helpers import events, sim_cell

from states import calibrate, change_tool, guards, home, pick, place, verify
from states.context import CameraCalibration, Placement, RoutineError
from states.triggers import Trigger
from vision.errors import CalibrationError
from vision.poses import invert, pose_difference, pose_from_xyzrpy


def test_home_moves_home_and_passes_over_the_finished_tasks(tmp_path):
    ctx, _world, store = sim_cell(tmp_path)
    ctx.robot.move_linear(pose_from_xyzrpy([1200, 300, 500, 180, 0, 45]), 300)
    assert home.run(ctx) is Trigger.HOMED
    assert np.allclose(ctx.robot.tcp_pose(), pose_from_xyzrpy(ctx.profile.poses.home))
    assert ctx.progress.task == 0
    # both boards of the first task are placed: Home moves on to the cladding task, which needs the other tool
    for target in (0, 1):
        ctx.progress.placements.append(Placement(task=0, target=target, material="insulation", planned=[0.0] * 6))
    assert home.run(ctx) is Trigger.HOMED
    assert ctx.progress.task == 1 and guards.tool_change_needed(ctx)
    assert [(e["task"], e["placed"]) for e in events(store) if e["event"] == "task_done"] == [(0, 2)]
    for target in (0, 1):
        ctx.progress.placements.append(Placement(task=1, target=target, material="cladding_long", planned=[0.0] * 6))
    ctx.progress.rows[1].progress_mm = 720.0  # the only row is full
    assert home.run(ctx) is Trigger.HOMED
    assert ctx.progress.task == 2 and not guards.tasks_left(ctx)
    assert [(e["task"], e["placed"]) for e in events(store) if e["event"] == "task_done"] == [(0, 2), (1, 2)]


def test_home_lets_go_of_a_part_it_no_longer_holds(tmp_path):
    ctx, world, store = sim_cell(tmp_path)
    ctx.progress.holding = "insulation"  # the checkpoint says so, but nothing is on the cups
    assert world.attached is None
    assert home.run(ctx) is Trigger.HOMED
    assert ctx.progress.holding is None and not guards.part_held(ctx)
    assert [e["material"] for e in events(store) if e["event"] == "part_lost"] == ["insulation"]


def test_calibration_finds_the_real_camera_mounting(tmp_path):
    ctx, world, _ = sim_cell(tmp_path)
    nominal_error = pose_difference(ctx.T_flange_cam(), world.T_flange_cam)
    assert nominal_error[0] > 1.0  # the sim's camera is mounted off the nominal pose
    assert calibrate.run(ctx) is Trigger.CALIBRATED
    dt, dr = pose_difference(ctx.T_flange_cam(), world.T_flange_cam)
    assert dt < 0.3 and dr < 0.05


def test_pick_chooses_the_highest_part_then_verify_grips_it(tmp_path):
    ctx, world, store = sim_cell(tmp_path)
    calibrate.run(ctx)
    assert pick.run(ctx) is Trigger.CHOSEN
    tops = [
        world.scene.boxes[i].top_center()[2] for i in world.parts() if world.scene.boxes[i].material == "insulation"
    ]
    assert ctx.chosen.material == "insulation"
    assert ctx.chosen.center[2] == pytest.approx(max(tops), abs=1.0)
    assert verify.run(ctx) is Trigger.GRIPPED
    assert world.attached is not None and ctx.progress.holding == "insulation"
    held = world.scene.boxes[world.attached]
    # the estimate the pick was made on is within a fraction of a millimetre of the truth
    T_est = ctx.robot.tcp_pose() @ np.array(ctx.progress.T_tcp_part)
    assert np.linalg.norm(T_est[:2, 3] - held.top_center()[:2]) < 0.5
    assert [e["event"] for e in events(store)].count("capture") >= 4


def test_no_vacuum_is_retried_once_then_an_error(tmp_path):
    ctx, world, store = sim_cell(tmp_path, faults=["no_grip=2@1"])
    calibrate.run(ctx)
    pick.run(ctx)
    with pytest.raises(RoutineError, match="no vacuum on insulation after 2 attempts"):
        verify.run(ctx)
    assert [e["attempt"] for e in events(store) if e["event"] == "no_vacuum"] == [1, 2]
    assert world.attached is None


def test_one_failed_grip_is_recovered(tmp_path):
    ctx, world, _ = sim_cell(tmp_path, faults=["no_grip=1@1"])
    calibrate.run(ctx)
    pick.run(ctx)
    assert verify.run(ctx) is Trigger.GRIPPED and world.attached is not None
    assert ctx.progress.retries == 1


def test_missed_detections_move_on_then_fail_clearly(tmp_path):
    ctx, _, store = sim_cell(tmp_path, faults=["missed_detection=3@1"])
    calibrate.run(ctx)  # the chessboard alone in view: not one of the three captures that miss the parts
    assert pick.run(ctx) is Trigger.CHOSEN  # three overview captures saw nothing, the fourth did
    assert len([e for e in events(store) if e["event"] == "no_match"]) == 3
    ctx2, _, _ = sim_cell(tmp_path / "b", faults=["missed_detection@1"])
    calibrate.run(ctx2)
    with pytest.raises(RoutineError, match="no insulation found in pickup zone 'insulation_stock' after 4"):
        pick.run(ctx2)


def test_place_puts_the_part_on_its_target(tmp_path):
    ctx, world, _ = sim_cell(tmp_path)
    calibrate.run(ctx)
    pick.run(ctx)
    verify.run(ctx)
    i = world.attached
    assert place.run(ctx) is Trigger.PLACED
    T = world.scene.boxes[i].T_base_box
    target = pose_from_xyzrpy(ctx.recipe.tasks[0].targets[0])
    assert np.linalg.norm(T[:3, 3] - target[:3, 3]) < 0.5
    assert ctx.progress.placements[0].target == 0 and ctx.progress.holding is None


def test_a_part_lost_on_the_way_is_an_error(tmp_path):
    ctx, world, _ = sim_cell(tmp_path, faults=["drop_part@1"])
    calibrate.run(ctx)
    pick.run(ctx)
    verify.run(ctx)
    with pytest.raises(RoutineError, match="lost on the way"):
        place.run(ctx)
    assert world.attached is None and ctx.progress.placements == []


def test_a_place_the_robot_refuses_names_the_task_and_target_and_keeps_the_part_held(tmp_path):
    ctx, world, _ = sim_cell(tmp_path)
    calibrate.run(ctx)
    pick.run(ctx)
    verify.run(ctx)
    ctx.robot.lo[0] = 800.0  # the cell's limits refuse the first target (x = 705), found only now
    refused = r"task 0 target 0: the insulation in hand cannot be placed: .* x = 705.0 mm is below the minimum 800"
    with pytest.raises(RoutineError, match=refused):
        place.run(ctx)
    assert world.attached is not None and ctx.progress.holding == "insulation" and ctx.progress.placements == []


def test_tool_change_swaps_tool_and_tcp(tmp_path):
    ctx, world, _ = sim_cell(tmp_path)
    ctx.progress.task = 1
    ctx.progress.calibrations["camera"] = CameraCalibration(world.T_flange_cam.tolist(), picks=0, task=1)
    assert change_tool.run(ctx) is Trigger.TOOL_CHANGED
    assert world.active_tool == "cladding_tool" == ctx.progress.active_tool
    T_tcp_cam_true = invert(world.tool().T_flange_tcp) @ world.T_flange_cam
    assert np.allclose(ctx.T_tcp_cam(), T_tcp_cam_true)


def test_calibration_against_a_board_that_is_not_where_the_profile_says_is_refused(tmp_path):
    ctx, _, _ = sim_cell(tmp_path)
    x, y, z, r, p, yaw = ctx.profile.chessboard.pose
    ctx.profile.chessboard.pose = (x + 40.0, y, z, r, p, yaw)  # the board was moved 40 mm
    with pytest.raises(CalibrationError, match="from its nominal mounting"):
        calibrate.run(ctx)
    assert ctx.progress.calibrations == {}


def test_the_profile_can_point_to_a_calibration_file_for_this_camera_only(tmp_path):
    from vision.calibration import SingleShotCalibration, save_calibration

    ctx, world, _ = sim_cell(tmp_path)
    T_tcp_cam = invert(ctx.T_flange_tcp("cladding_tool")) @ world.T_flange_cam
    result = SingleShotCalibration(T_tcp_cam, np.eye(4), 0.01, 0.02, 54, "pnp")
    good = save_calibration(
        tmp_path / "cal.json", result, camera_serial=ctx.camera.serial, tool="cladding_tool", date="2026-12-14T09:00:00"
    )
    ctx.profile.camera.calibration = str(good)
    ctx.profile.camera.T_tcp_cam = None
    assert pose_difference(ctx.T_flange_cam(), world.T_flange_cam)[0] < 1e-9
    other, _, _ = sim_cell(tmp_path / "b")
    save_calibration(
        tmp_path / "other.json", result, camera_serial="123456789012", tool="cladding_tool", date="2026-12-14T09:00:00"
    )
    other.profile.camera.calibration = str(tmp_path / "other.json")
    with pytest.raises(CalibrationError, match="123456789012"):
        other.T_flange_cam()
