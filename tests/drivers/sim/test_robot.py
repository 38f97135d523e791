"""The simulated robot, gripper and world physics."""

import numpy as np
import pytest
from helpers import sim_cell

from drivers.errors import ConnectionLost, MotionRefused
from drivers.world.world import SimWorld
from vision.poses import pose_from_xyzrpy


def _top_part(world, material):
    parts = [i for i in world.parts() if world.scene.boxes[i].material == material]
    return max(parts, key=lambda i: world.scene.boxes[i].top_center()[2])


def test_workspace_limits_refuse_and_the_robot_stays(tmp_path):
    ctx, _world, _ = sim_cell(tmp_path)
    sim = ctx.robot.robot  # the sim robot itself, behind the run's safety guard: it has limits of its own
    before = sim.tcp_pose()
    with pytest.raises(MotionRefused, match="outside the workspace"):
        sim.move_linear(pose_from_xyzrpy([0, 0, -50, 180, 0, 0]), 100)
    with pytest.raises(MotionRefused, match="speed"):
        sim.move_linear(before, 10_000)
    with pytest.raises(MotionRefused, match="tool 'cladding_tool'"):
        sim.move_linear(before, 100, tool="cladding_tool")  # the panel gripper is on the flange
    assert np.array_equal(sim.tcp_pose(), before)


def test_simulated_time_comes_from_distance_and_speed(tmp_path):
    ctx, _world, _ = sim_cell(tmp_path)
    T = ctx.robot.tcp_pose()
    t0 = ctx.robot.time_s()
    T2 = T.copy()
    T2[0, 3] += 200.0
    ctx.robot.move_linear(T2, 100.0)
    assert ctx.robot.time_s() - t0 == pytest.approx(2.0 + 0.05)


def test_vacuum_picks_the_part_under_the_cups_and_a_sloppy_pick_gives_a_sloppy_place(tmp_path):
    ctx, world, _ = sim_cell(tmp_path)
    ctx.robot.set_tool("cladding_tool", ctx.T_flange_tcp("cladding_tool"))
    ctx.progress.active_tool = "cladding_tool"
    i = _top_part(world, "cladding_long")
    box = world.scene.boxes[i]
    top = box.top_center()
    yaw = np.degrees(np.arctan2(box.T_base_box[1, 0], box.T_base_box[0, 0]))
    offset = np.array([4.0, -3.0])  # the pick misses the centre by 5 mm
    grasp = pose_from_xyzrpy([top[0] + offset[0], top[1] + offset[1], top[2] - 2.0, 180, 0, yaw])
    ctx.robot.move_linear(grasp, 100)
    ctx.vacuum(True)
    assert ctx.vacuum_sensed() and world.attached == i
    target = pose_from_xyzrpy([1000.0, 0.0, 18.0, 180, 0, 0])  # TCP over the empty assembly table
    ctx.robot.move_linear(target, 300)
    ctx.vacuum(False)
    assert not ctx.vacuum_sensed() and world.attached is None
    placed = world.scene.boxes[i].T_base_box
    assert placed[2, 3] == pytest.approx(0.0)  # settled onto the table
    centre_offset = placed[:2, 3] - target[:2, 3]
    assert np.linalg.norm(centre_offset) == pytest.approx(5.0, abs=1e-6)


def test_vacuum_over_nothing_grips_nothing(tmp_path):
    ctx, _world, _ = sim_cell(tmp_path)
    ctx.robot.move_linear(pose_from_xyzrpy([1000.0, 0.0, 50.0, 180, 0, 0]), 100)
    ctx.vacuum(True)
    assert not ctx.vacuum_sensed()


def test_disconnect_fault_drops_the_link_at_motion_n(tmp_path):
    ctx, _world, _ = sim_cell(tmp_path, faults=["robot_disconnect@2"])
    T = ctx.robot.tcp_pose()
    ctx.robot.move_linear(T, 100)
    with pytest.raises(ConnectionLost, match="motion 2"):
        ctx.robot.move_linear(T, 100)
    with pytest.raises(ConnectionLost):
        ctx.robot.tcp_pose()
    ctx.robot.stop()  # stopping is always possible
    assert ctx.robot.stopped


def test_world_round_trips_through_json(tmp_path):
    _, world, _ = sim_cell(tmp_path)
    again = SimWorld.from_json(world.to_json())
    assert again.to_json() == world.to_json()
    assert len(again.scene.boxes) == len(world.scene.boxes)
