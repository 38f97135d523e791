"""The sim's physics of a released part: it rests on what is under it, tips over an edge it overhangs, and a
part released into another is a collision (the sim is the fake: these are its own rules, with real values)."""

import json

import numpy as np
import pytest

from drivers.world.scene import Box, Scene
from drivers.world.world import COLLISION_AREA_MM2, SimWorld, surface_heights
from vision.poses import pose_from_xyzrpy, pose_to_xyzrpy

BRICK = (200.0, 100.0, 50.0)


def _world(*poses: list[float], size=BRICK) -> SimWorld:
    boxes = [Box(size, pose_from_xyzrpy(p), (170, 120, 90), "brick", f"b{k}") for k, p in enumerate(poses)]
    return SimWorld(
        scene=Scene(boxes=boxes, table_z=0.0), tools={}, T_flange_cam=np.eye(4), T_base_flange=np.eye(4), active_tool=""
    )


def _release(world: SimWorld, i: int) -> np.ndarray:
    """Let box ``i`` go where it is (as the gripper does); its pose [x, y, z, roll, pitch, yaw] at rest."""
    world.attached = i
    world.T_flange_part = world.scene.boxes[i].T_base_box.copy()
    world.release()
    return pose_to_xyzrpy(world.scene.boxes[i].T_base_box)


def _tilt_deg(world: SimWorld, i: int) -> float:
    return float(np.degrees(np.arccos(world.scene.boxes[i].T_base_box[2, 2])))


def test_a_part_released_above_the_table_drops_onto_it_keeping_its_place_and_yaw():
    w = _world([300, 40, 6, 0, 0, 25])
    assert _release(w, 0) == pytest.approx([300, 40, 0, 0, 0, 25], abs=1e-9)
    assert w.collisions == [] and w.releases[-1].part == "b0"


def test_a_part_released_over_an_unfilled_bed_joint_drops_onto_the_course_below_flat():
    # planned 10 mm above the brick under it (a bed joint the sim does not lay): it comes to rest 10 mm lower
    w = _world([0, 0, 0, 0, 0, 0], [0.4, -0.3, 60, 0, 0, 0.5])
    assert _release(w, 1) == pytest.approx([0.4, -0.3, 50, 0, 0, 0.5], abs=1e-9)
    assert w.collisions == []


def test_a_part_bridging_two_parts_of_one_height_lies_flat_on_both():
    w = _world([0, 0, 0, 0, 0, 0], [300, 0, 0, 0, 0, 0], [150, 0, 51, 0, 0, 0])  # a 100 mm gap under its centre
    assert _release(w, 2) == pytest.approx([150, 0, 50, 0, 0, 0], abs=1e-9)


def test_a_part_overhanging_its_support_tips_over_the_edge_until_its_far_end_meets_the_table():
    # the brick below spans x -100..100; the one released spans 50..250: its centre of mass (x 150) is over nothing
    w = _world([0, 0, 0, 0, 0, 0], [150, 0, 52, 0, 0, 0])
    x, y, z, roll, pitch, yaw = _release(w, 1)
    theta = np.degrees(np.arcsin(50.0 / 150.0))  # about the edge at x 100, z 50: its far end, 150 mm out, 50 down
    assert _tilt_deg(w, 1) == pytest.approx(theta, abs=0.01)
    assert pitch == pytest.approx(theta, abs=0.01) and roll == pytest.approx(0, abs=1e-9) and yaw == pytest.approx(0)
    # its bottom-face centre, 50 mm out from the edge, went down with it
    assert [x, y, z] == pytest.approx([100 + 50 * np.cos(np.radians(theta)), 0, 50 - 50 * np.sin(np.radians(theta))])
    far_end = w.scene.boxes[1].T_base_box @ np.array([100.0, 0.0, 0.0, 1.0])
    assert far_end[2] == pytest.approx(0.0, abs=0.01)  # resting on the table
    assert "b1 tipped over the edge of its support" in w.log[-1]


def test_a_part_on_one_support_tips_sideways_toward_the_gap():
    w = _world([0, 0, 0, 0, 0, 0], [0, -60, 60, 0, 0, 0])  # supported across y -50..-10, its centre at -60
    _release(w, 1)
    T = w.scene.boxes[1].T_base_box
    assert _tilt_deg(w, 1) == pytest.approx(np.degrees(np.arcsin(50.0 / 60.0)), abs=0.01)
    assert T[1, 2] < 0  # its top turned toward -y, the side it fell to


def test_a_part_released_into_another_is_a_collision_and_rests_on_top_of_it():
    w = _world([0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0])  # two targets in one place: the second pushed into the first
    assert _release(w, 1) == pytest.approx([0, 0, 50, 0, 0, 0], abs=1e-9)
    (c,) = w.collisions
    assert (c.part, c.other) == ("b1", "b0") and c.depth_mm == pytest.approx(50.0)
    assert c.area_mm2 == pytest.approx(200 * 100, rel=0.02)
    # kept with the world (the checkpoint)
    back = SimWorld.from_json(json.loads(json.dumps(w.to_json())))
    assert [x.to_json() for x in back.collisions] == [c.to_json()]


def test_a_partial_overlap_is_a_collision_too_and_the_part_rests_on_the_other():
    w = _world([0, 0, 0, 0, 0, 0], [12.5, 0, 0, 0, 0, 0])
    assert _release(w, 1) == pytest.approx([12.5, 0, 50, 0, 0, 0], abs=1e-9)  # its centre is over the other: flat
    assert [(c.part, c.other) for c in w.collisions] == [("b1", "b0")]


def test_a_graze_of_a_neighbours_edge_is_no_collision():
    # 0.4 mm into its neighbour along 200 mm: 80 mm^2, less than a collision's area; it slides past to the table
    assert 200 * 0.4 < COLLISION_AREA_MM2
    w = _world([0, 0, 0, 0, 0, 0], [0, 99.6, 1, 0, 0, 0])
    assert _release(w, 1) == pytest.approx([0, 99.6, 0, 0, 0, 0], abs=1e-9)
    assert w.collisions == []


def test_a_part_placed_well_on_a_part_is_no_collision_though_pressed_a_little_into_it():
    w = _world([0, 0, 0, 0, 0, 0], [0.3, 0.2, 48.5, 0, 0, 0])  # the tool's spring presses it 1.5 mm down
    assert _release(w, 1) == pytest.approx([0.3, 0.2, 50, 0, 0, 0], abs=1e-9)
    assert w.collisions == []


def test_the_surface_of_a_tilted_part_is_its_top_face_seen_from_above():
    b = Box(BRICK, pose_from_xyzrpy([0, 0, 0, 0, 10, 0]), (1, 1, 1))  # pitched 10 deg about its bottom-face centre
    z = surface_heights(b, np.array([[0.0, 0.0], [500.0, 0.0]]))
    # over its centre: its top face, 50 mm up its z axis, the plane through it sloping down toward +x
    top = b.top_center()
    assert z[0] == pytest.approx(top[2] + top[0] * np.tan(np.radians(10)), abs=1e-9)
    assert np.isnan(z[1])
    w = _world([0, 0, 0, 0, 10, 0], [0, 0, 80, 0, 0, 0])
    _release(w, 1)  # a part released on a tilted one comes to rest on it
    assert w.scene.boxes[1].T_base_box[2, 3] > 20.0 and w.collisions == []
