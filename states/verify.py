"""Verify: look at the chosen part from close up, aligned with it, average three estimates; then pick it.

The camera goes about 450 mm above the part (higher for parts too big to see whole from there), turned
so its x axis lies along the part's long axis (the paper's rotated verification). A part that is gone
or has moved goes back to Pick. The pick itself: slow approach, vacuum on, check the vacuum sensor,
lift; no vacuum: retry once, then an error.
"""

from __future__ import annotations

import numpy as np

from states.context import CLEARANCE_MM, PRESS_MM, RoutineError, RunContext
from states.triggers import Trigger
from vision.detect import Detection, DetectionParams, detect_materials
from vision.frame import Frame
from vision.materials import Material
from vision.overlay import draw_detections
from vision.poses import circular_axis_mean_deg, invert, pose_from_xyzrpy, pose_to_xyzrpy

FRAMES = 3
MOVED_MM = 10.0
MAX_VERIFY_FAILURES = 3


#: Field of view of the D435 colour camera as focal length over image size (909 px / 1280 px, / 720 px).
FOV_X, FOV_Y = 909.0 / 1280.0, 909.0 / 720.0


def view_height_mm(material: Material, margin: float = 1.3) -> float:
    """Camera height above a top face from which the whole part is seen with a margin (>= 450 mm).

    The camera's x axis lies along the part's length.
    """
    need = max(material.length_mm * FOV_X, material.width_mm * FOV_Y) * margin
    return float(max(450.0, need))


def look(
    ctx: RunContext,
    material: Material,
    x: float,
    y: float,
    z_top: float,
    yaw: float,
    name: str,
    frames: int,
    table_z: float,
    near_mm: float = MOVED_MM,
    captured: list[tuple[Frame, Detection | None]] | None = None,
):
    """Capture ``frames`` views from above (x, y) aligned with ``yaw``; the detections within ``near_mm`` of
    (x, y), one a frame at most (the highest). ``captured``, when given, gets every frame captured with its
    detection (None where there was none), in order."""
    ctx.travel(ctx.camera_over(x, y, z_top + view_height_mm(material), yaw))
    found = []
    for k in range(frames):
        frame = ctx.capture(f"{name}_{k}")
        result = detect_materials(frame, [material], DetectionParams(table_z_mm=table_z))
        ctx.keep(f"{name}_{k}", frame, decision=k == 0)
        if k == 0:
            ctx.save_image(name, draw_detections(frame.color, result))
        near = [d for d in result.detections if np.hypot(d.center[0] - x, d.center[1] - y) < near_mm]
        if near:
            found.append(near[0])
        if captured is not None:
            captured.append((frame, near[0] if near else None))
    return found


def run(ctx: RunContext) -> Trigger:
    d = ctx.chosen
    assert d is not None
    material = ctx.material(d.material)
    n = len(ctx.progress.placements)
    task = ctx.task()
    assert task is not None
    zone_z = ctx.profile.zone(task.zone).z
    found = look(ctx, material, d.center[0], d.center[1], d.center[2], d.yaw_deg, f"verify_{n:03d}", FRAMES, zone_z)
    if not found:
        ctx.verify_failures += 1
        ctx.event("verify_failed", reason="part gone or moved", failures=ctx.verify_failures)
        if ctx.verify_failures >= MAX_VERIFY_FAILURES:
            raise RoutineError(f"verification failed {ctx.verify_failures} times in a row: parts move or vanish")
        ctx.chosen = None
        ctx.progress.retries += 1
        return Trigger.VERIFY_FAILED
    ctx.verify_failures = 0
    centre = np.mean([f.center for f in found], axis=0)
    yaw = circular_axis_mean_deg([f.yaw_deg for f in found])
    ctx.event(
        "verified",
        material=material.name,
        x=round(float(centre[0]), 3),
        y=round(float(centre[1]), 3),
        z=round(float(centre[2]), 3),
        yaw_deg=round(yaw, 4),
        frames=len(found),
        length=round(float(np.mean([f.length_mm for f in found])), 3),
    )
    grasp(ctx, material, centre, yaw)
    return Trigger.GRIPPED


def grasp(ctx: RunContext, material: Material, centre: np.ndarray, yaw: float) -> None:
    """Pick the part whose top face centre is ``centre`` with its long axis along ``yaw``."""
    T_part = pose_from_xyzrpy([centre[0], centre[1], centre[2], 0.0, 0.0, yaw])  # top face, z up
    T_grasp = ctx.tool_down_at(centre[0], centre[1], centre[2] - PRESS_MM, yaw)
    above = T_grasp.copy()
    above[2, 3] = centre[2] + CLEARANCE_MM
    for attempt in (1, 2):
        ctx.travel(above)
        ctx.approach(T_grasp)
        ctx.vacuum(True)
        if ctx.vacuum_sensed():
            ctx.progress.holding = material.name
            ctx.progress.T_tcp_part = (invert(T_grasp) @ T_part).tolist()
            ctx.approach(above)
            if not ctx.vacuum_sensed():
                raise RoutineError(f"{material.name} lost while lifting it (vacuum sensor off)")
            ctx.event("gripped", material=material.name, attempt=attempt, tcp=pose_to_xyzrpy(T_grasp).round(3).tolist())
            return
        ctx.vacuum(False)
        ctx.approach(above)
        ctx.progress.retries += 1
        ctx.event("no_vacuum", material=material.name, attempt=attempt)
    raise RoutineError(f"no vacuum on {material.name} after 2 attempts (worn cups, porous part, or nothing there)")
