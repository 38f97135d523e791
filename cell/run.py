"""Running a recipe: wire the drivers, the context and the machine; checkpoint; summarise; resume.

A run folder holds ``run.json`` (what was run: recipe, seed, sim or not, injected faults),
``checkpoint.json`` (the progress after every transition and, in a dry run, the sim world at that moment,
as one record, so a kill at any instant leaves the two consistent and a resumed dry run continues in the
same world; while the run goes, ``checkpoint.jsonl`` holds what changed since the whole record was last
written, :mod:`cell.journal`), ``run.lock`` (the owner's lock and PID), the event log, the artifacts and
``summary.json``.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from cell.checkpoint import check_run_info, progress_problem, read_run_file, restore_progress, restore_world
from cell.devices import (
    Devices,
    RecordingCamera,
    RobotURL,
    build_devices,
    close_devices,
    parse_robot_url,
    start_devices,
)
from cell.journal import CheckpointWriter, read_checkpoint
from cell.machine import CellMachine
from cell.report import CARRIED_TRUTH, ProgressLine, Resumed, carried_truth, live_line, summarise
from cell.runs import RunError, RunLock, RunStore, write_json_atomic
from cell.stopping import StopRequested, StopSignals, stop_signals
from drivers.protocols import Camera
from drivers.realsense import RecordingWriter
from drivers.world.build import build_sim
from drivers.world.faults import FaultPlan
from drivers.world.world import SimWorld
from recipes.errors import RecipeError
from recipes.loader import LoadedRecipe
from states.context import Progress, RunContext
from states.preflight import load_checked
from states.print_ import job_file
from vision.errors import CellError

__all__ = ["RunError", "RunResult", "live_line", "resume_run", "run_recipe", "run_robot", "sim_context"]


@dataclass
class RunResult:
    state: str
    summary: dict
    #: the stop signal that ended the run (SIGTERM, SIGHUP, SIGINT), if one did
    stopped_by: int | None = None

    @property
    def exit_status(self) -> int:
        """0 Done, 1 Fault, 128 + the signal for a run a stop signal ended."""
        if self.stopped_by is not None:
            return 128 + self.stopped_by
        return 0 if self.state == "Done" else 1


def _execute(
    loaded: LoadedRecipe,
    store: RunStore,
    devices: Devices,
    progress: Progress,
    live: Callable[[str, bool], None] | None,
    stops: StopSignals,
    resumed: Resumed | None = None,
) -> RunResult:
    """Walk the machine over connected devices (:func:`~cell.devices.start_devices`), checkpointing every
    transition; then make the cell safe, close the devices and write the summary.

    A stop signal (``stops``) while the machine runs is a fault like any other; once the machine is in
    Fault, or has ended, no signal interrupts what follows (safing, checkpoint, summary). A resumed run
    (``resumed``) starts with the reports of the tasks done before it, and its summary is the whole run's."""
    world = devices.world
    ctx = _context(loaded, devices, store, progress)
    if live is not None:
        ctx.event = _showing_warnings(store.event)
    truth: dict = {}
    if resumed is not None:
        ctx.print_report = resumed.print_report
        ctx.inspection_reports = list(resumed.inspection_reports)
        truth.update(resumed.sim_truth)
    t0 = time.monotonic()
    store.clock = (lambda: world.clock_s) if world is not None else (lambda: time.monotonic() - t0)
    writer = CheckpointWriter(store.path)
    checkpoint = _checkpointer(writer, progress, world, lambda: _carried(ctx, truth))
    ctx.commit = lambda: checkpoint(store.state, durable=True)  # an irreversible act's intent, before the act
    line = ProgressLine(loaded, progress, "sim" if world is not None else "t", store.clock)

    def on_transition(t: dict) -> None:
        if t["state"] == "Fault":
            stops.disarm()  # the cell is making itself safe: a signal now is counted, not raised
        store.transition(t)
        checkpoint(t["state"])
        if live is not None:
            live(line.text(t["state"]), t["state"] in ("Inspect", "Done", "Fault"))

    wall0 = time.perf_counter()
    machine = CellMachine(ctx, on_transition)
    try:
        final = machine.run()
    except StopRequested:  # a signal in the instant between the last transition and the machine's return
        final = machine.state
    finally:  # the end of every run, a fault or a stop signal: the heater goes off, the feed stops
        stops.disarm()
        _extruder_off(devices, store)
    progress.done = final == "Done"
    checkpoint(final)  # again, with what the final state recorded (the fault's reason)
    _close_run_devices(devices, store)
    wall = _add_wall_time(store, time.perf_counter() - wall0)
    summary = summarise(ctx, world, final, wall, str(store.path.absolute()), resumed)
    if stops.received:
        summary["stopped_by"] = signal.Signals(stops.first).name
    truth.update(carried_truth(summary))  # what a resume cannot score again, carried in the checkpoint
    checkpoint(final)
    writer.close()  # the whole record, synced: the folder of a finished run holds checkpoint.json alone
    store.write_json("summary.json", summary)
    store.event("summary", **{k: v for k, v in summary.items() if k != "run_dir"})
    store.close()
    return RunResult(final, summary, stops.first)


def _recorder(
    store: RunStore, loaded: LoadedRecipe, devices: Devices, rrd: bool, view: str | None, tool: str | None
) -> None:
    """The run's recording (``run.rrd``, :mod:`cell.recording`), when asked for; in a dry run with the robot's
    pose at every event (the simulated robot answers at once)."""
    if not rrd and view is None:
        return
    from cell.recording import attach

    pose = devices.robot.tcp_pose if devices.world is not None and devices.air is None else None
    attach(store, loaded, True, view, pose, tool)


def _checkpointer(
    writer: CheckpointWriter, progress: Progress, world: SimWorld | None, carried: Callable[[], dict]
) -> Callable[..., None]:
    """Checkpoints the state, the progress, the reports of the tasks done (``carried()``: what a resumed run's
    summary takes over, :func:`_carried`) and, in a dry run, the sim world, as one record (never one without the
    other, whenever the process is killed), through ``writer`` (:mod:`cell.journal`: what changed, synced to the
    disk when ``durable``)."""

    def checkpoint(state: str, durable: bool = False) -> None:
        record = {"state": state, "progress": progress.to_json(), "carried": carried()}
        if world is not None:
            record["world"] = world.to_json()
        writer.write(record, durable)

    return checkpoint


def _carried(ctx: RunContext, truth: dict) -> dict:
    """What the checkpoint carries for a resumed run's summary: the print's report, the inspections' reports and
    the sim's truth of the tasks only the attempt that did them can score (:data:`cell.report.CARRIED_TRUTH`)."""
    return {"print": ctx.print_report, "inspections": ctx.inspection_reports, "sim_truth": truth}


def _extruder_off(devices: Devices, store: RunStore) -> None:
    if devices.extruder is not None:
        try:
            devices.extruder.safe_off()
            store.event("extruder_off", heater="off", feed="stopped")
        except CellError as exc:
            store.event("extruder_not_safe", error=str(exc))


def _close_run_devices(devices: Devices, store: RunStore) -> None:
    others = [d for d in (devices.extruder, devices.profiler, devices.pose_stream) if d is not None]
    for dev in (devices.robot, *devices.cameras.values(), *others):
        try:
            dev.close()
        except CellError as exc:  # a robot that dropped the connection cannot say goodbye
            store.event("close_failed", device=dev.name, error=str(exc))


def _recording(cameras: dict[str, Camera], path: Path) -> dict[str, Camera]:
    """Each camera also writing every frame it captures to a recording: ``path`` for a cell of one camera; for
    several, one file each, the camera's name before the suffix (``rec.db3``: ``rec.top.db3``...)."""
    one = len(cameras) == 1
    return {
        n: RecordingCamera(
            c,
            RecordingWriter(path if one else path.with_name(f"{path.stem}.{n}{path.suffix}"), serial=c.serial or "sim"),
        )
        for n, c in cameras.items()
    }


def _add_wall_time(store: RunStore, seconds: float) -> float:
    """Add this process's wall time to the run's (a resumed run adds up); returns the total."""
    run_info = json.loads((store.path / "run.json").read_text())
    wall = run_info.get("wall_seconds", 0.0) + seconds
    run_info["wall_seconds"] = wall
    write_json_atomic(store.path / "run.json", run_info)
    return wall


def _showing_warnings(event: Callable[..., None]) -> Callable[..., None]:
    """``event``, and an event that carries a ``warning`` (a placement Inspect could not measure...) also
    shown in the run's output, on stderr."""

    def logged(kind: str, **data) -> None:
        event(kind, **data)
        if isinstance(data.get("warning"), str):
            print(f"\nwarning: {data['warning']}", file=sys.stderr, flush=True)

    return logged


def _context(loaded: LoadedRecipe, devices: Devices, store: RunStore, progress: Progress) -> RunContext:
    def save_map(dmap, name: str) -> None:
        npy, png = dmap.save(store.path / "maps" / name)
        grid = dmap.grid  # where the map lies (for the recording's map over the bed)
        store.event(
            "map_saved", npy=npy, png=png, T_base_bed=dmap.T_base_bed, cell_mm=grid.cell_mm, origin_mm=grid.origin_mm
        )

    return RunContext(
        robot=devices.robot,
        cameras=devices.cameras,
        loaded=loaded,
        event=store.event,
        save_frame=store.save_frame,
        save_image=store.save_image,
        progress=progress,
        extruder=devices.extruder,
        save_map=save_map,
        save_text=store.save_text,
        artifact_path=store.artifact_path,
        profiler=devices.profiler,
        pose_stream=devices.pose_stream,
    )


def sim_context(loaded: LoadedRecipe, world: SimWorld, store: RunStore, progress: Progress, seed: int) -> RunContext:
    """The run context over the simulated cell's drivers, connected (the robot behind the safety guard)."""
    devices = build_devices(loaded, RobotURL("sim"), world, seed, 1.0)
    if progress.active_tool is None:
        progress.active_tool = world.active_tool  # the cell starts with this tool mounted
    start_devices(devices, loaded, progress)
    store.clock = lambda: world.clock_s
    return _context(loaded, devices, store, progress)


def run_recipe(
    recipe_path: str | Path,
    sim: bool,
    seed: int = 0,
    faults: list[str] | None = None,
    runs_root: str | Path = "runs",
    frames: str = "decisions",
    live: Callable[[str, bool], None] | None = None,
    robot_url: str | None = None,
    speed_scale: float = 1.0,
    camera: str | None = None,
    record: str | Path | None = None,
    extruder: str | None = None,
    time_scale: float = 0.0,
    rrd: bool = False,
    view: str | None = None,
) -> RunResult:
    """Run a recipe from the start.

    ``sim`` with the robot ``sim`` (the profile's or ``robot_url``) is a dry run; ``sim`` with a real
    robot's URL is an air run (the real arm moves, the world is simulated); without ``sim`` it is a
    production run on the real cell (``camera``: ``realsense[:SERIAL]`` or a recording; default the
    profile's). ``record`` also writes every captured frame to a ``.db3`` recording. ``time_scale``: in a
    dry run, the wall seconds each simulated second of motion takes (0, the default: as fast as it computes;
    1: real time, to watch it). ``rrd``: also record the run in Rerun (``run.rrd``); ``view``: stream it to a
    viewer too (``"spawn"``, or a viewer's URL), :mod:`cell.recording`.
    """
    with stop_signals() as stops:
        loaded = load_checked(recipe_path)  # the whole plan checked before anything moves
        plan = FaultPlan.parse(faults)
        url = parse_robot_url(robot_url or loaded.profile.robot.url)
        if not sim and url.kind == "sim":
            raise RunError(f"{recipe_path}: the robot is the sim; add --sim for a dry run, or give --robot URL")
        if not sim and plan.faults:
            raise RunError("--fault injects faults into the simulated cell: it needs --sim")
        world = build_sim(loaded, seed, plan) if sim else None
        if time_scale and not sim:
            raise RunError("--time-scale paces the simulated cell: it needs --sim")
        devices = build_devices(loaded, url, world, seed, speed_scale, camera, extruder, time_scale)
        if record is not None:
            devices.cameras = _recording(devices.cameras, Path(record))
        # the tool on the flange at start: the sim's, or on the real cell the profile's first (docs say so)
        progress = Progress(active_tool=world.active_tool if world is not None else loaded.profile.tools[0].name)
        start_devices(devices, loaded, progress)  # before the run folder: a cell that cannot start leaves none
        try:
            store = RunStore.create(Path(runs_root), loaded.recipe.name, frames=frames)
            _recorder(store, loaded, devices, rrd, view, progress.active_tool)
            write_json_atomic(
                store.path / "run.json",
                {
                    "recipe": str(Path(recipe_path).resolve()),
                    "sim": sim,
                    "robot": str(url),
                    "camera": camera,
                    "speed_scale": speed_scale,
                    "seed": seed,
                    "faults": faults or [],
                    "frames": frames,
                    "wall_seconds": 0.0,
                },
            )
            store.event("run_start", recipe=str(recipe_path), seed=seed, faults=faults or [], sim=sim, robot=str(url))
        except BaseException:
            close_devices(devices)
            raise
        return _execute(loaded, store, devices, progress, live, stops)


def resume_run(
    run_dir: str | Path,
    live: Callable[[str, bool], None] | None = None,
    robot_url: str | None = None,
    speed_scale: float | None = None,
    rrd: bool = False,
    view: str | None = None,
) -> RunResult:
    """Continue a run that stopped in Fault, from its checkpoint (in the sim: in its saved world).

    The robot is the one the run used unless ``robot_url`` says otherwise (a dry run cannot become an
    air run, nor the reverse). Injected faults do not fire again: the resumed run is the recovery.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"{run_dir}: not a run folder (not a folder)")
    if not (run_dir / "run.json").is_file():
        raise RunError(f"{run_dir}: not a run folder (no run.json)")
    with stop_signals() as stops:
        lock = RunLock(run_dir)  # before reading the checkpoint: the one this process resumes from is its own
        try:
            return _resume(run_dir, lock, stops, live, robot_url, speed_scale, rrd, view)
        except BaseException:
            lock.release()
            raise


def _resume(
    run_dir: Path,
    lock: RunLock,
    stops: StopSignals,
    live: Callable[[str, bool], None] | None,
    robot_url: str | None,
    speed_scale: float | None,
    rrd: bool = False,
    view: str | None = None,
) -> RunResult:
    info = read_run_file(run_dir, "run.json")
    check_run_info(run_dir, info)
    ckpt = read_checkpoint(run_dir)
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("progress"), dict):
        raise RunError(f"{run_dir}: damaged run files (run.json or checkpoint.json is not a run's record)")
    if not isinstance(ckpt.get("state"), str):
        raise RunError(f"{run_dir}: damaged checkpoint (no state)")
    world_json = ckpt.get("world") if info.get("sim") else None
    if info.get("sim") and not isinstance(world_json, dict):
        raise RunError(f"{run_dir}: damaged run files (the checkpoint of a dry run holds no sim world)")
    progress = restore_progress(run_dir, ckpt["progress"])
    if progress.done:
        raise RunError(f"{run_dir}: the run is already complete")
    try:
        loaded = load_checked(info["recipe"])
    except RecipeError:  # not repeated here: the file run.json names may not be a recipe at all
        raise RunError(
            f"{run_dir}: the recipe it ran, {info['recipe']}, does not load (cell validate says why)"
        ) from None
    problem = progress_problem(progress, loaded)
    if problem:
        raise RunError(f"{run_dir}: damaged checkpoint (progress.{problem})")
    task = loaded.recipe.tasks[progress.task] if progress.task < len(loaded.recipe.tasks) else None
    if task is not None and task.kind == "print" and progress.task not in progress.printed_tasks:
        raise RunError(
            f"{run_dir}: it stopped in a print task, and a print cannot be continued from a checkpoint yet "
            "(the bead would restart mid-line): clear the bed and start a new run"
        )
    lost_inspection = None
    if task is not None and task.kind == "print" and progress.task not in progress.inspected_tasks:
        # the print was made; its inspection is made from the print's kept state (states.print_.save_job)
        carried = ckpt.get("carried")
        if isinstance(carried, dict) and carried.get("print") is not None:
            progress.inspected_tasks.append(progress.task)  # inspected (a checkpoint of before prints counted so)
        elif not (run_dir / job_file(progress.task)).is_file():
            progress.inspected_tasks.append(progress.task)
            lost_inspection = f"task {progress.task}: the print's state was not kept (an older run): not inspected"
    recorded = parse_robot_url(info.get("robot", "sim"))
    url = parse_robot_url(robot_url) if robot_url else recorded
    if (url.kind == "sim") != (recorded.kind == "sim"):
        raise RunError(f"{run_dir}: the run used the robot {recorded}; it cannot be resumed with {url}")
    resumed = restore_carried(run_dir, ckpt.get("carried"), progress, loaded)
    resumed.from_state = ckpt["state"]
    world = None
    if world_json is not None:
        world = restore_world(run_dir, world_json, loaded, info)
        for f in world.faults.faults:
            f.fired = True
    scale = float(info.get("speed_scale", 1.0) if speed_scale is None else speed_scale)
    devices = build_devices(loaded, url, world, int(info.get("seed", 0)) + 7919, scale, info.get("camera"))
    start_devices(devices, loaded, progress)
    try:
        store = RunStore(run_dir, frames=info.get("frames", "decisions"), lock=lock)
        _recorder(store, loaded, devices, rrd, view, progress.active_tool)
        store.event("resume", from_state=ckpt["state"], placed=len(progress.placements), robot=str(url))
        if lost_inspection is not None:
            _showing_warnings(store.event)("print_not_inspected", warning=lost_inspection)
    except BaseException:
        close_devices(devices)
        raise
    return _execute(loaded, store, devices, progress, live, stops, resumed)


_MAYBE_NUMBER = (int, float, type(None))
#: What the summary's readers (``cell resume``'s lines) take from a carried report or its truth, by inspection
#: kind: each key's JSON types, a mapping's keys in turn, ``[spec]`` a list of items; other keys are free.
_REPORTS = {
    "tape": {
        "task": int,
        "inspect": str,
        "window_count": int,
        "width_mm": _MAYBE_NUMBER,
        "thickness_mm": _MAYBE_NUMBER,
        "lateral_offset_mm": _MAYBE_NUMBER,
        "defects": [{"kind": str}],
    },
    "fibre": {"task": int, "inspect": str, "elements": int, "evaluated": int, "ranks": {"good": int}},
}
_TRUTHS = {
    "tape": {
        "width_error_um_max": _MAYBE_NUMBER,
        "thickness_error_um_max": _MAYBE_NUMBER,
        "lateral_error_um_max": _MAYBE_NUMBER,
        "defects_found": int,
        "defects": list,
    },
    "fibre": {"systems_right_fraction": _MAYBE_NUMBER, "angle_error_deg": (type(None), {"mean": (int, float)})},
}
#: The rest of the carried truth: the print's (each key's spec, as above).
_PRINT_TRUTH = {"print": dict, "map": dict, "line_width_mm_mean": (int, float)}


def _spec_problem(value: object, spec: object, where: str) -> str | None:
    """Where ``value`` (JSON data) is not what ``spec`` says, or None: a type (booleans are not numbers), a tuple
    of specs (any of them), a mapping of required keys to their specs (other keys are free), ``[spec]`` a list
    of items."""
    if isinstance(spec, tuple):
        if any(_spec_problem(value, one, where) is None for one in spec):
            return None
        return f"{where}: not of the kind a run writes there"
    if isinstance(spec, dict):
        if not isinstance(value, dict):
            return f"{where}: expected an object"
        for key, sub in spec.items():
            if key not in value:
                return f"{where}.{key}: missing"
            if problem := _spec_problem(value[key], sub, f"{where}.{key}"):
                return problem
        return None
    if isinstance(spec, list):
        if not isinstance(value, list):
            return f"{where}: expected a list"
        return next((p for i, v in enumerate(value) if (p := _spec_problem(v, spec[0], f"{where}[{i}]"))), None)
    assert isinstance(spec, type)
    ok = isinstance(value, spec) and (spec is bool or not isinstance(value, bool))
    return None if ok else f"{where}: expected {spec.__name__}"


def restore_carried(run_dir: Path, data: object, progress: Progress, loaded: LoadedRecipe) -> Resumed:
    """What the checkpoint carries for the resumed run's summary (``carried``: the reports of the tasks done and
    the sim's truth of them), checked against the progress and the recipe: a print's report only when its print
    is done, an inspection's only for an inspection done, once, of its kind, with what the summary's readers
    take from it; else :class:`RunError`. A checkpoint that carries nothing (an older run's) carries nothing."""
    resumed = Resumed(from_state="", faults=len(progress.faults))
    if data is None:
        return resumed

    def bad(what: str) -> RunError:
        return RunError(f"{run_dir}: damaged checkpoint (carried{what[:120]})")

    if not isinstance(data, dict) or set(data) - {"print", "inspections", "sim_truth"}:
        raise bad(": not the reports a run carries")
    report, reports, truth = data.get("print"), data.get("inspections") or [], data.get("sim_truth") or {}
    tasks = loaded.recipe.tasks
    if report is not None and (not isinstance(report, dict) or not progress.printed_tasks):
        raise bad(".print: not the report of a print done")
    if not isinstance(reports, list) or not isinstance(truth, dict):
        raise bad(": not the reports a run carries")
    done = {i: tasks[i].inspect for i in progress.inspected_tasks if tasks[i].kind == "inspect"}
    seen: set[int] = set()
    for k, r in enumerate(reports):
        i = r.get("task") if isinstance(r, dict) else None
        if not isinstance(i, int) or isinstance(i, bool) or i in seen or i not in done:
            raise bad(f".inspections[{k}]: not the report of an inspection done")
        if problem := (None if r.get("inspect") == done[i] else ".inspect: not its task's") or _spec_problem(
            r, _REPORTS[done[i]], ""
        ):
            raise bad(f".inspections[{k}]{problem}")
        seen.add(i)
    if set(truth) - set(CARRIED_TRUTH):
        raise bad(".sim_truth: not the truth a run carries")
    for key, spec in _PRINT_TRUTH.items():
        if key in truth and (problem := _spec_problem(truth[key], spec, f".{key}")):
            raise bad(f".sim_truth{problem}")
    scored = truth.get("inspections", {})
    if not isinstance(scored, dict):
        raise bad(".sim_truth.inspections: expected an object")
    for key, t in scored.items():
        if not (key.isdigit() and int(key) in done):
            raise bad(f".sim_truth.inspections.{key[:20]}: not an inspection done")
        if problem := _spec_problem(t, _TRUTHS[done[int(key)]], ""):
            raise bad(f".sim_truth.inspections.{key}{problem}")
    resumed.print_report, resumed.inspection_reports, resumed.sim_truth = report, reports, truth
    return resumed


def run_robot(run_dir: str | Path) -> RobotURL:
    """The robot a run folder's run used (``sim`` when its ``run.json`` cannot say: :func:`resume_run` then
    says what is wrong with the folder)."""
    try:
        info = read_run_file(Path(run_dir), "run.json")
    except RunError:
        return RobotURL("sim")
    robot = info.get("robot", "sim") if isinstance(info, dict) else "sim"
    return parse_robot_url(robot if isinstance(robot, str) else "sim")
