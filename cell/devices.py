"""Building the cell's devices from robot URLs and the cell profile, and connecting them all at once.

Robot URLs: ``sim`` (the simulated cell), ``abb://HOST[:PORT]`` (the RAPID server, port 5000 by
default; its logger task's pose stream on PORT + 1 when it is there) and ``ur://HOST`` (RTDE, whose
ports are fixed).

An *air run* (:class:`AirRobot`) moves the real robot through a recipe while the world stays
simulated: every motion goes to the real arm, then the simulated world (parts, the vacuum, the
camera's view) follows the pose the real arm reports; the vacuum is switched in the sim only.
Every robot, whatever it is, is wrapped in the safety guard (:class:`drivers.safety.GuardedRobot`).
The wrappers here (:class:`AirRobot`, :class:`AirExtruder`) have the lifecycle of :mod:`drivers.lifecycle`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from cell.air import AirExtruder, AirRobot
from cell.runs import RunError
from drivers.errors import DeviceError
from drivers.lifecycle import Lifecycle
from drivers.protocols import Camera, Extruder, PoseStream, Profiler, Robot
from drivers.realsense import RecordingWriter
from drivers.safety import GuardedRobot
from drivers.sim.camera import SimBedCamera, SimCamera, SimCellCamera, SimInspectionCamera
from drivers.sim.extruder import SimExtruder
from drivers.sim.profiler import SimPoseStream, SimProfiler
from drivers.sim.robot import SimRobot
from drivers.world.render import sim_intrinsics
from drivers.world.tape import TapeLayup
from drivers.world.world import SimWorld
from recipes.loader import LoadedRecipe
from recipes.schema import CameraSpec, CellProfile
from states.context import Progress
from vision.errors import CellError
from vision.frame import Frame
from vision.poses import pose_from_xyzrpy

ABB_DEFAULT_PORT = 5000
_URL = re.compile(r"^(?P<scheme>abb|ur)://(?P<host>[A-Za-z0-9_.\-]+|\[[0-9A-Fa-f:]+\])(?::(?P<port>\d{1,5}))?/?$")


def camera_settings(c: CameraSpec):
    """The RealSense stream settings of a camera of the cell profile."""
    from drivers.realsense import DepthFilters, StreamSettings

    f = c.filters
    return StreamSettings(
        width=c.width,
        height=c.height,
        fps=c.fps,
        depth_units_m=c.depth_units_m,
        filters=DepthFilters(f.decimation, f.spatial, f.temporal, f.hole_filling),
        warmup_frames=c.warmup_frames,
    )


def make_camera(choice: str | None, spec: CameraSpec):
    """A real camera (not connected): ``realsense``, ``realsense:SERIAL``, a recording file, or what the
    profile's entry ``spec`` says.

    The sim camera is built with the simulated world (``--sim``), not here.
    """
    from drivers.realsense import RealSenseCamera

    text = choice or spec.kind
    if text == "sim":
        raise DeviceError("the sim camera renders the simulated world: it needs --sim")
    if text == "realsense" or text.startswith("realsense:"):
        serial = text.partition(":")[2] or spec.serial
        return RealSenseCamera(serial or None, settings=camera_settings(spec))
    from pathlib import Path

    if not Path(text).is_file():
        raise DeviceError(f"camera {text!r}: expected sim, realsense, realsense:SERIAL or a recording file that exists")
    return RealSenseCamera(recording=text, settings=camera_settings(spec))


def camera_choices(choice: str | None, profile: CellProfile) -> dict[str, str | None]:
    """``--camera`` for each of the profile's cameras, by name: for a cell of one camera the choice itself; for
    a cell of several ``NAME=CHOICE[,NAME=CHOICE...]`` (the others as the profile says)."""
    names = [c.name for c in profile.cameras]
    if choice is None or len(names) == 1:
        return {n: choice.removeprefix(f"{n}=") if choice else None for n in names}
    out: dict[str, str | None] = dict.fromkeys(names)
    for part in choice.split(","):
        name, eq, value = part.partition("=")
        if not eq or not value:
            raise DeviceError(f"--camera {choice}: the cell has cameras {names}: give NAME=CHOICE for each one meant")
        if name not in out:
            raise DeviceError(f"--camera {choice}: no camera {name!r} in the cell (its cameras: {names})")
        out[name] = value
    return out


def make_cameras(choice: str | None, profile: CellProfile) -> dict[str, Camera]:
    """The real cameras of a cell (not connected), by name (:func:`camera_choices`, :func:`make_camera`).

    Two live cameras that would open the same device are refused: a cell of several RealSense cameras names
    each by its serial."""
    choices = camera_choices(choice, profile)
    live = [c.name for c in profile.cameras if (choices[c.name] or c.kind) == "realsense" and c.serial is None]
    if len(live) > 1:
        raise DeviceError(
            f"cameras {live} are RealSense cameras without a serial: each would open the first one found; give "
            "each its serial in the profile (or --camera NAME=realsense:SERIAL)"
        )
    return {c.name: make_camera(choices[c.name], c) for c in profile.cameras}


@dataclass(frozen=True)
class RobotURL:
    kind: str  # "sim", "abb" or "ur"
    host: str = ""
    port: int | None = None

    def __str__(self) -> str:
        if self.kind == "sim":
            return "sim"
        return f"{self.kind}://{self.host}" + (f":{self.port}" if self.port is not None else "")


def parse_robot_url(url: str) -> RobotURL:
    """``sim``, ``abb://HOST[:PORT]`` or ``ur://HOST``; anything else is a ``DeviceError`` saying so."""
    text = url.strip()
    if text == "sim":
        return RobotURL("sim")
    m = _URL.match(text)
    if m is None:
        raise DeviceError(f"robot URL {url!r}: expected sim, abb://HOST[:PORT] or ur://HOST")
    kind, host, port = m["scheme"], m["host"].strip("[]"), m["port"]
    if kind == "ur":
        if port is not None:
            raise DeviceError(f"robot URL {url!r}: a UR's RTDE ports are fixed, give ur://HOST")
        return RobotURL("ur", host)
    p = int(port) if port is not None else ABB_DEFAULT_PORT
    if not 0 < p < 65536:
        raise DeviceError(f"robot URL {url!r}: port {p} is out of range")
    return RobotURL("abb", host, p)


def make_robot(url: str | RobotURL) -> Robot:
    """The driver of a real robot (not connected)."""
    u = parse_robot_url(url) if isinstance(url, str) else url
    if u.kind == "abb":
        from drivers.abb import ABBRobot

        assert u.port is not None
        return ABBRobot(u.host, u.port, logger_port=u.port + 1, name=str(u))
    if u.kind == "ur":
        from drivers.ur import URRobot

        return URRobot(u.host, name=str(u))
    raise DeviceError(f"{u}: not a real robot (the sim robot is built with the simulated world)")


def guard(robot: Robot, profile: CellProfile, speed_scale: float = 1.0) -> GuardedRobot:
    """The robot behind the cell profile's limits: workspace box, speed limit, its tools and TCPs."""
    return GuardedRobot(
        robot,
        profile.workspace.min,
        profile.workspace.max,
        profile.speeds.max_mm_s,
        speed_scale=speed_scale,
        tools={t.name: pose_from_xyzrpy(t.tcp) for t in profile.tools},
    )


Device = Robot | Camera | Extruder | Profiler | PoseStream


def connect_all(devices: dict[str, Device]) -> None:
    """Connect every device; if any fails, close those that connected and report every failure at once."""
    failures: list[str] = []
    connected: list[Device] = []
    for role, dev in devices.items():
        try:
            dev.connect()
            connected.append(dev)
        except Exception as exc:
            failures.append(f"{role} ({dev.name}): {exc}")
    if failures:
        for dev in connected:
            try:
                dev.close()
            except Exception:
                pass
        raise DeviceError("cannot connect " + "; ".join(failures))


def needs_vacuum(profile: CellProfile, tools_used: set[str]) -> bool:
    return any(t.kind == "vacuum" and t.vacuum_output is not None for t in profile.tools if t.name in tools_used)


def make_extruder(choice: str | None, profile: CellProfile):
    """A real extruder board (not connected): the ``--extruder`` device or pyserial URL, else the profile's."""
    from drivers.marlin import MarlinExtruder

    e = profile.extruder
    port = choice or (e.port if e is not None and e.kind == "marlin" else None)
    if port is None:
        raise DeviceError("no extruder device: give --extruder DEVICE or extruder: {kind: marlin, port: ...}")
    kw = {"baud": e.baud, "max_feed_chunk_mm": e.max_feed_chunk_mm} if e is not None else {}
    return MarlinExtruder(port, **kw)


# -- the simulated cell's drivers ---------------------------------------------------------------------
@dataclass
class SimDrivers:
    """The simulated drivers of a world, unconnected: a robot, the cameras by name, and what the cell has
    besides."""

    robot: SimRobot
    cameras: dict[str, Camera]
    extruder: SimExtruder | None = None
    profiler: SimProfiler | None = None
    pose_stream: SimPoseStream | None = None


def sim_drivers(world: SimWorld, loaded: LoadedRecipe, seed: int, time_scale: float = 0.0) -> SimDrivers:
    """The simulated drivers of a world as the recipe's cell profile describes them: the robot (within the
    workspace and speed limit; ``time_scale``: wall seconds a motion takes a simulated second, 0 as fast as it
    computes), the camera, the extruder of a cell with a bed and the profiler and pose stream of a cell that
    scans tapes (a profiler in the profile, tapes in the world).

    The camera renders what the world holds: a world of one kind has the camera of that kind (a printing
    cell's sees its bed, an inspection cell's its draped parts, a pick-and-place cell's the scene); a world of
    several (parts and a bed, parts and draped parts, ...) has :class:`~drivers.sim.camera.SimCellCamera`, which
    renders them all, composited by depth, at the profile's intrinsics."""
    p = loaded.profile
    robot = SimRobot(world, (p.workspace.min, p.workspace.max), p.speeds.max_mm_s, time_scale=time_scale)
    out = SimDrivers(robot, {})
    for i, c in enumerate(p.cameras):
        # the first camera's noise as it always was; each other camera's its own
        cam = _sim_camera(world, c, seed if i == 0 else seed * 101 + 7919 * i, mount=i > 0)
        if len(p.cameras) > 1:  # each camera of the cell its own name and serial, as real ones have
            cam.name, cam.serial = f"{cam.name}:{c.name}", f"{cam.serial}-{c.name.upper()}"
        out.cameras[c.name] = cam
    if world.bed is not None:
        out.extruder = SimExtruder(world.bed, world=world)
        robot.motion_listeners.append(out.extruder.motion)
    spec = p.profiler
    if spec is not None and world.tapes:
        tapes = world.tapes[0] if len(world.tapes) == 1 else TapeLayup(world.tapes)
        out.profiler = SimProfiler(
            robot,
            tapes,
            pose_from_xyzrpy(spec.T_tcp_sensor),
            rate_hz=spec.rate_hz,
            points_per_profile=spec.points,
            fov_mm=spec.line_mm,
            seed=seed,
        )
        out.pose_stream = SimPoseStream(robot, spec.pose_rate_hz)
    return out


def _sim_camera(world: SimWorld, c: CameraSpec, seed: int, mount: bool) -> Camera:
    """The sim camera of the profile's entry ``c``: it renders what the world holds from where the camera is
    (``mount``: mounted as the world's ``cam_mounts[c.name]``, else as its first camera; fixed: its
    ``T_base_cam``)."""
    K, w, h = sim_intrinsics(c.width, c.height, c.fx_px)
    fixed = pose_from_xyzrpy(c.T_base_cam) if c.mounting == "fixed" else None
    name = c.name if mount else None
    kinds = sum((bool(world.scene.boxes), world.bed is not None, world.textile is not None))
    if kinds > 1:
        return SimCellCamera(world, K, w, h, seed=seed, T_base_cam=fixed, mount=name)
    if world.bed is not None:
        return SimBedCamera(world, world.bed, K, w, h, seed=seed, mount=name)
    if world.textile is not None or fixed is not None:
        return SimInspectionCamera(world, K, w, h, seed=seed, T_base_cam=fixed, mount=name)
    return SimCamera(world, seed=seed, mount=name)


# -- the devices of a run ------------------------------------------------------------------------------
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
    """The run's devices: the guarded robot, the cameras by name, and in a dry or air run the simulated world."""

    robot: Robot
    cameras: dict[str, Camera]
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
        return Devices(real, make_cameras(camera, loaded.profile), None, extruder=ext)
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
    return Devices(robot, sim.cameras, world, air, ext, sim.profiler, sim.pose_stream)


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
        {"robot": devices.robot}
        | {(f"camera {n!r}" if len(devices.cameras) > 1 else "camera"): c for n, c in devices.cameras.items()}
        | ({"extruder": devices.extruder} if devices.extruder is not None else {})
        | ({"profiler": devices.profiler} if devices.profiler is not None else {})
        | ({"pose stream": devices.pose_stream} if devices.pose_stream is not None else {})
    )
    try:
        # the vacuum sensors are read on the real robot in an air run too (a read switches nothing): a server
        # without the I/O codes, or an index with no signal, is found before the arm moves, not at the cell
        check_vacuum_inputs(devices.air.real if devices.air is not None else devices.robot, loaded)
        tool = progress.active_tool or loaded.profile.tools[0].name
        devices.robot.set_tool(tool, pose_from_xyzrpy(loaded.profile.tool(tool).tcp))
        if devices.air is not None:
            devices.air.follow()
    except BaseException:
        close_devices(devices)
        raise


def close_devices(devices: Devices) -> None:
    """Close every device of a run that will not start (each one tried, whatever the others do)."""
    for dev in (devices.robot, *devices.cameras.values(), devices.extruder, devices.profiler, devices.pose_stream):
        if dev is None:
            continue
        try:
            dev.close()
        except CellError:
            pass
