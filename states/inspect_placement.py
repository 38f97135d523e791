"""Inspect a placement: measure the part just placed against the plan, log it, feed the row's drift forward.

The paper's future work: use the camera to track the assembly and compensate accrued error. Along a
row, the measured position of the module just placed shifts where the next one starts, so the gap
stays what the recipe asks even when placements drift.
"""

from __future__ import annotations

import numpy as np

from states.context import RunContext
from states.triggers import Trigger
from states.verify import look
from vision.poses import axis_angle_difference_deg, invert, pose_from_xyzrpy, yaw_deg


def run(ctx: RunContext) -> Trigger:
    p = ctx.progress
    placement = p.placements[-1]
    material = ctx.material(placement.material)
    planned = pose_from_xyzrpy(placement.planned)
    top = planned @ pose_from_xyzrpy([0, 0, material.thickness_mm, 0, 0, 0])
    x, y, z = top[:3, 3]
    yaw = yaw_deg(planned)
    found = look(ctx, material, x, y, z, yaw, f"inspect_{len(p.placements) - 1:03d}", 1, ctx.profile.assembly.z)
    if not found:
        ctx.event("inspect_unseen", material=material.name, target=placement.target)
        return Trigger.NEXT
    d = found[0]
    # error in the target's own frame: along (x) and across (y) the part, and yaw
    local = invert(planned) @ np.array([d.center[0], d.center[1], planned[2, 3], 1.0])
    err_yaw = float(axis_angle_difference_deg(d.yaw_deg, yaw))
    placement.measured = [round(float(d.center[0]), 4), round(float(d.center[1]), 4), round(float(d.yaw_deg), 4)]
    placement.error_mm = round(float(np.hypot(local[0], local[1])), 4)
    placement.error_deg = round(err_yaw, 4)
    task = ctx.task()
    if task is not None and task.fill_rows is not None and placement.row is not None:
        state = p.rows[p.task]
        if state.row == placement.row:
            # the placement frame's x is the row's direction: shift the rest of the row by the drift
            state.offset_mm += float(local[0])
    ctx.event(
        "inspected",
        material=material.name,
        target=placement.target,
        along_mm=round(float(local[0]), 4),
        across_mm=round(float(local[1]), 4),
        yaw_err_deg=round(err_yaw, 4),
    )
    return Trigger.NEXT
