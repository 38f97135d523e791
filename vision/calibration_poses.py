"""Views for a multi-pose hand-eye calibration: camera poses that look at the chessboard's centre.

A hand-eye calibration (:func:`vision.calibration.solve_hand_eye`) is only as good as the motions between its
views: the tool must turn about different axes, by enough, and every view must see the whole board. The views
here are made around a *look frame* (:func:`look_frame`): its origin at the board's centre, its z axis into
the board (the optical axis of a camera straight over it), its x and y axes as close as they can be to those of
a reference camera orientation (the cell profile's calibration view). A view (:class:`ViewSpec`) is the camera
``distance_mm`` from the board's centre, looking at it, its viewing direction *tilted* from the board's normal
by ``tilt_deg`` (the camera swung about an axis in the board's plane, at ``azimuth_deg`` from the look frame's
x axis), and *turned* about its own optical axis by ``turn_deg`` (:func:`view_pose`).

:func:`view_specs` gives the sequence of views a calibration works through: the centre view, two small tilts
about perpendicular axes (enough motion for a first estimate of the mounting, with little risk of losing the
board while the mounting is only nominal), then tilts of 15-30 degrees spread around the board by the golden
angle, with turns of up to 90 degrees about the optical axis. :func:`board_margin_px` says how far inside the
image the board's printed squares would lie from a camera pose, and :func:`fit_view` backs a view off until the
board fits with a margin (a wider view for a turned or steep one). Everything is pure geometry: the cell
(:mod:`cell.calibrate`) checks each pose against the robot's limits and moves.

>>> import numpy as np
>>> from vision.calibration import BoardSpec
>>> from vision.poses import pose_from_xyzrpy
>>> board = BoardSpec((9, 6), 25.0)
>>> look = look_frame(pose_from_xyzrpy([0, 0, 0, 0, 0, 0]), board, pose_from_xyzrpy([0, 0, 400, 180, 0, 0]))
>>> np.round(view_pose(look, ViewSpec(0.0, 0.0, 0.0, 400.0))[:3, 3], 6) + 0.0
array([100. ,  62.5, 400. ])
>>> specs = view_specs(15)
>>> len(specs), specs[0].tilt_deg, all(15.0 <= s.tilt_deg <= 30.0 for s in specs[1:])
(15, 0.0, True)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from vision.calibration import BoardSpec
from vision.camera import project
from vision.errors import CalibrationError
from vision.poses import invert, make_pose, transform_points

#: Views a calibration takes by default, the centre view included.
DEFAULT_VIEWS = 15
#: The tilts of the views after the first three, degrees (the issue's 15-30).
MIN_TILT_DEG, MAX_TILT_DEG = 15.0, 30.0
#: The first two views after the centre: small tilts, no turn, about perpendicular axes.
BOOTSTRAP_TILT_DEG = 15.0
#: Turns about the optical axis of the views after the first three, in the order they are used, degrees
#: (within +-90: the wrist turns at most a quarter turn from the calibration view; at most 60 degrees from one
#: view to the next).
TURNS_DEG = (90.0, 60.0, 30.0, -30.0, -60.0, -90.0, -45.0, 0.0, 45.0, 75.0, 15.0, -15.0, -75.0)
#: The golden angle, degrees: successive azimuths this far apart never bunch up.
GOLDEN_DEG = 180.0 * (3.0 - math.sqrt(5.0))
#: How far :func:`fit_view` may back a view off (times its distance), and in what steps.
MAX_BACKOFF = 1.6
BACKOFF_STEP = 1.08
#: The printed squares need a quiet zone around them to be found: this fraction of a square.
QUIET_ZONE = 0.5


@dataclass(frozen=True)
class ViewSpec:
    """One view of the board (see the module docstring): degrees and mm."""

    tilt_deg: float
    azimuth_deg: float
    turn_deg: float
    distance_mm: float

    def with_distance(self, distance_mm: float) -> ViewSpec:
        return ViewSpec(self.tilt_deg, self.azimuth_deg, self.turn_deg, float(distance_mm))

    def to_json(self) -> dict[str, float]:
        return {
            "tilt_deg": round(self.tilt_deg, 6),
            "azimuth_deg": round(self.azimuth_deg, 6),
            "turn_deg": round(self.turn_deg, 6),
            "distance_mm": round(self.distance_mm, 6),
        }

    @classmethod
    def from_json(cls, d: object) -> ViewSpec:
        """A spec from :meth:`to_json`'s data; anything else is a :class:`CalibrationError`."""
        keys = ("tilt_deg", "azimuth_deg", "turn_deg", "distance_mm")
        if not isinstance(d, dict) or set(d) != set(keys):
            raise CalibrationError(f"a view is {{{', '.join(keys)}}}")
        values = [d[k] for k in keys]
        if not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in values):
            raise CalibrationError("a view's tilt, azimuth, turn and distance are finite numbers")
        if not (0.0 <= values[0] < 90.0 and values[3] > 0.0):
            raise CalibrationError("a view's tilt is in [0, 90) degrees and its distance positive")
        return cls(*(float(v) for v in values))


def board_centre(board: BoardSpec) -> np.ndarray:
    """The centre of the board's inner corners (3,), in the board frame, mm."""
    cols, rows = board.pattern
    s = float(board.square_mm)
    return np.array([(cols - 1) * s / 2.0, (rows - 1) * s / 2.0, 0.0])


def board_outline(board: BoardSpec) -> np.ndarray:
    """The corners (4, 3) of the board's printed squares with their quiet zone, in the board frame, mm."""
    cols, rows = board.pattern
    s = float(board.square_mm)
    lo, hx, hy = -s * (1.0 + QUIET_ZONE), s * (cols + QUIET_ZONE), s * (rows + QUIET_ZONE)
    return np.array([[lo, lo, 0.0], [hx, lo, 0.0], [hx, hy, 0.0], [lo, hy, 0.0]])


def look_frame(T_base_board: np.ndarray, board: BoardSpec, T_base_ref: np.ndarray | None = None) -> np.ndarray:
    """The look frame (4, 4) of a board: at its centre, z into the printed face, x and y as near as they can be
    to those of the reference camera pose ``T_base_ref`` (default: the board's own x and y, turned to face it).

    Raises
    ------
    CalibrationError
        The reference camera looks along the board's plane (its x axis along the board's normal).
    """
    T_base_board = np.asarray(T_base_board, dtype=np.float64)
    z = -T_base_board[:3, 2]
    x_ref = T_base_board[:3, 0] if T_base_ref is None else np.asarray(T_base_ref, dtype=np.float64)[:3, 0]
    x = x_ref - z * float(x_ref @ z)
    norm = float(np.linalg.norm(x))
    if norm < 1e-6:
        raise CalibrationError("the reference camera's x axis is along the board's normal: no look frame")
    x /= norm
    y = np.cross(z, x)
    return make_pose(np.column_stack([x, y, z]), transform_points(T_base_board, board_centre(board)))


def view_pose(T_base_look: np.ndarray, spec: ViewSpec) -> np.ndarray:
    """The camera pose ``T_base_cam`` (4, 4) of a view (see the module docstring), looking at the look frame's
    origin."""
    a = math.radians(spec.azimuth_deg)
    swing = Rotation.from_rotvec(math.radians(spec.tilt_deg) * np.array([math.cos(a), math.sin(a), 0.0]))
    back = make_pose(np.eye(3), [0.0, 0.0, -spec.distance_mm])
    turn = make_pose(Rotation.from_euler("z", spec.turn_deg, degrees=True), [0.0, 0.0, 0.0])
    return np.asarray(T_base_look, dtype=np.float64) @ make_pose(swing, [0.0, 0.0, 0.0]) @ back @ turn


def view_specs(n: int = DEFAULT_VIEWS, distance_mm: float = 400.0) -> list[ViewSpec]:
    """The views a calibration works through, in order (see the module docstring), all ``distance_mm`` from the
    board's centre: the centre view, two small tilts about perpendicular axes, then tilts of
    :data:`MIN_TILT_DEG`-:data:`MAX_TILT_DEG` degrees spread by the golden angle with the turns of
    :data:`TURNS_DEG`.

    ``n`` may be more than a calibration needs: a cell takes the first that it can reach and that see the board.
    """
    if n < 1:
        raise CalibrationError(f"a calibration needs at least one view, got {n}")
    out = [
        ViewSpec(0.0, 0.0, 0.0, distance_mm),
        ViewSpec(BOOTSTRAP_TILT_DEG, 0.0, 0.0, distance_mm),
        ViewSpec(BOOTSTRAP_TILT_DEG, 90.0, 0.0, distance_mm),
    ][:n]
    phi = (math.sqrt(5.0) - 1.0) / 2.0
    for k in range(n - len(out)):
        tilt = MIN_TILT_DEG + (MAX_TILT_DEG - MIN_TILT_DEG) * ((0.5 + k * phi) % 1.0)
        azimuth = (45.0 + k * GOLDEN_DEG) % 360.0
        out.append(ViewSpec(tilt, azimuth, TURNS_DEG[k % len(TURNS_DEG)], distance_mm))
    return out


def board_margin_px(
    T_base_cam: np.ndarray,
    T_base_board: np.ndarray,
    board: BoardSpec,
    K: np.ndarray,
    width: int,
    height: int,
) -> float:
    """How far (px) the board's printed squares, with their quiet zone, lie inside the image of a camera at
    ``T_base_cam``: the smallest distance of the outline's projection to the image border; negative when some of
    it is outside the image, ``-inf`` when some of it is behind the camera or the camera sees the board's back."""
    T_cam_board = invert(np.asarray(T_base_cam, dtype=np.float64)) @ np.asarray(T_base_board, dtype=np.float64)
    if T_cam_board[2, 2] >= 0.0:  # the board's z axis (out of the print) points away from the camera
        return -math.inf
    outline = transform_points(T_cam_board, board_outline(board))
    if np.any(outline[:, 2] <= 1.0):
        return -math.inf
    uv, _ = project(outline, np.asarray(K, dtype=np.float64))
    u, v = uv[:, 0], uv[:, 1]
    return float(min(u.min(), v.min(), (width - 1) - u.max(), (height - 1) - v.max()))


def fit_view(
    spec: ViewSpec,
    T_base_look: np.ndarray,
    T_base_board: np.ndarray,
    board: BoardSpec,
    K: np.ndarray,
    width: int,
    height: int,
    margin_mm: float,
    max_backoff: float = MAX_BACKOFF,
) -> tuple[ViewSpec, np.ndarray] | None:
    """The view backed off (its distance grown by :data:`BACKOFF_STEP` at a time, up to ``max_backoff`` times)
    until the board lies ``margin_mm`` (seen at the board's distance) inside the image, and its camera pose; None
    when it never does.

    ``margin_mm`` is how far the board may be from where ``T_base_board`` and the camera pose say (the
    uncertainty of the estimates the pose is made from): at distance d it is ``fx * margin_mm / d`` pixels.
    """
    fx = float(np.asarray(K)[0, 0])
    d = spec.distance_mm
    while d <= spec.distance_mm * max_backoff + 1e-9:
        candidate = spec.with_distance(d)
        T = view_pose(T_base_look, candidate)
        if board_margin_px(T, T_base_board, board, K, width, height) >= fx * margin_mm / d:
            return candidate, T
        d *= BACKOFF_STEP
    return None


def plan_views(
    specs: Sequence[ViewSpec],
    T_base_look: np.ndarray,
    T_base_board: np.ndarray,
    board: BoardSpec,
    K: np.ndarray,
    width: int,
    height: int,
    margin_mm: float,
    n: int,
    refuse: Callable[[np.ndarray], str | None] = lambda T: None,
) -> tuple[list[tuple[ViewSpec, np.ndarray]], list[tuple[ViewSpec, str]]]:
    """The first ``n`` of ``specs`` that can be made: fitted (:func:`fit_view`) and not refused by ``refuse`` (a
    camera pose -> None, or why it cannot be used: out of the robot's reach...). Returns the views with their
    camera poses, in order, and the specs left out with why (those tried before ``n`` were found)."""
    views: list[tuple[ViewSpec, np.ndarray]] = []
    left_out: list[tuple[ViewSpec, str]] = []
    for spec in specs:
        if len(views) >= n:
            break
        fitted = fit_view(spec, T_base_look, T_base_board, board, K, width, height, margin_mm)
        if fitted is None:
            left_out.append((spec, "the board would not fit in the image"))
            continue
        why = refuse(fitted[1])
        if why is not None:
            left_out.append((spec, why))
            continue
        views.append(fitted)
    return views, left_out


__all__ = [
    "DEFAULT_VIEWS",
    "MAX_TILT_DEG",
    "MIN_TILT_DEG",
    "TURNS_DEG",
    "ViewSpec",
    "board_centre",
    "board_margin_px",
    "board_outline",
    "fit_view",
    "look_frame",
    "plan_views",
    "view_pose",
    "view_specs",
]
