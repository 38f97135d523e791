"""Fault: make the cell safe and say why. Nothing clever: stop, vacuum to the safe state, record.

It returns nothing: Fault is final, the machine fires nothing after it (a run goes on by resuming).
"""

from __future__ import annotations

from states.context import RunContext


def run(ctx: RunContext, reason: str) -> None:
    safe = []
    try:
        ctx.robot.stop()
        safe.append("motion stopped")
    except Exception as exc:  # the robot may be the reason (disconnected)
        safe.append(f"stop failed: {type(exc).__name__}: {exc}")
    try:
        tool = ctx.tool_spec()
        if tool.kind == "vacuum" and tool.vacuum_output is not None:
            hold = tool.safe_vacuum == "hold" and ctx.progress.holding is not None
            ctx.robot.set_digital_output(tool.vacuum_output, hold)
            safe.append("vacuum held" if hold else "vacuum off")
    except Exception as exc:
        safe.append(f"vacuum not set: {type(exc).__name__}: {exc}")
    if ctx.extruder is not None:
        try:
            ctx.extruder.safe_off()
            safe.append("heater off, feed stopped")
        except Exception as exc:
            safe.append(f"extruder not made safe: {type(exc).__name__}: {exc}")
    ctx.progress.faults.append(reason)
    ctx.event("fault", reason=reason, safe=safe)
