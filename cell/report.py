"""The run's reports: the live progress line while it runs, and the summary at its end.

The summary (``summary.json``, and the last line of ``cell run --json``) says what was planned and placed,
the retries and faults, the times, what the camera measured of the placed parts, the print's and the
inspections' reports and, in a dry run, the sim's truth (:mod:`drivers.world.truth`).

A resumed run's summary is the whole run's: every task's report, those of the tasks done before the resume
included (carried in the checkpoint, :class:`Resumed`), and the sim's truth of them; its ``state`` and
``faults`` are this attempt's, and ``resumed`` says what it resumed from (the state the checkpoint was left
in, and the faults the attempts before it ended in).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass, field

from drivers.world.truth import inspection_truth, print_truth, sim_truth
from drivers.world.world import SimWorld
from recipes.loader import LoadedRecipe
from states.context import Progress, RunContext
from states.print_ import alignment_report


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


#: The sim's truth of a task that only the attempt that did it can score (it needs the deposit map, the tape's
#: recording): a resumed run carries it over from the attempts before.
CARRIED_TRUTH = ("print", "map", "line_width_mm_mean", "inspections")


@dataclass
class Resumed:
    """What a resumed run's summary takes from the attempts before it (module docstring).

    ``from_state``: the state its checkpoint was left in; ``faults``: how many of the progress's faults (the
    first ones) the attempts before it ended in; ``print_report``, ``inspection_reports``: the reports of the
    tasks they finished; ``sim_truth``: the sim's truth of those tasks (:data:`CARRIED_TRUTH`).
    """

    from_state: str
    faults: int = 0
    print_report: dict | None = None
    inspection_reports: list[dict] = field(default_factory=list)
    sim_truth: dict = field(default_factory=dict)


def carried_truth(summary: dict) -> dict:
    """The part of a summary's sim truth a resumed run carries over (:data:`CARRIED_TRUTH`)."""
    truth = summary.get("sim_truth") or {}
    return {k: truth[k] for k in CARRIED_TRUTH if k in truth}


def summarise(
    ctx: RunContext, world: SimWorld | None, final: str, wall_s: float, run_dir: str, resumed: Resumed | None = None
) -> dict:
    """The run's summary (module docstring); in a dry run with the sim's truth. ``run_dir`` is given absolute;
    ``resumed``: what a resumed run takes from the attempts before it."""
    loaded, progress = ctx.loaded, ctx.progress
    earlier = resumed.faults if resumed is not None else 0
    summary = {
        "recipe": loaded.recipe.name,
        "state": final,
        "planned": planned_parts(loaded, progress),
        "placed": len(progress.placements),
        "retries": progress.retries,
        "faults": list(progress.faults[earlier:]),
        "sim_seconds": round(world.clock_s, 2) if world is not None else None,
        "wall_seconds": round(wall_s, 2),
        "run_dir": run_dir,
        "robot": str(ctx.robot.name),
        "camera": ctx.cameras[ctx.profile.cameras[0].name].name,
        "inspect": _inspect_stats(progress),
    }
    if len(ctx.cameras) > 1:
        summary["cameras"] = {n: c.name for n, c in ctx.cameras.items()}
    if resumed is not None:
        summary["resumed"] = {"from_state": resumed.from_state, "earlier_faults": list(progress.faults[:earlier])}
    if ctx.print_job is not None and ctx.print_report is not None:
        # what the alignment check measured (also in the report the checkpoint carries to a resumed run)
        ctx.print_report["alignment"] = alignment_report(ctx.print_job)
    if ctx.print_report is not None:
        summary["print"] = ctx.print_report
    elif ctx.print_job is not None:
        # a print stopped before its inspection: what it did, and what the alignment check measured
        job = ctx.print_job
        summary["print"] = {
            "moves": job.moves,
            "extruded_mm": round(job.extruded_mm, 1),
            "alignment": alignment_report(job),
        }
    if ctx.inspection_reports:
        summary["inspections"] = sorted(ctx.inspection_reports, key=lambda r: r["task"])
    if world is not None:
        summary["sim_truth"] = _sim_truth(ctx, world, summary, resumed.sim_truth if resumed is not None else {})
    return summary


def _sim_truth(ctx: RunContext, world: SimWorld, summary: dict, earlier: dict) -> dict:
    """Where the parts really are, what the print really laid, what the inspections should have found (of the
    tasks done before a resume: ``earlier``, their truth as the attempt that did them scored it)."""
    loaded = ctx.loaded
    truth = sim_truth(world, loaded, ctx.progress.placements)
    for key in ("print", "map", "line_width_mm_mean"):
        if key in earlier:
            truth[key] = earlier[key]
    if ctx.print_job is not None and world.bed is not None:
        job = ctx.print_job
        pt = print_truth(world.bed, job.dmap, job.crossings, job.polylines, job.corrected_at_move)
        truth["print"] = pt
        truth["map"] = {k: pt["map"][k] for k in ("accuracy", "sensitivity", "specificity")}
        truth["line_width_mm_mean"] = pt["line_width_mm_mean"]
        if "intersections" in summary.get("print", {}):
            summary["print"]["intersections"]["within_1mm"] = pt["found_within_1mm"]
    inspections = dict(earlier.get("inspections", {}))
    if ctx.inspection_results:
        inspections.update(inspection_truth(world, loaded, ctx.inspection_results))
    if inspections:
        truth["inspections"] = dict(sorted(inspections.items(), key=lambda kv: int(kv[0])))
    return truth


def _inspect_stats(progress: Progress) -> dict:
    """What Inspect measured of the placed parts: how many, their errors in plan, yaw, height and tilt, and
    how many it could not measure (``unseen``)."""
    errs = [p.error_mm for p in progress.placements if p.error_mm is not None]
    out: dict = {"measured": len(errs), "unseen": progress.inspect_unseen}
    if not errs:
        return out
    yaws = [p.error_deg for p in progress.placements if p.error_deg is not None]
    heights = [abs(p.error_z_mm) for p in progress.placements if p.error_z_mm is not None]
    tilts = [p.tilt_deg for p in progress.placements if p.tilt_deg is not None]
    for key, values in (("error_mm", errs), ("yaw_error_deg", yaws), ("height_error_mm", heights), ("tilt_deg", tilts)):
        if values:
            out[key] = {"mean": round(sum(values) / len(values), 4), "max": round(max(values), 4)}
    return out
