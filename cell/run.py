"""Running a recipe: wire the drivers, the context and the machine; checkpoint; summarise; resume.

A run folder holds ``run.json`` (what was run: recipe, seed, sim or not, injected faults),
``checkpoint.json`` (the progress, after every transition), ``world.json`` (in a dry run: the sim
world at that checkpoint, so a resumed dry run continues in the same world), the event log, the
artifacts and ``summary.json``.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from cell.machine import CellMachine
from cell.runs import RunStore, write_json_atomic
from cell.sim_cell import build_sim, sim_drivers, sim_truth
from drivers.sim.faults import FaultPlan
from drivers.sim.world import SimWorld
from recipes.loader import LoadedRecipe, load_recipe
from states.context import Progress, RunContext
from vision.errors import CellError


class RunError(CellError):
    """A run cannot be started or resumed (not a run folder, finished already, no sim for hardware...)."""


@dataclass
class RunResult:
    state: str
    summary: dict


def _planned(loaded: LoadedRecipe, progress: Progress) -> int:
    n = 0
    for i, task in enumerate(loaded.recipe.tasks):
        if task.targets is not None:
            n += len(task.targets)
        else:
            n += sum(1 for p in progress.placements if p.task == i)
    return n


def _execute(
    loaded: LoadedRecipe,
    store: RunStore,
    world: SimWorld,
    progress: Progress,
    seed: int,
    live: Callable[[str, bool], None] | None,
) -> RunResult:
    ctx = sim_context(loaded, world, store, progress, seed)
    robot, camera = ctx.robot, ctx.camera
    total = _planned(loaded, progress)

    def checkpoint(state: str) -> None:
        write_json_atomic(store.path / "world.json", world.to_json())
        write_json_atomic(store.path / "checkpoint.json", {"state": state, "progress": progress.to_json()})

    def on_transition(t: dict) -> None:
        store.transition(t)
        checkpoint(t["state"])
        if live is not None:
            placed = len(progress.placements)
            planned = max(total, _planned(loaded, progress))
            live(
                f"{t['state']:<10} part {min(placed + 1, planned)} of {planned}  placed {placed}"
                f"  sim {world.clock_s:6.0f} s",
                t["state"] in ("Inspect", "Done", "Fault"),
            )

    wall0 = time.perf_counter()
    machine = CellMachine(ctx, on_transition)
    final = machine.run()
    progress.done = final == "Done"
    checkpoint(final)  # again, with what the final state recorded (the fault's reason)
    robot.close()
    camera.close()
    run_info = json.loads((store.path / "run.json").read_text())
    wall = run_info.get("wall_seconds", 0.0) + (time.perf_counter() - wall0)
    run_info["wall_seconds"] = wall
    write_json_atomic(store.path / "run.json", run_info)
    summary = {
        "recipe": loaded.recipe.name,
        "state": final,
        "planned": _planned(loaded, progress),
        "placed": len(progress.placements),
        "retries": progress.retries,
        "faults": list(progress.faults),
        "sim_seconds": round(world.clock_s, 2),
        "wall_seconds": round(wall, 2),
        "run_dir": str(store.path),
        "inspect": _inspect_stats(progress),
        "sim_truth": sim_truth(world, loaded, progress.placements),
    }
    store.write_json("summary.json", summary)
    store.event("summary", **{k: v for k, v in summary.items() if k != "run_dir"})
    store.close()
    return RunResult(final, summary)


def sim_context(loaded: LoadedRecipe, world: SimWorld, store: RunStore, progress: Progress, seed: int) -> RunContext:
    """The run context over the simulated cell's drivers, connected."""
    robot, camera = sim_drivers(world, loaded, seed)
    robot.connect()
    camera.connect()
    store.clock = lambda: world.clock_s
    if progress.active_tool is None:
        progress.active_tool = world.active_tool  # the cell starts with this tool mounted
    return RunContext(
        robot=robot,
        camera=camera,
        loaded=loaded,
        event=store.event,
        save_frame=store.save_frame,
        save_image=store.save_image,
        progress=progress,
    )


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


def run_recipe(
    recipe_path: str | Path,
    sim: bool,
    seed: int = 0,
    faults: list[str] | None = None,
    runs_root: str | Path = "runs",
    frames: str = "decisions",
    live: Callable[[str, bool], None] | None = None,
) -> RunResult:
    """Run a recipe from the start; in the sim when ``sim``."""
    loaded = load_recipe(recipe_path)
    plan = FaultPlan.parse(faults)
    if not sim:
        raise RunError(
            f"{recipe_path}: running on the {loaded.profile.robot.kind} cell is not available yet; "
            "use --sim for a dry run"
        )
    world = build_sim(loaded, seed, plan)
    store = RunStore.create(Path(runs_root), loaded.recipe.name, frames=frames)
    write_json_atomic(
        store.path / "run.json",
        {
            "recipe": str(Path(recipe_path).resolve()),
            "sim": True,
            "seed": seed,
            "faults": faults or [],
            "frames": frames,
            "wall_seconds": 0.0,
        },
    )
    store.event("run_start", recipe=str(recipe_path), seed=seed, faults=faults or [], sim=True)
    return _execute(loaded, store, world, Progress(), seed, live)


def resume_run(run_dir: str | Path, live: Callable[[str, bool], None] | None = None) -> RunResult:
    """Continue a run that stopped in Fault, from its checkpoint (in the sim: in its saved world).

    Injected faults do not fire again: the resumed run is the recovery.
    """
    run_dir = Path(run_dir)
    try:
        info = json.loads((run_dir / "run.json").read_text())
        ckpt = json.loads((run_dir / "checkpoint.json").read_text())
    except FileNotFoundError as exc:
        raise RunError(f"{run_dir}: not a run folder (no {Path(exc.filename).name})") from None
    except json.JSONDecodeError as exc:
        raise RunError(f"{run_dir}: damaged run files ({exc})") from None
    progress = Progress.from_json(ckpt["progress"])
    if progress.done:
        raise RunError(f"{run_dir}: the run is already complete")
    loaded = load_recipe(info["recipe"])
    if not info.get("sim"):
        raise RunError(f"{run_dir}: resuming on hardware is not available yet")
    world = SimWorld.from_json(json.loads((run_dir / "world.json").read_text()))
    for f in world.faults.faults:
        f.fired = True
    store = RunStore(run_dir, frames=info.get("frames", "decisions"))
    store.event("resume", from_state=ckpt["state"], placed=len(progress.placements))
    return _execute(loaded, store, world, progress, int(info.get("seed", 0)) + 7919, live)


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
