"""Pick: overview capture over the pickup zone, detect, choose the highest part the task can use.

No match: the next overview pose of the zone, then the next; when every pose has been tried twice,
a clear error (the machine goes to Fault).
"""

from __future__ import annotations

import numpy as np

from states.context import RoutineError, RunContext
from states.targets import allowed_materials
from states.triggers import Trigger
from vision.detect import DetectionParams, detect_materials
from vision.materials import restrict
from vision.overlay import draw_detections
from vision.poses import invert, pose_from_xyzrpy

ROUNDS = 2


def wanted(ctx: RunContext) -> list[str]:
    task = ctx.task()
    assert task is not None
    p = ctx.progress
    placed = sum(1 for x in p.placements if x.task == p.task)
    materials = {m.name: m for m in ctx.loaded.materials}
    return list(allowed_materials(task, placed, p.rows.get(p.task), materials))


def _outlines(result, points: int = 24) -> list[dict]:
    """The rejected candidates' outlines in the image (at most ``points`` pixels each) and why, for the recording."""
    out = []
    for r in result.rejections:
        c = np.asarray(r.contour_px, float).reshape(-1, 2)
        step = max(1, len(c) // points)
        out.append({"reason": r.reason, "outline_px": np.round(c[::step], 1).tolist()})
    return out


def run(ctx: RunContext) -> Trigger:
    task = ctx.task()
    assert task is not None
    zone = ctx.profile.zone(task.zone)
    names = wanted(ctx)
    materials = restrict(ctx.loaded.materials, names)
    n = len(ctx.progress.placements)
    tries = 0
    for _round in range(ROUNDS):
        for k, pose in enumerate(zone.overview):
            tries += 1
            ctx.travel(pose_from_xyzrpy(pose) @ invert(ctx.T_tcp_cam()))
            frame = ctx.capture(f"pick_{n:03d}_overview{tries}")
            result = detect_materials(frame, materials, DetectionParams(table_z_mm=zone.z))
            ctx.save_image(f"pick_{n:03d}_overview{tries}", draw_detections(frame.color, result))
            ctx.keep(f"pick_{n:03d}_overview{tries}", frame, decision=bool(result.detections))
            if result.detections:
                ctx.chosen = result.detections[0]  # highest first
                d = ctx.chosen
                ctx.event(
                    "chosen",
                    material=d.material,
                    **{k2: v for k2, v in d.to_json().items() if k2 != "material"},
                    detections=[x.to_json() for x in result.detections],
                    rejected_outlines=_outlines(result),
                )
                return Trigger.CHOSEN
            ctx.progress.retries += 1
            ctx.event(
                "no_match",
                overview=k,
                wanted=names,
                rejected=[r.reason for r in result.rejections],
                rejected_outlines=_outlines(result),
            )
    raise RoutineError(
        f"no {' or '.join(names)} found in pickup zone {zone.name!r} after {tries} overview captures "
        f"(is the zone empty, or the camera or lighting at fault?)"
    )
