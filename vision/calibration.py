"""Eye-in-hand calibration: where the camera sits on the tool (``T_tcp_cam``).

Frames (poses ``T_a_b`` = pose of b in frame a, mm):

- ``base``: the robot base; ``tcp``: the tool centre point, as the robot reports it (``T_base_tcp``);
- ``cam``: the colour camera, OpenCV axes (x right, y down, z forward);
- ``board``: the chessboard, origin at the first inner corner, x along a row of ``pattern[0]`` inner
  corners, y along the ``pattern[1]`` rows, z out of the printed face. The square diagonally before
  corner 0 (board x, y = -s/2, -s/2) is black. Corners are numbered row by row, as OpenCV lists them.

Two ways to calibrate:

- :func:`calibrate_single_shot`, as in the assembly paper (section 2.1.1): one capture of a board whose
  pose in the base frame is known; the corners in the camera frame (from PnP, or from the depth image)
  are matched to the known corners in the base frame by the Kabsch algorithm, giving ``T_base_cam`` and
  ``T_tcp_cam = inv(T_base_tcp) @ T_base_cam``.
- :func:`calibrate_hand_eye`: N >= 3 captures of a board lying anywhere, from different robot poses;
  OpenCV's hand-eye solvers (AX = XB: Tsai, Park, Horaud, Andreff, Daniilidis; AX = ZB: Shah, Li) run
  on the tool and board poses (:func:`solve_hand_eye`) and the one whose answer best predicts held-out
  views is kept. It also estimates the board pose.

The result is kept in a versioned JSON file (:func:`save_calibration`, :func:`load_calibration`)
that names the camera and the tool it was made for::

    {"format": "cell-controller/hand-eye-calibration", "version": 1,
     "camera_serial": "213622070123", "tool": "vacuum_gripper", "date": "2024-05-02T10:31:00",
     "method": "TSAI", "T_tcp_cam": [[...], [...], [...], [0, 0, 0, 1]],
     "T_tcp_cam_xyzrpy": {"x": 32.0, "y": -61.5, "z": -118.0, "roll": 0.4, "pitch": -0.3, "yaw": 90.2},
     "residuals": {...}}

>>> board = BoardSpec((9, 6), 25.0)
>>> board.corners_board()[[0, 1, 9]].tolist()
[[0.0, 0.0, 0.0], [25.0, 0.0, 0.0], [0.0, 25.0, 0.0]]
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from vision.camera import fit_plane, intersect_rays_with_plane, rays_for_pixels
from vision.errors import CalibrationError, NoValidDepth
from vision.frame import Frame
from vision.poses import (
    invert,
    is_rigid,
    make_pose,
    pose_difference,
    pose_from_xyzrpy,
    pose_to_xyzrpy,
    transform_points,
)

#: Name and version written into (and required from) every calibration file.
CALIBRATION_FORMAT = "cell-controller/hand-eye-calibration"
CALIBRATION_VERSION = 1

#: OpenCV's AX = XB solvers (``cv2.calibrateHandEye``), by the name reports use.
HAND_EYE_METHODS = {
    "TSAI": cv2.CALIB_HAND_EYE_TSAI,
    "PARK": cv2.CALIB_HAND_EYE_PARK,
    "HORAUD": cv2.CALIB_HAND_EYE_HORAUD,
    "ANDREFF": cv2.CALIB_HAND_EYE_ANDREFF,
    "DANIILIDIS": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
#: OpenCV's AX = ZB solvers (``cv2.calibrateRobotWorldHandEye``), which also solve for the board.
ROBOT_WORLD_METHODS = {
    "SHAH": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
    "LI": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI,
}
ALL_METHODS = (*HAND_EYE_METHODS, *ROBOT_WORLD_METHODS)

#: Smallest tool rotation between two views that counts as a motion for :func:`check_motions`, degrees.
MIN_MOTION_DEG = 5.0
#: Smallest angle between the axes of two such motions, degrees.
MIN_AXIS_SPREAD_DEG = 10.0
#: Fewest board pixels with depth for a plane fit.
MIN_PLANE_POINTS = 50
#: Least grey-level difference between the board's white and black squares to tell its orientation.
MIN_SQUARE_CONTRAST = 8.0

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)


# -- the board -------------------------------------------------------------------------------------
def _check_pattern(pattern: Sequence[int]) -> tuple[int, int]:
    if len(pattern) != 2 or any(int(p) != p or p < 3 for p in pattern):
        raise CalibrationError(f"a chessboard pattern is two integers >= 3 (inner corners), got {tuple(pattern)}")
    cols, rows = int(pattern[0]), int(pattern[1])
    if (cols + rows) % 2 == 0:
        raise CalibrationError(
            f"a {cols}x{rows} chessboard looks the same turned by 180 degrees, so its corners cannot be numbered; "
            "use a board with an odd and an even number of inner corners (e.g. 9x6)"
        )
    return cols, rows


@dataclass(frozen=True)
class BoardSpec:
    """A chessboard target.

    Parameters
    ----------
    pattern:
        Inner corners ``(along x, along y)``, e.g. ``(9, 6)``; one odd and one even, so that the board
        has only one orientation.
    square_mm:
        Side of a printed square, mm.
    """

    pattern: tuple[int, int]
    square_mm: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "pattern", _check_pattern(self.pattern))
        if not (math.isfinite(self.square_mm) and self.square_mm > 0):
            raise CalibrationError(f"square_mm must be a positive length in mm, got {self.square_mm!r}")

    @property
    def n_corners(self) -> int:
        """Number of inner corners."""
        return self.pattern[0] * self.pattern[1]

    def corners_board(self) -> np.ndarray:
        """Inner-corner positions (N, 3) in the board frame, mm, in OpenCV's row-major order."""
        cols, rows = self.pattern
        j, i = np.mgrid[0:rows, 0:cols]
        s = float(self.square_mm)
        return np.stack([i.ravel() * s, j.ravel() * s, np.zeros(i.size)], axis=1)


# -- corners in the image --------------------------------------------------------------------------
def find_chessboard(color_rgb: np.ndarray, pattern: tuple[int, int], detector: str = "auto") -> np.ndarray:
    """Sub-pixel inner-corner positions of a chessboard, numbered as :meth:`BoardSpec.corners_board`.

    By default ``cv2.findChessboardCornersSB`` with ``CALIB_CB_ACCURACY`` finds the corners (on the
    simulated D435 at 1280x720 it is the more accurate detector, see ``bench/calibration.py``); when it
    finds nothing, ``cv2.findChessboardCorners`` and ``cv2.cornerSubPix`` are tried. OpenCV numbers the
    corners of a board in one of four ways (turned by 180 degrees, and with the board's z axis into or
    out of the print); they are renumbered so that the board's z axis points toward the camera and the
    square diagonally before corner 0 is black.

    Parameters
    ----------
    color_rgb:
        uint8 (H, W, 3) RGB image, or (H, W) grey.
    pattern:
        Inner corners ``(along x, along y)``.
    detector:
        ``"auto"`` (the sector-based detector, then the classic one), ``"sb"`` or ``"classic"`` only.

    Returns
    -------
    numpy.ndarray
        float64 (N, 2) pixel positions ``(u, v)``, N = ``pattern[0] * pattern[1]``.

    Raises
    ------
    CalibrationError
        No chessboard of that pattern in the image, or its orientation cannot be told.
    """
    cols, rows = _check_pattern(pattern)
    if detector not in ("auto", "sb", "classic"):
        raise CalibrationError(f"unknown chessboard detector {detector!r} (use 'auto', 'sb' or 'classic')")
    img = np.asarray(color_rgb)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    gray = np.ascontiguousarray(gray, dtype=np.uint8)
    corners = _detect_sb(gray, (cols, rows)) if detector != "classic" else None
    if corners is None and detector != "sb":
        corners = _detect_classic(gray, (cols, rows))
    if corners is None:
        raise CalibrationError(f"no chessboard {cols}x{rows} found in the colour image")
    return _orient(gray, corners, (cols, rows))


def _detect_sb(gray: np.ndarray, pattern: tuple[int, int]) -> np.ndarray | None:
    found, corners = cv2.findChessboardCornersSB(gray, pattern, flags=cv2.CALIB_CB_ACCURACY)
    return corners.reshape(-1, 2).astype(np.float64) if found else None


def _detect_classic(gray: np.ndarray, pattern: tuple[int, int]) -> np.ndarray | None:
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, pattern, flags=flags)
    if not found:
        return None
    cols, rows = pattern
    g = corners.reshape(rows, cols, 2)
    spacing = min(np.linalg.norm(np.diff(g, axis=0), axis=2).min(), np.linalg.norm(np.diff(g, axis=1), axis=2).min())
    half = int(np.clip(0.3 * spacing, 2, 15))  # the search window must stay clear of the neighbours
    refined = cv2.cornerSubPix(gray, corners.astype(np.float32), (half, half), (-1, -1), _SUBPIX_CRITERIA)
    return refined.reshape(-1, 2).astype(np.float64)


def _orient(gray: np.ndarray, corners: np.ndarray, pattern: tuple[int, int]) -> np.ndarray:
    """Renumber detected corners (N, 2) to the board convention of the module docstring."""
    cols, rows = pattern
    g = corners.reshape(rows, cols, 2)
    x = g[0, -1] - g[0, 0]
    y = g[-1, 0] - g[0, 0]
    if x[0] * y[1] - x[1] * y[0] > 0:
        # x cross y points away from the camera (image v is down): OpenCV's board z into the print
        g = g[::-1]
    # The square between corners (i, j) and (i + 1, j + 1) is black when i + j is even; numbered the
    # other way round (turned by 180 degrees) its colour flips, since pattern[0] + pattern[1] is odd.
    centres = (g[:-1, :-1] + g[:-1, 1:] + g[1:, :-1] + g[1:, 1:]) / 4.0
    j, i = np.mgrid[0 : rows - 1, 0 : cols - 1]
    black = (i + j) % 2 == 0
    blurred = cv2.blur(gray, (3, 3)).astype(np.float64)
    h, w = gray.shape
    u = np.clip(np.rint(centres[..., 0]).astype(int), 0, w - 1)
    v = np.clip(np.rint(centres[..., 1]).astype(int), 0, h - 1)
    values = blurred[v, u]
    contrast = values[~black].mean() - values[black].mean()
    if abs(contrast) < MIN_SQUARE_CONTRAST:
        raise CalibrationError(
            f"chessboard {cols}x{rows} found but its squares are too alike in brightness "
            f"({abs(contrast):.1f} grey levels) to tell its orientation"
        )
    if contrast < 0:
        g = g[::-1, ::-1]
    return np.ascontiguousarray(g.reshape(-1, 2))


# -- corners in the camera frame -------------------------------------------------------------------
def _dist(dist: np.ndarray | None) -> np.ndarray | None:
    if dist is None:
        return None
    d = np.asarray(dist, dtype=np.float64).reshape(-1)
    return d if np.any(d != 0) else None


def _undistort(uv: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """Pixel positions (N, 2) of an ideal pinhole camera with the same ``K``."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    d = _dist(dist)
    if d is None:
        return uv
    return cv2.undistortPoints(uv.reshape(-1, 1, 2), K, d, P=K).reshape(-1, 2)


def board_pose_from_corners(
    corners_px: np.ndarray, board: BoardSpec, K: np.ndarray, dist: np.ndarray | None = None
) -> np.ndarray:
    """Board pose in the camera frame, ``T_cam_board`` (4, 4), from its corner pixels.

    ``cv2.solvePnP`` with the planar IPPE solver, refined by Levenberg-Marquardt
    (``cv2.solvePnPRefineLM``) on the reprojection error.

    Parameters
    ----------
    corners_px:
        (N, 2) corner pixels numbered as :meth:`BoardSpec.corners_board` (see :func:`find_chessboard`).
    board:
        The board.
    K, dist:
        (3, 3) intrinsics and OpenCV distortion coefficients (None: no distortion).
    """
    obj = board.corners_board()
    img = np.asarray(corners_px, dtype=np.float64).reshape(-1, 2)
    if len(img) != len(obj):
        raise CalibrationError(f"{len(img)} corner pixels for a {board.pattern[0]}x{board.pattern[1]} board")
    d = _dist(dist)
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, d, flags=cv2.SOLVEPNP_IPPE)
        if ok:
            rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, d, rvec, tvec)
    except cv2.error as exc:
        raise CalibrationError(f"board pose from its corners failed: {exc.err}") from exc
    if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        raise CalibrationError("board pose from its corners failed (solvePnP found no pose)")
    return make_pose(Rotation.from_rotvec(rvec.reshape(3)), tvec.reshape(3))


def corners_cam_from_pnp(
    corners_px: np.ndarray, board: BoardSpec, K: np.ndarray, dist: np.ndarray | None = None
) -> np.ndarray:
    """Corner positions (N, 3) in the camera frame, mm, through the PnP board pose."""
    return transform_points(board_pose_from_corners(corners_px, board, K, dist), board.corners_board())


def board_region_mask(corners_px: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Boolean (H, W) mask of the pixels inside the convex hull of the corner pixels (N, 2)."""
    mask = np.zeros(shape, np.uint8)
    hull = cv2.convexHull(np.rint(np.asarray(corners_px) * 16).astype(np.int32).reshape(-1, 1, 2))
    cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def corners_cam_from_depth(frame: Frame, corners_px: np.ndarray) -> np.ndarray:
    """Corner positions (N, 3) in the camera frame, mm, from the depth image.

    A plane is fitted (:func:`fit_plane`) to the deprojected depth pixels inside the board region (the
    convex hull of the corners) and the rays through the corner pixels are intersected with it.

    Parameters
    ----------
    frame:
        The capture; its depth must be aligned to the colour image the corners come from.
    corners_px:
        (N, 2) corner pixels.

    Raises
    ------
    NoValidDepth
        Fewer than :data:`MIN_PLANE_POINTS` board pixels have depth.
    """
    mask = board_region_mask(corners_px, frame.shape)
    region = int(mask.sum())
    mask &= frame.depth_mm > 0
    n = int(mask.sum())
    if n < MIN_PLANE_POINTS:
        raise NoValidDepth(
            f"the chessboard region ({region} pixels) has depth at {n} pixels; "
            f"at least {MIN_PLANE_POINTS} are needed to fit the board plane"
        )
    v, u = np.nonzero(mask)
    rays = rays_for_pixels(frame.K, _undistort(np.stack([u, v], axis=1), frame.K, frame.dist))
    point, normal = fit_plane(rays * frame.depth_mm[v, u, None].astype(np.float64))
    corner_rays = rays_for_pixels(frame.K, _undistort(corners_px, frame.K, frame.dist))
    return intersect_rays_with_plane(corner_rays, point, normal)


# -- single shot (Kabsch) --------------------------------------------------------------------------
def rigid_transform(points_b: np.ndarray, points_a: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares rigid transform ``T_a_b`` (4, 4) with ``points_a ~ T_a_b @ points_b`` (Kabsch).

    Parameters
    ----------
    points_b, points_a:
        Matching points (N, 3), N >= 3 not on a line, in frames b and a (mm).

    Returns
    -------
    (T_a_b, rms_mm)
        The transform and the RMS distance between ``points_a`` and the transformed ``points_b``.
    """
    pb = np.asarray(points_b, dtype=np.float64).reshape(-1, 3)
    pa = np.asarray(points_a, dtype=np.float64).reshape(-1, 3)
    cb, ca = pb.mean(axis=0), pa.mean(axis=0)
    R, _ = Rotation.align_vectors(pa - ca, pb - cb)
    T = make_pose(R, ca - R.apply(cb))
    rms = float(np.sqrt(np.mean(np.sum((transform_points(T, pb) - pa) ** 2, axis=1))))
    return T, rms


@dataclass
class SingleShotCalibration:
    """Result of :func:`calibrate_single_shot`.

    Attributes
    ----------
    T_tcp_cam:
        (4, 4) camera pose in the tool frame, mm.
    T_base_cam:
        (4, 4) camera pose in the base frame at capture, mm.
    rms_mm:
        RMS distance between the known corners and the measured ones mapped into the base frame, mm.
        With ``method="pnp"`` it is zero up to rounding (the PnP corners are a rigid copy of the board);
        ``reprojection_rms_px`` is the check that means something there.
    reprojection_rms_px:
        RMS distance in pixels between the detected corners and the known corners seen through the
        calibrated camera pose.
    n_corners:
        Corners used.
    method:
        ``"pnp"`` or ``"depth"``: how the corners were placed in the camera frame.
    """

    T_tcp_cam: np.ndarray
    T_base_cam: np.ndarray
    rms_mm: float
    reprojection_rms_px: float
    n_corners: int
    method: str

    def residual_summary(self) -> dict[str, Any]:
        """The residuals as plain JSON values (mm, pixels)."""
        return {
            "kind": "single_shot",
            "rms_mm": self.rms_mm,
            "reprojection_rms_px": self.reprojection_rms_px,
            "n_corners": self.n_corners,
        }


def calibrate_single_shot(
    frame: Frame,
    T_base_tcp: np.ndarray,
    board: BoardSpec,
    T_base_board: np.ndarray,
    method: str = "pnp",
    corners_px: np.ndarray | None = None,
    max_rms_mm: float | None = 3.0,
) -> SingleShotCalibration:
    """Eye-in-hand calibration from one capture of a board at a known pose (paper section 2.1.1).

    The known corners ``T_base_board @ corners_board`` and the measured corners in the camera frame
    are aligned by the Kabsch algorithm, giving ``T_base_cam``; then
    ``T_tcp_cam = inv(T_base_tcp) @ T_base_cam``.

    Parameters
    ----------
    frame:
        The capture (colour, depth, ``K``, ``dist``; its ``T_base_cam`` is not used).
    T_base_tcp:
        (4, 4) tool pose the robot reported at capture, mm.
    board:
        The board.
    T_base_board:
        (4, 4) known board pose in the base frame, mm.
    method:
        ``"pnp"``: corners from the PnP board pose; ``"depth"``: corner rays meet the plane fitted to
        the depth image.
    corners_px:
        (N, 2) corner pixels when already found; by default :func:`find_chessboard` on ``frame.color``.
    max_rms_mm:
        Refuse a fit whose RMS residual is larger; None: no check. With ``"depth"`` it catches a board
        of another size, a bent board or a bad plane fit; with ``"pnp"`` the residual is zero by
        construction. Neither catches an error of the given board pose: a single shot takes it as true.

    Raises
    ------
    CalibrationError
        No board, an unknown method, or a residual above ``max_rms_mm``.
    NoValidDepth
        ``method="depth"`` and the board region has no depth.
    """
    if method not in ("pnp", "depth"):
        raise CalibrationError(f"unknown single-shot method {method!r} (use 'pnp' or 'depth')")
    if corners_px is None:
        corners_px = find_chessboard(frame.color, board.pattern)
    corners_px = np.asarray(corners_px, dtype=np.float64).reshape(-1, 2)
    if method == "pnp":
        corners_cam = corners_cam_from_pnp(corners_px, board, frame.K, frame.dist)
    else:
        corners_cam = corners_cam_from_depth(frame, corners_px)
    corners_base = transform_points(np.asarray(T_base_board, dtype=float), board.corners_board())
    ok = np.all(np.isfinite(corners_cam), axis=1)
    if ok.sum() < 3:
        raise CalibrationError(f"only {int(ok.sum())} corners could be placed in the camera frame")
    T_base_cam, rms = rigid_transform(corners_cam[ok], corners_base[ok])
    if max_rms_mm is not None and rms > max_rms_mm:
        raise CalibrationError(
            f"single-shot calibration ({method}) residual {rms:.2f} mm exceeds {max_rms_mm:.2f} mm: "
            "is the board pose right, and is the board flat and fully seen?"
        )
    seen = transform_points(invert(T_base_cam), corners_base)
    uv, _ = cv2.projectPoints(seen, np.zeros(3), np.zeros(3), frame.K, _dist(frame.dist))
    reprojection = float(np.sqrt(np.mean(np.sum((uv.reshape(-1, 2) - corners_px) ** 2, axis=1))))
    return SingleShotCalibration(
        T_tcp_cam=invert(T_base_tcp) @ T_base_cam,
        T_base_cam=T_base_cam,
        rms_mm=rms,
        reprojection_rms_px=reprojection,
        n_corners=int(ok.sum()),
        method=method,
    )


# -- multi-pose hand-eye ---------------------------------------------------------------------------
@dataclass
class MethodResidual:
    """How well one hand-eye solver did.

    Attributes
    ----------
    method:
        Solver name (a key of :data:`HAND_EYE_METHODS` or :data:`ROBOT_WORLD_METHODS`).
    ok:
        False when the solver failed (raised, or gave a non-finite or non-rigid answer) on all views
        or on any hold-out fold; ``error`` says why.
    T_tcp_cam:
        (4, 4) its answer from all views, or None.
    fit_rms_mm, fit_rot_deg:
        With the answer from all views, RMS spread of the board corners (mm) and of the board rotation
        (degrees) over the views, around the mean board pose.
    holdout_rms_mm, holdout_rot_deg:
        Leave-one-out: calibrated on the other views, RMS distance (mm) between the held-out view's board
        corners in the base frame and those of the board estimated from the other views, and RMS angle
        between the two board poses (degrees). NaN with fewer than 4 views.
    """

    method: str
    ok: bool
    T_tcp_cam: np.ndarray | None = None
    fit_rms_mm: float = math.nan
    fit_rot_deg: float = math.nan
    holdout_rms_mm: float = math.nan
    holdout_rot_deg: float = math.nan
    error: str | None = None

    @property
    def score_mm(self) -> float:
        """What the methods are ranked by: hold-out RMS when there is one, else the fit RMS."""
        return self.holdout_rms_mm if math.isfinite(self.holdout_rms_mm) else self.fit_rms_mm

    def summary(self) -> dict[str, Any]:
        """Plain JSON values (NaN as None)."""
        out: dict[str, Any] = {"ok": self.ok}
        for key in ("fit_rms_mm", "fit_rot_deg", "holdout_rms_mm", "holdout_rot_deg"):
            value = getattr(self, key)
            out[key] = float(value) if math.isfinite(value) else None
        if self.error is not None:
            out["error"] = self.error
        return out


@dataclass
class HandEyeCalibration:
    """Result of :func:`calibrate_hand_eye`.

    Attributes
    ----------
    T_tcp_cam:
        (4, 4) camera pose in the tool frame from the best method, mm.
    method:
        Name of the best method.
    residuals:
        Every method tried, by name.
    T_base_board:
        (4, 4) board pose in the base frame estimated with the best method (mean over the views).
    n_views:
        Views used.
    """

    T_tcp_cam: np.ndarray
    method: str
    residuals: dict[str, MethodResidual]
    T_base_board: np.ndarray
    n_views: int

    def residual_summary(self) -> dict[str, Any]:
        """The residuals as plain JSON values (mm, degrees)."""
        return {
            "kind": "hand_eye",
            "n_views": self.n_views,
            "methods": {name: r.summary() for name, r in self.residuals.items()},
        }


def _solve(method: str, T_base_tcp: list[np.ndarray], T_cam_board: list[np.ndarray]) -> np.ndarray:
    """``T_tcp_cam`` from one OpenCV solver; raises on failure or a non-finite/non-rigid answer."""
    if method in HAND_EYE_METHODS:
        # inputs gripper->base (T_base_tcp) and target->camera (T_cam_board); output camera->gripper
        R, t = cv2.calibrateHandEye(
            [T[:3, :3] for T in T_base_tcp],
            [T[:3, 3:] for T in T_base_tcp],
            [T[:3, :3] for T in T_cam_board],
            [T[:3, 3:] for T in T_cam_board],
            method=HAND_EYE_METHODS[method],
        )
        T_tcp_cam = np.eye(4)
        T_tcp_cam[:3, :3], T_tcp_cam[:3, 3] = R, np.asarray(t).reshape(3)
    elif method in ROBOT_WORLD_METHODS:
        # inputs world->camera (T_cam_board) and base->gripper (T_tcp_base); outputs base->world
        # (T_board_base) and gripper->camera (T_cam_tcp)
        T_tcp_base = [invert(T) for T in T_base_tcp]
        _, _, R, t = cv2.calibrateRobotWorldHandEye(
            [T[:3, :3] for T in T_cam_board],
            [T[:3, 3:] for T in T_cam_board],
            [T[:3, :3] for T in T_tcp_base],
            [T[:3, 3:] for T in T_tcp_base],
            method=ROBOT_WORLD_METHODS[method],
        )
        T_cam_tcp = np.eye(4)
        T_cam_tcp[:3, :3], T_cam_tcp[:3, 3] = R, np.asarray(t).reshape(3)
        if not np.all(np.isfinite(T_cam_tcp)):
            raise CalibrationError("non-finite result")
        T_tcp_cam = invert(T_cam_tcp)
    else:
        raise CalibrationError(f"unknown hand-eye method {method!r} (known: {', '.join(ALL_METHODS)})")
    if not is_rigid(T_tcp_cam, tol=1e-6):
        raise CalibrationError("non-finite or non-rigid result")
    return T_tcp_cam


def _board_poses(
    T_tcp_cam: np.ndarray, T_base_tcp: list[np.ndarray], T_cam_board: list[np.ndarray]
) -> list[np.ndarray]:
    return [Tb @ T_tcp_cam @ Tc for Tb, Tc in zip(T_base_tcp, T_cam_board, strict=True)]


def _mean_pose(poses: list[np.ndarray]) -> np.ndarray:
    rotation = Rotation.from_matrix(np.stack([T[:3, :3] for T in poses])).mean()
    return make_pose(rotation, np.mean([T[:3, 3] for T in poses], axis=0))


def _pose_errors(T_est: np.ndarray, poses: list[np.ndarray], corners: np.ndarray) -> tuple[float, float]:
    """RMS corner distance (mm) and RMS rotation angle (degrees) of ``poses`` around ``T_est``."""
    ref = transform_points(T_est, corners)
    sq = [np.mean(np.sum((transform_points(T, corners) - ref) ** 2, axis=1)) for T in poses]
    angles = [pose_difference(T_est, T)[1] for T in poses]
    return float(np.sqrt(np.mean(sq))), float(np.sqrt(np.mean(np.square(angles))))


def _evaluate(
    method: str, T_base_tcp: list[np.ndarray], T_cam_board: list[np.ndarray], corners: np.ndarray
) -> MethodResidual:
    """One solver on all views, then leave-one-out (4 views or more); failures become a failed residual."""
    n = len(T_base_tcp)
    try:
        X = _solve(method, T_base_tcp, T_cam_board)
        boards = _board_poses(X, T_base_tcp, T_cam_board)
        fit_mm, fit_deg = _pose_errors(_mean_pose(boards), boards, corners)
        hold_mm = hold_deg = math.nan
        if n >= 4:
            sq_mm, sq_deg = [], []
            for k in range(n):
                tcp = T_base_tcp[:k] + T_base_tcp[k + 1 :]
                cam = T_cam_board[:k] + T_cam_board[k + 1 :]
                Xk = _solve(method, tcp, cam)
                mm, deg = _pose_errors(
                    _mean_pose(_board_poses(Xk, tcp, cam)), [T_base_tcp[k] @ Xk @ T_cam_board[k]], corners
                )
                sq_mm.append(mm**2)
                sq_deg.append(deg**2)
            hold_mm, hold_deg = float(np.sqrt(np.mean(sq_mm))), float(np.sqrt(np.mean(sq_deg)))
    except cv2.error as exc:
        return MethodResidual(method=method, ok=False, error=f"cv2.error: {exc.err}")
    except (CalibrationError, np.linalg.LinAlgError, ValueError) as exc:
        return MethodResidual(method=method, ok=False, error=f"{type(exc).__name__}: {exc}")
    values = (fit_mm, fit_deg) + ((hold_mm, hold_deg) if n >= 4 else ())
    if not all(math.isfinite(v) for v in values):
        return MethodResidual(method=method, ok=False, T_tcp_cam=X, error="non-finite residuals")
    return MethodResidual(
        method=method,
        ok=True,
        T_tcp_cam=X,
        fit_rms_mm=fit_mm,
        fit_rot_deg=fit_deg,
        holdout_rms_mm=hold_mm,
        holdout_rot_deg=hold_deg,
    )


def check_motions(T_base_tcp: Sequence[np.ndarray]) -> float:
    """Check that tool poses determine a hand-eye calibration; returns the axis spread in degrees.

    The tool must turn between views (by :data:`MIN_MOTION_DEG` at least) about two axes
    :data:`MIN_AXIS_SPREAD_DEG` apart or more: turns about one axis only leave the camera's position
    along that axis undetermined, and some solvers then return a wrong answer that still looks
    consistent on held-out views.

    Raises
    ------
    CalibrationError
        The poses do not.
    """
    R = np.stack([np.asarray(T, dtype=np.float64)[:3, :3] for T in T_base_tcp])
    i, j = np.triu_indices(len(R), k=1)
    rotvecs = Rotation.from_matrix(np.transpose(R[i], (0, 2, 1)) @ R[j]).as_rotvec().reshape(-1, 3)
    angles = np.linalg.norm(rotvecs, axis=1)
    axes = rotvecs[angles >= np.radians(MIN_MOTION_DEG)]
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    spread = 0.0
    if len(axes) > 1:
        sines = np.linalg.norm(np.cross(axes[:, None, :], axes[None, :, :]), axis=2)  # sign-free axis angles
        spread = float(np.degrees(np.arcsin(min(float(sines.max()), 1.0))))
    if spread < MIN_AXIS_SPREAD_DEG:
        raise CalibrationError(
            f"the tool poses do not turn the tool about two different axes (largest angle between the axes of "
            f"turns of {MIN_MOTION_DEG:g} degrees or more: {spread:.1f} degrees, need {MIN_AXIS_SPREAD_DEG:g}); "
            "tilt the tool in different directions as well as turning it about its axis"
        )
    return spread


def solve_hand_eye(
    T_base_tcp: Sequence[np.ndarray],
    T_cam_board: Sequence[np.ndarray],
    board: BoardSpec,
    methods: Sequence[str] = ALL_METHODS,
) -> HandEyeCalibration:
    """Hand-eye calibration from N >= 3 pairs of tool pose and board pose in the camera.

    Each solver in ``methods`` gives a ``T_tcp_cam`` from all views and, with 4 views or more, is
    checked by leave-one-out: calibrated on the other views, the held-out view's board
    ``T_base_tcp_i @ T_tcp_cam @ T_cam_board_i`` is compared with the board estimated from the other
    views (see :class:`MethodResidual`). The method with the smallest hold-out RMS (the fit RMS with 3
    views) wins; a solver that fails is reported as failed.

    Parameters
    ----------
    T_base_tcp:
        N (4, 4) tool poses the robot reported, mm.
    T_cam_board:
        N (4, 4) board poses in the camera frame at those tool poses, mm (e.g. from
        :func:`board_pose_from_corners`).
    board:
        The board (its corners weigh the residuals; its pose need not be known).
    methods:
        Solver names, by default all of :data:`ALL_METHODS`.

    Raises
    ------
    CalibrationError
        Fewer than 3 views, poses that do not determine the calibration (:func:`check_motions`), an
        unknown method, or every method failed.
    """
    n = len(T_base_tcp)
    if n < 3 or len(T_cam_board) != n:
        raise CalibrationError(
            f"hand-eye calibration needs at least 3 views with a tool pose and a board pose each, "
            f"got {n} tool poses and {len(T_cam_board)} board poses"
        )
    unknown = [m for m in methods if m not in ALL_METHODS]
    if unknown or not methods:
        raise CalibrationError(f"unknown hand-eye method(s) {unknown} (known: {', '.join(ALL_METHODS)})")
    tcp = [np.asarray(T, dtype=np.float64) for T in T_base_tcp]
    cam = [np.asarray(T, dtype=np.float64) for T in T_cam_board]
    check_motions(tcp)
    corners_board = board.corners_board()
    residuals = {m: _evaluate(m, tcp, cam, corners_board) for m in methods}
    good = [r for r in residuals.values() if r.ok]
    if not good:
        problems = "; ".join(f"{r.method}: {r.error}" for r in residuals.values())
        raise CalibrationError(f"every hand-eye method failed ({problems})")
    best = min(good, key=lambda r: r.score_mm)
    assert best.T_tcp_cam is not None
    return HandEyeCalibration(
        T_tcp_cam=best.T_tcp_cam,
        method=best.method,
        residuals=residuals,
        T_base_board=_mean_pose(_board_poses(best.T_tcp_cam, tcp, cam)),
        n_views=n,
    )


def calibrate_hand_eye(
    views: Sequence[tuple[np.ndarray, Frame]],
    board: BoardSpec,
    methods: Sequence[str] = ALL_METHODS,
) -> HandEyeCalibration:
    """Eye-in-hand calibration from N >= 3 captures of a fixed board from different robot poses.

    For each view the board pose ``T_cam_board_i`` comes from :func:`find_chessboard` and
    :func:`board_pose_from_corners`; then :func:`solve_hand_eye`. Pose the tool about different axes
    (tilts of 15-25 degrees in different directions and turns about the tool axis).

    Parameters
    ----------
    views:
        ``(T_base_tcp_i, frame_i)`` pairs: the tool pose the robot reported (4, 4, mm) and the capture.
    board:
        The board (its pose need not be known).
    methods:
        Solver names, by default all of :data:`ALL_METHODS`.

    Raises
    ------
    CalibrationError
        A view without the board (named by its index), or anything :func:`solve_hand_eye` refuses.
    """
    if len(views) < 3:
        raise CalibrationError(f"hand-eye calibration needs at least 3 views, got {len(views)}")
    T_base_tcp, T_cam_board = [], []
    for i, (T_tcp, frame) in enumerate(views):
        try:
            corners = find_chessboard(frame.color, board.pattern)
            T_cam_board.append(board_pose_from_corners(corners, board, frame.K, frame.dist))
        except CalibrationError as exc:
            raise CalibrationError(f"view {i}: {exc}") from exc
        T_base_tcp.append(T_tcp)
    return solve_hand_eye(T_base_tcp, T_cam_board, board, methods)


# -- the solve's report: conditioning, residuals per view and method, refusals ---------------------
@dataclass(frozen=True)
class MotionConditioning:
    """How well the tool poses of a hand-eye calibration condition the solve.

    Attributes
    ----------
    rotation_spread_deg:
        The largest rotation of the tool between two views, degrees.
    axis_angle_deg:
        The largest angle between the axes of two motions (pairs of views turned by :data:`MIN_MOTION_DEG` or
        more), degrees, sign-free (0-90): what :func:`check_motions` checks. Turns about one axis only (0) leave
        the camera's position along that axis undetermined.
    motions:
        Pairs of views turned by :data:`MIN_MOTION_DEG` or more.
    """

    rotation_spread_deg: float
    axis_angle_deg: float
    motions: int

    def summary(self) -> dict[str, Any]:
        return {
            "rotation_spread_deg": round(self.rotation_spread_deg, 4),
            "axis_angle_deg": round(self.axis_angle_deg, 4),
            "motions": self.motions,
        }


def motion_conditioning(T_base_tcp: Sequence[np.ndarray]) -> MotionConditioning:
    """The conditioning of tool poses (see :class:`MotionConditioning`); never raises for two poses or more."""
    R = np.stack([np.asarray(T, dtype=np.float64)[:3, :3] for T in T_base_tcp])
    if len(R) < 2:
        return MotionConditioning(0.0, 0.0, 0)
    i, j = np.triu_indices(len(R), k=1)
    rotvecs = Rotation.from_matrix(np.transpose(R[i], (0, 2, 1)) @ R[j]).as_rotvec().reshape(-1, 3)
    angles = np.linalg.norm(rotvecs, axis=1)
    moving = angles >= np.radians(MIN_MOTION_DEG)
    axes = rotvecs[moving] / angles[moving, None]
    spread = 0.0
    if len(axes) > 1:
        sines = np.linalg.norm(np.cross(axes[:, None, :], axes[None, :, :]), axis=2)
        spread = float(np.degrees(np.arcsin(min(float(sines.max()), 1.0))))
    return MotionConditioning(float(np.degrees(angles.max())), spread, int(moving.sum()))


def reprojection_px(
    T_tcp_cam: np.ndarray,
    T_base_board: np.ndarray,
    T_base_tcp: Sequence[np.ndarray],
    corners_px: Sequence[np.ndarray],
    board: BoardSpec,
    K: np.ndarray,
    dist: np.ndarray | None = None,
) -> np.ndarray:
    """Per view, the RMS distance (px) between the detected corners and the board's corners at ``T_base_board``
    seen through the camera at ``T_base_tcp_i @ T_tcp_cam``: (N,)."""
    corners_base = transform_points(np.asarray(T_base_board, dtype=np.float64), board.corners_board())
    out = []
    for T, uv in zip(T_base_tcp, corners_px, strict=True):
        seen = transform_points(invert(np.asarray(T, dtype=np.float64) @ T_tcp_cam), corners_base)
        proj, _ = cv2.projectPoints(seen, np.zeros(3), np.zeros(3), np.asarray(K, dtype=np.float64), _dist(dist))
        err = proj.reshape(-1, 2) - np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        out.append(float(np.sqrt(np.mean(np.sum(err**2, axis=1)))))
    return np.array(out)


def view_residuals(
    T_tcp_cam: np.ndarray,
    T_base_board: np.ndarray,
    T_base_tcp: Sequence[np.ndarray],
    T_cam_board: Sequence[np.ndarray],
    board: BoardSpec,
) -> tuple[np.ndarray, np.ndarray]:
    """Per view, how far the board that view sees (``T_base_tcp_i @ T_tcp_cam @ T_cam_board_i``) lies from
    ``T_base_board``: the RMS corner distance (mm) and the rotation (degrees), each (N,)."""
    corners = board.corners_board()
    ref = transform_points(np.asarray(T_base_board, dtype=np.float64), corners)
    mm, deg = [], []
    for Tb, Tc in zip(T_base_tcp, T_cam_board, strict=True):
        seen = np.asarray(Tb, dtype=np.float64) @ T_tcp_cam @ np.asarray(Tc, dtype=np.float64)
        mm.append(float(np.sqrt(np.mean(np.sum((transform_points(seen, corners) - ref) ** 2, axis=1)))))
        deg.append(pose_difference(T_base_board, seen)[1])
    return np.array(mm), np.array(deg)


@dataclass
class MethodReport:
    """One hand-eye method's answer and residuals over the views of a calibration.

    Attributes
    ----------
    method, ok, error:
        As :class:`MethodResidual`.
    T_tcp_cam, T_base_board:
        Its mounting and the board it puts in the base frame (the mean over the views), or None.
    fit_mm, fit_deg, holdout_mm, holdout_deg:
        :class:`MethodResidual`'s ``fit_rms_mm``, ``fit_rot_deg``, ``holdout_rms_mm``, ``holdout_rot_deg``.
    reprojection_px:
        RMS over every corner of every view of the distance between where it was found and where its board and
        mounting put it (px).
    view_mm, view_deg, view_px:
        Per view: :func:`view_residuals` and :func:`reprojection_px` with its board and mounting.
    """

    method: str
    ok: bool
    error: str | None = None
    T_tcp_cam: np.ndarray | None = None
    T_base_board: np.ndarray | None = None
    fit_mm: float = math.nan
    fit_deg: float = math.nan
    holdout_mm: float = math.nan
    holdout_deg: float = math.nan
    reprojection_px: float = math.nan
    view_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    view_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    view_px: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def score_mm(self) -> float:
        """Hold-out RMS when there is one, else the fit's (as :attr:`MethodResidual.score_mm`)."""
        return self.holdout_mm if math.isfinite(self.holdout_mm) else self.fit_mm

    @property
    def score_deg(self) -> float:
        return self.holdout_deg if math.isfinite(self.holdout_deg) else self.fit_deg

    def summary(self) -> dict[str, Any]:
        """Plain JSON values (NaN as None; mm, degrees, px rounded to 4 decimals), without the per-view lists."""

        def num(v: float) -> float | None:
            return round(float(v), 4) if math.isfinite(v) else None

        out: dict[str, Any] = {
            "ok": self.ok,
            "fit_mm": num(self.fit_mm),
            "fit_deg": num(self.fit_deg),
            "holdout_mm": num(self.holdout_mm),
            "holdout_deg": num(self.holdout_deg),
            "px": num(self.reprojection_px),
        }
        if self.T_tcp_cam is not None:
            out["T_tcp_cam"] = [round(float(v), 4) for v in pose_to_xyzrpy(self.T_tcp_cam)]
        if self.error is not None:
            out["error"] = self.error
        return out


@dataclass
class HandEyeReport:
    """A hand-eye calibration with every method's residuals per view (:func:`hand_eye_report`)."""

    calibration: HandEyeCalibration
    methods: dict[str, MethodReport]
    conditioning: MotionConditioning

    @property
    def best(self) -> MethodReport:
        """The chosen method's report."""
        return self.methods[self.calibration.method]

    def summary(self) -> dict[str, Any]:
        """Plain JSON: the chosen method, the conditioning and every method's residuals."""
        return {
            "method": self.calibration.method,
            "n_views": self.calibration.n_views,
            "conditioning": self.conditioning.summary(),
            "methods": {name: r.summary() for name, r in self.methods.items()},
        }


def hand_eye_report(
    calibration: HandEyeCalibration,
    T_base_tcp: Sequence[np.ndarray],
    T_cam_board: Sequence[np.ndarray],
    corners_px: Sequence[np.ndarray],
    board: BoardSpec,
    K: np.ndarray,
    dist: np.ndarray | None = None,
) -> HandEyeReport:
    """Every method of ``calibration`` (from :func:`solve_hand_eye` on these views) with its residuals per view:
    its board (the mean of what its mounting makes of each view), the distance of each view's board from it (mm,
    degrees) and the reprojection of that board into each view (px); and the conditioning of the tool poses."""
    tcp = [np.asarray(T, dtype=np.float64) for T in T_base_tcp]
    cam = [np.asarray(T, dtype=np.float64) for T in T_cam_board]
    methods: dict[str, MethodReport] = {}
    for name, r in calibration.residuals.items():
        rep = MethodReport(method=name, ok=r.ok, error=r.error, T_tcp_cam=r.T_tcp_cam)
        if r.ok and r.T_tcp_cam is not None:
            X = r.T_tcp_cam
            B = _mean_pose(_board_poses(X, tcp, cam))
            px = reprojection_px(X, B, tcp, corners_px, board, K, dist)
            mm, deg = view_residuals(X, B, tcp, cam, board)
            rep.T_base_board = B
            rep.fit_mm, rep.fit_deg = r.fit_rms_mm, r.fit_rot_deg
            rep.holdout_mm, rep.holdout_deg = r.holdout_rms_mm, r.holdout_rot_deg
            rep.reprojection_px = float(np.sqrt(np.mean(px**2)))
            rep.view_mm, rep.view_deg, rep.view_px = mm, deg, px
        methods[name] = rep
    return HandEyeReport(calibration, methods, motion_conditioning(tcp))


@dataclass(frozen=True)
class SolveLimits:
    """What a hand-eye solve must meet to be kept (:func:`refusals`): the chosen method's hold-out residual
    (its fit's with 3 views) in mm and degrees and its reprojection RMS in px at most these; the tool's largest
    rotation between two views and the largest angle between the axes of two motions at least these."""

    max_mm: float = 1.0
    max_deg: float = 0.5
    max_px: float = 2.0
    min_rotation_spread_deg: float = 20.0
    min_axis_angle_deg: float = 30.0


def refusals(report: HandEyeReport, limits: SolveLimits = SolveLimits()) -> list[str]:
    """Why the solve of ``report`` should not be kept (empty: it may be), each a sentence naming the number and
    the limit."""
    best, c = report.best, report.conditioning
    kind = "hold-out" if math.isfinite(best.holdout_mm) else "fit"
    out = []
    if not best.score_mm <= limits.max_mm:
        out.append(f"the {kind} residual of {best.method} is {best.score_mm:.3f} mm (limit {limits.max_mm:g} mm)")
    if not best.score_deg <= limits.max_deg:
        out.append(
            f"the {kind} rotation residual of {best.method} is {best.score_deg:.3f} deg (limit {limits.max_deg:g})"
        )
    if not best.reprojection_px <= limits.max_px:
        out.append(f"the reprojection error is {best.reprojection_px:.2f} px (limit {limits.max_px:g} px)")
    if c.rotation_spread_deg < limits.min_rotation_spread_deg:
        out.append(
            f"the tool turns at most {c.rotation_spread_deg:.1f} deg between views "
            f"(need {limits.min_rotation_spread_deg:g}): the motions do not condition the solve"
        )
    if c.axis_angle_deg < limits.min_axis_angle_deg:
        out.append(
            f"the axes the tool turns about are at most {c.axis_angle_deg:.1f} deg apart "
            f"(need {limits.min_axis_angle_deg:g}): tilt it in different directions as well as turning it"
        )
    return out


# -- pictures for people to check a calibration ----------------------------------------------------
_OK_RGB = (40, 200, 60)
_BAD_RGB = (230, 50, 40)
_AXES_RGB = ((230, 50, 40), (40, 200, 60), (60, 120, 255))


def _project(points_cam: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    uv, _ = cv2.projectPoints(np.asarray(points_cam, np.float64), np.zeros(3), np.zeros(3), K, _dist(dist))
    return uv.reshape(-1, 2)


def _label(img: np.ndarray, text: str, org: tuple[int, int], scale: float, rgb: tuple[int, int, int]) -> None:
    thick = max(1, round(scale * 2))
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, rgb, thick, cv2.LINE_AA)


def draw_calibration_view(
    color_rgb: np.ndarray,
    board: BoardSpec,
    K: np.ndarray,
    dist: np.ndarray | None = None,
    corners_px: np.ndarray | None = None,
    T_cam_board: np.ndarray | None = None,
    label: str = "",
) -> np.ndarray:
    """A copy of a view's colour image (uint8 RGB) with the corners found (green circles), the board where the
    calibration puts it (``T_cam_board``: its corners as red crosses joined row by row, and its axes, three
    squares long: x red, y green, z blue) and ``label``."""
    img = np.ascontiguousarray(np.asarray(color_rgb, dtype=np.uint8).copy())
    h = img.shape[0]
    scale = max(0.4, h / 1440)
    r = max(2, round(h / 240))
    if corners_px is not None:
        for u, v in np.asarray(corners_px, dtype=np.float64).reshape(-1, 2):
            cv2.circle(img, (round(u * 16), round(v * 16)), r * 16, _OK_RGB, 1, cv2.LINE_AA, shift=4)
    if T_cam_board is not None:
        T = np.asarray(T_cam_board, dtype=np.float64)
        cols, _ = board.pattern
        uv = _project(transform_points(T, board.corners_board()), K, dist)
        rows = uv.reshape(-1, cols, 2)
        cv2.polylines(img, [np.round(row * 16).astype(np.int32) for row in rows], False, _BAD_RGB, 1, cv2.LINE_AA, 4)
        for u, v in uv:
            p, q = round(u * 16), round(v * 16)
            cv2.line(img, (p - r * 16, q), (p + r * 16, q), _BAD_RGB, 1, cv2.LINE_AA, 4)
            cv2.line(img, (p, q - r * 16), (p, q + r * 16), _BAD_RGB, 1, cv2.LINE_AA, 4)
        s = 3.0 * board.square_mm
        ends = _project(transform_points(T, np.array([[0, 0, 0], [s, 0, 0], [0, s, 0], [0, 0, s]], float)), K, dist)
        o = tuple(int(v) for v in np.round(ends[0]))
        for k in range(3):
            cv2.arrowedLine(img, o, tuple(int(v) for v in np.round(ends[k + 1])), _AXES_RGB[k], 2 * max(1, r // 2))
    if label:
        _label(img, label, (12, round(40 * scale) + 8), scale, (255, 255, 255))
    return img


def draw_residual_table(report: HandEyeReport, view_names: Sequence[str]) -> np.ndarray:
    """One picture of the residuals per view and method: a table, a row per method and a column per view, each
    cell the view's distance from the method's board (mm) over its reprojection error (px), coloured from green
    (0) to red (the method's largest); the chosen method's row marked. Returns uint8 RGB."""
    names = list(report.methods)
    n = len(view_names)
    cell_w, cell_h, head_w, head_h = 86, 44, 150, 52
    img = np.full((head_h + cell_h * (len(names) + 1), head_w + cell_w * max(n, 1) + 110, 3), 255, np.uint8)
    font, small = cv2.FONT_HERSHEY_SIMPLEX, 0.42

    def text(s: str, x: int, y: int, scale: float = small, rgb=(0, 0, 0)) -> None:
        cv2.putText(img, s, (x, y), font, scale, rgb, 1, cv2.LINE_AA)

    text("residual per view: mm (board) / px (reprojection)", 8, 20, 0.5)
    for j, v in enumerate(view_names):
        text(str(v)[:10], head_w + j * cell_w + 6, head_h - 8)
    text("RMS px", head_w + n * cell_w + 10, head_h - 8)
    for i, name in enumerate(names):
        rep = report.methods[name]
        y0 = head_h + i * cell_h
        chosen = name == report.calibration.method
        text(("> " if chosen else "  ") + name, 6, y0 + cell_h // 2 + 5, 0.5, (0, 0, 0) if rep.ok else (150, 150, 150))
        if not rep.ok or len(rep.view_mm) != n:
            text("failed" if not rep.ok else "-", head_w + 6, y0 + cell_h // 2 + 5, small, (150, 150, 150))
            continue
        top = max(float(rep.view_mm.max()), 1e-9)
        for j in range(n):
            t = float(np.clip(rep.view_mm[j] / top, 0.0, 1.0))
            rgb = tuple(int(round(a + (b - a) * t)) for a, b in zip((200, 240, 200), (245, 170, 160), strict=True))
            x0 = head_w + j * cell_w
            cv2.rectangle(img, (x0 + 1, y0 + 1), (x0 + cell_w - 1, y0 + cell_h - 1), rgb, -1)
            text(f"{rep.view_mm[j]:.3f}", x0 + 6, y0 + 18)
            text(f"{rep.view_px[j]:.2f}px", x0 + 6, y0 + 36)
        text(f"{rep.reprojection_px:.3f}", head_w + n * cell_w + 10, y0 + cell_h // 2 + 5)
        if chosen:
            cv2.rectangle(img, (2, y0 + 1), (img.shape[1] - 3, y0 + cell_h - 1), (40, 40, 40), 1)
    c = report.conditioning
    text(
        f"conditioning: largest turn between views {c.rotation_spread_deg:.1f} deg, "
        f"largest angle between motion axes {c.axis_angle_deg:.1f} deg",
        8,
        img.shape[0] - 14,
        0.45,
    )
    return img


# -- the calibration file --------------------------------------------------------------------------
_XYZRPY = ("x", "y", "z", "roll", "pitch", "yaw")


@dataclass
class CalibrationRecord:
    """A calibration as read from its file.

    Attributes
    ----------
    T_tcp_cam:
        (4, 4) camera pose in the tool frame, mm.
    camera_serial, tool:
        What it was made for.
    date:
        ISO 8601 date and time of the calibration.
    method:
        ``"pnp"``/``"depth"`` (single shot) or a hand-eye method name.
    residuals:
        As the calibration reported them (``residual_summary()``).
    path:
        The file it was read from.
    """

    T_tcp_cam: np.ndarray
    camera_serial: str
    tool: str
    date: str
    method: str
    residuals: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None


def _iso_date(date: datetime | str) -> str:
    if isinstance(date, datetime):
        return date.isoformat()
    try:
        return datetime.fromisoformat(str(date)).isoformat()
    except ValueError:
        raise CalibrationError(f"date must be an ISO 8601 date/time, got {date!r}") from None


def save_calibration(
    path: str | os.PathLike[str],
    calibration: SingleShotCalibration | HandEyeCalibration,
    *,
    camera_serial: str,
    tool: str,
    date: datetime | str,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a calibration file (format in the module docstring); returns its path.

    The date is the caller's (this package does not read the clock). The file is written to a temporary
    name and moved into place, so a reader never sees half a file. ``extra``: more keys to write (plain JSON,
    finite; readers ignore them), e.g. the board pose and the solve's report; it cannot replace the format's own.
    """
    if not camera_serial or not tool:
        raise CalibrationError("a calibration file needs the camera serial and the tool it was made for")
    T = np.asarray(calibration.T_tcp_cam, dtype=np.float64)
    data = {
        "format": CALIBRATION_FORMAT,
        "version": CALIBRATION_VERSION,
        "camera_serial": str(camera_serial),
        "tool": str(tool),
        "date": _iso_date(date),
        "method": calibration.method,
        "T_tcp_cam": T.tolist(),
        "T_tcp_cam_xyzrpy": dict(zip(_XYZRPY, (float(v) for v in pose_to_xyzrpy(T)), strict=True)),
        "residuals": calibration.residual_summary(),
    }
    clash = sorted(set(extra or {}) & set(data))
    if clash:
        raise CalibrationError(f"extra keys {clash} would replace the calibration file's own")
    data.update(extra or {})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)
    return path


def load_calibration(path: str | os.PathLike[str], *, camera_serial: str, tool: str) -> CalibrationRecord:
    """Read a calibration file and check it was made for this camera and tool.

    Raises
    ------
    CalibrationError
        The file is missing, malformed or of another version (the message names the file and the
        problem), or it was made for another camera or tool (the message names both values).
    """
    name = str(path)

    def bad(problem: str) -> CalibrationError:
        return CalibrationError(f"{name}: {problem}")

    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise bad("no such calibration file") from None
    except OSError as exc:
        raise bad(f"cannot read ({exc.strerror or exc})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise bad(f"not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise bad(f"a calibration file holds a JSON object, got {type(data).__name__}")
    if data.get("format") != CALIBRATION_FORMAT:
        raise bad(f"not a calibration file (format {data.get('format')!r}, expected {CALIBRATION_FORMAT!r})")
    if data.get("version") != CALIBRATION_VERSION:
        raise bad(
            f"unsupported calibration file version {data.get('version')!r} "
            f"(this controller reads version {CALIBRATION_VERSION})"
        )
    missing = [
        k
        for k in ("camera_serial", "tool", "date", "method", "T_tcp_cam", "T_tcp_cam_xyzrpy", "residuals")
        if k not in data
    ]
    if missing:
        raise bad(f"missing key(s) {', '.join(missing)}")
    for key in ("camera_serial", "tool", "method"):
        if not isinstance(data[key], str) or not data[key]:
            raise bad(f"{key} must be a non-empty string, got {data[key]!r}")
    try:
        date = _iso_date(data["date"])
    except CalibrationError as exc:
        raise bad(str(exc)) from None
    try:
        T = np.array(data["T_tcp_cam"], dtype=np.float64)
    except (TypeError, ValueError):
        raise bad("T_tcp_cam must be a 4x4 list of numbers") from None
    if T.shape != (4, 4) or not is_rigid(T, tol=1e-6):
        raise bad("T_tcp_cam must be a 4x4 rigid transform (orthonormal rotation, last row 0 0 0 1)")
    xyzrpy = data["T_tcp_cam_xyzrpy"]
    if (
        not isinstance(xyzrpy, dict)
        or set(xyzrpy) != set(_XYZRPY)
        or not all(isinstance(xyzrpy[k], int | float) and not isinstance(xyzrpy[k], bool) for k in _XYZRPY)
    ):
        raise bad(f"T_tcp_cam_xyzrpy must be an object with the numbers {', '.join(_XYZRPY)}")
    d_mm, d_deg = pose_difference(T, pose_from_xyzrpy([xyzrpy[k] for k in _XYZRPY]))
    if d_mm > 0.01 or d_deg > 0.01:
        raise bad(f"T_tcp_cam and T_tcp_cam_xyzrpy disagree by {d_mm:.3f} mm and {d_deg:.3f} deg")
    if not isinstance(data["residuals"], dict):
        raise bad("residuals must be a JSON object")
    mismatches = []
    if data["camera_serial"] != camera_serial:
        mismatches.append(f"camera {data['camera_serial']!r}, not this camera {camera_serial!r}")
    if data["tool"] != tool:
        mismatches.append(f"tool {data['tool']!r}, not the current tool {tool!r}")
    if mismatches:
        raise bad(f"calibration made for {' and '.join(mismatches)}")
    return CalibrationRecord(
        T_tcp_cam=T,
        camera_serial=data["camera_serial"],
        tool=data["tool"],
        date=date,
        method=data["method"],
        residuals=data["residuals"],
        path=Path(path),
    )
