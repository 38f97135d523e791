"""Inspect a print: a last survey, line width along the path, crossings seen and found, map coverage and
alignment, reported for the summary (``ctx.print_report``)."""

from __future__ import annotations

import itertools

import numpy as np

from states.context import RoutineError, RunContext
from states.print_ import alignment_report, job_file, restore_job, survey
from states.triggers import Trigger
from vision.print_quality import line_width_mm


def run(ctx: RunContext) -> Trigger:
    job = ctx.print_job
    if job is None:  # a resumed run, stopped after the print and before this: the print's state as it was kept
        if ctx.artifact_path is None:
            raise RoutineError("the print's state was not kept: its inspection cannot be made")
        task = ctx.task()
        job = ctx.print_job = restore_job(ctx, task, ctx.artifact_path(job_file(ctx.progress.task)))
        ctx.event("print_restored", moves=job.moves, crossings=len(job.crossings), checks=len(job.alignments))
    task = job.task
    # a last look at the whole print from above: the map then holds what was deposited everywhere,
    # including what the camera, looking ahead of the nozzle, saw only before it was printed
    looks = survey(ctx, job, job.dmap, job.z_cam, "inspect_print")
    job.dmap.logodds[job.pre_existing] = 0.0
    if ctx.save_map is not None:
        ctx.save_map(job.dmap, "final")
    widths: list[float] = []
    for line in job.polylines:
        for a, b in itertools.pairwise(line):
            widths += line_width_mm(job.dmap, a, b)
    pts = np.vstack(job.polylines)[:, :2]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    ij0 = np.clip(job.dmap.grid.cell_of(lo[None])[0].astype(int), 0, None)
    ij1 = job.dmap.grid.cell_of(hi[None])[0].astype(int) + 1
    region = job.dmap.observed()[ij0[0] : ij1[0], ij0[1] : ij1[1]]
    in_view = [c for c in job.crossings if c.in_view]
    found = [c for c in in_view if c.observed is not None]
    report = {
        "moves": job.moves,
        "extruded_mm": round(job.extruded_mm, 1),
        "line_width_mm": {
            "measured_mean": round(float(np.mean(widths)), 4) if widths else None,
            "measured_samples": len(widths),
            "expected": task.bead_width_mm,
        },
        "intersections": {"planned": len(job.crossings), "in_view": len(in_view), "found": len(found)},
        "map": {
            "images": job.dmap.images,
            "final_survey_images": looks,
            "coverage": round(float(region.mean()), 4) if region.size else 0.0,
        },
        "alignment": alignment_report(job),
    }
    ctx.print_report = report
    ctx.event("print_inspected", **report)
    ctx.progress.inspected_tasks.append(ctx.progress.task)
    return Trigger.NEXT
