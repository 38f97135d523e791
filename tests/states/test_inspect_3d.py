"""Inspect judges a placement in 3D against the simulated cell: position, yaw, the top face's height and tilt; out of
tolerance is a Fault naming the part, its target and the error; parts too close to separate are measured against
the plan's edges or flagged, never skipped. The parts are laid where a place would leave them (the sim's world is
the fake), then Inspect looks at them through the sim camera."""

import numpy as np
import pytest
from helpers import events, sim_cell

from drivers.world.render import DepthNoise
from states import inspect_placement, place
from states.context import CameraCalibration, Placement, RoutineError
from states.targets import commit_row
from states.triggers import Trigger
from vision.poses import pose_from_xyzrpy, pose_to_xyzrpy

RECIPE = "tests/data/wall_tight_joints.yaml"


def _cell(tmp_path, task: int = 0):
    ctx, world, store = sim_cell(tmp_path, recipe=RECIPE)
    # calibrated: the camera's real mounting
    ctx.progress.calibrations["camera"] = CameraCalibration(world.T_flange_cam.tolist(), picks=0, task=task)
    ctx.progress.task = task
    return ctx, world, store


def _lay(world, pose: list[float], used: set[int]) -> int:
    """A tile from the stock laid at ``pose`` (bottom-face centre); its box index."""
    i = next(i for i in world.parts() if world.scene.boxes[i].material == "tile" and i not in used)
    used.add(i)
    world.scene.boxes[i].T_base_box = pose_from_xyzrpy(pose)
    world.version += 1
    return i


def _placed(ctx, target: int, planned: list[float], task: int = 0, row: int | None = None) -> Placement:
    placement = Placement(task=task, target=target, material="tile", planned=[float(v) for v in planned], row=row)
    ctx.progress.placements.append(placement)  # Place records it before Inspect runs
    return placement


def test_a_row_of_tiles_3mm_apart_is_measured_every_one_against_its_truth(tmp_path):
    ctx, world, store = _cell(tmp_path)
    rng = np.random.default_rng(11)
    used: set[int] = set()
    truths = []
    for k, target in enumerate(ctx.recipe.tasks[0].targets):
        e = rng.normal(0.0, 0.3, 3)
        i = _lay(world, [target[0] + e[0], target[1] + e[1], 0, 0, 0, 0.2 * e[2]], used)
        truths.append(world.scene.boxes[i].top_center())
        _placed(ctx, k, target)
        assert inspect_placement.run(ctx) is Trigger.NEXT
    log = events(store)
    inspected = [e for e in log if e["event"] == "inspected"]
    unseen = [e for e in log if e["event"] == "inspect_unseen"]
    # every placement measured or flagged, none silently skipped; the count is kept for the summary
    assert sorted([e["target"] for e in inspected] + [e["target"] for e in unseen if e["measured"] == "nothing"]) == [
        *range(8)
    ]
    assert ctx.progress.inspect_unseen == len(unseen)
    hows = [p.inspected for p in ctx.progress.placements]
    assert "plan" in hows  # neighbours merged: measured against the plan's edges
    for p, truth in zip(ctx.progress.placements, truths, strict=True):
        if p.inspected in ("detected", "plan"):
            assert np.hypot(p.measured[0] - truth[0], p.measured[1] - truth[1]) < 0.5, p
            assert p.error_mm < 1.5 and p.error_deg < 0.3
        assert p.inspected != "unseen"
        assert abs(p.error_z_mm) < 0.5 and p.tilt_deg < 0.3 and p.measured_top_z == pytest.approx(20.0, abs=0.5)


def test_butted_tiles_along_a_row_are_flagged_and_the_drift_correction_is_said_to_be_skipped(tmp_path):
    ctx, world, store = _cell(tmp_path, task=1)
    used: set[int] = set()
    fill = ctx.recipe.tasks[1].fill_rows
    for _ in range(4):
        T, index, row = place.next_target(ctx, "tile")
        planned = pose_to_xyzrpy(T).round(4).tolist()
        _lay(world, planned, used)  # exactly at its target, its end touching the one before
        placement = _placed(ctx, index, planned, task=1, row=row)
        commit_row(fill, ctx.progress.rows[1], ctx.material("tile"))
        offset = ctx.progress.rows[1].offset_mm
        assert inspect_placement.run(ctx) is Trigger.NEXT
        if placement.inspected == "height":  # its height and tilt judged, its position not: no drift fed forward
            assert ctx.progress.rows[1].offset_mm == offset
    unseen = [e for e in events(store) if e["event"] == "inspect_unseen"]
    assert [e["target"] for e in unseen] == [1, 2, 3]  # the first had no neighbour yet when it was inspected
    assert all(e["drift_correction"] == "skipped" and "drift correction was skipped" in e["warning"] for e in unseen)
    assert ctx.progress.inspect_unseen == 3
    assert all(abs(p.error_z_mm) < 0.5 and p.tilt_deg < 0.3 for p in ctx.progress.placements)


@pytest.mark.parametrize(
    ("laid", "planned", "message"),
    [
        # a bed joint nobody laid: planned 10 mm up, resting on the table
        ([700, -200, 0, 0, 0, 0], [700, -200, 10, 0, 0, 0], r"top face 10\.0 mm below plan \(planned z 30\.0 mm"),
        ([700, -200, 0, 0, 3, 0], [700, -200, 0, 0, 0, 0], r"tilted 3\.0 deg"),
        ([704, -200, 0, 0, 0, 0], [700, -200, 0, 0, 0, 0], r"4\.0 mm off plan in x-y \(along \+4\.0, across [+-]0\.0"),
        ([700, -200, 0, 0, 0, 2], [700, -200, 0, 0, 0, 0], r"yaw 2\.00 deg off plan"),
        # nothing there at all (it fell, it was never let go): the table is seen in its footprint
        (None, [700, -200, 0, 0, 0, 0], r"top face 20\.0 mm below plan"),
    ],
)
def test_a_placement_out_of_tolerance_is_a_fault_naming_the_part_its_target_and_the_error(
    tmp_path, laid, planned, message
):
    ctx, world, _ = _cell(tmp_path)
    if laid is not None:
        _lay(world, laid, set())
    placement = _placed(ctx, 0, planned)
    with pytest.raises(RoutineError, match=r"^task 0 'tight joints' target 0 \(tile\): " + message):
        inspect_placement.run(ctx)
    # what was measured is on the placement, which stays recorded: a resume goes on with the next target
    assert ctx.progress.placements == [placement] and placement.error_z_mm is not None
    assert ctx.progress.to_json()["placements"][0]["error_z_mm"] == placement.error_z_mm


def test_a_part_resting_on_another_is_a_fault_above_plan(tmp_path):
    ctx, world, _ = _cell(tmp_path)
    used: set[int] = set()
    _lay(world, [700, -200, 0, 0, 0, 0], used)
    _lay(world, [700.3, -200, 20, 0, 0, 0], used)  # the second of two targets in one place, on the first
    _placed(ctx, 0, [700, -200, 0, 0, 0, 0])
    with pytest.raises(RoutineError, match=r"target 0 \(tile\): top face 20\.0 mm above plan"):
        inspect_placement.run(ctx)


def test_a_frame_without_depth_where_the_part_is_flags_it_unseen(tmp_path):
    ctx, world, store = _cell(tmp_path)
    _lay(world, [700, -200, 0, 0, 0, 0], set())
    ctx.camera.noise = DepthNoise(dropout_fraction=0.9)  # the sensor sees almost nothing
    placement = _placed(ctx, 0, [700, -200, 0, 0, 0, 0])
    assert inspect_placement.run(ctx) is Trigger.NEXT
    (e,) = [e for e in events(store) if e["event"] == "inspect_unseen"]
    assert e["measured"] == "nothing" and "no depth" in e["reason"] and e["drift_correction"] is None
    assert placement.inspected == "unseen" and placement.error_z_mm is None and ctx.progress.inspect_unseen == 1


def test_a_materials_own_tolerance_is_the_one_judged(tmp_path):
    ctx, world, _ = _cell(tmp_path)
    ctx.recipe.materials["tile"].place_tolerance_mm = 5.0
    _lay(world, [704, -200, 0, 0, 0, 0], set())
    _placed(ctx, 0, [700, -200, 0, 0, 0, 0])
    assert inspect_placement.run(ctx) is Trigger.NEXT  # 4 mm off: within its 5 mm
