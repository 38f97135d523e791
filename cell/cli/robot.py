"""``cell robot ping|pose|move|unlock URL``: talk to a real robot, behind the safety guard."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from cell.cli._common import Parser, UsageError, confirm, number, pose_arg, pose_json, print_json, speed_scale
from vision.errors import CellError


def register(sub) -> None:
    """Add ``robot`` and its subcommands to the subcommands ``sub``."""
    rb = sub.add_parser("robot", help="talk to a real robot: ping, pose, move, unlock")
    rsub = rb.add_subparsers(dest="robot_command", parser_class=Parser, metavar="ROBOT_COMMAND", required=True)
    for name, func, help_ in (
        ("ping", _cmd_robot_ping, "connect, report round trip and pose (JSON)"),
        ("pose", _cmd_robot_pose, 'print the TCP pose as JSON {"x", "y", "z", "roll", "pitch", "yaw"} (mm, deg)'),
        ("move", _cmd_robot_move, "move the TCP linearly to a pose, after the safety checks"),
    ):
        c = rsub.add_parser(name, help=help_)
        c.add_argument("url", help="abb://HOST[:PORT] or ur://HOST")
        if name == "move":
            c.add_argument("pose", nargs=6, metavar="X Y Z ROLL PITCH YAW", help="TCP target, mm and degrees")
            c.add_argument(
                "--speed-mm-s", type=number(0, 10000, above=True), default=50.0, help="TCP speed (default 50 mm/s)"
            )
            c.add_argument("--speed-scale", type=speed_scale, default=1.0, help="scale every speed by 0-1")
            c.add_argument("--yes", action="store_true", help="do not ask for confirmation")
        c.add_argument("--cell", help="cell profile: its workspace, speed limit and tools are checked")
        c.add_argument("--tool", help="the tool on the flange (a tool of --cell; default its only tool)")
        c.set_defaults(func=func)
    u = rsub.add_parser("unlock", help="after a protective stop's cause is cleared: release it (UR)")
    u.add_argument("url", help="ur://HOST")
    u.set_defaults(func=_cmd_robot_unlock)


def _robot_with_tool(args: argparse.Namespace):
    """The robot of ``args.url``, connected, behind the guard of ``--cell`` (if given), with its tool declared."""
    from cell.devices import guard, make_robot, parse_robot_url
    from drivers.errors import DeviceError
    from drivers.safety import GuardedRobot
    from recipes.loader import load_profile
    from vision.poses import pose_from_xyzrpy

    url = parse_robot_url(args.url)
    if url.kind == "sim":
        raise UsageError("cell robot talks to a real robot: give abb://HOST[:PORT] or ur://HOST")
    robot = make_robot(url)
    cell = getattr(args, "cell", None)
    if cell:
        profile = load_profile(cell)
        names = [t.name for t in profile.tools]
        tool = args.tool or (names[0] if len(names) == 1 else None)
        if tool not in names:
            raise UsageError(f"--tool: give the tool on the flange, one of {names}")
        T_tcp = pose_from_xyzrpy(profile.tool(tool).tcp)
        guarded = guard(robot, profile, getattr(args, "speed_scale", 1.0))
    else:
        if getattr(args, "tool", None):
            raise UsageError("--tool needs --cell PROFILE (the tool's TCP is in the profile)")
        tool, T_tcp = "flange", np.eye(4)
        guarded = GuardedRobot(robot, [-1e5] * 3, [1e5] * 3, 100.0, getattr(args, "speed_scale", 1.0))
    try:
        guarded.connect()
    except CellError as exc:
        raise DeviceError(str(exc)) from exc
    try:
        guarded.set_tool(tool, T_tcp)
    except BaseException:
        guarded.close()
        raise
    return guarded, url, tool


def _cmd_robot_ping(args: argparse.Namespace) -> int:
    robot, url, _ = _robot_with_tool(args)
    try:
        out: dict[str, object] = {"robot": str(url), "name": robot.name}
        if hasattr(robot.robot, "ping"):
            rt = robot.ping()
            out["round_trip_ms"] = round(1000 * rt, 2) if isinstance(rt, float) else rt
        if url.kind == "abb":
            out["digital_io"] = robot.has_digital_io
        out["pose"] = pose_json(robot.tcp_pose())
    finally:
        robot.close()
    print_json(out)
    return 0


def _cmd_robot_pose(args: argparse.Namespace) -> int:
    robot, _, _ = _robot_with_tool(args)
    try:
        T = robot.tcp_pose()
    finally:
        robot.close()
    print_json(pose_json(T))
    return 0


def _cmd_robot_move(args: argparse.Namespace) -> int:
    target = pose_arg(args.pose, "pose")
    if not args.cell:
        print("warning: no --cell PROFILE: no workspace check; moving the flange at most 100 mm/s", file=sys.stderr)
    robot, url, tool = _robot_with_tool(args)
    try:
        here = robot.tcp_pose()
        dist = float(np.linalg.norm(target[:3, 3] - here[:3, 3]))
        robot.check_move(target, args.speed_mm_s, tool)  # refuse before asking
        confirm(
            f"This will move the TCP of {tool!r} on {url} {dist:.0f} mm in a line at {args.speed_mm_s:g} mm/s.",
            args.yes,
        )
        robot.move_linear(target, args.speed_mm_s, tool=tool)
        T = robot.tcp_pose()
    finally:
        robot.close()
    print_json(pose_json(T))
    return 0


def _cmd_robot_unlock(args: argparse.Namespace) -> int:
    from cell.devices import make_robot, parse_robot_url

    url = parse_robot_url(args.url)
    if url.kind != "ur":
        raise UsageError(
            f"{url}: an ABB is recovered at the controller (clear the error on the FlexPendant, then PP to main "
            "and start the SERVER task); cell robot unlock is for UR protective stops"
        )
    robot = make_robot(url)
    try:
        robot.unlock()  # connects itself: in a protective stop a plain connect cannot start the control script
        out = {"robot": str(url), "unlocked": True, "status": robot.status()}
    finally:
        robot.close()
    print_json(out)
    return 0
