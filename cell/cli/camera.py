"""``cell camera info|record|export``: RealSense cameras and their recordings."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from cell.cli._common import Parser, UsageError, number, pose_arg, print_json


def register(sub) -> None:
    """Add ``camera`` and its subcommands to the subcommands ``sub``."""
    cam = sub.add_parser("camera", help="RealSense cameras and recordings: info, record, export")
    csub = cam.add_subparsers(dest="camera_command", parser_class=Parser, metavar="CAMERA_COMMAND", required=True)
    ci = csub.add_parser("info", help="list attached cameras (serial, firmware, stream profiles) as JSON")
    ci.add_argument("--recording", help="list the streams of this recording instead")
    ci.set_defaults(func=_cmd_camera_info)
    cr = csub.add_parser("record", help="record a live camera to a .db3 recording")
    cr.add_argument("output", help="recording to write (.db3)")
    cr.add_argument("--seconds", type=number(0, 86400, above=True), required=True, help="how long to record")
    cr.add_argument("--serial", help="the camera (default: the only one attached)")
    ce = csub.add_parser("export", help="write every frame of a recording as a frame file (.npz) for cell detect")
    ce.add_argument("recording", help="the recording (.db3 or .bag)")
    ce.add_argument("outdir", help="folder for frame_NNNNNN.npz")
    ce.add_argument(
        "--camera-pose",
        nargs=6,
        metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"),
        help="pose T_base_cam of the (fixed) camera, mm and degrees (default: identity)",
    )
    side, fps = number(1, 8192, integer=True), number(1, 1000, integer=True)
    for c, default in ((cr, "1280x720 at 30 fps"), (ce, "the recording's")):
        c.add_argument("--width", type=side, help=f"stream width (default {default})")
        c.add_argument("--height", type=side, help="stream height")
        c.add_argument("--fps", type=fps, help="frames per second")
    cr.set_defaults(func=_cmd_camera_record)
    ce.set_defaults(func=_cmd_camera_export)


def _camera_settings(args: argparse.Namespace):
    from drivers.realsense import StreamSettings

    if (args.width is None) != (args.height is None):
        raise UsageError("give --width and --height together")
    return StreamSettings(width=args.width, height=args.height, fps=args.fps)


def _cmd_camera_info(args: argparse.Namespace) -> int:
    from drivers.realsense import list_cameras, recording_streams

    if args.recording:
        if not Path(args.recording).is_file():
            raise UsageError(f"{args.recording}: no such recording (or not a regular file)")
        print_json({"recording": args.recording, "profiles": recording_streams(args.recording)})
        return 0
    cams = list_cameras()
    print_json({"cameras": cams})
    if not cams:
        print("no RealSense camera attached", file=sys.stderr)
    return 0


def _cmd_camera_record(args: argparse.Namespace) -> int:
    from drivers.realsense import RealSenseCamera, RecordingWriter

    if not str(args.output).endswith(".db3"):
        raise UsageError(f"{args.output}: recordings are .db3 files (pyrealsense2 2.58+)")
    if args.seconds <= 0:
        raise UsageError("--seconds must be positive")
    cam = RealSenseCamera(args.serial, settings=_camera_settings(args))
    cam.connect()
    writer = RecordingWriter(args.output, serial=cam.serial, fps=args.fps or 30)
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < args.seconds:
            writer.add(cam.capture())
    finally:
        writer.close()
        cam.close()
    print_json({"recording": str(args.output), "frames": writer.count, "serial": cam.serial})
    return 0


def _cmd_camera_export(args: argparse.Namespace) -> int:
    from drivers.errors import DeviceError
    from drivers.realsense import RealSenseCamera

    T = pose_arg(args.camera_pose, "--camera-pose") if args.camera_pose else np.eye(4)
    out = Path(args.outdir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{out}: {exc.strerror or exc}") from None
    cam = RealSenseCamera(recording=args.recording, settings=_camera_settings(args))
    cam.connect()
    n, first = 0, None
    try:
        for frame in cam.frames():
            frame.T_base_cam = T
            try:
                path = frame.save(out / f"frame_{frame.frame_number or n + 1:06d}.npz")
            except OSError as exc:
                raise UsageError(f"{out}: cannot write frame {n + 1} ({exc.strerror or type(exc).__name__})") from None
            first = first or str(path)
            n += 1
    except RuntimeError as exc:  # pyrealsense2 on a recording damaged past its start
        raise DeviceError(f"recording {args.recording}: unreadable after {n} frames ({str(exc)[:120]})") from None
    finally:
        cam.close()
    print_json({"frames": n, "outdir": str(out), "first": first})
    return 0
