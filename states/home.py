"""Home: move to the home pose (a joint move, which unwinds the wrist), check a part still held, pass over
the finished tasks. Where the cell goes next the machine's table decides (:mod:`states.guards`)."""

from __future__ import annotations

from states.context import RowState, RunContext
from states.place import resolve_release
from states.targets import allowed_materials
from states.triggers import Trigger
from vision.poses import pose_from_xyzrpy


def _next_open_task(ctx: RunContext) -> None:
    """Advance ``progress.task`` past the finished tasks, logging each one (``task_done``)."""
    p = ctx.progress
    materials = {m.name: m for m in ctx.loaded.materials}
    while (task := ctx.task()) is not None:
        if task.kind in ("print", "inspect"):
            # a print is done once printed and inspected; an inspection once made
            if p.task not in p.inspected_tasks or (task.kind == "print" and p.task not in p.printed_tasks):
                return
            ctx.event("task_done", task=p.task)
            p.task += 1
            continue
        placed = sum(1 for x in p.placements if x.task == p.task)
        state = p.rows.setdefault(p.task, RowState()) if task.fill_rows else None
        if allowed_materials(task, placed, state, materials):
            return
        ctx.event("task_done", task=p.task, placed=placed)
        p.task += 1


def run(ctx: RunContext) -> Trigger:
    ctx.travel(pose_from_xyzrpy(ctx.profile.poses.home), joint=True)
    if ctx.progress.holding is not None:
        if ctx.vacuum_sensed():
            ctx.progress.intent = None  # the release did not happen: Place does it again
            return Trigger.HOMED  # resumed with a part in hand: the table takes it to Place
        if ctx.progress.intent is not None and ctx.progress.intent.get("act") == "release":
            resolve_release(ctx)  # let go, or lost? the camera looks at the target
    if ctx.progress.holding is not None:
        ctx.event("part_lost", material=ctx.progress.holding)
        ctx.progress.holding = None
        ctx.vacuum(False)
    _next_open_task(ctx)
    return Trigger.HOMED
