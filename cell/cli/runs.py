"""``cell run`` and ``cell resume``: a recipe through the state machine, and its summary."""

from __future__ import annotations

import argparse
import sys

from cell.cli._common import (
    UsageError,
    confirm,
    print_json,
    runs_folder,
    seed_arg,
    short_text,
    speed_scale,
    time_scale,
)


def register(sub) -> None:
    """Add ``run`` and ``resume`` to the subcommands ``sub``."""
    r = sub.add_parser("run", help="run a recipe (--sim: a dry run against the simulated cell)")
    r.add_argument("recipe", help="recipe YAML file")
    r.add_argument("--sim", action="store_true", help="run against the simulated cell")
    r.add_argument("--seed", type=seed_arg, default=0, help="seed of the simulated world and noise (0 .. 2**32 - 1)")
    r.add_argument("--json", action="store_true", help="print the summary as JSON (last line on stdout)")
    r.add_argument(
        "--fault",
        action="append",
        type=short_text(100),
        metavar="NAME[=VALUE][@N]",
        help="inject a fault into the sim: missed_detection, no_grip, drop_part, robot_disconnect",
    )
    r.add_argument("--runs", type=runs_folder, default="runs", help="folder for run folders (default runs/)")
    r.add_argument(
        "--frames",
        choices=["all", "decisions", "none"],
        default="decisions",
        help="captured frames to keep as .npz: all, those a decision was taken on (default), none; "
        "overlays are always kept",
    )
    _real_robot_args(r)
    r.add_argument(
        "--camera",
        metavar="CAMERA",
        help="without --sim: realsense, realsense:SERIAL or a recording file (default: the cell profile's); a cell "
        "of several cameras: NAME=CAMERA[,NAME=CAMERA]",
    )
    r.add_argument(
        "--record",
        metavar="FILE.db3",
        help="also write every captured frame to this recording (a cell of several cameras: FILE.NAME.db3 each)",
    )
    r.add_argument(
        "--extruder",
        metavar="DEVICE",
        help="a real extruder board (device path or pyserial URL) instead of the profile's; with --sim the "
        "simulated world deposits what it is commanded to feed",
    )
    r.add_argument(
        "--time-scale",
        type=time_scale,
        default=0.0,
        metavar="S",
        help="with --sim: wall seconds each simulated second of motion takes (default 0, as fast as it "
        "computes; 1 is real time)",
    )
    _view_args(r)
    r.set_defaults(func=_cmd_run)

    rs = sub.add_parser("resume", help="continue a run that stopped in Fault from its checkpoint")
    rs.add_argument("run_dir", help="the run folder")
    rs.add_argument("--json", action="store_true", help="print the summary as JSON")
    _real_robot_args(rs)
    _view_args(rs)
    rs.set_defaults(func=_cmd_resume)


def _view_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-rrd", action="store_true", help="do not record the run in Rerun (run.rrd in its folder)")
    p.add_argument(
        "--view",
        nargs="?",
        const="spawn",
        metavar="URL",
        help="watch the run live in Rerun: a viewer started here, or the one at URL (rerun+http://HOST:9876/proxy "
        "or HOST[:PORT]) on another machine",
    )


def _real_robot_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--robot",
        metavar="URL",
        help="the robot: sim, abb://HOST[:PORT] or ur://HOST (default: the cell profile's); "
        "with --sim and a real robot, an air run: the real arm moves through a simulated world",
    )
    p.add_argument("--speed-scale", type=speed_scale, help="scale every speed by this factor in (0, 1] (first runs)")
    p.add_argument("--yes", action="store_true", help="move a real robot without asking for confirmation")


def _cmd_run(args: argparse.Namespace) -> int:
    from cell.devices import parse_robot_url
    from cell.report import live_line
    from cell.run import run_recipe
    from states.preflight import load_checked

    if args.record is not None and not str(args.record).endswith(".db3"):
        raise UsageError(f"--record {args.record}: recordings are .db3 files (pyrealsense2 2.58+)")
    url = parse_robot_url(args.robot or load_checked(args.recipe).profile.robot.url)
    if url.kind != "sim":
        what = "air-run the recipe (simulated world)" if args.sim else "run the recipe on the real cell"
        confirm(f"This will move the real robot at {url} to {what}.", args.yes)
    live = None if args.json else live_line()
    result = run_recipe(
        args.recipe,
        sim=args.sim,
        seed=args.seed,
        faults=args.fault,
        runs_root=args.runs,
        frames=args.frames,
        live=live,
        robot_url=args.robot,
        speed_scale=args.speed_scale or 1.0,
        camera=args.camera,
        record=args.record,
        extruder=args.extruder,
        time_scale=args.time_scale,
        rrd=not args.no_rrd,
        view=_view(args),
    )
    return _report(result, args.json)


def _cmd_resume(args: argparse.Namespace) -> int:
    from cell.devices import parse_robot_url
    from cell.report import live_line
    from cell.run import resume_run, run_robot

    url = parse_robot_url(args.robot) if args.robot else run_robot(args.run_dir)
    if url.kind != "sim":
        confirm(f"This will move the real robot at {url} to resume {args.run_dir}.", args.yes)
    result = resume_run(
        args.run_dir,
        live=None if args.json else live_line(),
        robot_url=args.robot,
        speed_scale=args.speed_scale,
        rrd=not args.no_rrd,
        view=_view(args),
    )
    return _report(result, args.json)


def _view(args: argparse.Namespace) -> str | None:
    """``--view``'s viewer (``spawn``, or a URL checked now: a bad one is bad input before anything moves)."""
    if args.view is None or args.view == "spawn":
        return args.view
    from cell.recording import ViewError, viewer_url

    try:
        viewer_url(args.view)
    except ViewError as exc:
        raise UsageError(str(exc)) from None
    return args.view


def _report(result, as_json: bool) -> int:
    """Print a run's summary (JSON, or readable lines after the live line) and return its exit status."""
    s = result.summary
    if as_json:
        print_json(s)
        return result.exit_status
    t = s.get("sim_truth")
    print(file=sys.stderr)
    took = f"{s['sim_seconds']:.0f} s simulated in " if s.get("sim_seconds") is not None else ""
    n = len(s.get("inspections", []))
    work = f"placed {s['placed']} of {s['planned']}, {s['retries']} retries"
    if n and not s["planned"]:
        work = f"{n} inspected"
    print(f"{s['state']}: {work}, {took}{s['wall_seconds']:.0f} s")
    for r in s.get("inspections", []):
        print(_inspection_line(r, (t or {}).get("inspections", {}).get(str(r["task"]))))
    if t and t["placement_error_mm"]["mean"] is not None:
        print(
            f"sim truth: placement error mean {t['placement_error_mm']['mean']:.2f} mm "
            f"max {t['placement_error_mm']['max']:.2f} mm, yaw mean {t['yaw_error_deg']['mean']:.3f} deg; "
            f"missing {len(t['missing'])}, double {len(t['double_placed'])}"
        )
    for reason in s["faults"]:
        print(f"fault: {reason}")
    print(f"run folder: {s['run_dir']}")
    return result.exit_status


def _inspection_line(r: dict, truth: dict | None) -> str:
    """One line of an inspection's report (and the sim's scoring of it)."""
    if r["inspect"] == "fibre":
        line = (
            f"fibre (task {r['task']}): {r['elements']} elements, {r['evaluated']} evaluated "
            f"({r['ranks']['good']} good), {r.get('expected_systems_fraction', 0) * 100:.1f} % with "
            f"{r.get('expected_systems')} fibre systems"
        )
        if truth and truth.get("angle_error_deg"):
            line += (
                f"; sim truth: angle error mean {truth['angle_error_deg']['mean']:.2f} deg, systems right "
                f"{truth['systems_right_fraction'] * 100:.1f} %"
            )
        return line
    kinds: dict[str, int] = {}
    for d in r["defects"]:
        kinds[d["kind"]] = kinds.get(d["kind"], 0) + 1
    width = "-" if r["width_mm"] is None else f"{r['width_mm']:.3f}"
    thick = "-" if r["thickness_mm"] is None else f"{r['thickness_mm']:.4f}"
    lateral = "-" if r["lateral_offset_mm"] is None else f"{r['lateral_offset_mm']:+.3f}"
    line = (
        f"tape (task {r['task']}): {r['window_count']} windows, width {width} mm, thickness {thick} mm, "
        f"lateral {lateral} mm; defects: {', '.join(f'{k} x{n}' for k, n in kinds.items()) or 'none'}"
    )
    if truth and truth.get("width_error_um_max") is not None:
        line += (
            f"; sim truth: width within {truth['width_error_um_max']:.1f} um, thickness "
            f"{truth['thickness_error_um_max']:.1f} um, lateral {truth['lateral_error_um_max']:.1f} um, "
            f"defects found {truth['defects_found']} of {len(truth['defects'])}"
        )
    return line
