"""Calibrate: look at the chessboard, compute where the camera sits (single shot, as the paper), check it."""

from __future__ import annotations

from states.context import CameraCalibration, RunContext
from states.triggers import Trigger
from vision.calibration import BoardSpec, calibrate_single_shot
from vision.errors import CalibrationError
from vision.poses import invert, pose_difference, pose_from_xyzrpy

MAX_OFF_NOMINAL_MM = 15.0
MAX_OFF_NOMINAL_DEG = 5.0


def run(ctx: RunContext) -> Trigger:
    board = ctx.profile.chessboard
    ctx.travel(pose_from_xyzrpy(ctx.profile.poses.calibration) @ invert(ctx.T_tcp_cam()))
    n = len(ctx.progress.placements)
    label = f"calibrate_{n:03d}" if len(ctx.profile.cameras) == 1 else f"calibrate_{ctx.camera_spec.name}_{n:03d}"
    frame = ctx.capture(label)
    ctx.keep(label, frame, decision=True)
    T_base_tcp = ctx.robot.tcp_pose()
    result = calibrate_single_shot(
        frame,
        T_base_tcp,
        BoardSpec(tuple(board.pattern), board.square_mm),
        pose_from_xyzrpy(board.pose),
        max_rms_mm=None,
    )
    limit_px = 1.0
    if result.reprojection_rms_px > limit_px or result.rms_mm > ctx.profile.calibration_max_rms_mm:
        raise CalibrationError(
            f"calibration residual too large: {result.rms_mm:.2f} mm, {result.reprojection_rms_px:.2f} px "
            f"(limits {ctx.profile.calibration_max_rms_mm} mm, {limit_px} px); "
            "is the chessboard where the profile says, and flat?"
        )
    # a single shot cannot see a wrong board pose in its residual; a mounting far from the nominal
    # one (a knocked camera, a moved board, the wrong profile) can be seen, and is refused
    nominal = ctx.nominal_T_tcp_cam()
    if nominal is not None:
        moved_mm, turned_deg = pose_difference(nominal, result.T_tcp_cam)
        if moved_mm > MAX_OFF_NOMINAL_MM or turned_deg > MAX_OFF_NOMINAL_DEG:
            raise CalibrationError(
                f"calibration puts the camera {moved_mm:.1f} mm and {turned_deg:.1f} deg from its nominal mounting "
                f"(limits {MAX_OFF_NOMINAL_MM} mm, {MAX_OFF_NOMINAL_DEG} deg): is the chessboard where the profile "
                "says, or has the camera been knocked?"
            )
    before = ctx.T_tcp_cam()
    name = ctx.camera_spec.name
    ctx.progress.calibrations[name] = CameraCalibration(
        (ctx.T_flange_tcp() @ result.T_tcp_cam).tolist(), picks=n, task=ctx.progress.task
    )
    dt, dr = pose_difference(before, result.T_tcp_cam)
    ctx.event(
        "calibrated",
        camera=name,
        rms_mm=round(result.rms_mm, 4),
        reprojection_px=round(result.reprojection_rms_px, 4),
        change_mm=round(dt, 3),
        change_deg=round(dr, 4),
    )
    return Trigger.CALIBRATED
