"""The sim's scoring of a pick and place run against its truth, in 3D."""

from helpers import MINI

from drivers.world.build import build_sim
from drivers.world.faults import FaultPlan
from drivers.world.truth import sim_truth
from recipes.loader import load_recipe
from states.context import Placement
from vision.poses import pose_from_xyzrpy


def _world_with(boards_at: list[list[float]]):
    loaded = load_recipe(MINI)
    world = build_sim(loaded, 3, FaultPlan.parse(None))
    boards = [i for i in world.parts() if world.scene.boxes[i].material == "insulation"]
    for i, pose in zip(boards, boards_at, strict=False):
        world.scene.boxes[i].T_base_box = pose_from_xyzrpy(pose)
    return loaded, world


PLANNED = [Placement(0, 0, "insulation", [705, 0, 0, 0, 0, 0]), Placement(0, 1, "insulation", [1315, 0, 0, 0, 0, 0])]


def test_parts_where_they_belong_are_scored_by_their_3d_error():
    loaded, world = _world_with([[705.4, 0.3, 0, 0, 0, 0.2], [1315, -0.5, 0, 0, 0, 0]])
    t = sim_truth(world, loaded, PLANNED)
    assert t["double_placed"] == [] and t["missing"] == []
    assert t["placement_error_mm"]["max"] == 0.5
    assert t["yaw_error_deg"]["max"] == 0.2


def test_a_part_lying_on_a_part_doubles_its_target_at_any_height():
    loaded, world = _world_with([[705, 0, 0, 0, 0, 0], [705, 0, 50, 0, 0, 0]])
    t = sim_truth(world, loaded, PLANNED)
    assert t["double_placed"] == ["0:0"]
    assert t["missing"] == ["0:1"]  # and the target it was meant for is empty
    assert t["placement_error_mm"]["max"] == 0.0  # the one at the target is where it belongs


def test_a_part_far_below_its_target_is_its_targets_not_missing():
    loaded, world = _world_with([[705, 0, -20, 0, 0, 0], [1315, 0, 0, 0, 0, 0]])
    t = sim_truth(world, loaded, PLANNED)
    assert t["missing"] == [] and t["placement_error_mm"]["max"] == 20.0


def test_a_part_resting_below_its_target_is_low_by_how_far_and_still_its_targets():
    loaded, world = _world_with([[705, 0, -10, 0, 0, 0], [1315, 0, 0, 0, 8, 0]])  # fell into a gap; tipped
    t = sim_truth(world, loaded, PLANNED)
    assert t["missing"] == [] and t["parts_scored"] == 2
    assert t["low"] == [{"target": "0:0", "below_mm": 10.0}] and t["high"] == []
    assert [x["target"] for x in t["tilted"]] == ["0:1"] and t["tilt_deg"]["max"] == 8.0
    by_target = {p["target"]: p for p in t["parts"]}
    assert by_target["0:0"]["height_error_mm"] == -10.0 and by_target["0:1"]["tilt_deg"] == 8.0


def test_a_part_released_into_another_is_a_collision_not_a_missing_target():
    loaded, world = _world_with([[705, 0, 0, 0, 0, 0], [705.5, 0, 0, 0, 0, 0]])  # the second pushed into the first
    second = next(i for i in world.parts() if world.scene.boxes[i].T_base_box[0, 3] == 705.5)
    world.attached, world.T_flange_part = second, world.scene.boxes[second].T_base_box.copy()
    world.release()  # the sim's physics: it rests on top of the first, the collision recorded
    same_place = [
        Placement(0, 0, "insulation", [705, 0, 0, 0, 0, 0]),
        Placement(0, 1, "insulation", [705, 0, 0, 0, 0, 0]),
    ]
    t = sim_truth(world, loaded, same_place)
    assert t["collisions"] == 1 and t["collided"][0]["part"] == world.scene.boxes[second].name
    assert t["collided"][0]["depth_mm"] == 50.0
    assert t["missing"] == [] and t["double_placed"] == [] and t["parts_scored"] == 2
    assert [h["above_mm"] for h in t["high"]] == [50.0]
