"""The pydantic schema of what people write: materials blocks, cell profiles and recipes.

Lengths in mm. Every model forbids unknown keys, so a misspelt field is an error, not a silent default.
Every yes/no field is a ``StrictBool``: only YAML's ``true`` / ``false`` (the loader keeps ``on``, ``off``,
``yes`` and ``no`` as strings, and pydantic's lax mode would take them, or ``1``, as booleans). Every number
is finite (``allow_inf_nan=False``: not ``.inf``, ``nan`` or ``"1e400"``).

Files a recipe or a cell profile names (``cell``, ``toolpath.csv``, ``camera.calibration``) are paths
relative to the file that names them, and the loader (:mod:`recipes.loader`) reads them only inside that
file's folder (and below), the profile's ``data_dirs``, or the bundled examples (``recipes/``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    PositiveFloat,
    PositiveInt,
    PrivateAttr,
    StrictBool,
    Tag,
    model_validator,
)

from recipes.material_schema import MaterialName, MaterialSpec
from recipes.material_schema import MaterialsBlock as MaterialsBlock  # re-exported: the whole schema is here

# ------------------------------------------------------------------------------------------------
# Cell profiles
# ------------------------------------------------------------------------------------------------
Pose6 = Annotated[
    tuple[float, float, float, float, float, float],
    Field(description="A pose [x, y, z, roll, pitch, yaw]: mm and degrees, fixed-axis XYZ, in the base frame"),
]
Vec3 = Annotated[tuple[float, float, float], Field(description="[x, y, z] in mm")]


class _Strict(BaseModel):
    # schemas built on first use, not at import: every command imports this module, few validate a recipe
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, defer_build=True)


class RobotSpec(_Strict):
    """Which robot drives the cell and how to reach it."""

    url: str = Field(
        pattern=r"^(sim|abb://[^\s/:]+(:[0-9]{1,5})?|ur://[^\s/:]+)$",
        description="sim (the simulated cell), abb://HOST[:PORT] (the RAPID server, port 5000 by default) "
        "or ur://HOST (RTDE); the command line's --robot overrides it",
    )
    reach_mm: PositiveFloat | None = Field(
        None,
        description="The arm's reach: the farthest the flange centre gets from the base frame's origin, mm (e.g. "
        "2550 for an IRB 4600-40/2.55, 1300 for a UR10); every pose a recipe implies is checked against it",
    )

    @property
    def kind(self) -> str:
        return self.url.split("://", 1)[0]


class ToolSpec(_Strict):
    """A tool the robot can carry."""

    name: MaterialName = Field(description="Name tasks use to ask for this tool")
    kind: Literal["vacuum", "extruder", "sensor"] = Field(
        description="vacuum gripper, filament extruder, or sensor (a head that carries a camera or a laser profiler)"
    )
    tcp: Pose6 = Field(description="The tool centre point relative to the robot flange (T_flange_tcp), mm/deg")
    vacuum_output: int | None = Field(None, ge=0, description="Digital output that switches the vacuum on")
    vacuum_input: int | None = Field(None, ge=0, description="Digital input that is on while vacuum holds a part")
    cups_mm: list[tuple[float, float]] = Field(
        default_factory=lambda: [(0.0, 0.0)],
        description="Suction cup centres in the TCP's x-y plane, mm (the TCP is on the cups' contact plane)",
    )
    safe_vacuum: Literal["hold", "release"] = Field(
        "hold", description="What Fault does with the vacuum: hold (keep a part from dropping) or release"
    )
    rack_pose: Pose6 | None = Field(None, description="Flange pose where this tool is parked in the tool rack")


class DepthFiltersSpec(_Strict):
    """RealSense post-processing of depth before it is aligned to colour; each is optional."""

    decimation: int | None = Field(None, ge=2, le=8, description="Decimation magnitude 2-8 (fewer, smoother pixels)")
    spatial: StrictBool = Field(False, description="Edge-preserving spatial smoothing")
    temporal: StrictBool = Field(False, description="Temporal smoothing over successive frames")
    hole_filling: Literal[0, 1, 2] | None = Field(
        None, description="Fill holes: 0 from the left, 1 the farthest around, 2 the nearest around"
    )


#: What a task uses a camera for: its kind (a fibre inspection is ``inspect``; a tape scan uses the profiler).
CameraUse = Literal["pick_place", "print", "inspect"]


class CameraSpec(_Strict):
    """A camera of the cell: eye-in-hand on a tool, or fixed."""

    name: MaterialName = Field("camera", description="Name of the camera (tasks name it in camera:)")
    default_for: list[CameraUse] = Field(
        default_factory=list,
        description="The task kinds (pick_place, print, inspect) that use this camera unless they name one; "
        "a cell of one camera uses it for everything",
    )
    kind: Literal["sim", "realsense"] = Field(description="sim (rendered by the simulated cell) or realsense")
    serial: str | None = Field(None, description="Camera serial number (realsense; also checked against calibration)")
    width: PositiveInt = Field(1280, description="Stream width, pixels (depth and colour)")
    height: PositiveInt = Field(720, description="Stream height, pixels")
    fps: PositiveInt = Field(30, description="Frames per second")
    depth_units_m: PositiveFloat = Field(0.001, description="Depth units of a live camera, metres")
    filters: DepthFiltersSpec = Field(default_factory=DepthFiltersSpec, description="Depth post-processing")
    warmup_frames: int = Field(30, ge=0, description="Frames dropped after start so auto-exposure settles (live)")
    fx_px: PositiveFloat | None = Field(
        None, description="sim: focal length in pixels (default: the D435 colour camera's field of view)"
    )
    mounting: Literal["eye_in_hand", "fixed"] = Field(
        "eye_in_hand",
        description="eye_in_hand: on a tool, moving with the robot (T_tcp_cam); fixed: a stationary camera at "
        "a calibrated T_base_cam (inspection cells)",
    )
    tool: str | None = Field(None, description="eye_in_hand: the tool whose TCP T_tcp_cam is given for")
    T_tcp_cam: Pose6 | None = Field(None, description="Nominal camera pose in that tool's TCP frame, mm/deg")
    T_base_cam: Pose6 | None = Field(None, description="fixed: the camera's calibrated pose in the base frame, mm/deg")
    calibration: str | None = Field(
        None,
        description="Calibration file (JSON from calibration) to use instead of T_tcp_cam; relative to the "
        "profile, inside the profile's folder or its data_dirs",
    )

    @model_validator(mode="after")
    def _mounting(self) -> CameraSpec:
        if self.mounting == "fixed":
            if self.T_base_cam is None:
                raise ValueError("a fixed camera needs its calibrated pose T_base_cam")
            if self.T_tcp_cam is not None or self.calibration is not None:
                raise ValueError("a fixed camera has T_base_cam, not T_tcp_cam or a hand-eye calibration file")
            return self
        if self.tool is None:
            raise ValueError("an eye_in_hand camera needs the tool it is mounted on (camera.tool)")
        if self.T_base_cam is not None:
            raise ValueError("T_base_cam is for mounting: fixed; an eye_in_hand camera has T_tcp_cam")
        if self.T_tcp_cam is None and self.calibration is None:
            raise ValueError("give the mounting as T_tcp_cam or a calibration file")
        return self


class ChessboardSpec(_Strict):
    """The calibration chessboard and where it lies."""

    pattern: tuple[PositiveInt, PositiveInt] = Field(description="Inner corners along a row, and rows")
    square_mm: PositiveFloat = Field(description="Side of a square, mm")
    pose: Pose6 = Field(description="Pose of the first inner corner on the printed face, in the base frame")


class ZoneSpec(_Strict):
    """A pickup zone: a table area where parts are laid out, and where the camera looks for them."""

    name: MaterialName = Field(description="Name tasks use to pick from this zone")
    area: tuple[float, float, float, float] = Field(description="[x_min, y_min, x_max, y_max] in mm, base frame")
    z: float = Field(description="Height of the table top, mm")
    overview: list[Pose6] = Field(
        min_length=1,
        description="Camera poses T_base_cam for overview captures (about 1000 mm above the zone, looking "
        "down: roll 180), tried in order; the TCP pose follows from the camera mounting of the tool in use",
    )


class AssemblySpec(_Strict):
    """The assembly table."""

    area: tuple[float, float, float, float] = Field(description="[x_min, y_min, x_max, y_max] in mm, base frame")
    z: float = Field(description="Height of the assembly table top, mm")


class PosesSpec(_Strict):
    """Named TCP poses of the cell."""

    home: Pose6 = Field(description="Home TCP pose (over the pickup zone, tool pointing down)")
    calibration: Pose6 = Field(description="Camera pose T_base_cam from which the camera sees the whole chessboard")


class _Box(_Strict):
    """A box in the base frame, its lower corner below its upper one on every axis."""

    min: Vec3 = Field(description="Lower corner [x, y, z], mm")
    max: Vec3 = Field(description="Upper corner [x, y, z], mm")

    @model_validator(mode="after")
    def _ordered(self) -> _Box:
        if any(a >= b for a, b in zip(self.min, self.max, strict=True)):
            raise ValueError("min must be below max on every axis")
        return self


class WorkspaceSpec(_Box):
    """Box in the base frame the TCP must stay in; every motion target is checked against it."""


class SpeedSpec(_Strict):
    """Speed limits, mm/s."""

    travel_mm_s: PositiveFloat = Field(250.0, description="Free moves")
    approach_mm_s: PositiveFloat = Field(25.0, description="Last approach before a pick or a place")
    max_mm_s: PositiveFloat = Field(500.0, description="No motion is ever commanded faster than this")


class BedSpec(_Strict):
    """The print bed: its frame (x-y on the bed surface) and size."""

    pose: Pose6 = Field(description="Pose of the bed frame in the base frame: origin at a corner, x-y on the surface")
    size: tuple[PositiveFloat, PositiveFloat] = Field(description="Extent along bed x and y, mm")


class ExtruderSpec(_Strict):
    """The extruder board."""

    kind: Literal["sim", "marlin"] = Field(description="sim (the simulated extruder) or marlin (serial G-code)")
    port: str | None = Field(None, description="marlin: device path or pyserial URL (e.g. /dev/ttyACM0)")
    baud: PositiveInt = Field(115200, description="marlin: baud rate")
    max_feed_chunk_mm: PositiveFloat = Field(
        50.0, description="Longest single feed command, mm (below the firmware's long-extrusion limit)"
    )
    filament_diameter_mm: PositiveFloat = Field(1.75, description="Filament diameter, mm")


class ProfilerSpec(_Strict):
    """A laser line profiler on a tool: profiles along its x axis, range along its z axis."""

    kind: Literal["sim"] = Field(description="sim (the simulated profiler); real sensors need a driver first")
    tool: MaterialName = Field(description="The tool the profiler is mounted on")
    T_tcp_sensor: Pose6 = Field(description="The sensor frame in that tool's TCP frame, mm/deg")
    rate_hz: PositiveFloat = Field(100.0, description="Profiles a second")
    points: PositiveInt = Field(1280, le=4096, description="Points a profile")
    line_mm: PositiveFloat = Field(40.0, description="Length of the laser line at the working range, mm")
    pose_rate_hz: PositiveFloat = Field(50.0, description="Robot poses sampled a second (the paper: 50 Hz)")


class CellProfile(_Strict):
    """A cell: robot, tools, camera, calibration target, zones, poses and limits."""

    name: str = Field(description="Name of the cell")
    robot: RobotSpec
    tools: list[ToolSpec] = Field(min_length=1, description="The tools of the cell")
    camera: CameraSpec | None = Field(None, description="The cell's camera (a cell of one camera)")
    cameras: list[CameraSpec] = Field(
        default_factory=list,
        max_length=8,
        description="The cell's cameras, each with a name (a cell of several: an eye-in-hand D435, a print camera, a "
        "fixed inspection camera); give camera: or cameras:",
    )
    chessboard: ChessboardSpec
    pickup_zones: list[ZoneSpec] = Field(default_factory=list, description="Where parts are picked from")
    assembly: AssemblySpec | None = Field(None, description="The assembly table (cells that pick and place)")
    poses: PosesSpec
    workspace: WorkspaceSpec
    speeds: SpeedSpec = Field(default_factory=SpeedSpec, description="Speed limits")
    calibration_max_rms_mm: PositiveFloat = Field(1.0, description="A calibration with a larger residual is refused")
    bed: BedSpec | None = Field(None, description="The print bed (cells that print)")
    extruder: ExtruderSpec | None = Field(None, description="The extruder board (cells that print)")
    profiler: ProfilerSpec | None = Field(None, description="A laser line profiler (cells that inspect tape)")
    data_dirs: list[str] = Field(
        default_factory=list,
        max_length=16,
        description="Folders (relative to the profile, or absolute) whose files recipes and this profile may name "
        "(toolpath CSVs, calibration files) besides those in their own folder; not /, /etc, /proc, /sys, /dev, "
        "/boot, /run or /var",
    )
    #: the data_dirs resolved and checked by the loader (recipes.loader.load_profile)
    _data_roots: list[Path] = PrivateAttr(default_factory=list)

    @model_validator(mode="after")
    def _references(self) -> CellProfile:
        names = [t.name for t in self.tools]
        if len(set(names)) != len(names):
            raise ValueError(f"tool names must be unique, got {names}")
        if self.camera is None and not self.cameras:
            raise ValueError("the cell has no camera: give camera: (one) or cameras: (a list of named ones)")
        if self.camera is not None and self.cameras:
            raise ValueError("give the cell's camera as camera: (one) or cameras: (a list of named ones), not both")
        if self.camera is not None:
            self.cameras = [self.camera]
        # the cameras' names, tools and defaults are checked by the loader (recipes.loader.camera_problems),
        # which names the line of each
        if self.profiler is not None and self.profiler.tool not in names:
            raise ValueError(f"profiler.tool {self.profiler.tool!r} is not one of the tools {names}")
        zones = [z.name for z in self.pickup_zones]
        if len(set(zones)) != len(zones):
            raise ValueError(f"pickup zone names must be unique, got {zones}")
        return self

    def tool(self, name: str) -> ToolSpec:
        return next(t for t in self.tools if t.name == name)

    def camera_named(self, name: str) -> CameraSpec:
        """The camera called ``name`` (``KeyError`` naming the cameras there are)."""
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no camera {name!r} in cell {self.name!r} (its cameras: {[c.name for c in self.cameras]})")

    def camera_for(self, use: str, name: str | None = None) -> CameraSpec:
        """The camera a task of kind ``use`` takes: the one it names, else the cell's default for its kind, else
        the cell's only camera (``KeyError`` saying which to name when that leaves a choice)."""
        if name is not None:
            return self.camera_named(name)
        for c in self.cameras:
            if use in c.default_for:
                return c
        if len(self.cameras) == 1:
            return self.cameras[0]
        raise KeyError(
            f"the cell has cameras {[c.name for c in self.cameras]} and none is default_for {use}: name the one "
            "this task uses (camera: NAME)"
        )

    def zone(self, name: str) -> ZoneSpec:
        return next(z for z in self.pickup_zones if z.name == name)


# ------------------------------------------------------------------------------------------------
# Recipes
# ------------------------------------------------------------------------------------------------
Direction = Literal["+x", "-x", "+y", "-y"]


class FillRows(_Strict):
    """Rows of modules of mixed sizes, placed end to end with a gap (the paper's cladding rows), in one layer or
    in courses stacked upward (a wall)."""

    origin: Pose6 = Field(
        description="Start corner of the first row on the surface the modules rest on, z the height of that "
        "surface; the rows run along `along` and follow each other along `across`, both axes of this pose"
    )
    row_length_mm: PositiveFloat = Field(description="Length available along each row, mm")
    rows: PositiveInt = Field(description="Number of rows in a course")
    gap_mm: float = Field(ge=0, description="Gap between modules, along and across rows (mortar), mm")
    modules: list[MaterialName] = Field(
        min_length=1, description="Materials to fill with, longest first preferred near a row's end"
    )
    along: Direction = Field("+x", description="Direction a row runs in, an axis of the origin pose: +x, -x, +y or -y")
    across: Direction = Field(
        "+y", description="Direction the next row follows in, an axis of the origin pose at right angles to `along`"
    )
    courses: PositiveInt = Field(
        1,
        description="Courses stacked upward, each on the one below (its modules' thickness plus the task's "
        "bed_joint_mm higher)",
    )

    @model_validator(mode="after")
    def _square(self) -> FillRows:
        if self.along[1] == self.across[1]:
            raise ValueError(f"along {self.along} and across {self.across} must be at right angles (x and y)")
        return self


class PickPlaceTask(_Strict):
    """Pick parts from a zone and place them: at fixed targets, or filling rows."""

    kind: Literal["pick_place"]
    name: str | None = Field(None, description="Name of the task in logs")
    materials: list[MaterialName] = Field(min_length=1, description="Materials this task picks (any of them)")
    tool: MaterialName = Field(description="Tool to pick with (a tool of the cell profile)")
    zone: MaterialName = Field(description="Pickup zone to pick from (a zone of the cell profile)")
    camera: MaterialName | None = Field(
        None, description="The camera this task uses (a name from the cell's cameras); default: the cell's for its kind"
    )
    targets: list[Pose6] | None = Field(
        None, description="Placement poses of the parts' bottom-face centres, in order (x along the part's length)"
    )
    fill_rows: FillRows | None = Field(None, description="Fill rows instead of fixed targets")
    bed_joint_mm: float = Field(
        0.0,
        ge=0,
        description="A layer (mortar, adhesive) something other than this cell lays between a part and what it "
        "rests on, mm: a target that far above the top of a part below it is supported",
    )
    tolerance_mm: PositiveFloat = Field(
        2.0,
        description="How far, in mm, a placed part (x, y and its top face's height) may be from the plan before "
        "the run stops in Fault; a material's place_tolerance_mm overrides it",
    )
    tolerance_deg: PositiveFloat = Field(
        1.0,
        description="How far, in degrees, a placed part's yaw and tilt may be from the plan; a material's "
        "place_tolerance_deg overrides it",
    )

    @model_validator(mode="after")
    def _one_plan(self) -> PickPlaceTask:
        if (self.targets is None) == (self.fill_rows is None):
            raise ValueError("give either targets: or fill_rows:, not both or neither")
        if self.targets is not None and not self.targets:
            raise ValueError("targets: is empty")
        return self


Point3 = tuple[float, float, float]


class ToolpathSpec(_Strict):
    """Where to print: polylines in the bed frame (mm), inline or from a CSV file."""

    polylines: list[Annotated[list[Point3], Field(min_length=2)]] | None = Field(
        None, description="Polylines, each a list of [x, y, z] points in the bed frame, mm, printed in order"
    )
    csv: str | None = Field(
        None,
        description="CSV file (relative to the recipe, inside its folder or the cell profile's data_dirs) with a "
        "header polyline,x,y,z: points in order, mm",
    )
    #: the CSV file resolved and checked by the loader (recipes.loader.load_recipe), and whether a bad line of
    #: it may be quoted in a message (a file of the recipe's own folder or of the bundled examples)
    _file: Path | None = PrivateAttr(None)
    _quote: bool = PrivateAttr(False)

    @model_validator(mode="after")
    def _one(self) -> ToolpathSpec:
        if (self.polylines is None) == (self.csv is None):
            raise ValueError("give either polylines: or csv:, not both or neither")
        return self


class SegmentSpec(_Strict):
    """How deposited material looks in HSV (OpenCV 8-bit: hue 0-179, saturation and value 0-255)."""

    hue: tuple[int, int] | None = Field(None, description="Hue range (may wrap, e.g. [170, 10]); none = any hue")
    saturation: tuple[int, int] = Field((0, 100), description="Saturation range of the material")
    value: tuple[int, int] = Field((90, 255), description="Value range after normalisation (128 = as bright as around)")
    median_px: int = Field(3, ge=1, le=15, description="Median filter aperture, pixels (odd)")


class MapSpec(_Strict):
    """The deposit occupancy map."""

    cell_mm: PositiveFloat = Field(0.4617, description="Cell size, mm (the paper: 0.4617 mm, 0.2132 mm^2)")
    p_hit: float = Field(0.85, gt=0.5, lt=1.0, description="P(occupied | material seen in the cell)")
    p_miss: float = Field(0.25, gt=0.0, lt=0.5, description="P(occupied | cell seen free)")
    clamp: PositiveFloat = Field(6.0, description="Log-odds are kept within +-clamp")
    segment: SegmentSpec = Field(default_factory=SegmentSpec, description="Segmentation of the material")
    survey: StrictBool = Field(True, description="Survey the empty bed first: material found then is pre-existing")


class MisalignmentSpec(_Strict):
    """What the alignment check between moves does when the print is not where it was planned."""

    action: Literal["abort", "correct"] = Field(
        "abort", description="abort: Fault and tell the operator; correct: shift the rest of the toolpath"
    )
    max_offset_mm: PositiveFloat = Field(1.5, description="Largest offset accepted, mm")
    max_rotation_deg: PositiveFloat = Field(1.0, description="Largest rotation accepted, degrees")


class PrintTask(_Strict):
    """Print a toolpath with the extruder, mapping what is deposited and acting on it."""

    kind: Literal["print"]
    name: str | None = Field(None, description="Name of the task in logs")
    tool: MaterialName = Field(description="The extruder tool (a tool of kind extruder in the cell profile)")
    toolpath: ToolpathSpec = Field(description="The polylines to print, in the bed frame")
    camera: MaterialName | None = Field(
        None, description="The camera this task uses (a name from the cell's cameras); default: the cell's for its kind"
    )
    bead_width_mm: PositiveFloat = Field(description="Expected bead width, mm")
    speed_mm_s: PositiveFloat = Field(description="Print speed along the path, mm/s")
    nozzle_temperature_c: float = Field(gt=150, lt=300, description="Nozzle temperature, degrees C")
    flow: PositiveFloat = Field(description="Filament fed per mm of path, mm/mm")
    move_mm: PositiveFloat = Field(10.0, description="Length of one move (move, extrude, capture, fuse), mm")
    travel_height_mm: PositiveFloat = Field(15.0, description="Lift above the bed between polylines, mm")
    press_depth_mm: float = Field(0.4, ge=0.0, description="Depth of the pressing motion at crossings; 0: none")
    map: MapSpec = Field(default_factory=MapSpec, description="The deposit occupancy map")
    misalignment: MisalignmentSpec = Field(default_factory=MisalignmentSpec, description="The alignment check")


class SpaceSpec(_Box):
    """A box in the base frame: the space of interest (the part, not its mounting or the table)."""


WEAVE_SYSTEMS = {"ud": 1, "ncf": 2, "plain": 2, "twill": 2, "twill31": 2, "satin5": 2, "satin8": 2, "triaxial": 3}


class TextileSpec(_Strict):
    """The reinforcement textile on the part."""

    weave: Literal["ud", "ncf", "plain", "twill", "twill31", "satin5", "satin8", "triaxial"] = Field(
        description="ud (unidirectional, 1 fibre system); ncf (biaxial non-crimp fabric), plain, twill (2/2), "
        "twill31 (3/1), satin5 or satin8 (5- and 8-harness satin): 2; triaxial (braid, 3)"
    )
    yarns_per_cm: PositiveFloat = Field(6.0, description="Yarns a centimetre (the paper's twill prepreg: 6)")

    @property
    def systems(self) -> int:
        return WEAVE_SYSTEMS[self.weave]


class SimPartSpec(_Strict):
    """The simulated cell only: the draped part it lays in the cell, with its textile's known orientation."""

    shape: Literal["flat", "dome", "cylinder"] = Field(
        description="flat panel, draped dome (a spherical cap) or curved panel (a cylinder about its y axis)"
    )
    pose: Pose6 = Field(description="Pose of the part frame (its footprint's centre, z up) in the base frame")
    size_mm: tuple[PositiveFloat, PositiveFloat] = Field(description="Footprint along part x and y, mm")
    radius_mm: PositiveFloat | None = Field(None, description="dome and cylinder: radius of curvature, mm")
    height_mm: PositiveFloat | None = Field(None, description="dome: height of the cap, mm")
    angle_deg: float = Field(0.0, description="Direction of the first yarn system in the part's x-y plane, degrees")
    shear_deg: float = Field(0.0, ge=0.0, le=30.0, description="Largest draping shear over the part, degrees")


class FibreInspectTask(_Strict):
    """Fibre orientation per surface element of a draped preform (the composite digital twin paper)."""

    kind: Literal["inspect"]
    inspect: Literal["fibre"]
    name: str | None = Field(None, description="Name of the task in logs")
    tool: MaterialName = Field(description="The tool carrying the camera (eye-in-hand), or any tool (fixed camera)")
    space: SpaceSpec = Field(description="The space of interest: points outside are not the part")
    camera: MaterialName | None = Field(
        None, description="The camera this task uses (a name from the cell's cameras); default: the cell's for its kind"
    )
    views: list[Pose6] = Field(
        default_factory=list,
        description="Camera poses T_base_cam to capture from (eye-in-hand); empty with a fixed camera (one shot)",
    )
    element_mm: PositiveFloat = Field(10.0, description="Element size of the surface mesh, mm (the paper: 10)")
    good_deg: float = Field(45.0, gt=0, lt=90, description="Elements seen within this of their normal are good")
    acceptable_deg: float = Field(65.0, gt=0, lt=90, description="... within this acceptable; else not evaluated")
    textile: TextileSpec = Field(description="The textile (its weave says how many fibre systems to expect)")
    sim: SimPartSpec | None = Field(None, description="The simulated cell only: the part it lays out")

    @model_validator(mode="after")
    def _ranks(self) -> FibreInspectTask:
        if self.good_deg > self.acceptable_deg:
            raise ValueError("good_deg must not exceed acceptable_deg")
        return self


class SimTapeDefect(_Strict):
    """The simulated cell only: a flaw of the placed tape."""

    kind: Literal["gap", "in_plane_buckle", "out_of_plane_buckle", "doubled"] = Field(
        description="gap (tape missing), in_plane_buckle (edges bulge sideways), out_of_plane_buckle (tape lifted), "
        "doubled (a second layer)"
    )
    at_mm: float = Field(ge=0, description="Where it starts, mm along the path")
    length_mm: PositiveFloat = Field(description="How long it is, mm")
    size_mm: float = Field(0.0, ge=0, description="Its size: the bulge's lateral amplitude or the lift, mm")


class SimTapeSpec(_Strict):
    """The simulated cell only: the tape it lays along the path."""

    offset_mm: float = Field(0.0, description="Lateral offset of the laid tape from the planned path, mm (+ left)")
    waviness_mm: float = Field(0.0, ge=0, description="Amplitude of the edges' waviness, mm")
    waviness_wavelength_mm: PositiveFloat = Field(80.0, description="Wavelength of the waviness, mm")
    defects: list[SimTapeDefect] = Field(default_factory=list, description="Flaws of the tape")


class TapeInspectTask(_Strict):
    """Scan a placed tape with the laser profiler and measure it (the online NDE of AFP paper)."""

    kind: Literal["inspect"]
    inspect: Literal["tape"]
    name: str | None = Field(None, description="Name of the task in logs")
    tool: MaterialName = Field(description="The tool carrying the profiler")
    path: list[Point3] = Field(min_length=2, description="The planned tape centreline, [x, y, z] points, base frame")
    standoff_mm: PositiveFloat = Field(60.0, description="Sensor above the tape surface while scanning, mm")
    speed_mm_s: PositiveFloat = Field(50.0, description="Scanning speed along the path, mm/s")
    window_s: PositiveFloat = Field(2.0, description="Length of an analysis window, s (the paper: 2)")
    width_mm: PositiveFloat = Field(25.4, description="Nominal tape width, mm")
    thickness_mm: PositiveFloat = Field(0.18, description="Nominal tape thickness, mm")
    width_tolerance_mm: PositiveFloat = Field(0.5, description="A window whose width is further off is flagged")
    max_curvature_per_mm: PositiveFloat = Field(0.002, description="Edge curvature above this is an in-plane buckle")
    buckle_mm: PositiveFloat = Field(0.05, description="Tape standing this far off its thickness is a buckle, mm")
    max_gap_mm: float = Field(
        0.76, ge=0, description="A gap to a neighbouring course wider than this is a course_gap defect, mm"
    )
    max_overlap_mm: float = Field(
        0.0, ge=0, description="An overlap with a neighbouring course wider than this is a course_overlap defect, mm"
    )
    sim: SimTapeSpec = Field(default_factory=SimTapeSpec, description="The simulated cell only: the laid tape")


def _task_tag(v) -> str | None:
    kind = v.get("kind") if isinstance(v, dict) else getattr(v, "kind", None)
    if kind == "inspect":
        what = v.get("inspect") if isinstance(v, dict) else getattr(v, "inspect", None)
        return f"inspect/{what}" if what in ("fibre", "tape") else "inspect/?"
    return kind


Task = Annotated[
    Annotated[PickPlaceTask, Tag("pick_place")]
    | Annotated[PrintTask, Tag("print")]
    | Annotated[FibreInspectTask, Tag("inspect/fibre")]
    | Annotated[TapeInspectTask, Tag("inspect/tape")],
    Discriminator(_task_tag),
]


def camera_use(task) -> str | None:
    """What a task uses a camera for (a :data:`CameraUse`), or None: a tape scan uses the profiler."""
    if task.kind == "inspect":
        return "inspect" if task.inspect == "fibre" else None
    return task.kind


def task_camera(profile: CellProfile, task) -> CameraSpec | None:
    """The camera ``task`` uses in the cell ``profile`` (None: it uses none); ``KeyError`` as
    :meth:`CellProfile.camera_for`."""
    use = camera_use(task)
    return None if use is None else profile.camera_for(use, getattr(task, "camera", None))


class CalibrationPolicy(_Strict):
    """When the camera is calibrated on the chessboard."""

    every: Literal["pick", "task", "once", "never"] = Field(
        "pick", description="Before every pick (the paper), before each task, once per run, or never"
    )


class Recipe(_Strict):
    """What the cell makes: the materials, and the tasks in order."""

    name: str = Field(description="Name of the recipe")
    cell: str = Field(
        description="Path of the cell profile this recipe is written for (relative to the recipe, inside its "
        "folder, or one of the bundled cells/)"
    )
    materials: dict[MaterialName, MaterialSpec] = Field(
        default_factory=dict, description="The material dictionary (pick and place)"
    )
    calibration: CalibrationPolicy = Field(default_factory=CalibrationPolicy, description="When to calibrate")
    tasks: list[Task] = Field(min_length=1, description="The tasks, done in order")
