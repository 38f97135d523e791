"""ChangeTool: park the tool on the flange in the rack and take the one the next task needs."""

from __future__ import annotations

from states.context import CLEARANCE_MM, RunContext
from states.triggers import Trigger
from vision.poses import pose_from_xyzrpy


def _rack_visit(ctx: RunContext, tool_name: str) -> None:
    tool = ctx.profile.tool(tool_name)
    if tool.rack_pose is None:
        return
    T_flange = pose_from_xyzrpy(tool.rack_pose)
    T_tcp = T_flange @ ctx.T_flange_tcp(ctx.progress.active_tool or tool_name)
    above = T_tcp.copy()
    above[2, 3] += CLEARANCE_MM
    ctx.travel(above)
    ctx.approach(T_tcp)
    ctx.approach(above)


def run(ctx: RunContext) -> Trigger:
    task = ctx.task()
    assert task is not None
    old = ctx.progress.active_tool
    if old is not None:
        _rack_visit(ctx, old)  # park
    ctx.robot.set_tool(task.tool, ctx.T_flange_tcp(task.tool))
    ctx.progress.active_tool = task.tool
    _rack_visit(ctx, task.tool)  # take
    ctx.travel(pose_from_xyzrpy(ctx.profile.poses.home), joint=True)
    ctx.event("tool_changed", old=old, new=task.tool)
    return Trigger.TOOL_CHANGED
