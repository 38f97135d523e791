"""A ready-made simulated scanning rig for benchmarks and tests: a robot carrying an AFP head and a laser
profiler over a simulated tape, and a scan along the tape's path.

:func:`build_scan_cell` makes the rig (a world, a robot whose TCP is the compaction roller, the profiler
behind it, a pose stream); :func:`scan_tape` scans the tape at a standoff and returns the base-frame
:class:`~vision.profiles.ProfileRecording`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivers.sim.profiler import DEFAULT_T_TCP_SENSOR, SimPoseStream, SimProfiler
from drivers.sim.robot import SimRobot
from drivers.world.scene import Scene
from drivers.world.tape import SimTape
from drivers.world.world import SimTool, SimWorld
from vision.poses import invert, pose_from_xyzrpy
from vision.profiles import ProfileRecording
from vision.trajectory import profile_recording
from vision.trajectory import scan_poses as trajectory_scan_poses


@dataclass
class ScanCell:
    """A simulated scanning cell: world, robot (connected), profiler (connected), pose stream (connected) and tape."""

    world: SimWorld
    robot: SimRobot
    profiler: SimProfiler
    pose_stream: SimPoseStream
    tape: SimTape

    def scan(self, standoff_mm: float = 65.0, speed_mm_s: float = 25.0) -> ProfileRecording:
        return scan_tape(self.robot, self.profiler, self.pose_stream, self.tape, standoff_mm, speed_mm_s)


def build_scan_cell(
    tape: SimTape,
    surface=None,
    T_tcp_sensor: np.ndarray = DEFAULT_T_TCP_SENSOR,
    seed: int = 0,
    rate_hz: float = 100.0,
    pose_rate_hz: float = 50.0,
    points_per_profile: int = 1280,
    fov_mm: float = 40.0,
    noise_um: float = 2.0,
    vibration_um: float = 30.0,
    T_flange_tcp: np.ndarray | None = None,
    workspace: tuple = ((-2000.0, -2000.0, -200.0), (2000.0, 2000.0, 2000.0)),
    home: Sequence[float] = (0.0, 0.0, 400.0, 180.0, 0.0, 0.0),
    **profiler_kwargs,
) -> ScanCell:
    """A world with the tool surface (the table at ``tape.tool_z``), a robot carrying an ``afp_head`` tool
    whose TCP is the roller (250 mm from the flange unless ``T_flange_tcp``), and the profiler mounted on it
    at ``T_tcp_sensor``; the robot stands at ``home`` (``[x, y, z, roll, pitch, yaw]``). The profiler sees
    ``surface`` (a :class:`~drivers.world.tape.TapeLayup` the tape is one of), or the tape alone."""
    T_flange_tcp = pose_from_xyzrpy([0.0, 0.0, 250.0, 0.0, 0.0, 0.0]) if T_flange_tcp is None else T_flange_tcp
    tool = SimTool("afp_head", np.asarray(T_flange_tcp, float), [], None, None)
    world = SimWorld(
        scene=Scene(boxes=[], chessboard=None, table_z=float(tape.tool_z)),
        tools={tool.name: tool},
        T_flange_cam=np.eye(4),
        T_base_flange=pose_from_xyzrpy(home) @ invert(tool.T_flange_tcp),
        active_tool=tool.name,
    )
    robot = SimRobot(world, workspace)
    robot.connect()
    profiler = SimProfiler(
        robot,
        tape if surface is None else surface,
        T_tcp_sensor,
        rate_hz=rate_hz,
        points_per_profile=points_per_profile,
        fov_mm=fov_mm,
        noise_um=noise_um,
        vibration_um=vibration_um,
        seed=seed,
        **profiler_kwargs,
    )
    profiler.connect()
    pose_stream = SimPoseStream(robot, pose_rate_hz)
    pose_stream.connect()
    return ScanCell(world, robot, profiler, pose_stream, tape)


def scan_poses(
    tape: SimTape, standoff_mm: float, step_mm: float | None = None, s_range: tuple[float, float] | None = None
) -> list[np.ndarray]:
    """Sensor poses ``T_base_sensor`` along the tape's path from arc length ``s_range[0]`` to ``s_range[1]``
    (default: all of it), ``standoff_mm`` above the true tool surface
    (:func:`vision.trajectory.scan_poses`); on a curved tool the path is cut into pieces of at most
    ``step_mm`` (default 10 mm) so the standoff follows the surface."""
    curved = any(k != 0.0 for k in tape.tool_curvature_per_mm) or getattr(tape, "mould", None) is not None
    step = step_mm if step_mm is not None else (10.0 if curved else None)
    return trajectory_scan_poses(tape.path, standoff_mm, surface_z=tape.surface_z, step_mm=step, s_range=s_range)


def scan_tape(
    robot: SimRobot,
    profiler: SimProfiler,
    pose_stream: SimPoseStream,
    tape: SimTape,
    standoff_mm: float = 65.0,
    speed_mm_s: float = 25.0,
    approach_speed_mm_s: float = 200.0,
    T_tcp_sensor: np.ndarray | None = None,
    margin_mm: float = 1.0,
) -> ProfileRecording:
    """Scan the tape from ``margin_mm`` after its path's start to ``margin_mm`` before its end (the laser line
    lying exactly on a cut end of the tape would see a ragged half tape) and return the base-frame recording.

    The robot first moves (not recording) to the first of :func:`scan_poses`, then the pose stream and the
    profiler are started, the robot moves through the rest at ``speed_mm_s``, both are stopped, and the
    profiles within the span of the poses are placed with them (:func:`vision.trajectory.profile_recording`)
    and the mounting ``T_tcp_sensor`` the controller believes (default: the profiler's true one).
    """
    T_tcp_sensor = profiler.T_tcp_sensor if T_tcp_sensor is None else np.asarray(T_tcp_sensor, float)
    T_sensor_tcp = invert(T_tcp_sensor)
    poses = scan_poses(tape, standoff_mm, s_range=(margin_mm, tape.length_mm - margin_mm))
    robot.move_linear(poses[0] @ T_sensor_tcp, approach_speed_mm_s)
    pose_stream.start()
    profiler.start()
    for T in poses[1:]:
        robot.move_linear(T @ T_sensor_tcp, speed_mm_s)
    batch = profiler.stop()
    t_pose, T_pose = pose_stream.stop()
    batch = batch.between(t_pose[0], t_pose[-1])
    return profile_recording(batch, t_pose, T_pose, T_tcp_sensor)
