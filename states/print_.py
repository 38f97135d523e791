"""Print: heat, survey the empty bed, then for each move: move, extrude, capture, fuse into the deposit map.

Decisions taken on what the map shows (the paper's future work and its alignment check):

- **Looking ahead.** The camera sits beside the nozzle, so the tool is turned about its axis to put the
  camera's view ahead of the nozzle along each segment: what the nozzle is about to cross has been seen.
- **Pressing at crossings.** Before a planned crossing of an earlier line, the line is found in the map
  along the path, and the pressing motion is done where it is seen, not where it was planned.
- **Alignment.** After every move the newest image is registered against the plan of the material laid
  before the last ``RECENT_MM`` of path (that lies where it was planned whatever the bed did before it, and
  would outvote the older material), keeping only the directions the material in view pins (a straight line
  across itself; its ends, turns and crossings along it too). An offset or rotation past the task's limits,
  seen by two checks running that pin it and agree, aborts to Fault telling the operator (``abort``) the move
  it was first seen at and the last check that agreed (after which the bed moved), or (``correct``) moves the
  bed frame by it, so the rest of the toolpath lands where the material laid before the move now lies and
  the map stays in the bed's frame. :func:`alignment_report` is what the summary says of it.

The map, with the survey's pre-existing material left out, is saved after each layer and at the end.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from recipes.loader import toolpath_of
from recipes.schema import PrintTask
from states.context import RoutineError, RunContext
from states.triggers import Trigger
from vision.deposit_map import DepositMap, GridSpec, SegmentParams
from vision.poses import invert, make_pose, pose_from_xyzrpy
from vision.print_quality import capsules, find_crossing, rasterise, register_pinned
from vision.segments import intersect

SURVEY_STEP = 0.8  # survey images overlap by 20 %
#: mm of bead edge across a direction for a view to pin the offset along it: one end of a 2.5 mm bead gives about 1.8
MIN_EDGE_MM = 1.2
#: how much shorter than its nozzle path plus half its width the camera sees a bead's end (blur, median filter)
END_SHORT_MM = 0.2
#: the beads laid over this much of the path before a check are left out of it (they lie where they were planned)
RECENT_MM = 40.0


@dataclass
class Crossing:
    """A planned crossing of the path with an earlier line, and what the map showed of it."""

    planned: tuple[float, float]
    line: int  # the earlier line's index
    direction: tuple[float, float] = (1.0, 0.0)  # of the path crossing it (bed frame)
    in_view: bool = False
    observed: tuple[float, float] | None = None
    pressed_at: tuple[float, float] | None = None


@dataclass
class PrintJob:
    """The state of a print task while it runs (its map, what was printed, what was decided)."""

    task: PrintTask
    polylines: list[np.ndarray]
    dmap: DepositMap
    T_base_bed: np.ndarray  # the bed frame as the controller believes it (corrected on misalignment)
    pre_existing: np.ndarray
    planned: np.ndarray  # planned coverage of what has been printed so far
    printed: list[tuple[np.ndarray, np.ndarray, int, int]] = field(default_factory=list)  # p, q, line, move
    crossings: list[Crossing] = field(default_factory=list)
    alignments: list[dict] = field(default_factory=list)
    moves: int = 0
    extruded_mm: float = 0.0
    path_mm: float = 0.0
    action: str = "none"
    z_cam: float = 187.0
    over_limit: int = 0  # checks running that saw the candidate shift
    candidate: dict | None = None  # the check that first saw an offset past the limits, not yet confirmed
    streak: list[dict] = field(default_factory=list)  # the checks that saw it
    agreed: list[dict] = field(default_factory=list)  # the checks within the limits
    shifts: list[dict] = field(default_factory=list)  # the shifts confirmed: offset, turn, first seen, after
    reference_from_move: int = 0  # the last correction's move
    corrected_T: np.ndarray = field(default_factory=lambda: np.eye(4))  # all corrections of the bed frame
    corrected_at_move: int | None = None
    off_plan: np.ndarray | None = None  # cells of material laid between a shift and its correction
    recent: list[tuple[float, np.ndarray]] = field(default_factory=list)  # the last beads: length, their cells

    def __post_init__(self) -> None:
        if self.off_plan is None:
            self.off_plan = np.zeros(self.dmap.grid.shape, bool)

    @property
    def corrected(self) -> np.ndarray:
        """All the corrections of the bed frame: dx, dy (mm), rotation (deg)."""
        T = self.corrected_T
        return np.array([T[0, 3], T[1, 3], np.degrees(np.arctan2(T[1, 0], T[0, 0]))])


def _segment_params(task: PrintTask) -> SegmentParams:
    s = task.map.segment
    return SegmentParams(
        hue=tuple(s.hue) if s.hue else None,
        saturation=tuple(s.saturation),
        value=tuple(s.value),
        median_px=s.median_px,
    )


def _camera_offset_xy(ctx: RunContext) -> np.ndarray:
    """Where the camera's axis meets the bed relative to the nozzle, in the TCP's x-y (tool pointing down)."""
    T = ctx.T_tcp_cam()
    return np.array([T[0, 3], T[1, 3]])


def _tool_yaw(ctx: RunContext, direction_bed: np.ndarray, T_base_bed: np.ndarray, here_yaw: float) -> float:
    """Tool yaw (deg, about base z) that puts the camera's view ahead along ``direction_bed``; of the
    equivalent yaws the one nearest the current one."""
    d = T_base_bed[:2, :2] @ np.asarray(direction_bed, float)[:2]
    off = _camera_offset_xy(ctx)
    # tool pointing down: R = Rz(yaw) Rx(180), so the camera's offset (a, b) appears as Rz(yaw) (a, -b)
    yaw = np.degrees(np.arctan2(d[1], d[0]) - np.arctan2(-off[1], off[0]))
    return float(here_yaw + ((yaw - here_yaw + 180.0) % 360.0 - 180.0))


def _tcp(T_base_bed: np.ndarray, xyz_bed: np.ndarray, yaw_deg: float) -> np.ndarray:
    p = T_base_bed @ np.array([*np.asarray(xyz_bed, float)[:3], 1.0])
    return pose_from_xyzrpy([p[0], p[1], p[2], 180.0, 0.0, yaw_deg])


def _crossings_on(job: PrintJob, p: np.ndarray, q: np.ndarray) -> list[tuple[float, np.ndarray, int]]:
    """Planned crossings of p -> q (bed x-y) with segments printed before: (distance along, point, line)."""
    out = []
    d1 = q[:2] - p[:2]
    for r, s, line, _move in job.printed:
        tu = intersect(p, d1, r, s[:2] - r[:2], min_cross=1e-9)
        if tu is None:
            continue
        t, u = tu
        if 0.0 < t <= 1.0 and 0.0 <= u < 1.0:  # half-open: a crossing at a joint of two segments counts once
            out.append((t * float(np.linalg.norm(d1)), p[:2] + t * d1, line))
    return sorted(out, key=lambda c: c[0])


def survey_grid(ctx: RunContext, job: PrintJob, z_cam: float):
    """Camera positions (bed x, y) covering the toolpath with overlap, in a serpentine order."""
    pts = np.vstack(job.polylines)[:, :2]
    (x0, y0), (x1, y1) = pts.min(axis=0) - 10.0, pts.max(axis=0) + 10.0
    fw, fh = ctx.camera_view_mm(z_cam)
    xs = np.arange(x0 + fw / 2, x1 + fw / 2, fw * SURVEY_STEP)
    ys = np.arange(y0 + fh / 2, y1 + fh / 2, fh * SURVEY_STEP)
    return [(x, y) for k, y in enumerate(ys) for x in (xs if k % 2 == 0 else xs[::-1])]


def survey(ctx: RunContext, job: PrintJob, dmap: DepositMap, z_cam: float, name: str) -> int:
    """Look at the whole toolpath's area from above and fuse every image into ``dmap``; returns the count."""
    params = _segment_params(job.task)
    n = 0
    for x, y in survey_grid(ctx, job, z_cam):
        cam = job.T_base_bed @ np.array([x, y, z_cam, 1.0])
        ctx.travel(pose_from_xyzrpy([cam[0], cam[1], cam[2], 180.0, 0.0, 0.0]) @ invert(ctx.T_tcp_cam()))
        frame = ctx.capture(f"{name}_{n:03d}")
        ctx.keep(f"{name}_{n:03d}", frame, decision=True)
        dmap.fuse_image(frame.color, frame.K, frame.T_base_cam, params)
        n += 1
    return n


def _survey(ctx: RunContext, job: PrintJob, z_cam: float) -> None:
    """Images of the empty bed over the toolpath: what is found there now was there before the print."""
    before = DepositMap(job.dmap.grid, T_base_bed=job.T_base_bed, p_hit=job.dmap.p_hit, p_miss=job.dmap.p_miss)
    n = survey(ctx, job, before, z_cam, "survey")
    job.pre_existing = before.occupied()
    ctx.event("surveyed", images=n, pre_existing_mm2=round(float(job.pre_existing.sum()) * job.dmap.grid.cell_mm**2, 1))


def _info_along(record: dict, u: np.ndarray) -> float:
    """How many mm of bead edge a check's view had across direction ``u`` (bed x-y, unit): what it tells of an
    offset along ``u``."""
    J = np.asarray(record["info_mm"], float)
    return float(u @ J @ u)


def _past(job: PrintJob, dx: float, dy: float, rotation: float) -> bool:
    lim = job.task.misalignment
    return bool(np.hypot(dx, dy) > lim.max_offset_mm or abs(rotation) > lim.max_rotation_deg)


def _says_about(record: dict, candidate: dict | None, min_edge_mm: float) -> bool:
    """Whether a check's view tells anything about the candidate shift: it pins the shift's direction (any
    direction when the candidate is only a turn, or there is none)."""
    if candidate is None:
        return bool(record["pinned"][0] or record["pinned"][1])
    d = np.array([candidate["dx_mm"], candidate["dy_mm"]])
    n = float(np.linalg.norm(d))
    if n < 0.3:
        return True
    return _info_along(record, d / n) >= min_edge_mm


def _check_alignment(ctx: RunContext, job: PrintJob, unseen: np.ndarray | None = None) -> bool:
    """Register the newest image against the plan of what was laid before (``unseen``: the cells of the newest
    beads and of material off the plan, with the search's margin, left out) keeping only what it pins; abort, or
    correct the bed frame (returns True then), once two checks running that pin it see the same offset past
    the limits."""
    lim = job.task.misalignment
    obs = job.dmap.last
    if obs is None or not job.printed:
        return False
    a = register_pinned(
        obs, job.planned, job.dmap.grid, unseen=unseen, clutter=job.pre_existing, min_edge_mm=MIN_EDGE_MM
    )
    if a is None or not any(a.pinned):
        return False
    J = a.axes @ np.diag(a.pins_mm) @ a.axes.T
    record = {
        "move": job.moves,
        "dx_mm": round(a.dx_mm, 3),
        "dy_mm": round(a.dy_mm, 3),
        "rotation_deg": round(a.rotation_deg, 3),
        "constrained": list(a.constrained),
        "pinned": list(a.pinned),
        "info_mm": [[round(float(v), 2) for v in row] for row in J],
        "centre_xy": [round(v, 2) for v in a.centre_xy],
        "turn_pin_mm3": round(a.turn_pin_mm3),
        "score": round(a.score, 3),
    }
    job.alignments.append(record)
    past = _past(job, a.dx_mm, a.dy_mm, a.rotation_deg)
    cand = job.candidate
    if not past:
        if cand is None or _says_about(record, cand, MIN_EDGE_MM):
            job.candidate, job.over_limit = None, 0
            job.agreed.append(record)
        return False
    if cand is not None:
        agrees = (
            np.hypot(cand["dx_mm"] - a.dx_mm, cand["dy_mm"] - a.dy_mm) < 0.7
            and abs(cand["rotation_deg"] - a.rotation_deg) < 0.7
        )
    else:
        agrees = False
    if agrees:
        job.over_limit += 1
        job.streak.append(record)
    else:
        # past a limit, not (yet) confirmed: the candidate of a shift, first seen now
        job.candidate, job.over_limit, job.streak = record, 1, [record]
    if job.over_limit < 2:
        return False
    # past a limit twice running, the two estimates agreeing: the bed has moved, not a bad view
    seen = {
        "dx_mm": float(np.mean([r["dx_mm"] for r in job.streak])),
        "dy_mm": float(np.mean([r["dy_mm"] for r in job.streak])),
        "rotation_deg": float(np.mean([r["rotation_deg"] for r in job.streak])),
        "centre_xy": job.streak[-1]["centre_xy"],
    }
    detected_at = job.streak[0]["move"]
    after = _happened_after(job, seen, detected_at)
    job.shifts.append({**seen, "detected_at_move": detected_at, "happened_after_move": after, "move": job.moves})
    if lim.action == "abort":
        job.action = "abort"
        ctx.event("misaligned", action="abort", detected_at_move=detected_at, happened_after_move=after, **record)
        off = float(np.hypot(seen["dx_mm"], seen["dy_mm"]))
        raise RoutineError(
            f"the print is misaligned: it is seen {off:.1f} mm ({seen['dx_mm']:+.1f}, {seen['dy_mm']:+.1f}) and "
            f"{seen['rotation_deg']:+.1f} deg from the plan (limits {lim.max_offset_mm} mm, {lim.max_rotation_deg} "
            f"deg), first at move {detected_at}, the bed moving after move {after}, seen again at move {job.moves}: "
            "check that the bed and the print are fixed, then resume or restart"
        )
    _correct(job, seen, after)
    job.corrected_at_move = job.moves
    job.action = "correct"
    job.candidate, job.over_limit, job.streak = None, 0, []
    ctx.event("misaligned", action="correct", detected_at_move=detected_at, happened_after_move=after, **record)
    return True


def _happened_after(job: PrintJob, seen: dict, detected_at: int) -> int:
    """The last check before ``detected_at`` that pinned the shift's direction and agreed with the plan: the bed
    moved after it (0: before any check could tell)."""
    for r in reversed(job.agreed):
        if r["move"] < detected_at and _says_about(r, seen, MIN_EDGE_MM):
            return int(r["move"])
    return max(job.reference_from_move, 0)


def _correct(job: PrintJob, seen: dict, after: int) -> None:
    """The bed (and the print on it) has moved by ``seen`` (an offset of the material at ``centre_xy`` and a turn
    about it): move the bed frame the controller uses, so the rest is printed where the material laid before
    the move now lies."""
    th = np.radians(seen["rotation_deg"])
    c, s = np.cos(th), np.sin(th)
    R = np.array([[c, -s], [s, c]])
    centre = np.asarray(seen["centre_xy"], float)
    t = centre + np.array([seen["dx_mm"], seen["dy_mm"]]) - R @ centre
    T = make_pose(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), [t[0], t[1], 0.0])
    job.T_base_bed = job.T_base_bed @ T
    job.dmap.T_base_bed = job.T_base_bed
    job.corrected_T = job.corrected_T @ T
    # the map was fused in the old frame: move what it holds into the new one
    job.dmap.transform_cells(invert(T))
    job.pre_existing = job.dmap.transform_array(job.pre_existing, invert(T))
    # the alignment reference holds what lies where it was planned in the new frame: what was laid before the
    # bed moved, and what is printed from now on; what was laid in between (after ``after``) lies off the plan
    # and is left out, so as not to be taken for a new shift
    grid, w = job.dmap.grid, job.task.bead_width_mm
    before = [(p, q) for p, q, _li, mv in job.printed if mv <= after]
    job.planned = capsules(grid, before, w, end_mm=w / 2 - END_SHORT_MM)
    between = [(p, q) for p, q, _li, mv in job.printed if mv > after]
    if between:
        job.off_plan |= rasterise(grid, between, w + 2.0 * float(np.hypot(t[0], t[1])) + 2.0) > 0
    job.reference_from_move = job.moves
    job.recent = []


def alignment_report(job: PrintJob) -> dict:
    """What the alignment check measured, for the summary: the bed's offset from the plan (what was corrected,
    or the shift that stopped the print, or the offset seen most consistently below the limits), the turn,
    the action taken, the checks made, the move a shift was first seen at and the move it happened after
    (null where none was seen), and what was corrected (dx, dy mm, deg)."""
    T = job.corrected_T
    corrected = [float(T[0, 3]), float(T[1, 3]), float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))]
    shift = job.shifts[-1] if job.shifts else None
    if job.action == "abort" and shift is not None:
        dx, dy, rot = shift["dx_mm"], shift["dy_mm"], shift["rotation_deg"]
    elif job.action == "correct":
        # the shift corrected, and whatever is still seen on top of it
        dx, dy, rot = corrected
        res = _consistent_offset(job.alignments, job.corrected_at_move or 0)
        if res is not None:
            dx, dy, rot = dx + res[0], dy + res[1], rot + res[2]
    else:
        res = _consistent_offset(job.alignments, 0)
        dx, dy, rot = res if res is not None else (0.0, 0.0, 0.0)
    below = _sub_limit_shift(job) if job.action == "none" else None
    first = shift if shift is not None else below
    return {
        "offset_mm": round(float(np.hypot(dx, dy)), 3),
        "offset_xy_mm": [round(float(dx), 3), round(float(dy), 3)],
        "rotation_deg": round(float(rot), 3),
        "action": job.action,
        "checks": len(job.alignments),
        "detected_at_move": first["detected_at_move"] if first is not None else None,
        "happened_after_move": first["happened_after_move"] if first is not None else None,
        "corrected": [round(v, 3) for v in corrected] if job.action == "correct" else None,
    }


def _consistent_offset(records: list[dict], after_move: int, run: int = 3) -> tuple[float, float, float] | None:
    """The offset seen by the most checks (after move ``after_move``) of the runs of ``run`` or more checks in a
    row that pin both directions and agree within 0.5 mm: the median of each run, the largest in size taken
    when one is off zero by more than the noise (0.5 mm); ``None`` when no check pinned both directions."""
    both = [r for r in records if r["move"] > after_move and all(r["pinned"])]
    if not both:
        return None
    runs, cur = [], [both[0]]
    for r in both[1:]:
        if np.hypot(r["dx_mm"] - cur[-1]["dx_mm"], r["dy_mm"] - cur[-1]["dy_mm"]) < 0.5:
            cur.append(r)
        else:
            runs.append(cur)
            cur = [r]
    runs.append(cur)

    def med(rs):
        return tuple(float(np.median([r[k] for r in rs])) for k in ("dx_mm", "dy_mm", "rotation_deg"))

    off = [med(rs) for rs in runs if len(rs) >= run and np.hypot(*med(rs)[:2]) > 0.5]
    if off:
        return max(off, key=lambda m: np.hypot(m[0], m[1]))
    return med(both)


def _sub_limit_shift(job: PrintJob) -> dict | None:
    """A shift below the limits, seen consistently (:func:`_consistent_offset` off zero): the first check of the
    run that saw it, and the last agreeing check before."""
    res = _consistent_offset(job.alignments, 0)
    if res is None or np.hypot(res[0], res[1]) <= 0.5:
        return None
    near = [r for r in job.alignments if all(r["pinned"]) and np.hypot(r["dx_mm"] - res[0], r["dy_mm"] - res[1]) < 0.5]
    first = near[0]["move"]
    seen = {"dx_mm": res[0], "dy_mm": res[1], "rotation_deg": res[2]}
    before = [
        r["move"]
        for r in job.alignments
        if r["move"] < first and np.hypot(r["dx_mm"], r["dy_mm"]) < 0.3 and _says_about(r, seen, MIN_EDGE_MM)
    ]
    return {"detected_at_move": first, "happened_after_move": before[-1] if before else 0}


def _capture_and_fuse(ctx: RunContext, job: PrintJob) -> None:
    frame = ctx.capture(f"print_{job.moves:04d}")
    ctx.keep(f"print_{job.moves:04d}", frame, decision=False)
    job.dmap.fuse_image(frame.color, frame.K, frame.T_base_cam, _segment_params(job.task))
    # the pre-existing material is not part of this print: keep its cells out of the map
    job.dmap.logodds[job.pre_existing] = 0.0


def _move(ctx: RunContext, job: PrintJob, q: np.ndarray, yaw: float, extrude: bool, line: int) -> None:
    task = job.task
    here = ctx.robot.tcp_pose()
    target = _tcp(job.T_base_bed, q, yaw)
    length = float(np.linalg.norm(target[:3, 3] - here[:3, 3]))
    if extrude and length > 0:
        e = task.flow * length
        ctx.extruder.feed(e, task.flow * task.speed_mm_s)
        job.extruded_mm += e
        job.path_mm += length
    ctx.robot.move_linear(target, task.speed_mm_s, tool=ctx.progress.active_tool)
    job.moves += 1


def _new_job(ctx: RunContext, task: PrintTask) -> PrintJob:
    """The job of ``task``: its toolpath, and a deposit map of the bed that knows nothing yet."""
    bed = ctx.profile.bed
    T_bed = pose_from_xyzrpy(bed.pose)
    grid = GridSpec((0.0, 0.0), tuple(bed.size), task.map.cell_mm)
    dmap = DepositMap(grid, T_base_bed=T_bed, p_hit=task.map.p_hit, p_miss=task.map.p_miss, clamp=task.map.clamp)
    polylines = toolpath_of(task, ctx.loaded.recipe_path)
    return PrintJob(task, polylines, dmap, T_bed, np.zeros(grid.shape, bool), np.zeros(grid.shape, np.float32))


def _heat(ctx: RunContext, task: PrintTask) -> None:
    """Heat the nozzle to the task's temperature, waiting for it."""
    reports = []
    ctx.extruder.set_temperature(task.nozzle_temperature_c, wait=True, progress=lambda c, t: reports.append(c))
    ctx.event("heated", target_c=task.nozzle_temperature_c, reports=len(reports))


def _press_crossings(
    ctx: RunContext, job: PrintJob, p: np.ndarray, q: np.ndarray, seg: np.ndarray, yaw: float, li: int
) -> np.ndarray:
    """At each planned crossing of the move p -> q (along ``seg``) with an earlier line: move (extruding) to
    the crossing as the map sees it, and press there. Returns where the nozzle is: p, or the last crossing."""
    task = job.task
    for _dist, c, other in _crossings_on(job, p, q):
        u = seg[:2] / np.linalg.norm(seg[:2])
        cross = Crossing((float(c[0]), float(c[1])), other, (float(u[0]), float(u[1])))
        seen, in_view = find_crossing(job.dmap, c, seg)
        cross.in_view = in_view
        if seen is not None:
            cross.observed = (float(seen[0]), float(seen[1]))
        at = seen if seen is not None else c
        # move (extruding) to the crossing as seen, press, go on
        stop = np.array([at[0], at[1], p[2] + (q[2] - p[2]) * 0.5])
        if np.dot(stop[:2] - p[:2], seg[:2]) > 0 and np.dot(q[:2] - stop[:2], seg[:2]) > 0:
            _move(ctx, job, stop, yaw, True, li)
            p = stop
        if task.press_depth_mm > 0:
            down = _tcp(job.T_base_bed, p - [0.0, 0.0, task.press_depth_mm], yaw)
            ctx.approach(down)
            ctx.approach(_tcp(job.T_base_bed, p, yaw))
            cross.pressed_at = (float(p[0]), float(p[1]))
        job.crossings.append(cross)
    return p


def _print_move(
    ctx: RunContext, job: PrintJob, p: np.ndarray, q: np.ndarray, seg: np.ndarray, yaw: float, li: int
) -> None:
    """One move p -> q of line ``li`` (along ``seg``): press at its crossings, print it, fuse the newest image
    into the map, check the alignment (after a correction, go on from where q really is)."""
    task = job.task
    grid = job.dmap.grid
    p = _press_crossings(ctx, job, p, q, seg, yaw, li)
    _move(ctx, job, q, yaw, True, li)
    job.printed.append((p.copy(), q.copy(), li, job.moves))
    newest = capsules(grid, [(p, q)], task.bead_width_mm, end_mm=task.bead_width_mm / 2 - END_SHORT_MM)
    # the prediction step of the Bayes filter: material was just laid here, so what the map knew
    # of these cells (free, seen before the nozzle came) no longer holds; they start again at 0.5
    wide = rasterise(grid, [(p, q)], task.bead_width_mm + 2.0) > 0
    job.dmap.logodds[wide] = np.maximum(job.dmap.logodds[wide], 0.0)
    _capture_and_fuse(ctx, job)
    # the older material is registered apart from the beads laid over the last RECENT_MM of path: a bed that
    # moved before them shows in the older material alone (they lie where they were planned, whatever happened
    # before), and they must not outvote it
    job.recent.append((float(np.linalg.norm(q[:2] - p[:2])), wide))
    while len(job.recent) > 1 and sum(length for length, _ in job.recent[1:]) >= RECENT_MM:
        job.recent.pop(0)
    unseen = job.off_plan.copy()
    for _length, band in job.recent:
        unseen |= band
    corrected = _check_alignment(ctx, job, unseen)
    if not corrected:
        job.planned = np.maximum(job.planned, newest)
    if corrected:
        # the bed frame moved: lift, go to where this point really is now, and carry on from there
        lift = np.array([0.0, 0.0, 2.0])
        ctx.approach(ctx.robot.tcp_pose() @ make_pose(np.eye(3), -lift))
        ctx.approach(_tcp(job.T_base_bed, q + lift, yaw))
        ctx.approach(_tcp(job.T_base_bed, q, yaw))


def _print_line(ctx: RunContext, job: PrintJob, li: int, line: np.ndarray, yaw: float) -> float:
    """Print polyline ``li``: travel above its start, approach, print it move by move (each at most
    ``move_mm``), wait for the extruder, lift. Returns the tool's yaw at its end."""
    task = job.task
    first_dir = line[1] - line[0]
    yaw = _tool_yaw(ctx, first_dir, job.T_base_bed, yaw)
    above = line[0] + [0.0, 0.0, task.travel_height_mm]
    ctx.travel(_tcp(job.T_base_bed, above, yaw))
    ctx.approach(_tcp(job.T_base_bed, line[0], yaw))
    first_move, first_cross, first_check = job.moves, len(job.crossings), len(job.alignments)
    for k in range(len(line) - 1):
        a, b = line[k], line[k + 1]
        seg = b - a
        length = float(np.linalg.norm(seg[:2]))
        yaw = _tool_yaw(ctx, seg, job.T_base_bed, yaw)
        n = max(1, int(np.ceil(length / task.move_mm)))
        for m in range(n):
            _print_move(ctx, job, a + seg * (m / n), a + seg * ((m + 1) / n), seg, yaw, li)
    ctx.extruder.wait_idle()
    ctx.travel(_tcp(job.T_base_bed, line[-1] + [0.0, 0.0, task.travel_height_mm], yaw))
    ctx.event(
        "line_printed",
        line=li,
        moves=job.moves,
        extruded_mm=round(job.extruded_mm, 1),
        **_line_record(job, li, first_move, first_cross, first_check),
    )
    return yaw


def _line_record(job: PrintJob, li: int, first_move: int, first_cross: int, first_check: int) -> dict:
    """What a line laid, for the event log's reader (the recording): its beads in the base frame, its crossings
    (planned and seen, base frame) and the alignment checks made while it was printed."""

    def base(xy, z=0.0):
        return [round(float(v), 2) for v in (job.T_base_bed @ np.array([xy[0], xy[1], z, 1.0]))[:3]]

    beads = [
        [base(p[:2], p[2]), base(q[:2], q[2])] for p, q, line, move in job.printed if line == li and move > first_move
    ]
    z = float(job.polylines[li][0][2])
    crossings = [
        {"planned": base(c.planned, z), "observed": None if c.observed is None else base(c.observed, z)}
        for c in job.crossings[first_cross:]
    ]
    checks = [{k: r[k] for k in ("move", "dx_mm", "dy_mm", "rotation_deg")} for r in job.alignments[first_check:]]
    return {"extruded": beads, "crossings": crossings, "checks": checks}


def run(ctx: RunContext) -> Trigger:
    """Heat, survey, print every line (saving the map at each new layer), and mark the task printed."""
    task = ctx.task()
    assert isinstance(task, PrintTask)
    if ctx.extruder is None:
        raise RoutineError("a print task needs an extruder, and the cell has none connected")
    job = _new_job(ctx, task)
    ctx.print_job = job
    z_cam = abs(float(ctx.T_tcp_cam()[2, 3]))  # the camera's height above the nozzle tip
    _heat(ctx, task)
    if task.map.survey:
        _survey(ctx, job, z_cam + job.polylines[0][0, 2])
    layer_z = job.polylines[0][0, 2]
    yaw = float(np.degrees(np.arctan2(ctx.robot.tcp_pose()[1, 0], ctx.robot.tcp_pose()[0, 0])))
    for li, line in enumerate(job.polylines):
        if abs(line[0, 2] - layer_z) > 1e-6:
            if ctx.save_map is not None:
                ctx.save_map(job.dmap, f"layer_{layer_z:.2f}")
            layer_z = line[0, 2]
        yaw = _print_line(ctx, job, li, line, yaw)
    ctx.extruder.wait_idle()
    job.z_cam = z_cam + job.polylines[-1][-1, 2]
    ctx.event("printed", moves=job.moves, extruded_mm=round(job.extruded_mm, 1), path_mm=round(job.path_mm, 1))
    save_job(ctx, job)  # before the print counts as done: a run stopped before its Inspect inspects from it
    ctx.progress.printed_tasks.append(ctx.progress.task)
    return Trigger.PRINTED


def job_file(task: int) -> str:
    """Where in the run folder a finished print's state is kept (:func:`save_job`)."""
    return f"print/task{task}.npz"


def _plain(v: Any) -> Any:
    """``v`` with numpy's scalars and arrays as JSON's numbers, booleans and lists."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in v]
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    return v


def save_job(ctx: RunContext, job: PrintJob) -> None:
    """Keep a finished print's state in the run (:func:`job_file`, written whole and synced): the map, what was
    there before, the bed frame as corrected, the crossings and the alignment checks, which is what its
    Inspect and the summary need. A run stopped after the print and before its inspection was reported is
    resumed from it (:func:`restore_job`): the bead is on the bed, only the inspection is still to do."""
    if ctx.artifact_path is None:
        return
    path = Path(ctx.artifact_path(job_file(ctx.progress.task)))
    state = {
        "moves": job.moves,
        "extruded_mm": job.extruded_mm,
        "path_mm": job.path_mm,
        "action": job.action,
        "z_cam": job.z_cam,
        "images": job.dmap.images,
        "crossings": [c.__dict__ for c in job.crossings],
        "alignments": job.alignments,
        "shifts": job.shifts,
        "corrected_at_move": job.corrected_at_move,
    }
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as f:
        np.savez(
            f,
            logodds=job.dmap.logodds,
            pre_existing=job.pre_existing,
            T_base_bed=job.T_base_bed,
            corrected_T=job.corrected_T,
            state=np.array(json.dumps(_plain(state))),
        )
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def restore_job(ctx: RunContext, task: PrintTask, path: Path) -> PrintJob:
    """The finished print's state :func:`save_job` kept at ``path``; ``RoutineError`` naming the file when it
    is not one (unreadable, another print's, damaged)."""
    job = _new_job(ctx, task)
    shape = job.dmap.grid.shape
    try:
        with np.load(path, allow_pickle=False) as z:
            logodds, pre, T_bed, T_cor = z["logodds"], z["pre_existing"], z["T_base_bed"], z["corrected_T"]
            state = json.loads(str(z["state"]))
        ok = logodds.shape == shape and pre.shape == shape and pre.dtype == bool
        ok = ok and T_bed.shape == (4, 4) and T_cor.shape == (4, 4) and bool(np.isfinite(logodds).all())
        if not ok:
            raise ValueError("not the map of this print's bed")
        crossings = [
            Crossing(
                planned=tuple(c["planned"]),
                line=int(c["line"]),
                direction=tuple(c["direction"]),
                in_view=bool(c["in_view"]),
                observed=None if c["observed"] is None else tuple(c["observed"]),
                pressed_at=None if c["pressed_at"] is None else tuple(c["pressed_at"]),
            )
            for c in state["crossings"]
        ]
        job.dmap.logodds[...] = logodds
        job.dmap.images = int(state["images"])
        job.pre_existing = pre.copy()
        job.T_base_bed = T_bed.astype(float)
        job.dmap.T_base_bed = job.T_base_bed
        job.corrected_T = T_cor.astype(float)
        job.crossings = crossings
        job.alignments, job.shifts = list(state["alignments"]), list(state["shifts"])
        job.moves, job.extruded_mm = int(state["moves"]), float(state["extruded_mm"])
        job.path_mm = float(state["path_mm"])
        job.action, job.z_cam = str(state["action"]), float(state["z_cam"])
        job.corrected_at_move = state["corrected_at_move"]
    except (OSError, EOFError, ValueError, KeyError, TypeError, zipfile.BadZipFile) as exc:
        raise RoutineError(f"{path}: the finished print's state cannot be read ({type(exc).__name__}: {exc})") from None
    return job
