"""``cell calibrate PROFILE``: calibrate a cell's eye-in-hand camera with its robot (:mod:`cell.calibrate`);
``--check`` compares the mounting with the existing calibration file; ``--resume RUN_DIR`` continues one that
stopped.

Exit status: 0 the calibration file was written (or ``--check``: the mounting has not moved), 1 the solve was
refused (too few views saw the board, poor residuals or conditioning) or the robot faulted (or ``--check``: the
mounting moved), 2 bad input before anything moved, 128 + the signal when a stop signal stopped it.
"""

from __future__ import annotations

import argparse
import sys

from cell.cli._common import (
    MAX_POSITION_MM,
    UsageError,
    confirm,
    number,
    print_json,
    runs_folder,
    seed_arg,
    speed_scale,
)

#: Options that only the start of a calibration takes (a resumed one goes on with those it began with).
_START_ONLY = (
    "sim",
    "camera",
    "tool",
    "poses",
    "poses_file",
    "center",
    "out",
    "sim_mounting",
    "sim_board",
    "settle_s",
    "check",
)


def register(sub) -> None:
    """Add ``calibrate`` to the subcommands ``sub``."""
    c = sub.add_parser(
        "calibrate",
        help="calibrate the eye-in-hand camera with the robot: views of the chessboard, a hand-eye solve, the "
        "calibration file (--check: has the mounting moved?)",
    )
    c.add_argument("profile", nargs="?", help="cell profile YAML (not with --resume)")
    c.add_argument("--sim", action="store_true", help="a dry run in the simulated cell (with --robot: an air run)")
    c.add_argument("--seed", type=seed_arg, default=0, help="seed of the simulated cell and its noise")
    c.add_argument(
        "--robot",
        metavar="URL",
        help="sim, abb://HOST[:PORT] or ur://HOST (default: the profile's); with --sim and a real robot an air run",
    )
    c.add_argument("--camera", metavar="CAMERA", help="without --sim: realsense, realsense:SERIAL or a recording file")
    c.add_argument(
        "--which", metavar="NAME", help="which camera of a cell of several eye-in-hand cameras (cameras: NAME)"
    )
    c.add_argument("--tool", metavar="NAME", help="the tool on the flange (default: the camera's, camera.tool)")
    c.add_argument(
        "--poses",
        type=number(0, 1000, integer=True),
        metavar="N",
        help="views to take (default 15, at least 4): the calibration view, then tilts of 15-30 deg and turns",
    )
    c.add_argument(
        "--poses-file",
        metavar="FILE",
        help="the views as your own TCP poses instead: YAML (a list of [x, y, z, roll, pitch, yaw] or of what "
        "'cell robot pose' prints) or CSV (header x,y,z,roll,pitch,yaw)",
    )
    c.add_argument(
        "--center",
        nargs=3,
        type=number(-MAX_POSITION_MM, MAX_POSITION_MM),
        metavar=("X", "Y", "Z"),
        help="the board's centre in the base frame (e.g. jogged to), when it is not where the profile says",
    )
    c.add_argument("--runs", type=runs_folder, default="runs", help="folder for run folders (default runs/)")
    c.add_argument(
        "--out",
        metavar="FILE",
        help="the calibration file to write (default: the profile's camera.calibration, else "
        "calibration/<serial>_<tool>.json beside the profile; in a dry or air run, the run folder), or to "
        "check with --check",
    )
    c.add_argument("--json", action="store_true", help="print the summary as one line of JSON")
    c.add_argument(
        "--no-rrd", action="store_true", help="do not record the calibration in Rerun (run.rrd in its folder)"
    )
    c.add_argument("--yes", action="store_true", help="move a real robot without asking for confirmation")
    c.add_argument("--speed-scale", type=speed_scale, help="scale every speed by this factor in (0, 1]")
    c.add_argument("--check", action="store_true", help="three views against the existing file: has it moved?")
    c.add_argument("--resume", metavar="RUN_DIR", help="continue a calibration that stopped, from its run folder")
    c.add_argument(
        "--sim-mounting",
        nargs=2,
        type=number(0, 200),
        metavar=("MM", "DEG"),
        help="with --sim: how far off its nominal mounting the sim mounts the camera (default 20 mm, 5 deg)",
    )
    c.add_argument(
        "--sim-board",
        nargs=2,
        type=number(0, 500),
        metavar=("MM", "DEG"),
        help="with --sim: how far from the profile's chessboard.pose the sim lays the board (default 50 mm, 10 deg)",
    )
    c.add_argument(
        "--settle-s",
        type=number(0, 10),
        metavar="S",
        help="wait after each motion before the pose is read (default 0.3 s with a real robot, 0 in a dry run)",
    )
    c.set_defaults(func=_cmd_calibrate)


def _options(args: argparse.Namespace):
    from pathlib import Path

    from cell.calibrate import SIM_BOARD, SIM_MOUNTING, Options
    from vision.calibration_poses import DEFAULT_VIEWS

    if not args.sim and (args.sim_mounting or args.sim_board):
        raise UsageError("--sim-mounting and --sim-board set up the simulated cell: they need --sim")
    if args.poses is not None and args.poses_file is not None:
        raise UsageError("--poses-file gives the views: not with --poses")
    if args.check and args.poses is not None:
        raise UsageError("--check takes three views: not --poses")
    return Options(
        profile=Path(args.profile),
        sim=args.sim,
        seed=args.seed,
        robot=args.robot,
        camera=args.camera,
        which=args.which,
        tool=args.tool,
        poses=DEFAULT_VIEWS if args.poses is None else args.poses,
        poses_file=None if args.poses_file is None else Path(args.poses_file),
        center=None if args.center is None else tuple(args.center),
        runs_root=Path(args.runs),
        out=None if args.out is None else Path(args.out),
        speed_scale=args.speed_scale or 1.0,
        sim_mounting=tuple(args.sim_mounting) if args.sim_mounting else SIM_MOUNTING,
        sim_board=tuple(args.sim_board) if args.sim_board else SIM_BOARD,
        settle_s=args.settle_s,
    )


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from cell.calibrate import prepare, prepare_resume, progress_line

    if args.resume is not None:
        given = [f"--{k.replace('_', '-')}" for k in _START_ONLY if getattr(args, k) not in (None, False)]
        if args.profile is not None or given:
            extra = ", ".join(given + (["PROFILE"] if args.profile is not None else []))
            raise UsageError(f"--resume goes on with the options the calibration began with: not {extra}")
        job = prepare_resume(args.resume, robot=args.robot, speed_scale=args.speed_scale)
    else:
        if args.profile is None:
            raise UsageError("give the cell profile: cell calibrate PROFILE (or --resume RUN_DIR)")
        job = prepare(_options(args), check=args.check)
    try:
        if job.real_robot:
            confirm(job.describe(), args.yes)
    except BaseException:
        job.close()
        raise
    outcome = job.run(live=None if args.json else progress_line())
    if not args.no_rrd and outcome.summary.get("run_dir"):
        from cell.recording import record_folder

        record_folder(outcome.summary["run_dir"])  # from the folder it wrote: its events, views and overlays
    if args.json:
        print_json(outcome.summary)
    elif job.check:
        _print_check(outcome.summary)
    else:
        _print_calibration(outcome.summary)
    if outcome.message and outcome.status != 0:
        from cell.cli import one_line

        kind = "Stopped" if outcome.status > 1 else ("MountingMoved" if job.check else "CalibrationRefused")
        if outcome.summary.get("state") == "fault":
            kind = "Fault"
        print(f"{kind}: {one_line(outcome.message)}", file=sys.stderr)
    return outcome.status


def _xyzrpy(v) -> str:
    return "[" + ", ".join(f"{x:.3f}" for x in v) + "]" if v else "-"


def _print_calibration(s: dict) -> None:
    r = s.get("residual")
    if r is not None:
        print(
            f"{s.get('state', '')}: {s['method']} from {s['used']} of {s['views']} views: {r['kind']} residual "
            f"{r['mm']:.3f} mm, {r['deg']:.4f} deg; reprojection {r['px']:.3f} px"
        )
        c = s["conditioning"]
        print(
            f"conditioning: the tool turns up to {c['rotation_spread_deg']:.1f} deg between views, about axes up to "
            f"{c['axis_angle_deg']:.1f} deg apart"
        )
        print(f"T_tcp_cam (tool {s['tool']}): {_xyzrpy(s['T_tcp_cam'])}")
        print(f"chessboard pose: {_xyzrpy(s['board_pose'])}")
    else:
        print(f"{s.get('state', '')}: {s['used']} of {s['views']} views saw the whole board")
    for k in s.get("skipped", []):
        print(f"skipped {k['view']}: {k['reason']}")
    t = s.get("sim_truth")
    if t:
        print(
            f"sim truth: mounting error {t['error_mm']:.3f} mm, {t['error_deg']:.4f} deg; board error "
            f"{t['board_error_mm']:.3f} mm, {t['board_error_deg']:.4f} deg"
        )
    if s.get("file"):
        print(f"calibration file: {s['file']}")
    if s.get("run_dir"):
        print(f"run folder: {s['run_dir']}")
    if s.get("run_dir") and s.get("profile_update"):
        from pathlib import Path

        text = (Path(s["run_dir"]) / "profile_update.yaml").read_text()
        print("to use it, in the cell profile:")
        print(text.rstrip("\n"))


def _print_check(s: dict) -> None:
    if "moved_mm" not in s:
        print(f"check: {s.get('used', 0)} of {s.get('views', 0)} views saw the whole board")
        return
    verdict = "within the limits" if s["within_limits"] else "MOVED"
    print(
        f"check of {s['file']}: the mounting moved {s['moved_mm']:.3f} mm and {s['moved_deg']:.4f} deg "
        f"({verdict}: {s['limits']['mm']:g} mm, {s['limits']['deg']:g} deg); the board is "
        f"{s['board_moved_mm']:.2f} mm and {s['board_moved_deg']:.3f} deg from the profile's chessboard.pose"
    )
    print(f"T_tcp_cam now: {_xyzrpy(s['T_tcp_cam'])} (file: {_xyzrpy(s['T_tcp_cam_file'])})")
