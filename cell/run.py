"""Running a recipe: wire the drivers, the context and the machine; checkpoint; summarise; resume.

A run folder holds ``run.json`` (what was run: recipe, seed, sim or not, injected faults),
``checkpoint.json`` (the progress after every transition and, in a dry run, the sim world at that moment,
in one atomic write, so a kill at any instant leaves the two consistent and a resumed dry run continues
in the same world), ``run.lock`` (the owner's lock and PID), the event log, the artifacts and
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

import numpy as np

from cell.devices import (
    AirExtruder,
    AirRobot,
    RobotURL,
    connect_all,
    guard,
    make_camera,
    make_extruder,
    make_robot,
    parse_robot_url,
    sim_drivers,
)
from cell.machine import CellMachine
from cell.runs import RunLock, RunStore, write_json_atomic
from cell.stopping import StopRequested, StopSignals, stop_signals
from drivers.errors import DeviceError
from drivers.lifecycle import Lifecycle
from drivers.protocols import Camera, Extruder, PoseStream, Profiler, Robot
from drivers.realsense import RecordingWriter
from drivers.world.build import build_sim
from drivers.world.faults import FaultPlan
from drivers.world.truth import inspection_truth, print_truth, sim_truth
from drivers.world.world import SimWorld
from recipes.loader import LoadedRecipe, load_recipe
from states.context import Progress, RunContext
from vision.errors import CellError
from vision.frame import Frame
from vision.poses import pose_from_xyzrpy


class RunError(CellError):
    """A run cannot be started or resumed (not a run folder, finished already, no sim for hardware...)."""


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


class RecordingCamera(Lifecycle):
    """A camera whose every captured frame is also written to a recording.

    ``name``, ``serial``, ``K``, ``width`` and ``height`` are the camera's (as it knows them now: a
    RealSense's once connected); ``connect()`` / ``close()`` connect and close it (closing the recording
    first), with the lifecycle of :mod:`drivers.lifecycle`.
    """

    device_kind = "camera"

    def __init__(self, camera: Camera, writer: RecordingWriter) -> None:
        self.camera, self.writer = camera, writer

    @property
    def name(self) -> str:
        return self.camera.name

    @property
    def serial(self) -> str:
        return self.camera.serial

    @property
    def K(self) -> np.ndarray | None:
        return self.camera.K

    @property
    def width(self) -> int | None:
        return self.camera.width

    @property
    def height(self) -> int | None:
        return self.camera.height

    def _connect(self) -> None:
        self.camera.connect()

    def _close(self) -> None:
        try:
            self.writer.close()
        finally:
            self.camera.close()

    def capture(self) -> Frame:
        self._require()
        frame = self.camera.capture()
        self.writer.add(frame)
        return frame


@dataclass
class Devices:
    """The run's devices: the guarded robot, the camera, and in a dry or air run the simulated world."""

    robot: Robot
    camera: Camera
    world: SimWorld | None
    air: AirRobot | None = None
    extruder: Extruder | None = None
    profiler: Profiler | None = None
    pose_stream: PoseStream | None = None


def build_devices(
    loaded: LoadedRecipe,
    url: RobotURL,
    world: SimWorld | None,
    seed: int,
    speed_scale: float,
    camera: str | None = None,
    extruder: str | None = None,
    time_scale: float = 0.0,
) -> Devices:
    """The devices of a run (not connected). With a world: a dry run (``url`` sim) or an air run, with the
    sim camera; without: a production run with the real robot and the camera ``camera`` (or the profile's)."""
    prints = any(t.kind == "print" for t in loaded.recipe.tasks)
    scans = any(t.kind == "inspect" and t.inspect == "tape" for t in loaded.recipe.tasks)
    if world is None:
        if scans:
            raise RunError(
                "the recipe scans tape, and the cell has no driver for a real laser profiler yet: "
                "dry-run it with --sim, or inspect a recording with 'cell inspect tape'"
            )
        real = guard(make_robot(url), loaded.profile, speed_scale)
        ext = make_extruder(extruder, loaded.profile) if prints else None
        return Devices(real, make_camera(camera, loaded.profile), None, extruder=ext)
    if camera not in (None, "sim"):
        raise RunError(f"--camera {camera}: with --sim the camera is the simulated one (it renders the sim world)")
    sim = sim_drivers(world, loaded, seed, time_scale)
    air = None if url.kind == "sim" else AirRobot(make_robot(url), sim.robot)
    ext: Extruder | None = sim.extruder
    if extruder is not None and sim.extruder is not None:
        ext = AirExtruder(make_extruder(extruder, loaded.profile), sim.extruder)
    if air is not None and scans:
        raise RunError("an air run of a tape scan is not supported: the sim profiler follows the sim robot only")
    robot = guard(air or sim.robot, loaded.profile, speed_scale)
    return Devices(robot, sim.camera, world, air, ext, sim.profiler, sim.pose_stream)


def check_vacuum_inputs(robot: Robot, loaded: LoadedRecipe) -> None:
    """Read every vacuum sensor the recipe's tools have, so a robot that cannot (an ABB server without the
    I/O codes, an unconfigured signal) is found before anything moves."""
    used = {t.tool for t in loaded.recipe.tasks}
    for tool in loaded.profile.tools:
        if tool.name in used and tool.kind == "vacuum" and tool.vacuum_input is not None:
            try:
                robot.digital_input(tool.vacuum_input)
            except CellError as exc:
                raise DeviceError(f"the vacuum sensor of tool {tool.name!r} cannot be read: {exc}") from exc


def start_devices(devices: Devices, loaded: LoadedRecipe, progress: Progress) -> None:
    """Connect every device (reporting all failures at once), declare the tool, and in an air run put the
    simulated flange where the real one is."""
    connect_all(
        {"robot": devices.robot, "camera": devices.camera}
        | ({"extruder": devices.extruder} if devices.extruder is not None else {})
        | ({"profiler": devices.profiler} if devices.profiler is not None else {})
        | ({"pose stream": devices.pose_stream} if devices.pose_stream is not None else {})
    )
    try:
        if devices.air is None:
            check_vacuum_inputs(devices.robot, loaded)
        tool = progress.active_tool or loaded.profile.tools[0].name
        devices.robot.set_tool(tool, pose_from_xyzrpy(loaded.profile.tool(tool).tcp))
        if devices.air is not None:
            devices.air.follow()
    except BaseException:
        close_devices(devices)
        raise


def close_devices(devices: Devices) -> None:
    """Close every device of a run that will not start (each one tried, whatever the others do)."""
    for dev in (devices.robot, devices.camera, devices.extruder, devices.profiler, devices.pose_stream):
        if dev is None:
            continue
        try:
            dev.close()
        except CellError:
            pass


def _planned(loaded: LoadedRecipe, progress: Progress) -> int:
    n = 0
    for i, task in enumerate(loaded.recipe.tasks):
        if task.kind != "pick_place":
            continue
        if task.targets is not None:
            n += len(task.targets)
        else:
            n += sum(1 for p in progress.placements if p.task == i)
    return n


def _execute(
    loaded: LoadedRecipe,
    store: RunStore,
    devices: Devices,
    progress: Progress,
    live: Callable[[str, bool], None] | None,
    stops: StopSignals,
) -> RunResult:
    """Walk the machine over connected devices (:func:`start_devices`), checkpointing every transition.

    A stop signal (``stops``) while the machine runs is a fault like any other; once the machine is in
    Fault, or has ended, no signal interrupts what follows (safing, checkpoint, summary)."""
    world = devices.world
    ctx = _context(loaded, devices, store, progress)
    t0 = time.monotonic()
    clock = (lambda: world.clock_s) if world is not None else (lambda: time.monotonic() - t0)
    store.clock = clock
    robot, camera = devices.robot, devices.camera
    total = _planned(loaded, progress)

    def checkpoint(state: str) -> None:
        record = {"state": state, "progress": progress.to_json()}
        if world is not None:
            record["world"] = world.to_json()  # with the progress, in one write: never one without the other
        write_json_atomic(store.path / "checkpoint.json", record)

    def on_transition(t: dict) -> None:
        if t["state"] == "Fault":
            stops.disarm()  # the cell is making itself safe: a signal now is counted, not raised
        store.transition(t)
        checkpoint(t["state"])
        if live is not None:
            placed = len(progress.placements)
            planned = max(total, _planned(loaded, progress))
            clock_text = f"{'sim' if world is not None else 't'} {clock():6.0f} s"
            if planned:
                text = f"{t['state']:<10} part {min(placed + 1, planned)} of {planned}  placed {placed}  {clock_text}"
            else:  # prints and inspections: by task
                n = len(loaded.recipe.tasks)
                text = f"{t['state']:<10} task {min(progress.task + 1, n)} of {n}  {clock_text}"
            live(text, t["state"] in ("Inspect", "Done", "Fault"))

    wall0 = time.perf_counter()
    machine = CellMachine(ctx, on_transition)
    try:
        final = machine.run()
    except StopRequested:  # a signal in the instant between the last transition and the machine's return
        final = machine.state
    finally:  # the end of every run, a fault or a stop signal: the heater goes off, the feed stops
        stops.disarm()
        if devices.extruder is not None:
            try:
                devices.extruder.safe_off()
                store.event("extruder_off", heater="off", feed="stopped")
            except CellError as exc:
                store.event("extruder_not_safe", error=str(exc))
    progress.done = final == "Done"
    checkpoint(final)  # again, with what the final state recorded (the fault's reason)
    others = [d for d in (devices.extruder, devices.profiler, devices.pose_stream) if d is not None]
    for dev in (robot, camera, *others):
        try:
            dev.close()
        except CellError as exc:  # a robot that dropped the connection cannot say goodbye
            store.event("close_failed", device=dev.name, error=str(exc))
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
        "sim_seconds": round(world.clock_s, 2) if world is not None else None,
        "wall_seconds": round(wall, 2),
        "run_dir": str(store.path),
        "robot": str(robot.name),
        "camera": camera.name,
        "inspect": _inspect_stats(progress),
    }
    if ctx.print_report is not None:
        summary["print"] = ctx.print_report
    if ctx.inspection_reports:
        summary["inspections"] = ctx.inspection_reports
    if world is not None:
        summary["sim_truth"] = sim_truth(world, loaded, progress.placements)
        if ctx.print_job is not None and world.bed is not None:
            job = ctx.print_job
            pt = print_truth(world.bed, job.dmap, job.crossings, job.polylines, job.corrected_at_move)
            summary["sim_truth"]["print"] = pt
            summary["sim_truth"]["map"] = {k: pt["map"][k] for k in ("accuracy", "sensitivity", "specificity")}
            summary["sim_truth"]["line_width_mm_mean"] = pt["line_width_mm_mean"]
            if "print" in summary:
                summary["print"]["intersections"]["within_1mm"] = summary["sim_truth"]["print"]["found_within_1mm"]
        if ctx.inspection_results:
            summary["sim_truth"]["inspections"] = inspection_truth(world, loaded, ctx.inspection_results)
    if stops.received:
        summary["stopped_by"] = signal.Signals(stops.first).name
    store.write_json("summary.json", summary)
    store.event("summary", **{k: v for k, v in summary.items() if k != "run_dir"})
    store.close()
    return RunResult(final, summary, stops.first)


def _context(loaded: LoadedRecipe, devices: Devices, store: RunStore, progress: Progress) -> RunContext:
    def save_map(dmap, name: str) -> None:
        npy, png = dmap.save(store.path / "maps" / name)
        store.event("map_saved", npy=npy, png=png)

    return RunContext(
        robot=devices.robot,
        camera=devices.camera,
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
    robot_url: str | None = None,
    speed_scale: float = 1.0,
    camera: str | None = None,
    record: str | Path | None = None,
    extruder: str | None = None,
    time_scale: float = 0.0,
) -> RunResult:
    """Run a recipe from the start.

    ``sim`` with the robot ``sim`` (the profile's or ``robot_url``) is a dry run; ``sim`` with a real
    robot's URL is an air run (the real arm moves, the world is simulated); without ``sim`` it is a
    production run on the real cell (``camera``: ``realsense[:SERIAL]`` or a recording; default the
    profile's). ``record`` also writes every captured frame to a ``.db3`` recording. ``time_scale``: in a
    dry run, the wall seconds each simulated second of motion takes (0, the default: as fast as it computes;
    1: real time, to watch it).
    """
    with stop_signals() as stops:
        loaded = load_recipe(recipe_path)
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
            serial = devices.camera.serial or "sim"
            devices.camera = RecordingCamera(devices.camera, RecordingWriter(record, serial=serial))
        # the tool on the flange at start: the sim's, or on the real cell the profile's first (docs say so)
        progress = Progress(active_tool=world.active_tool if world is not None else loaded.profile.tools[0].name)
        start_devices(devices, loaded, progress)  # before the run folder: a cell that cannot start leaves none
        try:
            store = RunStore.create(Path(runs_root), loaded.recipe.name, frames=frames)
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
            return _resume(run_dir, lock, stops, live, robot_url, speed_scale)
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
) -> RunResult:
    try:
        info = json.loads((run_dir / "run.json").read_text())
        ckpt = json.loads((run_dir / "checkpoint.json").read_text())
    except FileNotFoundError as exc:
        raise RunError(f"{run_dir}: not a run folder (no {Path(exc.filename).name})") from None
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as exc:
        raise RunError(f"{run_dir}: damaged run files ({exc})") from None
    if not isinstance(info, dict) or not isinstance(ckpt, dict) or not isinstance(ckpt.get("progress"), dict):
        raise RunError(f"{run_dir}: damaged run files (run.json or checkpoint.json is not a run's record)")
    world_json = ckpt.get("world") if info.get("sim") else None
    if info.get("sim") and not isinstance(world_json, dict):
        raise RunError(f"{run_dir}: damaged run files (the checkpoint of a dry run holds no sim world)")
    try:
        progress = Progress.from_json(ckpt["progress"])
    except (TypeError, ValueError, KeyError) as exc:
        raise RunError(f"{run_dir}: damaged checkpoint ({type(exc).__name__}: {exc})") from None
    if progress.done:
        raise RunError(f"{run_dir}: the run is already complete")
    loaded = load_recipe(info["recipe"])
    task = loaded.recipe.tasks[progress.task] if progress.task < len(loaded.recipe.tasks) else None
    if task is not None and task.kind == "print":
        raise RunError(
            f"{run_dir}: it stopped in a print task, and a print cannot be continued from a checkpoint yet "
            "(the bead would restart mid-line): clear the bed and start a new run"
        )
    recorded = parse_robot_url(info.get("robot", "sim"))
    url = parse_robot_url(robot_url) if robot_url else recorded
    if (url.kind == "sim") != (recorded.kind == "sim"):
        raise RunError(f"{run_dir}: the run used the robot {recorded}; it cannot be resumed with {url}")
    world = None
    if world_json is not None:
        try:
            world = SimWorld.from_json(world_json)
        except (TypeError, ValueError, KeyError, IndexError) as exc:
            raise RunError(f"{run_dir}: damaged checkpoint: its sim world ({type(exc).__name__}: {exc})") from None
        for f in world.faults.faults:
            f.fired = True
    scale = float(info.get("speed_scale", 1.0) if speed_scale is None else speed_scale)
    devices = build_devices(loaded, url, world, int(info.get("seed", 0)) + 7919, scale, info.get("camera"))
    start_devices(devices, loaded, progress)
    try:
        store = RunStore(run_dir, frames=info.get("frames", "decisions"), lock=lock)
        store.event("resume", from_state=ckpt["state"], placed=len(progress.placements), robot=str(url))
    except BaseException:
        close_devices(devices)
        raise
    return _execute(loaded, store, devices, progress, live, stops)


def run_robot(run_dir: str | Path) -> RobotURL:
    """The robot a run folder's run used."""
    try:
        info = json.loads((Path(run_dir) / "run.json").read_text())
    except (OSError, json.JSONDecodeError):
        return RobotURL("sim")
    return parse_robot_url(info.get("robot", "sim"))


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
