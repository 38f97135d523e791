"""Inspect a placement: measure the part just placed against the plan in 3D, judge it, feed the row's drift forward.

The paper's future work: use the camera to track the assembly and compensate accrued error. The camera looks
at the target from above (:func:`states.verify.look`) and the part is measured in 3D:

- found by the detection near its target (within half its width): its position and yaw from the detected
  rectangle, its top face's height and tilt from the depth inside that rectangle
  (:func:`vision.placement.measure_top_face`);
- not found (its neighbours are too close for the camera to separate: tight joints merge them into one
  blob): measured against the plan's edges instead (:func:`vision.placement.measure_against_plan`): its top
  face inside the planned footprint, its four sides found near the planned ones. Sides not found: its height
  and tilt are judged all the same, its position is not; no depth there at all: nothing is. Either way the
  placement is flagged, never silently skipped: an ``inspect_unseen`` event saying what was not measured and,
  along a row, that the row's drift correction was skipped for it; and ``Progress.inspect_unseen`` counts it.

It is judged against the placement tolerance of its task and material
(:meth:`~recipes.loader.LoadedRecipe.place_tolerance`): the error in the x-y plane (along and across the
part) and the top face's height against the millimetres, the yaw and the tilt against the degrees. A part
outside any of them stops the run in Fault (:class:`~states.context.RoutineError`), the message naming the
task, the target, the part and every error that broke its tolerance, planned and measured. The placement
was recorded by Place before Inspect runs, with what Inspect measured stored on it before the Fault, so the
checkpoint has the part placed: a resumed run goes on with the next target, never placing this one again.

Along a row the measured position of the module just placed shifts where the next one starts, so the gap
stays what the recipe asks even when placements drift.

Frames: :data:`FRAMES`. Measured on rendered frames with the D435 noise model (20 noise draws each, the
inspection height of :func:`~states.verify.view_height_mm`): one frame gives the top face's height within
0.01 mm (standard deviation; 450 mm above a 200 x 100 mm module) to 0.03 mm (656 mm above a 600 x 400 mm
board), its tilt within 0.01 to 0.02 degrees and the detected centre within 0.04 mm, against tolerances of
2 mm and 1 degree: 1/60 of them, so averaging frames adds no precision the judgement needs. Nor does it
rescue a part the detection cannot separate: with 3 mm joints the detection missed it in every frame (the
merging is the geometry, not the noise), which is what the measurement against the plan is for. Every
measurement is the mean over the frames taken, should the number be raised for a sensor noisier than the
model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from states.context import Placement, RoutineError, RunContext
from states.triggers import Trigger
from states.verify import look
from vision.detect import Detection
from vision.errors import NoValidDepth
from vision.frame import Frame
from vision.materials import Material
from vision.placement import TopFace, measure_against_plan, measure_top_face
from vision.poses import axis_angle_difference_deg, circular_axis_mean_deg, invert, pose_from_xyzrpy, yaw_deg

#: Frames Inspect measures on, averaged (see the module docstring for the measurement behind the number).
FRAMES = 1
#: How far inside and outside the planned sides a part's edges are looked for, measured against the plan, mm
#: (at most a quarter of its width).
PLAN_SEARCH_MM = 6.0


@dataclass
class Measurement:
    """What Inspect measured of a part, the mean over the frames it was measured on.

    ``how`` is ``"detected"``, ``"plan"`` (against the plan's edges), ``"height"`` (its top face only) or
    ``"unseen"``; ``center`` (2,) and ``yaw_deg`` its top face's centre and long axis when its position was
    measured; ``top_z`` the top face's height there (at the planned centre when its position was not) and
    ``normal`` (3,) the face's normal, when its top face was measured.
    """

    how: str
    frames: int = 0
    center: np.ndarray | None = None
    yaw_deg: float | None = None
    top_z: float | None = None
    normal: np.ndarray | None = None
    points: int = 0
    reason: str = ""


def run(ctx: RunContext) -> Trigger:
    p = ctx.progress
    placement = p.placements[-1]
    material = ctx.material(placement.material)
    planned = pose_from_xyzrpy(placement.planned)
    top = planned @ pose_from_xyzrpy([0, 0, material.thickness_mm, 0, 0, 0])
    x, y, z = top[:3, 3]
    yaw = yaw_deg(planned)
    captured: list[tuple[Frame, Detection | None]] = []
    name = f"inspect_{len(p.placements) - 1:03d}"
    table_z = ctx.profile.assembly.z
    look(ctx, material, x, y, z, yaw, name, FRAMES, table_z, near_mm=material.width_mm / 2, captured=captured)
    m = measure(captured, material, top)
    placement.inspected = m.how
    local = None
    if m.center is not None and m.yaw_deg is not None:
        # error in the target's own frame: along (x) and across (y) the part, and yaw
        local = invert(planned) @ np.array([m.center[0], m.center[1], planned[2, 3], 1.0])
        placement.measured = [round(float(m.center[0]), 4), round(float(m.center[1]), 4), round(m.yaw_deg, 4)]
        placement.error_mm = round(float(np.hypot(local[0], local[1])), 4)
        placement.error_deg = round(float(axis_angle_difference_deg(m.yaw_deg, yaw)), 4)
    if m.top_z is not None and m.normal is not None:
        placement.measured_top_z = round(m.top_z, 4)
        placement.error_z_mm = round(m.top_z - float(z), 4)
        cos = float(np.clip(m.normal @ top[:3, 2], -1.0, 1.0))
        placement.tilt_deg = round(float(np.degrees(np.arccos(cos))), 4)
    in_row = _in_current_row(ctx, placement)
    if local is not None and in_row:
        # the placement frame's x is the row's direction: shift the rest of the row by the drift
        p.rows[placement.task].offset_mm += float(local[0])
    if m.how in ("height", "unseen"):
        p.inspect_unseen += 1
        ctx.event(
            "inspect_unseen",
            task=placement.task,
            material=material.name,
            target=placement.target,
            row=placement.row,
            measured="height and tilt only" if m.how == "height" else "nothing",
            reason=m.reason,
            drift_correction="skipped" if in_row else None,
            warning=f"{_where(ctx, placement)}: not measured in position ({m.reason})"
            + ("; the row's drift correction was skipped for it" if in_row else ""),
        )
    if m.how != "unseen":
        ctx.event(
            "inspected",
            material=material.name,
            target=placement.target,
            how=m.how,
            frames=m.frames,
            points=m.points,
            along_mm=None if local is None else round(float(local[0]), 4),
            across_mm=None if local is None else round(float(local[1]), 4),
            yaw_err_deg=placement.error_deg,
            z_err_mm=placement.error_z_mm,
            tilt_deg=placement.tilt_deg,
            measured=placement.measured,
            measured_top_z=placement.measured_top_z,
        )
    problems = judge(ctx, placement, m, float(z), yaw, local)
    if problems:
        raise RoutineError(f"{_where(ctx, placement)}: {'; '.join(problems)}")
    return Trigger.NEXT


def measure(captured: list[tuple[Frame, Detection | None]], material: Material, top: np.ndarray) -> Measurement:
    """The part planned with its top face at ``top`` (4x4), measured on the frames ``captured`` (with the
    detection near the target in each, or None): from its detections where there are any, else against the
    plan (see the module docstring); the mean over the frames it was measured on."""
    detected = [(f, d) for f, d in captured if d is not None]
    centres, yaws, zs, tops = [], [], [], []
    reason = ""
    if detected:
        how = "detected"
        for frame, d in detected:
            centres.append(d.center[:2])
            yaws.append(d.yaw_deg)
            try:
                face = measure_top_face(frame, d.center[:2], d.yaw_deg, d.length_mm, d.width_mm, d.center[2])
            except NoValidDepth:
                continue
            tops.append(face)
            zs.append(face.z_mm)
    else:
        x, y, z = top[:3, 3]
        search = min(PLAN_SEARCH_MM, material.width_mm / 4.0)
        for frame, _ in captured:
            try:
                pm = measure_against_plan(frame, (x, y), yaw_deg(top), material.length_mm, material.width_mm, z, search)
            except NoValidDepth as exc:
                reason = f"no depth in its planned footprint: {exc}"
                continue
            tops.append(pm.top)
            if pm.center is not None and _fits(pm.length_mm, pm.width_mm, material):
                centres.append(pm.center[:2])
                yaws.append(pm.yaw_deg)
                zs.append(pm.center[2])
            else:
                zs.append(pm.top.z_mm)
                reason = (
                    f"no part detected near the target, and {pm.sides} of its 4 sides found near the planned ones"
                    if pm.center is None
                    else f"no part detected near the target, and the sides found near the planned ones make "
                    f"{pm.length_mm:.1f} x {pm.width_mm:.1f} mm"
                )
        if len(centres) < len(tops):  # a position only from every frame its face was measured on
            centres, yaws, zs = [], [], [t.z_mm for t in tops]
        how = "plan" if centres else ("height" if tops else "unseen")
        if how == "unseen" and not reason:
            reason = "nothing was captured"
    m = Measurement(how=how, frames=max(len(centres), len(tops)), reason=reason)
    if centres:
        m.center = np.mean(centres, axis=0)
        m.yaw_deg = circular_axis_mean_deg(yaws)
    if tops:
        m.top_z = float(np.mean(zs))
        m.normal = _mean_normal(tops)
        m.points = int(sum(t.points for t in tops))
    return m


def judge(
    ctx: RunContext, placement: Placement, m: Measurement, z_planned: float, yaw_planned: float, local
) -> list[str]:
    """What of a measured placement breaks its tolerance, one sentence each (planned and measured values)."""
    mm, deg = ctx.loaded.place_tolerance(placement.task, placement.material)
    problems = []
    if placement.error_z_mm is not None and abs(placement.error_z_mm) > mm:
        dz = placement.error_z_mm
        problems.append(
            f"top face {abs(dz):.1f} mm {'below' if dz < 0 else 'above'} plan (planned z {z_planned:.1f} mm, "
            f"measured {placement.measured_top_z:.1f} mm; tolerance {mm:g} mm)"
        )
    if placement.tilt_deg is not None and placement.tilt_deg > deg:
        assert m.normal is not None
        toward = float(np.degrees(np.arctan2(m.normal[1], m.normal[0])))
        problems.append(
            f"tilted {placement.tilt_deg:.1f} deg, sloping down toward {toward:.0f} deg about base z "
            f"(tolerance {deg:g} deg)"
        )
    if placement.error_mm is not None and placement.error_mm > mm:
        x, y = placement.planned[:2]
        mx, my = placement.measured[:2]
        problems.append(
            f"{placement.error_mm:.1f} mm off plan in x-y (along {local[0]:+.1f}, across {local[1]:+.1f} mm; "
            f"planned ({x:.1f}, {y:.1f}), measured ({mx:.1f}, {my:.1f}); tolerance {mm:g} mm)"
        )
    if placement.error_deg is not None and placement.error_deg > deg:
        problems.append(
            f"yaw {placement.error_deg:.2f} deg off plan (planned {yaw_planned:.2f}, measured "
            f"{placement.measured[2]:.2f} deg; tolerance {deg:g} deg)"
        )
    return problems


def _where(ctx: RunContext, placement: Placement) -> str:
    """The placement as a person finds it: ``task 1 'wall' target 7 (brick, row 0, course 1)``."""
    task = ctx.recipe.tasks[placement.task]
    name = f" {task.name!r}" if getattr(task, "name", None) else ""
    row = ""
    fill = getattr(task, "fill_rows", None)
    if placement.row is not None and fill is not None:
        course, r = divmod(placement.row, fill.rows)
        row = f", row {r}" + (f", course {course}" if getattr(fill, "courses", 1) > 1 else "")
    return f"task {placement.task}{name} target {placement.target} ({placement.material}{row})"


def _in_current_row(ctx: RunContext, placement: Placement) -> bool:
    """Whether the placement is a module of the row being filled (whose drift Inspect feeds forward)."""
    task = ctx.recipe.tasks[placement.task]
    if getattr(task, "fill_rows", None) is None or placement.row is None:
        return False
    state = ctx.progress.rows.get(placement.task)
    return state is not None and state.row == placement.row


def _fits(length: float | None, width: float | None, material: Material) -> bool:
    """Whether a rectangle measured against the plan has the material's size (within its tolerance)."""
    if length is None or width is None:
        return False
    return abs(length - material.length_mm) <= material.tolerance_mm and (
        abs(width - material.width_mm) <= material.tolerance_mm
    )


def _mean_normal(tops: list[TopFace]) -> np.ndarray:
    """The unit mean of the top faces' normals."""
    n = np.mean([t.normal for t in tops], axis=0)
    return n / np.linalg.norm(n)
