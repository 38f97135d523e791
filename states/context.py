"""The run context the state routines share: the devices, the recipe, and the progress of the run.

Structure (what the cell is, what the recipe asks) is kept apart from state (what has been done),
and the state is what the checkpoint stores: :meth:`RunContext.checkpoint` and :meth:`RunContext.restore`
round-trip it, so a run stopped in Fault continues without redoing or skipping work.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.protocols import Camera, Extruder, PoseStream, Profiler, Robot
from recipes.loader import LoadedRecipe
from recipes.schema import (
    CameraSpec,
    FibreInspectTask,
    PickPlaceTask,
    PrintTask,
    TapeInspectTask,
    ToolSpec,
    task_camera,
)
from vision.calibration import load_calibration
from vision.detect import Detection
from vision.errors import CellError
from vision.frame import Frame
from vision.materials import Material
from vision.poses import invert, pose_from_xyzrpy, pose_to_xyzrpy

#: Press a vacuum cup this far into a part's top face (the tool's spring takes it), mm.
PRESS_MM = 2.0
#: Clearance above parts for approach and retreat, mm.
CLEARANCE_MM = 80.0


class RoutineError(CellError):
    """A routine cannot go on (no part found, no vacuum, a lost part...); the message says why."""


@dataclass
class Placement:
    """A part placed: where it was meant to go and what Inspect measured."""

    task: int
    target: int  # index of the target within the task (fixed list index, or row-filling order)
    material: str
    planned: list[float]  # bottom-face centre [x, y, z, roll, pitch, yaw]
    row: int | None = None
    measured: list[float] | None = None  # [x, y, yaw] of the top-face centre, from Inspect
    error_mm: float | None = None  # in the x-y plane: hypot of the errors along and across the part
    error_deg: float | None = None  # of the yaw
    measured_top_z: float | None = None  # height of the top face, from Inspect (base z, mm)
    error_z_mm: float | None = None  # the top face's height less the planned one (negative: below plan)
    tilt_deg: float | None = None  # angle between the top face's normal and the planned one
    #: how Inspect measured it: "detected" (the detection found it), "plan" (against the plan's edges, its
    #: neighbours too close to separate), "height" (its top face only: its sides were not found), "unseen"
    inspected: str | None = None


@dataclass
class RowState:
    """Running counters of row filling: which row, how far along it the next module starts."""

    row: int = 0
    progress_mm: float = 0.0  # along the row, from the row origin to the next module's start
    offset_mm: float = 0.0  # measured drift of this row fed forward into the next target


@dataclass
class CameraCalibration:
    """A camera's mounting on the flange as the chessboard calibration found it, and when."""

    T_flange_cam: list[list[float]]
    picks: int  # number of placements when calibrated
    task: int  # the task it was calibrated for


@dataclass
class Progress:
    """What has been done: the serialisable part of the context (the checkpoint)."""

    task: int = 0
    placements: list[Placement] = field(default_factory=list)
    rows: dict[int, RowState] = field(default_factory=dict)
    active_tool: str | None = None
    #: the eye-in-hand cameras calibrated so far, by name (the last calibration of each)
    calibrations: dict[str, CameraCalibration] = field(default_factory=dict)
    holding: str | None = None  # material held
    T_tcp_part: list[list[float]] | None = None
    retries: int = 0
    faults: list[str] = field(default_factory=list)
    printed_tasks: list[int] = field(default_factory=list)  # print tasks finished
    inspected_tasks: list[int] = field(default_factory=list)  # inspections made: inspect tasks, and prints
    #: placements whose position Inspect could not measure (flagged by an ``inspect_unseen`` event)
    inspect_unseen: int = 0
    #: the irreversible act under way, committed before it is done and cleared once its outcome is recorded
    #: (``{"act": "release", "placement": {...}}``): a run stopped in between resolves it by looking
    intent: dict[str, Any] | None = None
    done: bool = False

    def to_json(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "placements": [p.__dict__ for p in self.placements],
            "rows": {str(k): v.__dict__ for k, v in self.rows.items()},
            "active_tool": self.active_tool,
            "calibrations": {k: dict(c.__dict__) for k, c in self.calibrations.items()},
            "holding": self.holding,
            "T_tcp_part": self.T_tcp_part,
            "retries": self.retries,
            "faults": list(self.faults),
            "printed_tasks": list(self.printed_tasks),
            "inspected_tasks": list(self.inspected_tasks),
            "inspect_unseen": self.inspect_unseen,
            "intent": self.intent,
            "done": self.done,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Progress:
        nested = ("placements", "rows", "calibrations", *LEGACY_CALIBRATION)
        p = cls(**{k: v for k, v in d.items() if k not in nested})
        p.placements = [Placement(**x) for x in d.get("placements", [])]
        p.rows = {int(k): RowState(**v) for k, v in d.get("rows", {}).items()}
        p.calibrations = {k: CameraCalibration(**v) for k, v in d.get("calibrations", {}).items()}
        if d.get("T_flange_cam") is not None:  # a checkpoint of a cell of one camera, written before cameras:
            p.calibrations.setdefault(
                "camera",
                CameraCalibration(d["T_flange_cam"], d.get("calibrated_picks") or 0, d.get("calibrated_task") or 0),
            )
        return p


#: the keys of a checkpoint written before a cell could have several cameras (one camera, called ``camera``)
LEGACY_CALIBRATION = ("T_flange_cam", "calibrated_picks", "calibrated_task")


@dataclass
class RunContext:
    """Everything a routine needs. ``event`` logs, ``save_frame`` and ``save_image`` keep artifacts."""

    robot: Robot
    cameras: dict[str, Camera]  # the cell's cameras by the names the profile gives them
    loaded: LoadedRecipe
    event: Callable[..., None]
    save_frame: Callable[[str, Frame, bool], str]
    save_image: Callable[[str, np.ndarray], str]
    progress: Progress = field(default_factory=Progress)
    extruder: Extruder | None = None
    save_map: Callable[[Any, str], None] | None = None  # keeps a print's deposit map (.npy and .png)
    save_text: Callable[[str, str], str] | None = None  # keeps a text artifact at a path within the run
    artifact_path: Callable[[str], Any] | None = None  # where an artifact written by its own writer goes
    commit: Callable[[], None] = lambda: None  # writes the checkpoint now (before an irreversible act)
    profiler: Profiler | None = None
    pose_stream: PoseStream | None = None
    # reports of the inspections done (for the summary), and their results (for the sim's scoring)
    inspection_reports: list[dict] = field(default_factory=list)
    inspection_results: dict[int, Any] = field(default_factory=dict)
    # transient state of the print being made (states.print_.PrintJob) and its report for the summary
    print_job: Any = None
    print_report: dict | None = None
    # transient state of the part being worked on
    chosen: Detection | None = None
    verify_failures: int = 0
    error: BaseException | None = None
    _calibration_files: dict[str, np.ndarray] = field(default_factory=dict)  # T_tcp_cam of each camera's file

    # -- structure --------------------------------------------------------------------------------
    @property
    def profile(self):
        return self.loaded.profile

    @property
    def recipe(self):
        return self.loaded.recipe

    def material(self, name: str) -> Material:
        return self.loaded.material(name)

    def task(self) -> PickPlaceTask | PrintTask | FibreInspectTask | TapeInspectTask | None:
        tasks = self.recipe.tasks
        return tasks[self.progress.task] if self.progress.task < len(tasks) else None

    def tool_spec(self, name: str | None = None) -> ToolSpec:
        return self.profile.tool(name or self.progress.active_tool or self.profile.tools[0].name)

    def T_flange_tcp(self, tool: str | None = None) -> np.ndarray:
        return pose_from_xyzrpy(self.tool_spec(tool).tcp)

    # -- the camera in use, and its mounting ---------------------------------------------------------
    @property
    def camera_spec(self) -> CameraSpec:
        """The profile's entry of the camera in use: the current task's (the one it names, or the cell's default
        for its kind); between tasks, or for a task that uses none (a tape scan), the cell's first."""
        task = self.task()
        spec = None if task is None else task_camera(self.profile, task)
        return spec if spec is not None else self.profile.cameras[0]

    @property
    def camera(self) -> Camera:
        """The camera in use (:attr:`camera_spec`)."""
        return self.cameras[self.camera_spec.name]

    def T_flange_cam(self) -> np.ndarray:
        """The camera in use on the flange: calibrated if it has been, else the profile's nominal mounting."""
        cal = self.progress.calibrations.get(self.camera_spec.name)
        if cal is not None:
            return np.array(cal.T_flange_cam)
        nominal = self._nominal_T_flange_cam()
        if nominal is None:
            raise RoutineError(
                f"camera {self.camera_spec.name!r} has no mounting: calibrate first or give its T_tcp_cam"
            )
        return nominal

    def _nominal_T_flange_cam(self) -> np.ndarray | None:
        """The mounting the profile gives the camera in use: its calibration file if it names one, else
        ``T_tcp_cam``.

        A calibration file made for another camera or tool is refused (``CalibrationError``).
        """
        cam = self.camera_spec
        if cam.calibration is not None:
            if cam.name not in self._calibration_files:
                path = (self.loaded.profile_path.parent / cam.calibration).resolve()
                serial = cam.serial or self.camera.serial
                self._calibration_files[cam.name] = load_calibration(
                    path, camera_serial=serial, tool=cam.tool
                ).T_tcp_cam
            return self.T_flange_tcp(cam.tool) @ self._calibration_files[cam.name]
        if cam.T_tcp_cam is None:
            return None
        return self.T_flange_tcp(cam.tool) @ pose_from_xyzrpy(cam.T_tcp_cam)

    def nominal_T_tcp_cam(self) -> np.ndarray | None:
        """The profile's nominal camera mounting for the tool in use, if it gives one."""
        nominal = self._nominal_T_flange_cam()
        return None if nominal is None else invert(self.T_flange_tcp()) @ nominal

    def T_tcp_cam(self) -> np.ndarray:
        return invert(self.T_flange_tcp()) @ self.T_flange_cam()

    def camera_view_mm(self, distance_mm: float) -> tuple[float, float]:
        """The camera's field of view (width, height) in mm on a plane ``distance_mm`` in front of it."""
        cam = self.camera
        K, w, h = cam.K, cam.width, cam.height
        if K is None or w is None or h is None:
            raise RoutineError(f"the camera {cam.name} does not know its intrinsics yet: it is not connected")
        return distance_mm * w / K[0, 0], distance_mm * h / K[1, 1]

    def capture(self, name: str) -> Frame:
        """Capture a frame and fill in ``T_base_cam``: from the robot pose and the camera mounting, or a fixed
        camera's calibrated pose."""
        frame = self.camera.capture()
        cam = self.camera_spec
        if cam.mounting == "fixed":
            frame.T_base_cam = pose_from_xyzrpy(cam.T_base_cam)
        else:
            frame.T_base_cam = self.robot.tcp_pose() @ self.T_tcp_cam()
        return frame

    def keep(self, name: str, frame: Frame, decision: bool) -> None:
        """Keep a captured frame in the run (``decision``: a choice or a measurement was taken on it)."""
        path = self.save_frame(name, frame, decision)
        self.event("capture", name=name, frame=path or None, decision=decision)

    # -- motion helpers -----------------------------------------------------------------------------
    def travel(self, T_base_tcp: np.ndarray, joint: bool = False) -> None:
        speed = min(self.profile.speeds.travel_mm_s, self.profile.speeds.max_mm_s)
        move = self.robot.move_joint if joint else self.robot.move_linear
        move(T_base_tcp, speed, tool=self.progress.active_tool)

    def approach(self, T_base_tcp: np.ndarray) -> None:
        speed = min(self.profile.speeds.approach_mm_s, self.profile.speeds.max_mm_s)
        self.robot.move_linear(T_base_tcp, speed, tool=self.progress.active_tool)

    def camera_over(self, x: float, y: float, z_cam: float, yaw_deg: float) -> np.ndarray:
        """The TCP pose that puts the camera at (x, y, z_cam) looking down, its x axis along ``yaw_deg``.

        Of the two camera yaws that look the same (``yaw`` and ``yaw + 180``), the one that turns the
        wrist least from where it is now.
        """
        here = self.robot.tcp_pose()
        best, best_turn = None, np.inf
        for yaw in (yaw_deg, yaw_deg + 180.0):
            T = pose_from_xyzrpy([x, y, z_cam, 180.0, 0.0, yaw]) @ invert(self.T_tcp_cam())
            turn = yaw_turn_deg(here, T)
            if turn < best_turn:
                best, best_turn = T, turn
        return best

    def tool_down_at(self, x: float, y: float, z: float, yaw_deg: float) -> np.ndarray:
        """The TCP pose at (x, y, z), tool pointing down, TCP x along ``yaw_deg`` or ``yaw + 180``."""
        here = self.robot.tcp_pose()
        cands = [pose_from_xyzrpy([x, y, z, 180.0, 0.0, yaw]) for yaw in (yaw_deg, yaw_deg + 180.0)]
        return min(cands, key=lambda T: yaw_turn_deg(here, T))

    def vacuum(self, on: bool) -> None:
        tool = self.tool_spec()
        if tool.vacuum_output is None:
            raise RoutineError(f"tool {tool.name!r} has no vacuum_output in the cell profile")
        self.robot.set_digital_output(tool.vacuum_output, on)

    def vacuum_sensed(self) -> bool:
        tool = self.tool_spec()
        if tool.vacuum_input is None:
            return True  # no sensor: trust the output
        return self.robot.digital_input(tool.vacuum_input)


def yaw_turn_deg(a: np.ndarray, b: np.ndarray) -> float:
    """How far (deg) the tool turns about base z from pose a to pose b (the wrist's unwinding cost)."""
    ya = pose_to_xyzrpy(a)[5]
    yb = pose_to_xyzrpy(b)[5]
    return float(abs((yb - ya + 180.0) % 360.0 - 180.0))
