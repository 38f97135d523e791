"""The guards the machine's table routes by, on run contexts over the simulated cell (nothing mocked)."""

import pytest
from helpers import MINI, sim_cell

from states import calibrate, home, pick, verify
from states.context import Placement
from states.guards import (
    calibration_due,
    part_held,
    task_is_inspection,
    task_is_pick_and_place,
    task_is_print,
    tasks_left,
    tool_change_needed,
)

PRINT = "tests/data/mini_print.yaml"
PREFORM = "tests/data/mini_preform.yaml"  # a fibre inspection under a fixed camera
TAPE = "recipes/afp_tape_inspection.yaml"


def test_part_held_after_a_grip_and_at_home_with_it(tmp_path):
    ctx, world, _ = sim_cell(tmp_path)
    assert not part_held(ctx)
    calibrate.run(ctx)
    pick.run(ctx)
    verify.run(ctx)
    assert part_held(ctx) and world.attached is not None
    home.run(ctx)  # the vacuum still holds it: resumed like this, the table takes it to Place
    assert part_held(ctx)


def test_tasks_left_until_the_last_is_done(tmp_path):
    ctx, _, _ = sim_cell(tmp_path)
    assert tasks_left(ctx)
    ctx.progress.task = len(ctx.recipe.tasks)
    assert not tasks_left(ctx)


def test_tool_change_needed_when_the_task_wants_another_tool(tmp_path):
    ctx, world, _ = sim_cell(tmp_path)
    assert ctx.progress.active_tool == world.active_tool == ctx.recipe.tasks[0].tool
    assert not tool_change_needed(ctx)
    ctx.progress.task = 1  # the cladding needs the cladding tool
    assert tool_change_needed(ctx)
    ctx.progress.task = 2  # no task: nothing to change for
    assert not tool_change_needed(ctx)


def test_calibration_due_as_the_recipe_says(tmp_path):
    ctx, _, _ = sim_cell(tmp_path)
    assert ctx.recipe.calibration.every == "task"
    assert calibration_due(ctx)  # never calibrated
    calibrate.run(ctx)
    assert not calibration_due(ctx)
    ctx.progress.task = 1
    assert calibration_due(ctx)  # a new task
    ctx.recipe.calibration.every = "once"
    assert not calibration_due(ctx)
    ctx.recipe.calibration.every = "pick"
    assert not calibration_due(ctx)  # calibrated with no part placed yet
    ctx.progress.placements.append(Placement(task=1, target=0, material="cladding_long", planned=[0.0] * 6))
    assert calibration_due(ctx)  # before every pick
    ctx.recipe.calibration.every = "never"
    ctx.progress.calibrations.clear()
    assert not calibration_due(ctx)


@pytest.mark.parametrize("recipe", [PREFORM, TAPE])
def test_no_calibration_for_a_fixed_camera_nor_a_tape_scan(tmp_path, recipe):
    ctx, _, _ = sim_cell(tmp_path, recipe=recipe)
    ctx.recipe.calibration.every = "pick"
    assert ctx.progress.calibrations == {}
    assert not calibration_due(ctx)


@pytest.mark.parametrize(
    ("recipe", "kind"),
    [(MINI, task_is_pick_and_place), (PRINT, task_is_print), (PREFORM, task_is_inspection), (TAPE, task_is_inspection)],
)
def test_the_task_kind_guards(tmp_path, recipe, kind):
    ctx, _, _ = sim_cell(tmp_path, recipe=recipe)
    for guard in (task_is_pick_and_place, task_is_print, task_is_inspection):
        assert guard(ctx) == (guard is kind)
    ctx.progress.task = len(ctx.recipe.tasks)
    assert not any(g(ctx) for g in (task_is_pick_and_place, task_is_print, task_is_inspection))
