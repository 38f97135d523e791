"""Scoring a dry run against the simulated world's ground truth: where the parts really are, what the print
really laid, what the tapes and textiles really are. Only the sim knows; the controller never sees this.

The inputs are the controller's own results as plain data (placements as they were planned, a deposit map
and the crossings it found, tape windows, fibre elements): nothing of the states.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Protocol

import numpy as np
from scipy.optimize import linear_sum_assignment

from drivers.world.bed import PrintBed
from drivers.world.tape import SimTape
from drivers.world.textile import TextileScene
from drivers.world.world import SimWorld
from recipes.loader import LoadedRecipe
from recipes.schema import TapeInspectTask
from vision.deposit_map import DepositMap
from vision.poses import axis_angle_difference_deg, pose_from_xyzrpy, transform_points, yaw_deg
from vision.print_quality import confusion
from vision.segments import intersect, nearest_on_segment

#: The cost of giving a part to a target it cannot be (outside its footprint, another material): never chosen.
_UNASSIGNABLE = 1e12


class PlannedPart(Protocol):
    """A part the controller placed, as it planned it: task and target, material, bottom-face pose."""

    task: int
    target: int
    material: str
    planned: list[float]


class SeenCrossing(Protocol):
    """A planned crossing of the path with an earlier line (bed frame), and where the map showed it."""

    planned: tuple[float, float]
    direction: tuple[float, float]
    observed: tuple[float, float] | None


def sim_truth(world: SimWorld, loaded: LoadedRecipe, placements: Sequence[PlannedPart]) -> dict:
    """Each placed part's true pose against its planned pose, in 3D; targets left empty or filled twice, parts
    resting below (fallen into a gap) or above their targets, tilted, and parts released into parts.

    Parts are given to the targets placed (one part each, of the target's material, lying in the target's
    footprint: its centre within half the material's width of the target's in x-y, at any height) so the
    parts' total 3D distance to their targets is least; a target no part is given to is ``missing``, one with
    more parts of its material in its footprint than were given to any target ``double_placed`` (a part lying
    on a part). A part given to its target whose top face lies more than the placement tolerance
    (:meth:`~recipes.loader.LoadedRecipe.place_tolerance`) below the plan is ``low`` (it fell into a gap, or
    tipped), above it ``high`` (it rests on something it was placed into); one tilted more than the tolerance,
    ``tilted``. ``collisions`` counts the releases of a part into another (``collided``: which into which, how
    deep), from the world's record.
    """
    mats = {m.name: m for m in loaded.materials}
    parts = [world.scene.boxes[i] for i in world.parts() if i != world.attached]
    missing: list[str] = []
    for ti, task in enumerate(loaded.recipe.tasks):
        if task.kind == "pick_place" and task.targets is not None:
            done = {p.target for p in placements if p.task == ti}
            missing += [f"{ti}:{k}" for k in range(len(task.targets)) if k not in done]
    targets = [(mats[p.material], pose_from_xyzrpy(p.planned), f"{p.task}:{p.target}", p) for p in placements]
    # which part may be which target's, and at what 3D distance
    cost = np.full((len(parts), len(targets)), np.inf)
    for a, b in enumerate(parts):
        for k, (m, T, _, _) in enumerate(targets):
            if b.material == m.name and np.linalg.norm(b.T_base_box[:2, 3] - T[:2, 3]) < m.width_mm / 2:
                cost[a, k] = float(np.linalg.norm(b.T_base_box[:3, 3] - T[:3, 3]))
    given: dict[int, int] = {}
    if cost.size and np.isfinite(cost).any():
        rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, _UNASSIGNABLE))
        given = {int(k): int(a) for a, k in zip(rows, cols, strict=True) if np.isfinite(cost[a, k])}
    taken = set(given.values())
    errors, yaws, dzs, tilts, double, low, high, tilted, scored = [], [], [], [], [], [], [], [], []
    for k, (m, T, label, placement) in enumerate(targets):
        if k not in given:
            missing.append(label)
            continue
        if any(np.isfinite(cost[a, k]) and a not in taken for a in range(len(parts))):
            double.append(label)
        b = parts[given[k]]
        mm, deg = loaded.place_tolerance(placement.task, placement.material)
        planned_top = transform_points(T, [0.0, 0.0, m.thickness_mm])
        dz = float(b.top_center()[2] - planned_top[2])
        tilt = float(np.degrees(np.arccos(np.clip(b.T_base_box[:3, 2] @ T[:3, 2], -1.0, 1.0))))
        errors.append(float(cost[given[k], k]))
        yaws.append(float(axis_angle_difference_deg(yaw_deg(b.T_base_box), yaw_deg(T))))
        dzs.append(abs(dz))
        tilts.append(tilt)
        if dz < -mm:
            low.append({"target": label, "below_mm": round(-dz, 3)})
        elif dz > mm:
            high.append({"target": label, "above_mm": round(dz, 3)})
        if tilt > deg:
            tilted.append({"target": label, "tilt_deg": round(tilt, 3)})
        scored.append(
            {
                "target": label,
                "part": b.name,
                "error_mm": round(errors[-1], 4),
                "height_error_mm": round(dz, 4),
                "tilt_deg": round(tilt, 4),
            }
        )

    def stats(v):
        return (
            {"mean": round(float(np.mean(v)), 4), "max": round(float(np.max(v)), 4)}
            if v
            else {"mean": None, "max": None}
        )

    return {
        "placement_error_mm": stats(errors),
        "yaw_error_deg": stats(yaws),
        "height_error_mm": stats(dzs),
        "tilt_deg": stats(tilts),
        "double_placed": double,
        "missing": missing,
        "low": low,
        "high": high,
        "tilted": tilted,
        "collisions": len(world.collisions),
        "collided": [
            {"part": c.part, "into": c.other, "depth_mm": round(c.depth_mm, 3), "time_s": round(c.time_s, 3)}
            for c in world.collisions
        ],
        "parts_scored": len(errors),
        "parts": scored,
    }


def print_truth(
    bed: PrintBed,
    dmap: DepositMap,
    crossings: Sequence[SeenCrossing],
    polylines: Sequence[np.ndarray],
    corrected_at_move: int | None = None,
) -> dict:
    """A print's map against the sim's truth over the observed cells (pre-existing material excluded from the
    print, so a leftover strand the map took for print is a false positive), the true mean line width, how
    many crossings the map found within 1 mm of where the earlier line really is, and, when the bed frame was
    corrected after move ``corrected_at_move``, how far the beads laid since are from the planned toolpath."""
    truth = bed.truth_on_grid(dmap.grid.origin_mm, dmap.grid.cell_mm, dmap.grid.shape, dmap.T_base_bed) >= 0.5
    scored = dmap.observed()
    predicted = dmap.probability() > 0.5
    within = 0
    errors = []
    for c in crossings:
        if c.observed is None:
            continue
        true = _true_crossing(bed, c)
        if true is None:
            continue
        err = float(np.hypot(c.observed[0] - true[0], c.observed[1] - true[1]))
        errors.append(err)
        within += err <= 1.0
    after = None
    if corrected_at_move is not None:
        after = _placement_error(bed, polylines, corrected_at_move)
    return {
        "map": confusion(predicted, truth, scored),
        "after_correction_error_mm": after,
        "line_width_mm_mean": round(bed.mean_width_mm(), 4),
        "found_within_1mm": within,
        "crossing_error_mm": {"mean": round(float(np.mean(errors)), 4), "max": round(float(np.max(errors)), 4)}
        if errors
        else None,
    }


def _true_crossing(bed: PrintBed, c: SeenCrossing) -> tuple[float, float] | None:
    """Where an earlier bead really crosses the path through the planned crossing (bed frame): the nearest
    intersection of that path with a deposited bead that runs across it."""
    p = np.array(c.planned)
    u = np.array(c.direction)
    best = None
    for b in bed.beads:
        r, s = np.array(b.p0), np.array(b.p1)
        d = s - r
        L = float(np.linalg.norm(d))
        tw = intersect(p, u, r, d, min_cross=0.5 * L) if L >= 1e-9 else None  # parallel-ish: the path, a neighbour
        if tw is None:
            continue
        t, w = tw
        if -0.05 <= w <= 1.05 and abs(t) < 5.0 and (best is None or abs(t) < abs(best[0])):
            best = (t, p + t * u)
    return None if best is None else (float(best[1][0]), float(best[1][1]))


def _placement_error(bed: PrintBed, polylines: Sequence[np.ndarray], after_move: int) -> dict | None:
    """How far the beads laid after ``after_move`` are from the planned toolpath, on the real bed (mm)."""
    segs = [(a[:2], b[:2]) for line in polylines for a, b in itertools.pairwise(line)]
    errs = []
    for b in bed.beads:
        if b.move <= after_move:
            continue
        m = (np.array(b.p0) + np.array(b.p1)) / 2.0
        d = min(nearest_on_segment(m, p, q)[1] for p, q in segs)
        errs.append(d)
    if not errs:
        return None
    return {"mean": round(float(np.mean(errs)), 4), "max": round(float(np.max(errs)), 4), "beads": len(errs)}


def inspection_truth(world: SimWorld, loaded: LoadedRecipe, results: dict) -> dict:
    """Each inspection against the sim's truth: a tape's width, thickness and lateral offset per window and
    where its defects are; a preform's fibre angles on the elements ranked good."""
    out = {}
    tape_k = 0
    for i, task in enumerate(loaded.recipe.tasks):
        if task.kind != "inspect":
            continue
        if task.inspect == "tape":
            tape = world.tapes[tape_k] if tape_k < len(world.tapes) else None
            tape_k += 1
            if tape is not None and i in results:
                out[str(i)] = tape_truth(tape, task, results[i])
        elif i in results and world.textile is not None:
            out[str(i)] = fibre_truth(world.textile, results[i])
    return out


def tape_truth(tape: SimTape, task: TapeInspectTask, result: dict) -> dict:
    """Each window's width, thickness and lateral offset against the sim tape's over the same stretch (the
    true width and centre offset averaged over the profiles, the nominal thickness), and every injected
    defect: found when a defect of a matching kind was reported within 5 mm of its stretch."""
    windows, rec = result["windows"], result["recording"]
    werr, terr, lerr = [], [], []
    for w, sl in zip(windows, result["slices"], strict=True):
        if w["width_mm"] is None:
            continue
        with np.errstate(invalid="ignore"):
            c = np.nanmean(rec.points[sl], axis=1)  # each profile's mean point: where it crosses the tape
        c = c[np.all(np.isfinite(c), axis=1)]
        s, _ = tape.along(c[:, 0], c[:, 1])
        on = s[(s >= 0) & (s <= tape.length_mm)]
        werr.append(abs(w["width_mm"] - float(np.mean(tape.width_at(on)))))
        terr.append(abs(w["thickness_mm"] - task.thickness_mm))
        if w["lateral_offset_mm"] is not None:
            lerr.append(abs(w["lateral_offset_mm"] - float(np.mean(tape.centre_offset_at(on)))))
    reported = [d for w in windows for d in w["defects"]]
    like = {
        "gap": ("gap", "segmentation_failed"),
        "in_plane_buckle": ("in_plane_buckle",),
        "out_of_plane_buckle": ("out_of_plane_buckle",),
        "doubled": ("doubled", "out_of_plane_buckle"),
    }
    defects = []
    for d in tape.defect_truth():
        near = [
            float(np.hypot(r["x"] - d["x"], r["y"] - d["y"]))
            for r in reported
            if r["kind"] in like[d["kind"]] and r["x"] is not None and np.isfinite(r["x"])
        ]
        half = (d["s1_mm"] - d["s0_mm"]) / 2.0
        found = bool(near) and min(near) <= half + 5.0
        defects.append(
            {
                "kind": d["kind"],
                "x": round(d["x"], 2),
                "y": round(d["y"], 2),
                "found": found,
                "distance_mm": round(min(near), 2) if near else None,
            }
        )

    def worst(v):
        return round(float(max(v)) * 1000.0, 2) if v else None

    return {
        "windows_measured": len(werr),
        "width_error_um_max": worst(werr),
        "thickness_error_um_max": worst(terr),
        "lateral_error_um_max": worst(lerr),
        "defects": defects,
        "defects_found": sum(d["found"] for d in defects),
    }


def fibre_truth(textile: TextileScene, result, with_errors: bool = False) -> dict:
    """A fibre inspection against the sim's known orientation field, on the elements ranked good: how many
    show the true number of systems, and the error of each measured angle against the nearest true one
    (every error as ``errors`` too, ``with_errors``: the benchmark pools them over its cases)."""
    good = [r for r in result.results if r.rank == "good"]
    _, truth = textile.true_field(np.array([r.centre for r in good])) if good else (None, [])
    errors, right, scored = [], 0, 0
    for r, a in zip(good, truth, strict=True):
        a = a[np.isfinite(a)]
        if not len(a):
            continue  # the element's centre is off the part (its edge)
        scored += 1
        if r.n_systems != len(a):
            continue
        right += 1
        errors += [float(np.min(np.abs(axis_angle_difference_deg(m, a)))) for m in r.angles_deg]
    out = {
        "good": len(good),
        "scored": scored,
        "systems_right": right,
        "systems_right_fraction": round(right / scored, 4) if scored else None,
        "angle_error_deg": {
            "mean": round(float(np.mean(errors)), 4),
            "p95": round(float(np.percentile(errors, 95)), 4),
            "max": round(float(np.max(errors)), 4),
        }
        if errors
        else None,
    }
    if with_errors:
        out["errors"] = errors
    return out
