"""The run's reports: the live progress line while it runs, and the summary at its end.

The summary (``summary.json``, and the last line of ``cell run --json``) says what was planned and placed,
the retries and faults, the times, what the camera measured of the placed parts, the print's and the
inspections' reports and, in a dry run, the sim's truth (:mod:`drivers.world.truth`).
"""

from __future__ import annotations

import sys
from collections.abc import Callable

from drivers.world.truth import inspection_truth, print_truth, sim_truth
from drivers.world.world import SimWorld
from recipes.loader import LoadedRecipe
from states.context import Progress, RunContext


def planned_parts(loaded: LoadedRecipe, progress: Progress) -> int:
    """Parts the recipe places: its fixed targets, and the rows filled so far."""
    n = 0
    for i, task in enumerate(loaded.recipe.tasks):
        if task.kind != "pick_place":
            continue
        if task.targets is not None:
            n += len(task.targets)
        else:
            n += sum(1 for p in progress.placements if p.task == i)
    return n


class ProgressLine:
    """The live line's text: by part for pick and place (``Place  part 3 of 12  placed 2  sim  140 s``), by
    task for prints and inspections."""

    def __init__(self, loaded: LoadedRecipe, progress: Progress, clock_name: str, clock: Callable[[], float]):
        self.loaded, self.progress, self.clock_name, self.clock = loaded, progress, clock_name, clock
        self.total = planned_parts(loaded, progress)

    def text(self, state: str) -> str:
        p = self.progress
        placed = len(p.placements)
        planned = max(self.total, planned_parts(self.loaded, p))
        clock_text = f"{self.clock_name} {self.clock():6.0f} s"
        if planned:
            return f"{state:<10} part {min(placed + 1, planned)} of {planned}  placed {placed}  {clock_text}"
        n = len(self.loaded.recipe.tasks)
        return f"{state:<10} task {min(p.task + 1, n)} of {n}  {clock_text}"


def live_line() -> Callable[[str, bool], None]:
    """Live progress on stderr: one line rewritten in place on a terminal, else a line per part placed."""
    tty = sys.stderr.isatty()

    def show(text: str, milestone: bool) -> None:
        if tty:
            sys.stderr.write("\r" + text.ljust(72))
            sys.stderr.flush()
        elif milestone:
            sys.stderr.write(text + "\n")

    return show


def summarise(ctx: RunContext, world: SimWorld | None, final: str, wall_s: float, run_dir: str) -> dict:
    """The run's summary (module docstring); in a dry run with the sim's truth."""
    loaded, progress = ctx.loaded, ctx.progress
    summary = {
        "recipe": loaded.recipe.name,
        "state": final,
        "planned": planned_parts(loaded, progress),
        "placed": len(progress.placements),
        "retries": progress.retries,
        "faults": list(progress.faults),
        "sim_seconds": round(world.clock_s, 2) if world is not None else None,
        "wall_seconds": round(wall_s, 2),
        "run_dir": run_dir,
        "robot": str(ctx.robot.name),
        "camera": ctx.camera.name,
        "inspect": _inspect_stats(progress),
    }
    if ctx.print_report is not None:
        summary["print"] = ctx.print_report
    if ctx.inspection_reports:
        summary["inspections"] = ctx.inspection_reports
    if world is not None:
        summary["sim_truth"] = _sim_truth(ctx, world, summary)
    return summary


def _sim_truth(ctx: RunContext, world: SimWorld, summary: dict) -> dict:
    """Where the parts really are, what the print really laid, what the inspections should have found."""
    loaded = ctx.loaded
    truth = sim_truth(world, loaded, ctx.progress.placements)
    if ctx.print_job is not None and world.bed is not None:
        job = ctx.print_job
        pt = print_truth(world.bed, job.dmap, job.crossings, job.polylines, job.corrected_at_move)
        truth["print"] = pt
        truth["map"] = {k: pt["map"][k] for k in ("accuracy", "sensitivity", "specificity")}
        truth["line_width_mm_mean"] = pt["line_width_mm_mean"]
        if "print" in summary:
            summary["print"]["intersections"]["within_1mm"] = pt["found_within_1mm"]
    if ctx.inspection_results:
        truth["inspections"] = inspection_truth(world, loaded, ctx.inspection_results)
    return truth


def _inspect_stats(progress: Progress) -> dict:
    errs = [p.error_mm for p in progress.placements if p.error_mm is not None]
    yaws = [p.error_deg for p in progress.placements if p.error_deg is not None]
    if not errs:
        return {"measured": 0}
    return {
        "measured": len(errs),
        "error_mm": {"mean": round(sum(errs) / len(errs), 4), "max": round(max(errs), 4)},
        "yaw_error_deg": {"mean": round(sum(yaws) / len(yaws), 4), "max": round(max(yaws), 4)},
    }
