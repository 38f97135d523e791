"""Inspect a placed tape with the laser line profiler (the online NDE of automated fibre placement paper).

The robot carries the profiler along the planned centreline, the line across the tape, at the task's
standoff and speed, while the profiler buffers profiles and the pose stream samples the TCP (50 Hz);
afterwards every profile is placed in the base frame with the TCP pose interpolated to its timestamp
(slerp for the rotation), the recording is kept in the run (``tape/task<i>.npz``), and each window of
``window_s`` is analysed (:func:`vision.tape.analyse_recording`): width, thickness, lateral offset against
the plan, edge curvature, the gaps (or overlaps) to the neighbouring courses laid before it, and gaps,
buckles and course gaps and overlaps past the task's ``max_gap_mm`` / ``max_overlap_mm`` where they are.
"""

from __future__ import annotations

import numpy as np

from recipes.schema import TapeInspectTask
from states.context import RoutineError, RunContext
from states.triggers import Trigger
from vision.errors import VisionError
from vision.poses import invert, pose_from_xyzrpy
from vision.tape import analyse_recording
from vision.trajectory import profile_recording, scan_poses

LEAD_MM = 10.0  # the scan starts and ends this far beyond the path's ends, so the tape's ends are seen


def run(ctx: RunContext) -> Trigger:
    task = ctx.task()
    assert task is not None and task.kind == "inspect" and task.inspect == "tape"
    i = ctx.progress.task
    if ctx.profiler is None or ctx.pose_stream is None:
        raise RoutineError(f"task {i} inspects tape but the cell has no profiler (profiler: in the cell profile)")
    spec = ctx.profile.profiler
    T_tcp_sensor = pose_from_xyzrpy(spec.T_tcp_sensor)
    T_sensor_tcp = invert(T_tcp_sensor)
    path = np.asarray(task.path, float)
    try:
        poses = scan_poses(path, task.standoff_mm, lead_mm=LEAD_MM)
    except VisionError as exc:
        raise RoutineError(str(exc)) from None
    speed = min(task.speed_mm_s, ctx.profile.speeds.max_mm_s)
    above = poses[0].copy()
    above[2, 3] += 50.0
    ctx.travel(above @ T_sensor_tcp)
    ctx.approach(poses[0] @ T_sensor_tcp)
    ctx.pose_stream.start()
    ctx.profiler.start()
    try:
        for T in poses[1:]:
            ctx.robot.move_linear(T @ T_sensor_tcp, speed, tool=ctx.progress.active_tool)
    finally:
        batch = ctx.profiler.stop()
        t_pose, T_pose = ctx.pose_stream.stop()
    end = poses[-1].copy()
    end[2, 3] += 50.0
    ctx.approach(end @ T_sensor_tcp)
    if len(batch) == 0 or len(t_pose) < 2:
        raise RoutineError(f"task {i}: the scan gave {len(batch)} profiles and {len(t_pose)} robot poses")
    try:
        rec = profile_recording(batch.between(t_pose[0], t_pose[-1]), t_pose, T_pose, T_tcp_sensor)
    except VisionError as exc:
        raise RoutineError(f"task {i}: the profiles cannot be placed with the robot poses: {exc}") from None
    files = {}
    if ctx.artifact_path is not None:
        p = ctx.artifact_path(f"tape/task{i}.npz")
        rec.save(p)
        files["profiles"] = f"tape/task{i}.npz"
    analysis = analyse_recording(
        rec, path, task.window_s, task.max_curvature_per_mm, task.buckle_mm, task.max_gap_mm, task.max_overlap_mm
    )
    results = analysis.to_json()["windows"]
    report = _report(i, task, rec, results)
    report["files"] = files
    ctx.inspection_results[i] = {"windows": results, "recording": rec, "slices": analysis.slices}
    ctx.inspection_reports.append(report)
    ctx.progress.inspected_tasks.append(i)
    ctx.event("tape_inspected", **{k: v for k, v in report.items() if k != "windows"})
    return Trigger.NEXT


def _report(i: int, task: TapeInspectTask, rec, results: list[dict]) -> dict:
    def mean(key):
        v = [w[key] for w in results if w[key] is not None]
        return round(float(np.mean(v)), 5) if v else None

    defects = [dict(d, t0=w["t0"]) for w in results for d in w["defects"]]
    tol = task.width_tolerance_mm
    off_width = [w["t0"] for w in results if w["width_mm"] is not None and abs(w["width_mm"] - task.width_mm) > tol]
    return {
        "task": i,
        "inspect": "tape",
        "profiles": len(rec.t),
        "seconds": round(float(rec.t[-1] - rec.t[0]), 3),
        "windows": results,
        "window_count": len(results),
        "width_mm": mean("width_mm"),
        "thickness_mm": mean("thickness_mm"),
        "lateral_offset_mm": mean("lateral_offset_mm"),
        "gap_left_mm": mean("gap_left_mm"),
        "gap_right_mm": mean("gap_right_mm"),
        "max_curvature_per_mm": max((w["max_curvature_per_mm"] or 0.0 for w in results), default=None),
        "defects": defects,
        "width_out_of_tolerance_at_s": off_width,
        "segmentation_failed": sum(1 for d in defects if d["kind"] == "segmentation_failed"),
        "course_gaps": sum(1 for d in defects if d["kind"] == "course_gap"),
        "course_overlaps": sum(1 for d in defects if d["kind"] == "course_overlap"),
    }
