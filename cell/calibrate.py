"""``cell calibrate``: bring up a cell's camera with its robot in one command.

The robot moves the eye-in-hand camera through views of the chessboard, waits for the arm to settle at each,
captures (three frames averaged), finds the board, and the multi-pose hand-eye calibration
(:func:`vision.calibration.solve_hand_eye`: every method, the best kept by its hold-out error) gives the camera's
mounting on the tool (``T_tcp_cam``) and, as a by-product, the board's pose in the base frame. A solve whose
residuals or conditioning are poor is refused with the reason (:func:`vision.calibration.refusals`); one that is
kept is written as the versioned calibration file the cell profile names.

The layers: the views are pure geometry (:mod:`vision.calibration_poses`), the solve and its report pure
computation (:mod:`vision.calibration`); this module moves, settles, captures and solves; the command is
:mod:`cell.cli.calibrate`.

**The views.** The first is the profile's calibration view (``poses.calibration``, or with ``center`` the same
orientation looking at that point, the board's centre as the operator found it). From what it sees the board's
pose is estimated through the nominal mounting, and the other views are aimed at the board as measured, not as the
profile says: two small tilts about perpendicular axes first, then tilts of 15-30 degrees spread around the board
with turns of up to 90 degrees about the optical axis (:func:`vision.calibration_poses.view_specs`). From the third
view that sees the board on, a first hand-eye solve replaces the nominal mounting for aiming, so the board stays
in view however far the camera is mounted from its nominal pose. A view the board would not fit in is backed off;
one the robot cannot reach is left out and the next taken instead. Every pose is checked against the workspace,
the arm's reach and the speed limit (:mod:`states.preflight`'s checks) before the first motion, and again, aimed,
before the robot moves to it; the safety guard checks every motion as well. A view whose capture does not see
the whole board is skipped and named; the run goes on while enough views (:data:`MIN_VIEWS`) can still be taken.
With ``poses_file`` the operator's own TCP poses are the views, in order, each checked before anything moves.

**Where it runs.** A dry run (``sim``: :func:`drivers.world.build.build_calibration_sim` mounts the camera off its
nominal pose and lays the board away from where the profile says, and the summary's ``sim_truth`` scores the
solve against them), an air run (``sim`` and a real robot: the real arm moves, the sim camera renders from where
it really is) and production (a real robot and the profile's, or the given, camera).

**What it leaves.** A run folder (:class:`cell.runs.RunStore`) like ``cell run``'s: ``run.json``, ``events.jsonl``,
``frames/view_NN.npz`` (each view's averaged frame, ``T_base_tcp`` among its arrays), ``overlays/view_NN.png``
(the corners found, the board where the calibration puts it, its axes), ``overlays/residuals.png`` (the residuals
per view and method), ``checkpoint.json`` (the views taken, written after each, so :func:`prepare_resume`
continues a calibration that stopped), ``summary.json``, ``profile_update.yaml`` (the lines that make the profile
use the result: the file, the board's pose, the calibration view moved over the board as found) and, in a
production run, ``previous_calibration.json`` (the file it replaced). The calibration file goes where the
profile's ``camera.calibration`` says (relative to the profile), else ``calibration/<camera serial>_<tool>.json``
beside the profile; in a dry or air run (a simulated camera) into the run folder, never over a real cell's file;
``out`` overrides either.

**Checking.** :func:`prepare` with ``check`` takes three views and solves them against the existing file: how far
the mounting moved since it was made (a knocked camera), writing nothing.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import re
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from cell.checkpoint import read_run_file
from cell.devices import Devices, RobotURL, build_devices, close_devices, parse_robot_url, start_devices
from cell.runs import RunError, RunLock, RunStore, write_json_atomic
from cell.stopping import StopRequested, StopSignals, stop_signals
from drivers.errors import DriverError, MotionRefused
from drivers.protocols import Camera
from drivers.sim.camera import SimInspectionCamera
from drivers.world.build import build_calibration_sim
from drivers.world.render import sim_intrinsics
from recipes.loader import LoadedRecipe, describe_read_error, load_profile_with_lines, read_text_file, read_yaml
from recipes.schema import CalibrationPolicy, CellProfile, Recipe
from states import preflight
from states.context import Progress
from vision.calibration import (
    BoardSpec,
    HandEyeReport,
    SolveLimits,
    board_pose_from_corners,
    draw_calibration_view,
    draw_residual_table,
    find_chessboard,
    hand_eye_report,
    load_calibration,
    refusals,
    save_calibration,
    solve_hand_eye,
)
from vision.calibration_poses import DEFAULT_VIEWS, ViewSpec, board_centre, fit_view, look_frame, view_specs
from vision.errors import CalibrationError, CellError
from vision.frame import Frame
from vision.poses import invert, is_rigid, make_pose, pose_difference, pose_from_xyzrpy, pose_to_xyzrpy

#: Fewest views a calibration may take or use: three to solve, one more to hold out.
MIN_VIEWS = 4
#: Most views one calibration takes.
MAX_VIEWS = 60
#: Frames averaged per view.
FRAMES = 3
#: Views of ``check``.
CHECK_VIEWS = 3
#: ``check`` says the mounting moved when the new solve is farther than this from the file's, mm and degrees.
CHECK_LIMIT_MM, CHECK_LIMIT_DEG = 2.0, 0.5
#: How far (mm) the board may be from where the estimates put it, before the first hand-eye estimate (the nominal
#: mounting may be some 20 mm and 5 degrees off) and after it: the margin views are fitted with.
NOMINAL_UNCERTAINTY_MM = 40.0
ESTIMATE_UNCERTAINTY_MM = 10.0
#: A first hand-eye estimate is used for aiming only when its fit is within this, mm.
ESTIMATE_FIT_MM = 5.0
#: Tilt of ``check``'s two tilted views, degrees.
CHECK_TILT_DEG = 20.0
#: On a real robot, the wait after a motion before the pose is read, and the poll until two reads agree, s.
SETTLE_S = 0.3
SETTLE_POLL_S = 0.1
SETTLE_TIMEOUT_S = 5.0
#: Two pose reads this close are the arm at rest, mm and degrees.
SETTLE_MM, SETTLE_DEG = 0.05, 0.02
#: The sim's defaults: how far off its nominal mounting it mounts the camera, and how far from where the profile
#: says it lays the board (mm, degrees).
SIM_MOUNTING = (20.0, 5.0)
SIM_BOARD = (50.0, 10.0)
#: The most poses a poses file may hold, and its largest size.
MAX_POSES_FILE_BYTES = 2**20
#: The methods the first estimate (for aiming) uses.
_QUICK_METHODS = ("PARK", "SHAH")
_XYZRPY = ("x", "y", "z", "roll", "pitch", "yaw")


class CalibrationRefused(CellError):
    """The calibration ran, but its result is not kept: too few views saw the board, the board was not seen from
    the calibration view, or the solve's residuals or conditioning are poor. The message says why (exit status 1);
    nothing is written but the run folder's record."""


@dataclass
class Options:
    """What to calibrate, and how (the command line's options; see :mod:`cell.cli.calibrate`)."""

    profile: Path
    sim: bool = False
    seed: int = 0
    robot: str | None = None
    camera: str | None = None
    #: which of the cell's cameras (a cell of several eye-in-hand cameras names it; None: its only one)
    which: str | None = None
    tool: str | None = None
    poses: int = DEFAULT_VIEWS
    poses_file: Path | None = None
    center: tuple[float, float, float] | None = None
    runs_root: Path = Path("runs")
    out: Path | None = None
    speed_scale: float = 1.0
    sim_mounting: tuple[float, float] = SIM_MOUNTING
    sim_board: tuple[float, float] = SIM_BOARD
    #: the wait after each motion (None: none in a dry run, :data:`SETTLE_S` with a real robot)
    settle_s: float | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "command": "calibrate",
            "profile": str(Path(self.profile).resolve()),
            "sim": self.sim,
            "robot": self.robot,
            "camera": self.camera,
            "which": self.which,
            "seed": self.seed,
            "tool": self.tool,
            "poses": self.poses,
            "poses_file": None if self.poses_file is None else str(Path(self.poses_file).resolve()),
            "center": None if self.center is None else list(self.center),
            "runs_root": str(self.runs_root),
            "out": None if self.out is None else str(Path(self.out).resolve()),
            "speed_scale": self.speed_scale,
            "sim_mounting": list(self.sim_mounting),
            "sim_board": list(self.sim_board),
            "settle_s": self.settle_s,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Options:
        def pair(v: object, default: tuple[float, float]) -> tuple[float, float]:
            return default if v is None else (float(v[0]), float(v[1]))  # type: ignore[index]

        return cls(
            profile=Path(d["profile"]),
            sim=bool(d["sim"]),
            robot=d.get("robot"),
            camera=d.get("camera"),
            which=d.get("which"),
            seed=int(d.get("seed", 0)),
            tool=d.get("tool"),
            poses=int(d.get("poses", DEFAULT_VIEWS)),
            poses_file=None if d.get("poses_file") is None else Path(d["poses_file"]),
            center=None if d.get("center") is None else tuple(float(v) for v in d["center"]),  # type: ignore[arg-type]
            runs_root=Path(d.get("runs_root", "runs")),
            out=None if d.get("out") is None else Path(d["out"]),
            speed_scale=float(d.get("speed_scale", 1.0)),
            sim_mounting=pair(d.get("sim_mounting"), SIM_MOUNTING),
            sim_board=pair(d.get("sim_board"), SIM_BOARD),
            settle_s=None if d.get("settle_s") is None else float(d["settle_s"]),
        )


@dataclass
class ViewRecord:
    """A view taken: its place in the pool of views, the tool pose the robot reported once settled, the corners
    found (None: the view is skipped, ``skipped`` says why), the frame kept."""

    index: int
    name: str
    spec: ViewSpec | None
    T_base_tcp: np.ndarray
    corners_px: np.ndarray | None
    skipped: str | None = None
    frame: str = ""

    def to_json(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "name": self.name,
            "spec": None if self.spec is None else self.spec.to_json(),
            "T_base_tcp": np.asarray(self.T_base_tcp).tolist(),
            "corners_px": None if self.corners_px is None else np.round(self.corners_px, 4).tolist(),
            "skipped": self.skipped,
            "frame": self.frame,
        }

    @classmethod
    def from_json(cls, d: object, n_corners: int) -> ViewRecord:
        """A view from the checkpoint; anything a run does not write there is a ``ValueError`` saying what."""
        if not isinstance(d, dict):
            raise ValueError("a view is not an object")
        index, name = d.get("index"), d.get("name")
        if not isinstance(index, int) or isinstance(index, bool) or index < 0:
            raise ValueError("a view's index is not a count")
        if not isinstance(name, str) or re.fullmatch(r"view_\d{2,3}", name) is None:
            raise ValueError("a view's name is not view_NN")
        T = _matrix(d.get("T_base_tcp"), (4, 4), "T_base_tcp")
        if not is_rigid(T, tol=1e-6):
            raise ValueError("a view's T_base_tcp is not a rigid transform")
        corners = d.get("corners_px")
        uv = None if corners is None else _matrix(corners, (n_corners, 2), "corners_px")
        skipped = d.get("skipped")
        if not (skipped is None or isinstance(skipped, str)) or (uv is None) != (skipped is not None):
            raise ValueError("a view has either its corners or why it was skipped")
        frame = d.get("frame", "")
        if frame not in ("", f"frames/{name}.npz"):
            raise ValueError(f"a view's frame is not its own (frames/{name}.npz)")
        spec = None if d.get("spec") is None else ViewSpec.from_json(d["spec"])
        return cls(index, name, spec, T, uv, skipped, frame)


def _matrix(value: object, shape: tuple[int, int], what: str) -> np.ndarray:
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what} is not a matrix of numbers") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} is not a {shape[0]}x{shape[1]} matrix of finite numbers")
    return a


@dataclass
class Outcome:
    """How a calibration (or a check) ended: its summary (what ``--json`` prints) and exit status."""

    summary: dict[str, Any]
    status: int
    message: str | None = None  # the one line of a refusal, a fault or a stop


# -- reading what the operator gives ----------------------------------------------------------------
def _profile_only(profile: CellProfile, path: Path, lines: dict) -> LoadedRecipe:
    """The profile as the device builders take it: a recipe with no tasks (nothing to print, scan or hold)."""
    recipe = Recipe.model_construct(
        name=f"calibrate-{profile.name}",
        cell=str(path),
        materials={},
        calibration=CalibrationPolicy(every="never"),
        tasks=[],
    )
    return LoadedRecipe(recipe, profile, path, path, {}, lines)


def read_poses_file(path: Path) -> list[np.ndarray]:
    """The operator's TCP poses (4, 4) from a YAML file (a list, or ``poses:`` a list, of ``[x, y, z, roll, pitch,
    yaw]`` or of ``{x, y, z, roll, pitch, yaw}``: what ``cell robot pose --cell PROFILE --tool NAME`` prints) or a
    CSV file (a header ``x,y,z,roll,pitch,yaw``, then a pose a row); mm and degrees. A problem is a
    :class:`~cell.runs.RunError` naming the file and the pose."""
    name = str(path)
    if path.suffix.lower() == ".csv":
        try:
            text = read_text_file(path, MAX_POSES_FILE_BYTES)
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise RunError(f"{name}: {describe_read_error(exc)}") from None
        rows = [r for r in csv.reader(io.StringIO(text)) if r and not r[0].lstrip().startswith("#")]
        if not rows or [c.strip().lower() for c in rows[0]] != list(_XYZRPY):
            raise RunError(f"{name}: line 1: a poses CSV starts with the header x,y,z,roll,pitch,yaw")
        raw: list[object] = [row for row in rows[1:]]
        where = [f"row {k + 2}" for k in range(len(raw))]
    elif path.suffix.lower() in (".yaml", ".yml"):
        try:
            data, _ = read_yaml(path)
        except CellError as exc:
            raise RunError(str(exc)) from None
        if isinstance(data, dict) and set(data) == {"poses"}:
            data = data["poses"]
        if not isinstance(data, list):
            raise RunError(f"{name}: a poses file holds a list of poses (or poses: a list)")
        raw = list(data)
        where = [f"poses[{k}]" for k in range(len(raw))]
    else:
        raise RunError(f"{name}: a poses file is .yaml, .yml or .csv")
    if not MIN_VIEWS <= len(raw) <= MAX_VIEWS:
        raise RunError(f"{name}: {len(raw)} poses; a calibration takes {MIN_VIEWS} to {MAX_VIEWS}")
    out = []
    for item, at in zip(raw, where, strict=True):
        if isinstance(item, dict):
            if set(item) != set(_XYZRPY):
                raise RunError(f"{name}: {at}: a pose is {{x, y, z, roll, pitch, yaw}}")
            item = [item[k] for k in _XYZRPY]
        try:
            if not isinstance(item, list) or len(item) != 6 or any(isinstance(v, bool) for v in item):
                raise ValueError
            values = [float(v) for v in item]
        except (TypeError, ValueError):
            raise RunError(f"{name}: {at}: a pose is six numbers x, y, z, roll, pitch, yaw (mm, degrees)") from None
        if (
            not all(math.isfinite(v) for v in values)
            or max(map(abs, values[:3])) > 1e6
            or max(map(abs, values[3:])) > 3600
        ):
            raise RunError(f"{name}: {at}: positions within 1e6 mm and angles within 3600 degrees, finite")
        out.append(pose_from_xyzrpy(values))
    return out


def nominal_mounting(profile: CellProfile, profile_path: Path, serial: str | None) -> tuple[np.ndarray, str]:
    """The camera's nominal mounting ``T_tcp_cam`` for the camera's tool, and where it comes from: the profile's
    ``camera.T_tcp_cam``, else its calibration file (made for the profile's ``camera.serial``, else ``serial``,
    else whichever camera it names); neither is a :class:`~cell.runs.RunError`: the views cannot be aimed without
    a rough mounting."""
    cam = profile.camera
    if cam.T_tcp_cam is not None:
        return pose_from_xyzrpy(cam.T_tcp_cam), "camera.T_tcp_cam"
    assert cam.calibration is not None  # the schema asks for one of the two
    path = (profile_path.parent / cam.calibration).resolve()
    try:
        want = cam.serial or serial or _file_serial(path)
        rec = load_calibration(path, camera_serial=want, tool=cam.tool or "")
    except CalibrationError as exc:
        raise RunError(
            f"{profile_path}: no nominal camera mounting to aim the views with ({exc}); give camera.T_tcp_cam "
            "(measured roughly: some 20 mm and 5 degrees will do) or camera.serial"
        ) from None
    return rec.T_tcp_cam, f"the calibration file {path}"


# -- the job ------------------------------------------------------------------------------------------
@dataclass
class _Estimate:
    """What the views seen so far say: the mounting (for the calibration tool) and the board, how far the board
    may be from where they put it (mm), and the camera's distance from the board."""

    T_tcp_cam: np.ndarray
    T_base_board: np.ndarray
    uncertainty_mm: float
    distance_mm: float
    solved: bool = False


@dataclass
class Job:
    """A calibration prepared and checked, nothing moved yet (:func:`prepare`, :func:`prepare_resume`):
    :attr:`url` and :meth:`describe` say what will move; :meth:`run` does it; :meth:`close` gives it up."""

    opts: Options
    check: bool
    profile: CellProfile
    profile_path: Path
    lines: dict
    loaded: LoadedRecipe
    url: RobotURL
    tool: str
    board: BoardSpec
    X_nominal: np.ndarray  # T_tcp_cam of the calibration tool, nominal
    nominal_source: str
    T_base_cam0: np.ndarray  # the first view
    T_base_board0: np.ndarray  # where the board is believed to be before anything is seen
    pool: list[ViewSpec] | None  # generated views, or
    poses: list[np.ndarray] | None  # the operator's TCP poses
    n: int  # views to take
    devices: Devices
    planned: int  # views that passed the checks before anything moved
    left_out: list[str] = field(default_factory=list)  # why the others did not
    views: list[ViewRecord] = field(default_factory=list)
    next_index: int = 0
    K: np.ndarray | None = None
    dist: np.ndarray | None = None
    serial: str = ""
    run_dir: Path | None = None  # resuming this folder
    lock: RunLock | None = None
    live: Callable[[str], None] | None = None
    _store: RunStore | None = None
    _colors: dict[str, np.ndarray] = field(default_factory=dict)
    _cams: dict[str, np.ndarray] = field(default_factory=dict)  # T_cam_board of each view seen
    _estimate: _Estimate | None = None
    _t0: float = 0.0

    # -- what it is ------------------------------------------------------------------------------
    @property
    def _camera(self) -> Camera:
        """The camera calibrated (the profile is narrowed to it: :func:`_load_profile`)."""
        return self.devices.cameras[self.profile.cameras[0].name]

    @property
    def cam_tool(self) -> str:
        assert self.profile.camera.tool is not None
        return self.profile.camera.tool

    @property
    def mode(self) -> str:
        if self.devices.world is None:
            return "production"
        return "dry run" if self.url.kind == "sim" else "air run"

    @property
    def real_robot(self) -> bool:
        return self.url.kind != "sim"

    def describe(self) -> str:
        """What will move, in a sentence (for the operator's confirmation)."""
        if self.run_dir is not None:
            left = self.n - len(self.views)
            return (
                f"This will move the real robot at {self.url} to continue the calibration in {self.run_dir}: "
                f"{left} more views of the chessboard (tool {self.tool!r}, {self.mode})."
            )
        what = "check the camera mounting in" if self.check else "calibrate the camera with"
        return (
            f"This will move the real robot at {self.url} to {what} {self.n} views of the chessboard "
            f"(tool {self.tool!r}, {self.mode})."
        )

    def _F(self, tool: str) -> np.ndarray:
        return pose_from_xyzrpy(self.profile.tool(tool).tcp)

    def to_cam_tool(self, X_tool: np.ndarray) -> np.ndarray:
        """A mounting for the calibration tool's TCP as one for the camera's tool (what the profile and the file
        give)."""
        return invert(self._F(self.cam_tool)) @ self._F(self.tool) @ X_tool

    def close(self) -> None:
        """Give the job up without running it (releases a resumed folder)."""
        close_devices(self.devices)
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    # -- checks ----------------------------------------------------------------------------------
    def pose_problem(self, T_base_tcp: np.ndarray, what: str, pose_index: int | None = None) -> str | None:
        """Why the robot may not go to ``T_base_tcp`` (the workspace, the arm's reach, the speed limit: the checks
        of :mod:`states.preflight`), or None."""
        move = preflight.Move("profile", ("poses", "calibration"), what, np.asarray(T_base_tcp, float), self.tool)
        report = preflight._Report(None, self.profile_path, self.lines)
        preflight._check_move(report, self.profile, move)
        speed = self._speed()
        if speed > self.profile.speeds.max_mm_s:  # never: the speed is clamped to it; checked all the same
            return f"{what}: {speed:g} mm/s is above the cell's limit of {self.profile.speeds.max_mm_s:g} mm/s"
        if not report.problems:
            return None
        p = report.problems[0]
        if pose_index is not None and self.opts.poses_file is not None:
            return f"{self.opts.poses_file}: pose {pose_index}: {p.message}"
        return str(p)

    def _speed(self) -> float:
        return min(self.profile.speeds.travel_mm_s, self.profile.speeds.max_mm_s)

    def intrinsics(self) -> tuple[np.ndarray, int, int]:
        """The camera's (K, width, height): its own once known, else the profile's nominal ones."""
        cam = self._camera
        if cam.K is not None and cam.width and cam.height:
            return np.asarray(cam.K, float), int(cam.width), int(cam.height)
        c = self.profile.camera
        return sim_intrinsics(c.width, c.height, c.fx_px)

    def plan(self) -> None:
        """Check every view before anything moves (raises :class:`~cell.runs.RunError` naming the problem when too
        few can be taken): the home pose and the first view, then the operator's poses (each), or the generated
        views aimed at where the board is believed to be (the first :attr:`n` that pass)."""
        problem = (
            self.pose_problem(pose_from_xyzrpy(self.profile.poses.home), f"home with tool {self.tool!r}")
            or self._first_view_problem()
        )
        if problem is not None:
            raise RunError(problem)
        if self.poses is not None:
            for k, T in enumerate(self.poses):
                if p := self.pose_problem(T, f"pose {k} of tool {self.tool!r}", k):
                    raise RunError(p)
            self.planned = len(self.poses)
            return
        assert self.pool is not None
        est = self._nominal_estimate()
        K, w, h = self.intrinsics()
        look = look_frame(est.T_base_board, self.board, self.T_base_cam0)
        ok, self.left_out = 1, []
        for k, spec in enumerate(self.pool[1:], start=1):
            if ok >= self.n:
                break
            fitted = fit_view(spec.with_distance(est.distance_mm), look, est.T_base_board, self.board, K, w, h, 0.0)
            if fitted is None:
                self.left_out.append(f"view {k}: the board would not fit in the image")
                continue
            why = self.pose_problem(fitted[1] @ invert(est.T_tcp_cam), f"calibration view {k} with tool {self.tool!r}")
            if why is not None:
                self.left_out.append(why)
                continue
            ok += 1
        self.planned = ok
        need = min(self.n, CHECK_VIEWS if self.check else MIN_VIEWS)
        if ok < need:
            raise RunError(
                f"only {ok} of the calibration views can be reached (need {need}): "
                + (self.left_out[0] if self.left_out else "no views")
            )

    def _first_view_problem(self) -> str | None:
        if self.poses is not None:
            return None
        T = self.T_base_cam0 @ invert(self.X_nominal)
        what = f"the calibration view with tool {self.tool!r}" + (" at --center" if self.opts.center else "")
        return self.pose_problem(T, what)

    def _nominal_estimate(self) -> _Estimate:
        centre = self.T_base_board0 @ np.append(board_centre(self.board), 1.0)
        d = float(np.linalg.norm(self.T_base_cam0[:3, 3] - centre[:3]))
        return _Estimate(self.X_nominal, self.T_base_board0, NOMINAL_UNCERTAINTY_MM, d)

    # -- running ---------------------------------------------------------------------------------
    def run(self, live: Callable[[str], None] | None = None) -> Outcome:
        """Connect, take the views, solve, write (or, checking, compare); the outcome and its summary. A stop
        signal stops the arm and keeps what was captured (exit status 128 + the signal)."""
        self.live = live
        self._t0 = time.perf_counter()
        with stop_signals() as stops:
            try:
                start_devices(self.devices, self.loaded, Progress(active_tool=self.tool))
            except BaseException:
                self._release()
                raise
            try:
                if not self.check:
                    self._open_store()
                return self._session(stops)
            finally:
                stops.disarm()
                close_devices(self.devices)
                self._release()

    def _release(self) -> None:
        if self._store is not None:
            self._store.close()
            self._store = None
        elif self.lock is not None:
            self.lock.release()
        self.lock = None

    def _open_store(self) -> None:
        world = self.devices.world
        if self.run_dir is None:
            self._store = RunStore.create(Path(self.opts.runs_root), f"calibrate-{self.profile.name}")
            info = self.opts.to_json() | {"robot": str(self.url), "wall_seconds": 0.0}
            write_json_atomic(self._store.path / "run.json", info)
            self._store.event("calibrate_start", profile=str(self.profile_path), mode=self.mode, robot=str(self.url))
        else:
            self._store = RunStore(self.run_dir, lock=self.lock)
            self._store.event("calibrate_resume", views=len(self.views), robot=str(self.url))
        self.lock = self._store.lock
        t0 = time.monotonic()
        self._store.clock = (lambda: world.clock_s) if world is not None else (lambda: time.monotonic() - t0)

    def _event(self, kind: str, **data: Any) -> None:
        if self._store is not None:
            self._store.event(kind, **data)

    def _say(self, text: str) -> None:
        if self.live is not None:
            self.live(text)

    def _session(self, stops: StopSignals) -> Outcome:
        cam = self._camera
        if cam.K is not None and self.K is not None and not np.allclose(cam.K, self.K, atol=1e-6):
            raise RunError("the camera is not the one the calibration began with (its intrinsics differ)")
        self.serial = self.serial or self.profile.camera.serial or cam.serial
        robot = self.devices.robot
        try:
            robot.move_joint(pose_from_xyzrpy(self.profile.poses.home), self._speed(), tool=self.tool)
            self._take_views()
            robot.move_joint(pose_from_xyzrpy(self.profile.poses.home), self._speed(), tool=self.tool)
        except StopRequested as stop:
            stops.disarm()
            return self._interrupted("stopped", f"stopped by {stop}", stop.exit_status, stopped_by=str(stop))
        except CalibrationRefused as exc:
            self._checkpoint("refused", str(exc))
            return self._finish_refused(str(exc))
        except DriverError as exc:
            stops.disarm()
            return self._interrupted("fault", f"{type(exc).__name__}: {exc}", 1)
        stops.disarm()  # from here on nothing moves: the solve and the files are not interrupted
        if self.check:
            return self._finish_check()
        return self._finish()

    def _interrupted(self, state: str, reason: str, status: int, stopped_by: str | None = None) -> Outcome:
        try:
            self.devices.robot.stop()
        except CellError as exc:
            self._event("stop_failed", error=str(exc))
        if self.check:
            return Outcome({"check": True, "views": len(self.views), "stopped_by": stopped_by}, status, reason)
        self._checkpoint(state, reason)
        hint = f"; continue with: cell calibrate --resume {self._store.path}" if self._store is not None else ""
        summary = self._summary(refused=None) | {"state": state, "reason": reason, "stopped_by": stopped_by}
        self._write_summary(summary)
        return Outcome(summary, status, f"{reason}: {self._n_used()} views kept{hint}")

    # -- the views ---------------------------------------------------------------------------------
    def _n_used(self) -> int:
        return sum(v.corners_px is not None for v in self.views)

    def _take_views(self) -> None:
        total = self.n
        while len(self.views) < total:
            if self.poses is not None:
                if self.next_index >= len(self.poses):
                    break
                k = self.next_index
                self.next_index += 1
                T_tcp, spec = self.poses[k], None  # each checked before anything moved
            else:
                assert self.pool is not None
                if self.next_index >= len(self.pool):
                    break
                k = self.next_index
                self.next_index += 1
                aimed = self._aim(k)
                if isinstance(aimed, str):
                    self._event("view_left_out", index=k, reason=aimed)
                    continue
                spec, T_tcp = aimed
            self._take(k, spec, T_tcp)
            self._checkpoint("capturing")
            if self.pool is not None and len(self.views) == 1 and self.views[0].corners_px is None:
                raise CalibrationRefused(
                    f"the chessboard is not seen from the calibration view ({self.views[0].skipped}); is it where the "
                    "profile's chessboard.pose says? jog the camera over it and give --center X Y Z (its centre)"
                )
            need = CHECK_VIEWS if self.check else MIN_VIEWS
            if self._n_used() + (total - len(self.views)) < need:
                skipped = "; ".join(f"{v.name}: {v.skipped}" for v in self.views if v.skipped)
                raise CalibrationRefused(
                    f"too few views see the whole board to calibrate: {self._n_used()} of {len(self.views)} taken, "
                    f"{total - len(self.views)} left, need {need} ({skipped})"
                )
        need = CHECK_VIEWS if self.check else MIN_VIEWS
        if self._n_used() < need:
            raise CalibrationRefused(
                f"only {self._n_used()} views see the whole board (need {need}); "
                + ("; ".join(self.left_out[:3]) or "no more views could be aimed at it")
            )

    def _aim(self, k: int) -> tuple[ViewSpec, np.ndarray] | str:
        """The k-th generated view aimed with what has been seen so far: (its spec, the TCP pose), or why it is
        left out."""
        assert self.pool is not None
        spec = self.pool[k]
        est = self._estimate or self._nominal_estimate()
        what = f"calibration view {k} with tool {self.tool!r}"
        if k == 0:
            T_cam = self.T_base_cam0
        else:
            K, w, h = self.intrinsics()
            look = look_frame(est.T_base_board, self.board, self.T_base_cam0)
            fitted = fit_view(
                spec.with_distance(est.distance_mm), look, est.T_base_board, self.board, K, w, h, est.uncertainty_mm
            )
            if fitted is None:
                return f"view {k}: the board would not fit in the image"
            spec, T_cam = fitted
        T_tcp = T_cam @ invert(est.T_tcp_cam)
        why = self.pose_problem(T_tcp, what)
        return why if why is not None else (spec, T_tcp)

    def _take(self, k: int, spec: ViewSpec | None, T_tcp: np.ndarray) -> None:
        """Move to the view, settle, capture, find the board; the view is recorded, seen or skipped."""
        name = f"view_{len(self.views):02d}"
        robot = self.devices.robot
        label = f"{name} ({len(self.views) + 1}/{self.n})"
        try:
            robot.move_linear(T_tcp, self._speed(), tool=self.tool)
        except MotionRefused as exc:
            self._record(ViewRecord(k, name, spec, robot.tcp_pose(), None, f"the robot refused the move: {exc}"))
            return
        T = self._settle()
        if T is None:
            self._record(ViewRecord(k, name, spec, robot.tcp_pose(), None, "the arm did not come to rest"))
            return
        frame = self._capture()
        after = robot.tcp_pose()
        d_mm, d_deg = pose_difference(T, after)
        if d_mm > SETTLE_MM or d_deg > SETTLE_DEG:
            self._record(ViewRecord(k, name, spec, T, None, f"the arm moved {d_mm:.2f} mm during the capture"))
            return
        est = self._estimate or self._nominal_estimate()
        frame.T_base_cam = T @ est.T_tcp_cam
        frame.extra["T_base_tcp"] = np.asarray(T, float)
        if self.K is None:
            self.K, self.dist = frame.K, frame.dist
        path = self._store.save_frame(name, frame, True) if self._store is not None else ""
        try:
            corners = find_chessboard(frame.color, self.board.pattern)
            T_cam_board = board_pose_from_corners(corners, self.board, frame.K, frame.dist)
        except CalibrationError as exc:
            rec = ViewRecord(k, name, spec, T, None, f"the whole board is not seen ({exc})", path)
            self._record(rec)
            if self._store is not None:
                text = f"{label}: skipped, the whole board is not seen"
                self._store.save_image(name, draw_calibration_view(frame.color, self.board, frame.K, label=text))
            return
        self._colors[name] = frame.color
        self._cams[name] = T_cam_board
        self._record(ViewRecord(k, name, spec, T, corners, None, path))
        self._update_estimate()

    def _record(self, view: ViewRecord) -> None:
        self.views.append(view)
        pose = [round(float(v), 3) for v in pose_to_xyzrpy(view.T_base_tcp)]
        spec = None if view.spec is None else view.spec.to_json()
        self._event(
            "view",
            name=view.name,
            index=view.index,
            spec=spec,
            T_base_tcp=pose,
            seen=view.skipped is None,
            skipped=view.skipped,
            frame=view.frame or None,
        )
        how = "board seen" if view.skipped is None else f"skipped: {view.skipped}"
        turn = "" if view.spec is None else f", tilt {view.spec.tilt_deg:.0f} deg, turn {view.spec.turn_deg:+.0f} deg"
        self._say(f"{view.name} {len(self.views)}/{self.n}{turn}: {how}")

    def _settle(self) -> np.ndarray | None:
        """The TCP pose once the arm is at rest (two reads :data:`SETTLE_POLL_S` apart agree), or None after
        :data:`SETTLE_TIMEOUT_S`; in an air run the sim then follows the arm to where it came to rest."""
        robot = self.devices.robot
        wait = self.opts.settle_s if self.opts.settle_s is not None else (SETTLE_S if self.real_robot else 0.0)
        if wait > 0:
            time.sleep(wait)
        deadline = time.monotonic() + SETTLE_TIMEOUT_S
        T = robot.tcp_pose()
        while True:
            if wait > 0:
                time.sleep(min(SETTLE_POLL_S, wait))
            T2 = robot.tcp_pose()
            d_mm, d_deg = pose_difference(T, T2)
            if d_mm <= SETTLE_MM and d_deg <= SETTLE_DEG:
                break
            if time.monotonic() > deadline:
                return None
            T = T2
        if self.devices.air is not None:
            self.devices.air.follow()
        return T2

    def _capture(self) -> Frame:
        """:data:`FRAMES` frames averaged: colour by the mean, depth by the mean of the frames that have it."""
        frames = [self._camera.capture() for _ in range(FRAMES)]
        color = np.rint(np.mean([f.color.astype(np.float32) for f in frames], axis=0)).astype(np.uint8)
        depth = np.stack([f.depth_mm.astype(np.float32) for f in frames])
        n = (depth > 0).sum(axis=0)
        mean = np.where(n > 0, depth.sum(axis=0) / np.maximum(n, 1), 0.0).astype(np.float32)
        last = frames[-1]
        return Frame(mean, color, last.K, np.eye(4), last.timestamp, last.dist, last.serial, last.frame_number)

    def _seen(self) -> tuple[list[ViewRecord], list[np.ndarray], list[np.ndarray]]:
        used = [v for v in self.views if v.corners_px is not None]
        cams = []
        for v in used:
            if v.name not in self._cams:
                assert v.corners_px is not None and self.K is not None
                self._cams[v.name] = board_pose_from_corners(v.corners_px, self.board, self.K, self.dist)
            cams.append(self._cams[v.name])
        return used, [v.T_base_tcp for v in used], cams

    def _update_estimate(self) -> None:
        """Aim the next views with what the views seen say: from three on, a first hand-eye solve (when its fit is
        good), else the nominal mounting and the mean of the boards it makes of the views."""
        used, tcps, cams = self._seen()
        if not used:
            return
        first = self._estimate or self._nominal_estimate()
        distance = float(np.linalg.norm((cams[0] @ np.append(board_centre(self.board), 1.0))[:3]))
        if len(used) >= 3 and self.pool is not None:
            try:
                cal = solve_hand_eye(tcps, cams, self.board, methods=_QUICK_METHODS)
                fit = cal.residuals[cal.method].fit_rms_mm
                if fit <= ESTIMATE_FIT_MM:
                    self._estimate = _Estimate(
                        cal.T_tcp_cam, cal.T_base_board, ESTIMATE_UNCERTAINTY_MM, distance, solved=True
                    )
                    self._event("estimate", views=len(used), method=cal.method, fit_mm=round(fit, 4))
                    return
            except CalibrationError:
                pass  # the motions do not determine it yet
        X = first.T_tcp_cam if first.solved else self.X_nominal
        boards = [Tb @ X @ Tc for Tb, Tc in zip(tcps, cams, strict=True)]
        rot = Rotation.from_matrix(np.stack([B[:3, :3] for B in boards])).mean()
        B = make_pose(rot, np.mean([B[:3, 3] for B in boards], axis=0))
        self._estimate = _Estimate(X, B, first.uncertainty_mm, distance, solved=first.solved)

    # -- the end -----------------------------------------------------------------------------------
    def _solve(self) -> tuple[HandEyeReport, list[ViewRecord]]:
        used, tcps, cams = self._seen()
        assert self.K is not None
        try:
            cal = solve_hand_eye(tcps, cams, self.board)
        except CalibrationError as exc:
            raise CalibrationRefused(f"the hand-eye solve is refused: {exc}") from None
        report = hand_eye_report(cal, tcps, cams, [v.corners_px for v in used], self.board, self.K, self.dist)
        return report, used

    def _pictures(self, report: HandEyeReport, used: list[ViewRecord]) -> None:
        """An overlay per view seen (the corners found, the board where the calibration puts it, its axes) and the
        picture of the residuals per view and method."""
        store = self._store
        if store is None:
            return
        best = report.best
        assert best.T_tcp_cam is not None and best.T_base_board is not None and self.K is not None
        for j, v in enumerate(used):
            color = self._colors.get(v.name)
            if color is None and v.frame:
                try:
                    color = Frame.load(store.path / v.frame).color
                except CellError:
                    color = None
            if color is None:
                continue
            T_cam_board = invert(v.T_base_tcp @ best.T_tcp_cam) @ best.T_base_board
            label = f"{v.name}: {best.view_px[j]:.2f} px, {best.view_mm[j]:.3f} mm ({best.method})"
            store.save_image(
                v.name, draw_calibration_view(color, self.board, self.K, self.dist, v.corners_px, T_cam_board, label)
            )
        store.save_image("residuals", draw_residual_table(report, [v.name for v in used]))

    def _finish(self) -> Outcome:
        report, used = self._solve()
        self._pictures(report, used)
        limits = SolveLimits(max_mm=self.profile.calibration_max_rms_mm)
        problems = refusals(report, limits)
        self._event("solved", **report.summary())
        if problems:
            reason = "the calibration is refused: " + "; ".join(problems)
            self._checkpoint("refused", reason)
            return self._finish_refused(reason, report)
        best = report.best
        assert best.T_tcp_cam is not None and best.T_base_board is not None and self._store is not None
        X = self.to_cam_tool(best.T_tcp_cam)
        target = self._target_file()
        if target.exists() and self.mode == "production":
            shutil.copy2(target, self._store.path / "previous_calibration.json")
        summary_methods = {name: self._method_summary(r.summary()) for name, r in report.methods.items()}
        board_xyzrpy = (float(v) for v in pose_to_xyzrpy(best.T_base_board))
        extra = {
            "T_base_board": best.T_base_board.tolist(),
            "T_base_board_xyzrpy": dict(zip(_XYZRPY, board_xyzrpy, strict=True)),
            "calibrated_with_tool": self.tool,
            "profile": str(self.profile_path.resolve()),
            "run_dir": str(self._store.path.resolve()),
            "report": report.summary() | {"methods": summary_methods},
        }
        cal = dataclasses.replace(report.calibration, T_tcp_cam=X)
        save_calibration(
            target, cal, camera_serial=self.serial, tool=self.cam_tool, date=datetime.now().astimezone(), extra=extra
        )
        self._event("written", file=str(target))
        update = self._profile_update(target, best.T_base_board)
        self._store.save_text("profile_update.yaml", self._profile_update_text(update, target))
        self._checkpoint("solved")
        summary = self._summary(report=report, file=target) | {"state": "solved", "profile_update": update}
        self._write_summary(summary)
        return Outcome(summary, 0)

    def _method_summary(self, s: dict[str, Any]) -> dict[str, Any]:
        """A method's summary with its mounting given for the camera's tool."""
        if "T_tcp_cam" in s:
            s = s | {"T_tcp_cam": _rounded(self.to_cam_tool(pose_from_xyzrpy(s["T_tcp_cam"])))}
        return s

    def _finish_refused(self, reason: str, report: HandEyeReport | None = None) -> Outcome:
        if self.check:
            summary = {"check": True, "views": len(self.views), "used": self._n_used(), "refused": reason}
            return Outcome(summary, 1, reason)
        summary = self._summary(report=report, refused=reason) | {"state": "refused"}
        self._write_summary(summary)
        return Outcome(summary, 1, reason)

    def _target_file(self) -> Path:
        """Where the calibration file goes (see the module docstring)."""
        if self.opts.out is not None:
            return Path(self.opts.out)
        if self.mode != "production":
            assert self._store is not None
            return self._store.path / "calibration.json"
        cam = self.profile.camera
        if cam.calibration is not None:
            return (self.profile_path.parent / cam.calibration).resolve()
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in f"{self.serial}_{self.cam_tool}")
        return self.profile_path.parent / "calibration" / f"{safe}.json"

    def _profile_update(self, target: Path, T_base_board: np.ndarray) -> dict[str, Any]:
        """What of the cell profile to change to use this calibration: ``camera.calibration`` (the file relative to
        the profile, or None when it lies outside the folders a profile may name files in, as a dry run's does),
        ``camera.serial`` (when the profile names none: the file is for this camera), ``chessboard`` with the
        board's pose as found, and ``poses.calibration``: the profile's calibration view moved to look at the
        board's centre as found, from the same distance (so the single-shot Calibrate state sees it whole)."""
        base = self.profile_path.resolve().parent
        try:
            rel: str | None = target.resolve().relative_to(base).as_posix()
        except ValueError:
            rel = None
        camera: dict[str, Any] = {"calibration": rel}
        if self.profile.cameras[0].name != "camera":  # an entry of cameras: (a cell of several)
            camera = {"name": self.profile.cameras[0].name, **camera}
        if self.profile.camera.serial is None:
            camera["serial"] = self.serial
        cb = self.profile.chessboard
        centre = board_centre(self.board)
        found = (T_base_board @ np.append(centre, 1.0))[:3]
        T_cal = pose_from_xyzrpy(self.profile.poses.calibration)
        believed = (pose_from_xyzrpy(cb.pose) @ np.append(centre, 1.0))[:3]
        d = float(np.linalg.norm(T_cal[:3, 3] - believed))
        view = make_pose(T_cal[:3, :3], found - d * T_cal[:3, 2])
        return {
            "camera": camera,
            "chessboard": {"pattern": list(cb.pattern), "square_mm": cb.square_mm, "pose": _rounded(T_base_board, 3)},
            "poses": {"calibration": _rounded(view, 3)},
        }

    def _profile_update_text(self, update: dict[str, Any], target: Path) -> str:
        """:meth:`_profile_update` as the YAML lines to put in the profile."""
        cam, cb = update["camera"], update["chessboard"]

        def nums(v: list[float]) -> str:
            return "[" + ", ".join(f"{x:g}" for x in v) + "]"

        base = self.profile_path.resolve().parent
        lines = [
            f"# {self.profile_path.name}: the camera's calibration and the chessboard where it was found",
            f"# ({datetime.now().astimezone().isoformat(timespec='seconds')}, {self.mode}; merge into the profile)",
        ]
        pad = "  "
        if "name" in cam:  # an entry of cameras:
            lines += ["cameras:   # the entry of this camera", f"  - name: {cam['name']}"]
            pad = "    "
        else:
            lines.append("camera:")
        lines.append(
            f"{pad}calibration: {cam['calibration']}"
            if cam["calibration"] is not None
            else f"{pad}# calibration: copy {target} into {base} (or a folder of data_dirs) and name it here"
        )
        if "serial" in cam:
            lines.append(f"{pad}serial: {cam['serial']}   # the file is for this camera")
        lines.append(
            f"chessboard: {{pattern: {nums(cb['pattern'])}, square_mm: {cb['square_mm']:g}, pose: {nums(cb['pose'])}}}"
        )
        lines += [
            "poses:",
            f"  calibration: {nums(update['poses']['calibration'])}   # over the board's centre as found",
        ]
        return "\n".join(lines) + "\n"

    def _summary(
        self, report: HandEyeReport | None = None, file: Path | None = None, refused: str | None = None
    ) -> dict[str, Any]:
        s: dict[str, Any] = {
            "profile": str(self.profile_path.resolve()),
            "mode": self.mode,
            "robot": str(self.url),
            "camera_serial": self.serial,
            "tool": self.cam_tool,
            "calibrated_with_tool": self.tool,
            "views": len(self.views),
            "used": self._n_used(),
            "skipped": [{"view": v.name, "reason": v.skipped} for v in self.views if v.skipped],
            "method": None,
            "residual": None,
            "conditioning": None,
            "methods": None,
            "T_tcp_cam": None,
            "board_pose": None,
            "file": None if file is None else str(Path(file).resolve()),
            "run_dir": None if self._store is None else str(self._store.path.resolve()),
            "refused": refused,
            "wall_seconds": round(time.perf_counter() - self._t0, 2),
        }
        if report is not None:
            best = report.best
            assert best.T_tcp_cam is not None and best.T_base_board is not None
            X = self.to_cam_tool(best.T_tcp_cam)
            s |= {
                "method": best.method,
                "residual": {
                    "mm": _num(best.score_mm),
                    "deg": _num(best.score_deg),
                    "px": _num(best.reprojection_px),
                    "kind": "hold-out" if math.isfinite(best.holdout_mm) else "fit",
                },
                "conditioning": report.conditioning.summary(),
                "methods": {name: self._method_summary(r.summary()) for name, r in report.methods.items()},
                "T_tcp_cam": _rounded(X),
                "board_pose": _rounded(best.T_base_board),
            }
            truth = self.sim_truth()
            if truth is not None:
                X_true, B_true = truth
                e_mm, e_deg = pose_difference(X_true, X)
                b_mm, b_deg = pose_difference(B_true, best.T_base_board)
                s["sim_truth"] = {
                    "error_mm": round(e_mm, 4),
                    "error_deg": round(e_deg, 4),
                    "board_error_mm": round(b_mm, 4),
                    "board_error_deg": round(b_deg, 4),
                    "T_tcp_cam": _rounded(X_true),
                    "board_pose": _rounded(B_true),
                }
        return s

    def sim_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """In a dry or air run, the sim's true mounting (for the camera's tool) and board pose."""
        world = self.devices.world
        if world is None or world.scene.chessboard is None:
            return None
        return invert(self._F(self.cam_tool)) @ world.T_flange_cam, world.scene.chessboard.T_base_board

    def _write_summary(self, summary: dict[str, Any]) -> None:
        if self._store is None:
            return
        run_json = self._store.path / "run.json"
        try:
            info = read_run_file(self._store.path, "run.json")
            if isinstance(info, dict):
                info["wall_seconds"] = float(info.get("wall_seconds") or 0.0) + summary["wall_seconds"]
                write_json_atomic(run_json, info)
        except RunError:
            pass
        self._store.write_json("summary.json", summary)
        self._store.event("summary", **{k: v for k, v in summary.items() if k not in ("run_dir", "profile_update")})

    def _checkpoint(self, state: str, reason: str | None = None) -> None:
        if self._store is None:
            return
        record = {
            "state": state,
            "reason": reason,
            "next": self.next_index,
            "n": self.n,
            "pool": None if self.pool is None else [s.to_json() for s in self.pool],
            "poses": None if self.poses is None else [T.tolist() for T in self.poses],
            "T_base_cam0": self.T_base_cam0.tolist(),
            "K": None if self.K is None else self.K.tolist(),
            "dist": None if self.dist is None else np.asarray(self.dist).tolist(),
            "serial": self.serial,
            "views": [v.to_json() for v in self.views],
        }
        write_json_atomic(self._store.path / "checkpoint.json", record)

    # -- checking an existing calibration -----------------------------------------------------------
    def _finish_check(self) -> Outcome:
        used, tcps, cams = self._seen()
        try:
            cal = solve_hand_eye(tcps, cams, self.board)
        except CalibrationError as exc:
            return self._finish_refused(f"the check's solve is refused: {exc}")
        X_now = self.to_cam_tool(cal.T_tcp_cam)
        X_file = self.to_cam_tool(self.X_nominal)
        moved_mm, moved_deg = pose_difference(X_file, X_now)
        boards = [Tb @ self.X_nominal @ Tc for Tb, Tc in zip(tcps, cams, strict=True)]
        spread = max(pose_difference(a, b)[0] for a in boards for b in boards)
        b_mm, b_deg = pose_difference(pose_from_xyzrpy(self.profile.chessboard.pose), cal.T_base_board)
        within = moved_mm <= CHECK_LIMIT_MM and moved_deg <= CHECK_LIMIT_DEG
        s: dict[str, Any] = {
            "check": True,
            "file": self.nominal_source.removeprefix("the calibration file "),
            "mode": self.mode,
            "views": len(self.views),
            "used": len(used),
            "method": cal.method,
            "moved_mm": round(moved_mm, 4),
            "moved_deg": round(moved_deg, 4),
            "within_limits": within,
            "limits": {"mm": CHECK_LIMIT_MM, "deg": CHECK_LIMIT_DEG},
            "T_tcp_cam": _rounded(X_now),
            "T_tcp_cam_file": _rounded(X_file),
            "board_pose": _rounded(cal.T_base_board),
            "board_moved_mm": round(b_mm, 4),
            "board_moved_deg": round(b_deg, 4),
            "views_disagree_mm": round(spread, 4),
            "wall_seconds": round(time.perf_counter() - self._t0, 2),
        }
        truth = self.sim_truth()
        if truth is not None:
            e_mm, e_deg = pose_difference(truth[0], X_now)
            s["sim_truth"] = {"error_mm": round(e_mm, 4), "error_deg": round(e_deg, 4)}
        if within:
            return Outcome(s, 0)
        return Outcome(
            s,
            1,
            f"the camera mounting moved {moved_mm:.2f} mm and {moved_deg:.3f} deg since the calibration "
            f"(limits {CHECK_LIMIT_MM:g} mm, {CHECK_LIMIT_DEG:g} deg): recalibrate with cell calibrate",
        )


def _num(v: float) -> float | None:
    return round(float(v), 4) if math.isfinite(v) else None


def _rounded(T: np.ndarray, digits: int = 4) -> list[float]:
    return [round(float(v), digits) + 0.0 for v in pose_to_xyzrpy(T)]


# -- preparing ------------------------------------------------------------------------------------------
def _load_profile(path: Path, which: str | None = None) -> tuple[CellProfile, dict]:
    """The cell profile at ``path``, as a cell of the one camera calibrated: ``which``, or the profile's only
    eye-in-hand camera."""
    profile, lines = load_profile_with_lines(path)
    names = [c.name for c in profile.cameras]
    if which is not None:
        if which not in names:
            raise RunError(f"{path}: --which {which}: no camera {which!r} in the cell (its cameras: {names})")
        cam = profile.camera_named(which)
    elif len(names) == 1:
        cam = profile.cameras[0]
    else:
        on_robot = [c.name for c in profile.cameras if c.mounting == "eye_in_hand"]
        if len(on_robot) != 1:
            raise RunError(
                f"{path}: the cell has cameras {names}, {len(on_robot)} of them on the robot: --which NAME says "
                "which one to calibrate"
            )
        cam = profile.camera_named(on_robot[0])
    if cam.mounting == "fixed" or cam.tool is None:
        which = "the camera" if len(names) == 1 else f"camera {cam.name!r}"
        raise RunError(
            f"{path}: {which} is fixed (mounting: fixed): it is not hand-eye calibrated on the robot; its pose is "
            "its T_base_cam"
        )
    # the rest of the calibration sees a cell of this one camera
    return profile.model_copy(update={"camera": cam, "cameras": [cam]}), lines


def _on_tool(profile: CellProfile, tool: str, X_cam_tool: np.ndarray) -> np.ndarray:
    """A camera mounting given for the camera's tool (``T_tcp_cam`` of ``camera.tool``) as seen from ``tool``'s
    TCP: the camera is on the flange, so only the TCPs differ."""
    F = {t.name: pose_from_xyzrpy(t.tcp) for t in profile.tools}
    return invert(F[tool]) @ F[profile.camera.tool] @ X_cam_tool


def _devices(opts: Options, loaded: LoadedRecipe, url: RobotURL, tool: str, X_cam_tool: np.ndarray | None, seed: int):
    """The devices (not connected): in a dry or air run the calibration sim, its camera mounted off ``X_cam_tool``
    (the profile's nominal mounting for the camera's tool)."""
    profile = loaded.profile
    world = None
    if opts.sim:
        if opts.camera not in (None, "sim"):
            raise RunError(f"--camera {opts.camera}: with --sim the camera is the simulated one")
        mm, deg = opts.sim_mounting
        bmm, bdeg = opts.sim_board
        world = build_calibration_sim(profile, opts.seed, mm, deg, bmm, bdeg, tool=tool, T_tcp_cam=X_cam_tool)
    elif url.kind == "sim":
        raise RunError(f"{opts.profile}: the robot is the sim; add --sim for a dry run, or give --robot URL")
    devices = build_devices(loaded, url, world, seed, opts.speed_scale, opts.camera)
    if world is not None:
        c = profile.camera
        K, w, h = sim_intrinsics(c.width, c.height, c.fx_px)
        cam = devices.cameras[c.name]
        if not (cam.width == w and cam.height == h and cam.K is not None and np.allclose(cam.K, K)):
            # the profile's camera, not the D435's
            devices.cameras[c.name] = SimInspectionCamera(world, K, w, h, seed=seed)
    return devices


def prepare(opts: Options, check: bool = False) -> Job:
    """A calibration (or with ``check`` a check of the existing file) prepared: the profile loaded, the devices
    built (not connected), every view checked against the cell's limits; nothing has moved. Bad input (a profile
    without an eye-in-hand camera or a board, too few views, views the robot cannot reach, a poses file that is
    not one) is a :class:`~vision.errors.CellError` naming it."""
    path = Path(opts.profile)
    profile, lines = _load_profile(path, opts.which)
    names = [t.name for t in profile.tools]
    tool = opts.tool or profile.camera.tool
    if tool not in names:
        raise RunError(f"--tool {tool}: not a tool of the cell {names}")
    if not check and not MIN_VIEWS <= opts.poses <= MAX_VIEWS:
        raise RunError(
            f"--poses {opts.poses}: a hand-eye calibration takes {MIN_VIEWS} to {MAX_VIEWS} views "
            f"(three to solve and one to hold out at least; {DEFAULT_VIEWS} by default)"
        )
    if opts.poses_file is not None and opts.center is not None:
        raise RunError("--center aims the generated views; with --poses-file the file's poses are the views")
    if check and opts.poses_file is not None:
        raise RunError("--check takes its own three views: not --poses-file")
    url = parse_robot_url(opts.robot or profile.robot.url)
    loaded = _profile_only(profile, path, lines)
    board = BoardSpec(tuple(profile.chessboard.pattern), profile.chessboard.square_mm)
    X_profile, source = nominal_mounting(profile, path, None) if opts.sim or not check else (None, "")
    X_cam_tool, source = _check_file(opts, profile, path) if check else (X_profile, source)
    devices = _devices(opts, loaded, url, tool, X_profile, opts.seed)  # the sim's camera: the profile's, off nominal
    X_tool = _on_tool(profile, tool, X_cam_tool)
    T_cam0 = pose_from_xyzrpy(profile.poses.calibration)
    T_board0 = pose_from_xyzrpy(profile.chessboard.pose)
    centre = board_centre(board)
    if opts.center is not None:
        c = np.asarray(opts.center, float)
        T_board0 = T_board0.copy()
        T_board0[:3, 3] = c - T_board0[:3, :3] @ centre  # the profile's orientation, its centre there
        profile_centre = pose_from_xyzrpy(profile.chessboard.pose) @ np.append(centre, 1.0)
        d = float(np.linalg.norm(T_cam0[:3, 3] - profile_centre[:3]))
        T_cam0 = make_pose(T_cam0[:3, :3], c - d * T_cam0[:3, 2])
    poses = read_poses_file(Path(opts.poses_file)) if opts.poses_file is not None else None
    n = CHECK_VIEWS if check else (len(poses) if poses is not None else opts.poses)
    if check:
        d0 = 1.0  # replaced by the aimed distance
        pool = [ViewSpec(0.0, 0.0, 0.0, d0), ViewSpec(CHECK_TILT_DEG, 0.0, 0.0, d0)]
        pool += [ViewSpec(CHECK_TILT_DEG, 90.0, 0.0, d0), *view_specs(3 * CHECK_VIEWS + 6)[3:]]
    else:
        pool = None if poses is not None else view_specs(max(3 * n, n + 12))
    job = Job(
        opts=opts,
        check=check,
        profile=profile,
        profile_path=path,
        lines=lines,
        loaded=loaded,
        url=url,
        tool=tool,
        board=board,
        X_nominal=X_tool,
        nominal_source=source,
        T_base_cam0=T_cam0,
        T_base_board0=T_board0,
        pool=pool,
        poses=poses,
        n=n,
        devices=devices,
        planned=0,
    )
    job.plan()
    return job


def _file_serial(path: Path) -> str:
    """The camera serial a calibration file names ("" when it cannot be read: :func:`load_calibration` then says
    why)."""
    try:
        serial = json.loads(read_text_file(path, MAX_POSES_FILE_BYTES)).get("camera_serial")
    except (OSError, UnicodeDecodeError, ValueError, AttributeError):
        return ""
    return serial if isinstance(serial, str) else ""


def _check_file(opts: Options, profile: CellProfile, path: Path) -> tuple[np.ndarray, str]:
    """The calibration file ``check`` compares with: ``out``, else the profile's ``camera.calibration``."""
    cam = profile.camera
    if opts.out is not None:
        file = Path(opts.out)
    elif cam.calibration is not None:
        file = (path.parent / cam.calibration).resolve()
    else:
        raise RunError(f"{path}: --check needs a calibration file: the profile names none (camera.calibration); --out")
    rec = load_calibration(file, camera_serial=cam.serial or _file_serial(file), tool=cam.tool or "")
    return rec.T_tcp_cam, f"the calibration file {file}"


def prepare_resume(run_dir: Path, robot: str | None = None, speed_scale: float | None = None) -> Job:
    """A calibration that stopped (a stop signal, a fault), prepared to go on from its checkpoint in its run folder,
    which it owns from now (:class:`~cell.runs.RunLock`); the views it took are kept, the rest checked again."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"{run_dir}: not a run folder (not a folder)")
    if not (run_dir / "run.json").is_file():
        raise RunError(f"{run_dir}: not a run folder (no run.json)")
    lock = RunLock(run_dir)
    try:
        return _prepare_resume(run_dir, lock, robot, speed_scale)
    except BaseException:
        lock.release()
        raise


def _prepare_resume(run_dir: Path, lock: RunLock, robot: str | None, speed_scale: float | None) -> Job:
    info = read_run_file(run_dir, "run.json")
    if not isinstance(info, dict) or info.get("command") != "calibrate" or not isinstance(info.get("profile"), str):
        raise RunError(f"{run_dir}: not the run folder of a calibration (cell calibrate); a recipe's is cell resume's")
    ckpt = read_run_file(run_dir, "checkpoint.json")
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("views"), list):
        raise RunError(f"{run_dir}: damaged checkpoint (no views)")
    if ckpt.get("state") in ("solved", "refused"):
        raise RunError(f"{run_dir}: the calibration is over ({ckpt['state']}); start a new one with cell calibrate")
    try:
        opts = Options.from_json(info)
    except (KeyError, TypeError, ValueError, IndexError):
        raise RunError(f"{run_dir}: damaged run files (run.json is not a calibration's record)") from None
    recorded = parse_robot_url(opts.robot or info.get("robot") or "sim")
    if robot is not None:
        url = parse_robot_url(robot)
        if (url.kind == "sim") != (recorded.kind == "sim"):
            raise RunError(f"{run_dir}: the calibration used the robot {recorded}; it cannot go on with {url}")
        opts.robot = robot
    if speed_scale is not None:
        opts.speed_scale = speed_scale
    path = opts.profile
    profile, lines = _load_profile(path, opts.which)
    tool = opts.tool or profile.camera.tool
    if tool not in [t.name for t in profile.tools]:
        raise RunError(f"{run_dir}: damaged run files (run.json: tool {tool!r} is not a tool of the cell)")
    board = BoardSpec(tuple(profile.chessboard.pattern), profile.chessboard.square_mm)
    try:
        views = [ViewRecord.from_json(v, board.n_corners) for v in ckpt["views"]]
        pool = None if ckpt.get("pool") is None else [ViewSpec.from_json(s) for s in ckpt["pool"]]
        poses = None if ckpt.get("poses") is None else [_matrix(T, (4, 4), "a pose") for T in ckpt["poses"]]
        T_cam0 = _matrix(ckpt.get("T_base_cam0"), (4, 4), "T_base_cam0")
        K = None if ckpt.get("K") is None else _matrix(ckpt["K"], (3, 3), "K")
        dist = None if ckpt.get("dist") is None else np.asarray(ckpt["dist"], dtype=np.float64).reshape(-1)
        nxt, n = ckpt.get("next"), ckpt.get("n")
        if (pool is None) == (poses is None):
            raise ValueError("it has neither generated views nor poses")
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (nxt, n)):
            raise ValueError("next and n are not counts")
        if not (len(views) <= nxt <= len(pool or poses or []) and len(views) <= n <= MAX_VIEWS):
            raise ValueError("its counts do not add up")
        if views and K is None:
            raise ValueError("views without the camera's intrinsics")
        serial = ckpt.get("serial", "")
        if not isinstance(serial, str):
            raise ValueError("serial is not a text")
    except (CalibrationError, ValueError, TypeError) as exc:
        raise RunError(f"{run_dir}: damaged checkpoint ({exc})") from None
    url = parse_robot_url(opts.robot or profile.robot.url)
    loaded = _profile_only(profile, path, lines)
    X_cam_tool, source = nominal_mounting(profile, path, serial or None)
    devices = _devices(opts, loaded, url, tool, X_cam_tool, opts.seed + 7919)
    job = Job(
        opts=opts,
        check=False,
        profile=profile,
        profile_path=path,
        lines=lines,
        loaded=loaded,
        url=url,
        tool=tool,
        board=board,
        X_nominal=_on_tool(profile, tool, X_cam_tool),
        nominal_source=source,
        T_base_cam0=T_cam0,
        T_base_board0=pose_from_xyzrpy(profile.chessboard.pose),
        pool=pool,
        poses=poses,
        n=n,
        devices=devices,
        planned=n,
        views=views,
        next_index=nxt,
        K=K,
        dist=dist,
        serial=serial,
        run_dir=run_dir,
        lock=lock,
    )
    problems = [job.pose_problem(pose_from_xyzrpy(profile.poses.home), f"home with tool {tool!r}")]
    if job.poses is not None:
        problems += [job.pose_problem(job.poses[k], f"pose {k} of tool {tool!r}", k) for k in range(nxt, len(poses))]
    if first := next((p for p in problems if p), None):
        raise RunError(first)
    job._update_estimate()
    return job


def progress_line(stream=sys.stderr) -> Callable[[str], None]:
    """What a calibration says as it goes, a line a view, on ``stream``."""

    def say(text: str) -> None:
        print(text, file=stream, flush=True)

    return say


__all__ = [
    "MIN_VIEWS",
    "CalibrationRefused",
    "Job",
    "Options",
    "Outcome",
    "ViewRecord",
    "nominal_mounting",
    "prepare",
    "prepare_resume",
    "progress_line",
    "read_poses_file",
]
