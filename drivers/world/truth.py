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

from drivers.world.bed import PrintBed
from drivers.world.tape import SimTape
from drivers.world.textile import TextileScene
from drivers.world.world import SimWorld
from recipes.loader import LoadedRecipe
from recipes.schema import TapeInspectTask
from vision.deposit_map import DepositMap
from vision.poses import axis_angle_difference_deg, pose_from_xyzrpy, yaw_deg
from vision.print_quality import confusion
from vision.segments import intersect, nearest_on_segment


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
    """Each placed part's true pose against its planned pose; targets left empty or filled twice."""
    mats = {m.name: m for m in loaded.materials}
    parts = [world.scene.boxes[i] for i in world.parts() if i != world.attached]
    errors, yaws, double, missing = [], [], [], []
    planned_targets: list[tuple[str, list[float], str]] = [
        (p.material, p.planned, f"{p.task}:{p.target}") for p in placements
    ]
    for ti, task in enumerate(loaded.recipe.tasks):
        if task.kind == "pick_place" and task.targets is not None:
            done = {p.target for p in placements if p.task == ti}
            for k in range(len(task.targets)):
                if k not in done:
                    missing.append(f"{ti}:{k}")
    # each part lying in the footprint of a placement's target is the target's whose position it is nearest
    # in 3D, at any height: a part lying on a part makes its target doubled, wherever it came to rest
    targets = [(mats[material], pose_from_xyzrpy(planned), label) for material, planned, label in planned_targets]
    owned: list[list] = [[] for _ in targets]
    for b in parts:
        best, best_d = None, np.inf
        for k, (m, T, _) in enumerate(targets):
            if np.linalg.norm(b.T_base_box[:2, 3] - T[:2, 3]) >= m.width_mm / 2:
                continue
            d = float(np.linalg.norm(b.T_base_box[:3, 3] - T[:3, 3]))
            if d < best_d:
                best, best_d = k, d
        if best is not None:
            owned[best].append((best_d, b))
    for (_, T, label), near in zip(targets, owned, strict=True):
        if not near:
            missing.append(label)
            continue
        if len(near) > 1:
            double.append(label)
        d, b = min(near, key=lambda x: x[0])
        errors.append(d)
        yaws.append(float(axis_angle_difference_deg(yaw_deg(b.T_base_box), yaw_deg(T))))

    def stats(v):
        return (
            {"mean": round(float(np.mean(v)), 4), "max": round(float(np.max(v)), 4)}
            if v
            else {"mean": None, "max": None}
        )

    return {
        "placement_error_mm": stats(errors),
        "yaw_error_deg": stats(yaws),
        "double_placed": double,
        "missing": missing,
        "parts_scored": len(errors),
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
