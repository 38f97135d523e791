"""Inspect a draped preform: fibre orientation per surface element (the composite digital twin paper).

The camera captures the part from the task's views (eye-in-hand: the robot takes the camera to each
pose) or once (a fixed camera); the frames are merged, meshed, ranked and read by
:func:`vision.fibre_export.inspect_frames`, and the run keeps what :func:`vision.fibre_export.export`
writes: the element table (CSV, JSON), the surface mesh with the orientations (VTK, for ParaView), an
Abaqus fragment with the local orientations for an "as-built" FEA, and an overlay of the directions on
each view an element was read in.
"""

from __future__ import annotations

import numpy as np

from recipes.schema import FibreInspectTask
from states.context import RoutineError, RunContext
from states.triggers import Trigger
from vision.errors import VisionError
from vision.fibre_export import export, inspect_frames
from vision.fibre_map import FibreInspection
from vision.poses import invert, pose_from_xyzrpy


def capture_views(ctx: RunContext, task: FibreInspectTask, prefix: str) -> list:
    """The frames of the task's views (eye-in-hand), or the fixed camera's one frame."""
    frames = []
    if ctx.camera_spec.mounting == "fixed":
        frames.append(ctx.capture(f"{prefix}_000"))
    else:
        T_cam_tcp = invert(ctx.T_tcp_cam())
        for k, view in enumerate(task.views):
            ctx.travel(pose_from_xyzrpy(view) @ T_cam_tcp)
            frames.append(ctx.capture(f"{prefix}_{k:03d}"))
    for k, f in enumerate(frames):
        ctx.keep(f"{prefix}_{k:03d}", f, True)
    return frames


def summarise(result: FibreInspection, expected_systems: int | None = None) -> dict:
    """Counts by rank, how many evaluated elements show the expected number of systems, the confidence."""
    ev = result.evaluated
    ranks = {r: sum(1 for x in result.results if x.rank == r) for r in ("good", "acceptable", "not_evaluated")}
    out = {
        "elements": len(result.results),
        "evaluated": len(ev),
        "ranks": ranks,
        "systems": {str(k): sum(1 for x in ev if x.n_systems == k) for k in range(4)},
        "confidence_mean": round(float(np.mean([x.confidence for x in ev])), 4) if ev else None,
    }
    if expected_systems is not None:
        out["expected_systems"] = expected_systems
        out["expected_systems_fraction"] = (
            round(sum(1 for x in ev if x.n_systems == expected_systems) / len(ev), 4) if ev else None
        )
    return out


class _RunWriter:
    """The run's store as the fibre export's writer: the texts in ``fibre/task<i>/`` (when the run keeps
    texts), the overlays beside the run's other overlays."""

    def __init__(self, ctx: RunContext, task: int, prefix: str) -> None:
        self.ctx, self.task, self.prefix = ctx, task, prefix

    def text(self, name: str, text: str) -> str | None:
        return None if self.ctx.save_text is None else self.ctx.save_text(f"fibre/task{self.task}/{name}", text)

    def image(self, view: int, rgb: np.ndarray) -> str:
        return self.ctx.save_image(f"{self.prefix}_{view:03d}_fibres", rgb)


def run(ctx: RunContext) -> Trigger:
    task = ctx.task()
    assert task is not None and task.kind == "inspect" and task.inspect == "fibre"
    i = ctx.progress.task
    prefix = f"fibre{i}"
    frames = capture_views(ctx, task, prefix)
    try:
        result = inspect_frames(
            frames, task.element_mm, (task.space.min, task.space.max), task.good_deg, task.acceptable_deg
        )
    except VisionError as exc:
        raise RoutineError(f"fibre inspection of task {i}: {exc}") from None
    files = export(result, frames, _RunWriter(ctx, i, prefix), title=f"fibre orientation, task {i}", every_view=False)
    report = {"task": i, "inspect": "fibre", "views": len(frames), **summarise(result, task.textile.systems)}
    report["files"] = files
    ctx.inspection_results[i] = result
    ctx.inspection_reports.append(report)
    ctx.progress.inspected_tasks.append(i)
    ctx.event("fibre_inspected", **report)
    return Trigger.NEXT
