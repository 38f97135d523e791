"""Guards: the decisions the machine's table routes by, each a pure function ``f(ctx) -> bool``.

A guard reads the run as the routines have left it (the progress, the current task) and changes nothing.
The machine evaluates the guards of a trigger when it fires, after the routine that returned it has done
its work and its bookkeeping (Home has passed over the finished tasks, so ``ctx.task()`` is the next open
one). Transitions with the same trigger and source are tried in the table's order and the first whose
guards hold is taken, so a guard says only what it is named for: ``calibration_due`` does not ask whether
a tool change comes first, the table's order does. A guard's name, spaces for underscores, labels its
arrow in the state diagram.
"""

from __future__ import annotations

from states.context import RunContext


def part_held(ctx: RunContext) -> bool:
    """A part is in the gripper at Home: a run resumed holding one (Home has checked the vacuum sensor)."""
    return ctx.progress.holding is not None


def tasks_left(ctx: RunContext) -> bool:
    """A task of the recipe is still open."""
    return ctx.task() is not None


def tool_change_needed(ctx: RunContext) -> bool:
    """The current task needs another tool than the one on the flange."""
    task = ctx.task()
    return task is not None and task.tool != ctx.progress.active_tool


def calibration_due(ctx: RunContext) -> bool:
    """The recipe's calibration policy (``calibration.every``) asks to calibrate the camera mounting now."""
    every = ctx.recipe.calibration.every
    p = ctx.progress
    task = ctx.task()
    if task is not None and task.kind == "inspect" and task.inspect == "tape":
        return False  # the profiler scans; the camera is not used
    cam = ctx.camera_spec  # the camera this task uses: each eye-in-hand camera is calibrated on its own
    if every == "never" or cam.mounting == "fixed":
        return False  # a fixed camera has its calibrated T_base_cam; the chessboard routine is hand-eye
    cal = p.calibrations.get(cam.name)
    if cal is None:
        return True
    if every == "once":
        return False
    if every == "task":
        return cal.task != p.task
    return cal.picks != len(p.placements)  # "pick": before every pick


def task_is_print(ctx: RunContext) -> bool:
    """The current task is a print not yet made (its work is done in Print)."""
    task = ctx.task()
    return task is not None and task.kind == "print" and ctx.progress.task not in ctx.progress.printed_tasks


def task_is_inspection(ctx: RunContext) -> bool:
    """The current task's work is done in Inspect: an inspection of its own (fibre or tape), or a print made and
    not yet inspected (a run resumed after the print, before its inspection was reported)."""
    task = ctx.task()
    if task is None:
        return False
    return task.kind == "inspect" or (task.kind == "print" and ctx.progress.task in ctx.progress.printed_tasks)


def task_is_pick_and_place(ctx: RunContext) -> bool:
    """The current task is a pick and place (its work begins in Pick)."""
    task = ctx.task()
    return task is not None and task.kind == "pick_place"
