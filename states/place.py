"""Place: the next target (a fixed list, or row filling), a slow place, vacuum off, retreat.

Releasing a part is the irreversible act of a pick and place: its intent (this part, this target) is
committed to the checkpoint before the vacuum goes off, and cleared once the placement is recorded. A run
stopped in between (killed, or the power gone) does not know whether the part was let go: on resume,
:func:`resolve_release` finds out by looking, never by guessing.
"""

from __future__ import annotations

import numpy as np

from drivers.errors import MotionRefused
from states.context import CLEARANCE_MM, PRESS_MM, Placement, RoutineError, RowState, RunContext, yaw_turn_deg
from states.targets import advance_rows, commit_row, row_target
from states.triggers import Trigger
from states.verify import look
from vision.poses import invert, pose_from_xyzrpy, pose_to_xyzrpy, yaw_deg

#: A part found at a target whose top face is this close to where it was meant to be was placed there, mm.
RESOLVE_HEIGHT_MM = 5.0


def next_target(ctx: RunContext, material_name: str) -> tuple[np.ndarray, int, int | None]:
    """(bottom-face-centre pose 4x4, target index, row) for the part in hand."""
    task = ctx.task()
    assert task is not None
    p = ctx.progress
    index = sum(1 for x in p.placements if x.task == p.task)
    if task.fill_rows is None:
        assert task.targets is not None
        if index >= len(task.targets):
            raise RoutineError(f"task {p.task} has no target left for the {material_name} in hand")
        return pose_from_xyzrpy(task.targets[index]), index, None
    materials = {m.name: m for m in ctx.loaded.materials}
    state = p.rows.setdefault(p.task, RowState())
    fits = advance_rows(task.fill_rows, state, materials)
    if material_name not in fits:
        raise RoutineError(f"the {material_name} in hand does not fit in row {state.row} (fits: {fits or 'none'})")
    T = row_target(task.fill_rows, state, materials[material_name], materials, task.bed_joint_mm)
    return T, index, state.row


def _where(ctx: RunContext, index: int, row: int | None) -> str:
    """``task 1 'wall' target 7 (row 0)``: the task and target a message is about."""
    task = ctx.task()
    name = f" {task.name!r}" if task is not None and task.name else ""
    return f"task {ctx.progress.task}{name} target {index}" + (f" (row {row})" if row is not None else "")


def _record(ctx: RunContext, placement: Placement) -> None:
    """The part is let go at its target: the placement is recorded, the row moves on, the intent is done."""
    p = ctx.progress
    p.holding = None
    p.T_tcp_part = None
    p.placements.append(placement)
    task = ctx.task()
    if task is not None and task.fill_rows is not None:
        commit_row(task.fill_rows, p.rows[p.task], ctx.material(placement.material))
    p.intent = None


def resolve_release(ctx: RunContext) -> None:
    """A run resumed with a release intended but not recorded, and no part on the cups (the vacuum sensor
    says so): look at the target. The part lying there, at the height it was meant to have, is placed (the
    placement recorded); none there, it was lost on the way and the intent is dropped. A part still held
    is not this function's: the release did not happen, and Place does it again."""
    p = ctx.progress
    placement = Placement(**p.intent["placement"])
    material = ctx.material(placement.material)
    T = pose_from_xyzrpy(placement.planned) @ pose_from_xyzrpy([0, 0, material.thickness_mm, 0, 0, 0])
    x, y, z = T[:3, 3]
    name = f"resolve_{len(p.placements):03d}"
    found = look(ctx, material, x, y, z, yaw_deg(T), name, 1, ctx.profile.assembly.z)
    there = [d for d in found if abs(d.center[2] - z) <= RESOLVE_HEIGHT_MM]
    ctx.event("release_resolved", target=placement.target, material=material.name, placed=bool(there))
    if there:
        _record(ctx, placement)
    else:
        p.intent = None


def run(ctx: RunContext) -> Trigger:
    p = ctx.progress
    if p.holding is None or p.T_tcp_part is None:
        raise RoutineError("Place without a part in hand")
    material = ctx.material(p.holding)
    T_target, index, row = next_target(ctx, material.name)
    T_tcp_part = np.array(p.T_tcp_part)
    # the part's top face goes to the target raised by its thickness; of the two equivalent yaws
    # (a rectangle turned by 180 degrees is the same), the one that turns the wrist least
    here = ctx.robot.tcp_pose()
    cands = []
    for flip in (0.0, 180.0):
        T_top = T_target @ pose_from_xyzrpy([0, 0, material.thickness_mm, 0, 0, flip])
        cands.append(T_top @ invert(T_tcp_part))
    T_place = min(cands, key=lambda T: yaw_turn_deg(here, T))
    above = T_place.copy()
    above[2, 3] += CLEARANCE_MM + PRESS_MM
    try:
        ctx.travel(above)
        if not ctx.vacuum_sensed():
            raise RoutineError(
                f"{material.name} lost on the way to the assembly (vacuum sensor off); it lies somewhere"
            )
        ctx.approach(T_place)
    except MotionRefused as exc:  # the part is still held: say which part and where it was going
        raise RoutineError(f"{_where(ctx, index, row)}: the {material.name} in hand cannot be placed: {exc}") from exc
    planned = [round(float(v), 4) for v in pose_to_xyzrpy(T_target)]
    placement = Placement(task=p.task, target=index, material=material.name, planned=planned, row=row)
    p.intent = {"act": "release", "placement": dict(placement.__dict__)}
    ctx.commit()
    ctx.vacuum(False)
    _record(ctx, placement)
    ctx.approach(above)
    ctx.event("placed", task=p.task, material=material.name, target=index, row=row, planned=planned)
    return Trigger.PLACED
