"""The ``cell`` command line.

Thin by design: every command parses its arguments, calls the layers below and prints. Exit status:
0 success, 2 bad input (one ``Type: message`` line on stderr, nothing on stdout), 1 a run that ended
in a fault (later issues).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vision.errors import CellError


class UsageError(CellError):
    """The command line itself is wrong (unknown option, missing argument)."""


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser that raises instead of printing usage and exiting."""

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(f"{message} (see '{self.prog} --help')")


def _pose_arg(values: Sequence[str], what: str) -> np.ndarray:
    from vision.poses import pose_from_xyzrpy

    try:
        nums = [float(v) for v in values]
    except ValueError:
        raise UsageError(
            f"{what}: expected six numbers X Y Z ROLL PITCH YAW (mm, degrees), got {' '.join(values)}"
        ) from None
    if not np.all(np.isfinite(nums)):
        raise UsageError(f"{what}: values must be finite")
    return pose_from_xyzrpy(nums)


# -- commands ---------------------------------------------------------------------------------------
def _cmd_sim_frame(args: argparse.Namespace) -> int:
    from drivers.world.layout import visible_parts
    from drivers.world.render import DepthNoise, Renderer, default_intrinsics
    from drivers.world.scene import load_scene
    from vision.camera import intrinsics

    scene = load_scene(args.scene)
    T_base_cam = _pose_arg(args.camera_pose, "--camera-pose")
    K, width, height = default_intrinsics()
    if args.width or args.height or args.fx:
        # the D435 colour camera's field of view at another size, or another focal length
        f = args.fx or K[0, 0] * (args.width or width) / width
        width, height = args.width or width, args.height or height
        if width < 16 or height < 16 or f <= 0:
            raise UsageError("--width and --height must be at least 16 pixels and --fx positive")
        K = intrinsics(f, f, width / 2.0, height / 2.0)
    noise = DepthNoise.none() if args.no_noise else DepthNoise()
    render = Renderer(scene).render(T_base_cam, K=K, width=width, height=height, noise=noise, seed=args.seed)
    out = render.frame.save(args.output)
    info: dict[str, object] = {"frame": str(out), "width": width, "height": height, "seed": args.seed}
    if args.truth:
        truth = [
            {
                "index": p.index,
                "material": p.material,
                "x": round(float(p.center[0]), 3),
                "y": round(float(p.center[1]), 3),
                "z": round(float(p.center[2]), 3),
                "yaw_deg": round(p.yaw_deg, 3),
                "visible_fraction": round(p.visible_fraction, 4),
                "fully_visible": p.fully_visible,
            }
            for p in visible_parts(scene, render)
        ]
        Path(args.truth).write_text(json.dumps({"parts": truth}, indent=1) + "\n")
        info["truth"] = str(args.truth)
    print(json.dumps(info))
    return 0


def _cmd_detect(args: argparse.Namespace) -> int:
    from recipes.loader import load_materials
    from vision.detect import DetectionParams, detect_materials
    from vision.frame import Frame

    frame = Frame.load(args.frame)
    materials = load_materials(args.materials)
    params = DetectionParams(table_z_mm=args.table_z)
    result = detect_materials(frame, materials, params)
    if args.overlay:
        from vision.overlay import draw_detections, save_png

        try:
            save_png(args.overlay, draw_detections(frame.color, result))
        except OSError as exc:
            raise UsageError(f"--overlay: {exc}") from None
    out = {
        "detections": [d.to_json() for d in result.detections],
        "table_z_mm": round(result.table_z_mm, 3),
        "rejected": [
            {
                "reason": r.reason,
                "u": round(float(r.contour_px[:, 0].mean()), 1),
                "v": round(float(r.contour_px[:, 1].mean()), 1),
            }
            for r in result.rejections
        ],
    }
    print(json.dumps(out))
    return 0


def _cmd_inspect_fibre(args: argparse.Namespace) -> int:
    from vision.errors import NoValidDepth
    from vision.fibre_export import overlay, to_abaqus, to_csv, to_vtk
    from vision.fibre_map import inspect_fibre
    from vision.frame import Frame
    from vision.overlay import save_png

    frames = [Frame.load(f) for f in args.frames]
    for name, f in zip(args.frames, frames, strict=True):
        if not np.any(f.depth_mm > 0):
            raise NoValidDepth(f"{name}: the frame has no valid depth (every depth_mm pixel is 0): nothing to mesh")
    box = None
    if args.space is not None:
        lo, hi = np.array(args.space[:3]), np.array(args.space[3:])
        if np.any(lo >= hi):
            raise UsageError("--space: give XMIN YMIN ZMIN XMAX YMAX ZMAX with each minimum below its maximum")
        box = (lo, hi)
    if not 0 < args.element_mm <= 1000:
        raise UsageError(f"--element-mm {args.element_mm}: give a size in mm, above 0")
    if not 0 < args.good_deg <= args.acceptable_deg < 90:
        raise UsageError("--good-deg and --acceptable-deg: need 0 < good <= acceptable < 90")
    t0 = time.perf_counter()
    result = inspect_fibre(frames, box, args.element_mm, args.good_deg, args.acceptable_deg)
    seconds = time.perf_counter() - t0
    out = Path(args.output)
    try:
        out.mkdir(parents=True, exist_ok=True)
        doc = result.to_json()
        (out / "elements.csv").write_text(to_csv(result))
        (out / "elements.json").write_text(json.dumps(doc) + "\n")
        (out / "surface.vtk").write_text(to_vtk(result))
        (out / "orientations.inp").write_text(to_abaqus(result))
        for v, f in enumerate(frames):
            save_png(out / f"overlay_{v:03d}.png", overlay(f.color, f.K, f.T_base_cam, result, v, f.dist))
    except OSError as exc:
        raise UsageError(f"-o {out}: {exc}") from None
    if args.json:
        print(json.dumps(doc))
    else:
        ev = result.evaluated
        systems = np.bincount([r.n_systems for r in ev], minlength=4) if ev else np.zeros(4, int)
        print(
            f"{len(result.results)} elements, {len(ev)} evaluated "
            f"({sum(r.rank == 'good' for r in ev)} good) in {seconds:.2f} s; fibre systems 0/1/2/3: "
            f"{'/'.join(str(int(n)) for n in systems[:4])}; written to {out}"
        )
    return 0


def _read_path_csv(path: str) -> np.ndarray:
    """A planned centreline: ``x,y,z`` rows in mm (a header line is allowed)."""
    rows: list[list[float]] = []
    header = False
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as exc:
        raise UsageError(f"--path {path}: {exc.strerror or exc}") from None
    for n, line in enumerate(lines, 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = [c.strip() for c in line.split(",")]
        try:
            vals = [float(c) for c in parts]
        except ValueError:
            if not rows and not header:
                header = True  # the first line may name the columns
                continue
            raise UsageError(f"{path}:{n}: expected x,y,z numbers in mm, got {line.strip()!r}") from None
        if len(vals) != 3 or not np.all(np.isfinite(vals)):
            raise UsageError(f"{path}:{n}: expected three finite numbers x,y,z, got {line.strip()!r}")
        rows.append(vals)
    if len(rows) < 2:
        raise UsageError(f"{path}: a path needs at least two x,y,z points, found {len(rows)}")
    return np.array(rows)


def _cmd_inspect_tape(args: argparse.Namespace) -> int:
    from vision.profiles import ProfileRecording, windows
    from vision.tape import analyse_window

    rec = ProfileRecording.load(args.profiles)
    path = _read_path_csv(args.path) if args.path else None
    if args.window_s <= 0:
        raise UsageError(f"--window-s {args.window_s}: give a positive number of seconds")
    results = [analyse_window(rec.t[w], rec.points[w], path) for w in windows(rec.t, args.window_s)]
    doc = {"windows": [w.to_json() for w in results]}
    if args.json:
        print(json.dumps(doc))
    else:
        for w in doc["windows"]:
            defects = ", ".join(f"{d['kind']} at ({d['x']}, {d['y']})" for d in w["defects"]) or "none"
            width = "-" if w["width_mm"] is None else f"{w['width_mm']:.3f}"
            thick = "-" if w["thickness_mm"] is None else f"{w['thickness_mm']:.4f}"
            lateral = "-" if w["lateral_offset_mm"] is None else f"{w['lateral_offset_mm']:+.3f}"
            print(
                f"{w['t0']:7.2f}-{w['t1']:7.2f} s  width {width} mm  thickness {thick} mm  "
                f"lateral {lateral} mm  defects: {defects}"
            )
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from cell.devices import parse_robot_url
    from cell.run import live_line, run_recipe
    from recipes.loader import load_recipe

    if args.record is not None and not str(args.record).endswith(".db3"):
        raise UsageError(f"--record {args.record}: recordings are .db3 files (pyrealsense2 2.58+)")
    url = parse_robot_url(args.robot or load_recipe(args.recipe).profile.robot.url)
    if url.kind != "sim":
        what = "air-run the recipe (simulated world)" if args.sim else "run the recipe on the real cell"
        _confirm(f"This will move the real robot at {url} to {what}.", args.yes)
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
    )
    return _report(result, args.json)


def _cmd_resume(args: argparse.Namespace) -> int:
    from cell.devices import parse_robot_url
    from cell.run import live_line, resume_run, run_robot

    url = parse_robot_url(args.robot) if args.robot else run_robot(args.run_dir)
    if url.kind != "sim":
        _confirm(f"This will move the real robot at {url} to resume {args.run_dir}.", args.yes)
    result = resume_run(
        args.run_dir, live=None if args.json else live_line(), robot_url=args.robot, speed_scale=args.speed_scale
    )
    return _report(result, args.json)


def _confirm(what: str, yes: bool) -> None:
    """Ask the operator at the terminal before a real robot moves, unless ``--yes``."""
    if yes:
        return
    if not sys.stdin.isatty():
        raise UsageError(f"{what} Refusing without confirmation: pass --yes")
    print(f"{what} Keep clear of the cell and a hand on the emergency stop.", file=sys.stderr)
    if input("Type yes to continue: ").strip().lower() != "yes":
        raise UsageError("not confirmed; nothing was moved")


def _speed_scale(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 < v <= 1.0:
        raise argparse.ArgumentTypeError(f"{v} is not in (0, 1]")
    return v


def _time_scale(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= v <= 100.0:
        raise argparse.ArgumentTypeError(f"{v} is not in [0, 100]")
    return v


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


def _pose_json(T: np.ndarray) -> dict:
    from vision.poses import pose_to_xyzrpy

    return dict(
        zip(("x", "y", "z", "roll", "pitch", "yaw"), (round(float(v), 3) for v in pose_to_xyzrpy(T)), strict=True)
    )


def _cmd_robot_ping(args: argparse.Namespace) -> int:
    robot, url, _ = _robot_with_tool(args)
    try:
        out: dict[str, object] = {"robot": str(url), "name": robot.name}
        if hasattr(robot.robot, "ping"):
            rt = robot.ping()
            out["round_trip_ms"] = round(1000 * rt, 2) if isinstance(rt, float) else rt
        if url.kind == "abb":
            out["digital_io"] = robot.has_digital_io
        out["pose"] = _pose_json(robot.tcp_pose())
    finally:
        robot.close()
    print(json.dumps(out))
    return 0


def _cmd_robot_pose(args: argparse.Namespace) -> int:
    robot, _, _ = _robot_with_tool(args)
    try:
        T = robot.tcp_pose()
    finally:
        robot.close()
    print(json.dumps(_pose_json(T)))
    return 0


def _cmd_robot_move(args: argparse.Namespace) -> int:
    target = _pose_arg(args.pose, "pose")
    if not args.cell:
        print("warning: no --cell PROFILE: no workspace check; moving the flange at most 100 mm/s", file=sys.stderr)
    robot, url, tool = _robot_with_tool(args)
    try:
        here = robot.tcp_pose()
        dist = float(np.linalg.norm(target[:3, 3] - here[:3, 3]))
        robot.check_move(target, args.speed_mm_s, tool)  # refuse before asking
        _confirm(
            f"This will move the TCP of {tool!r} on {url} {dist:.0f} mm in a line at {args.speed_mm_s:g} mm/s.",
            args.yes,
        )
        robot.move_linear(target, args.speed_mm_s, tool=tool)
        T = robot.tcp_pose()
    finally:
        robot.close()
    print(json.dumps(_pose_json(T)))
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
    print(json.dumps(out))
    return 0


def _report(result, as_json: bool) -> int:
    s = result.summary
    if as_json:
        print(json.dumps(s))
    else:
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


def _camera_settings(args: argparse.Namespace):
    from drivers.realsense import StreamSettings

    if (args.width is None) != (args.height is None):
        raise UsageError("give --width and --height together")
    return StreamSettings(width=args.width, height=args.height, fps=args.fps)


def _cmd_camera_info(args: argparse.Namespace) -> int:
    from drivers.realsense import list_cameras, recording_streams

    if args.recording:
        if not Path(args.recording).is_file():
            raise UsageError(f"{args.recording}: no such recording")
        print(json.dumps({"recording": args.recording, "profiles": recording_streams(args.recording)}))
        return 0
    cams = list_cameras()
    print(json.dumps({"cameras": cams}))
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
    print(json.dumps({"recording": str(args.output), "frames": writer.count, "serial": cam.serial}))
    return 0


def _cmd_camera_export(args: argparse.Namespace) -> int:
    from drivers.realsense import RealSenseCamera

    T = _pose_arg(args.camera_pose, "--camera-pose") if args.camera_pose else np.eye(4)
    out = Path(args.outdir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{out}: {exc}") from None
    cam = RealSenseCamera(recording=args.recording, settings=_camera_settings(args))
    cam.connect()
    n, first = 0, None
    try:
        for frame in cam.frames():
            frame.T_base_cam = T
            path = frame.save(out / f"frame_{frame.frame_number or n + 1:06d}.npz")
            first = first or str(path)
            n += 1
    finally:
        cam.close()
    print(json.dumps({"frames": n, "outdir": str(out), "first": first}))
    return 0


def _cmd_validate(args: argparse.Namespace) -> int:
    from recipes.loader import load_recipe

    loaded = load_recipe(args.recipe)
    from recipes.loader import toolpath_of

    tasks = loaded.recipe.tasks
    n = sum(len(t.targets or []) for t in tasks if t.kind == "pick_place")
    rows = sum(1 for t in tasks if t.kind == "pick_place" and t.fill_rows)
    prints = [t for t in tasks if t.kind == "print"]
    printed = ""
    if prints:
        lines = [toolpath_of(t, args.recipe) for t in prints]
        mm = sum(float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) for ls in lines for p in ls)
        printed = f", {len(prints)} prints of {sum(len(ls) for ls in lines)} polylines, {mm:.0f} mm"
    inspected = [t.inspect for t in tasks if t.kind == "inspect"]
    if inspected:
        kinds = ", ".join(f"{inspected.count(k)} {k}" for k in ("fibre", "tape") if k in inspected)
        printed += f", inspections: {kinds}"
    print(
        f"{args.recipe}: ok ({len(tasks)} tasks, {n} fixed targets, {rows} row fills{printed}; "
        f"cell {loaded.profile.name})"
    )
    return 0


def _cmd_schema(args: argparse.Namespace) -> int:
    from recipes.schema import CellProfile, Recipe

    print(json.dumps({"recipe": Recipe.model_json_schema(), "cell_profile": CellProfile.model_json_schema()}, indent=1))
    return 0


def _cmd_machine(args: argparse.Namespace) -> int:
    from cell.machine import mermaid

    print(mermaid())
    return 0


# -- parser ----------------------------------------------------------------------------------------
def _real_robot_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--robot",
        metavar="URL",
        help="the robot: sim, abb://HOST[:PORT] or ur://HOST (default: the cell profile's); "
        "with --sim and a real robot, an air run: the real arm moves through a simulated world",
    )
    p.add_argument("--speed-scale", type=_speed_scale, help="scale every speed by this factor in (0, 1] (first runs)")
    p.add_argument("--yes", action="store_true", help="move a real robot without asking for confirmation")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cell", description="Closed-loop robot cell controller.")
    sub = p.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")

    s = sub.add_parser("sim-frame", help="render what the simulated camera sees into a frame file (.npz)")
    s.add_argument("scene", help="scene YAML file (table, boxes, chessboard)")
    s.add_argument(
        "--camera-pose",
        nargs=6,
        required=True,
        metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"),
        help="camera pose T_base_cam in the base frame: mm and degrees, fixed-axis XYZ "
        "(e.g. 0 0 1000 180 0 0 looks straight down from 1 m)",
    )
    s.add_argument("-o", "--output", required=True, help="frame file to write (.npz)")
    s.add_argument("--seed", type=int, default=0, help="seed of the noise (default 0)")
    s.add_argument("--no-noise", action="store_true", help="ideal depth and colour, no sensor noise")
    s.add_argument("--width", type=int, help="image width in pixels (default 1280)")
    s.add_argument("--height", type=int, help="image height in pixels (default 720)")
    s.add_argument("--fx", type=float, help="focal length in pixels (default: the D435's 909 px at 1280 wide)")
    s.add_argument("--truth", help="also write the sim's ground truth of the parts (JSON) here")
    s.set_defaults(func=_cmd_sim_frame)

    d = sub.add_parser("detect", help="detect materials in a frame file; prints JSON")
    d.add_argument("frame", help="frame file (.npz with depth_mm, color, K, T_base_cam)")
    d.add_argument("--materials", required=True, help="YAML file with a top-level materials: block")
    d.add_argument("--overlay", help="write the colour image with the detections drawn on it (PNG)")
    d.add_argument("--table-z", type=float, help="height of the table top in the base frame, mm (default: estimated)")
    d.set_defaults(func=_cmd_detect)

    r = sub.add_parser("run", help="run a recipe (--sim: a dry run against the simulated cell)")
    r.add_argument("recipe", help="recipe YAML file")
    r.add_argument("--sim", action="store_true", help="run against the simulated cell")
    r.add_argument("--seed", type=int, default=0, help="seed of the simulated world and noise")
    r.add_argument("--json", action="store_true", help="print the summary as JSON (last line on stdout)")
    r.add_argument(
        "--fault",
        action="append",
        metavar="NAME[=VALUE][@N]",
        help="inject a fault into the sim: missed_detection, no_grip, drop_part, robot_disconnect",
    )
    r.add_argument("--runs", default="runs", help="folder for run folders (default runs/)")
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
        help="without --sim: realsense, realsense:SERIAL or a recording file (default: the cell profile's)",
    )
    r.add_argument("--record", metavar="FILE.db3", help="also write every captured frame to this recording")
    r.add_argument(
        "--extruder",
        metavar="DEVICE",
        help="a real extruder board (device path or pyserial URL) instead of the profile's; with --sim the "
        "simulated world deposits what it is commanded to feed",
    )
    r.add_argument(
        "--time-scale",
        type=_time_scale,
        default=0.0,
        metavar="S",
        help="with --sim: wall seconds each simulated second of motion takes (default 0, as fast as it "
        "computes; 1 is real time)",
    )
    r.set_defaults(func=_cmd_run)

    rs = sub.add_parser("resume", help="continue a run that stopped in Fault from its checkpoint")
    rs.add_argument("run_dir", help="the run folder")
    rs.add_argument("--json", action="store_true", help="print the summary as JSON")
    _real_robot_args(rs)
    rs.set_defaults(func=_cmd_resume)

    rb = sub.add_parser("robot", help="talk to a real robot: ping, pose, move, unlock")
    rsub = rb.add_subparsers(dest="robot_command", parser_class=_Parser, metavar="ROBOT_COMMAND", required=True)
    for name, func, help_ in (
        ("ping", _cmd_robot_ping, "connect, report round trip and pose (JSON)"),
        ("pose", _cmd_robot_pose, 'print the TCP pose as JSON {"x", "y", "z", "roll", "pitch", "yaw"} (mm, deg)'),
        ("move", _cmd_robot_move, "move the TCP linearly to a pose, after the safety checks"),
    ):
        c = rsub.add_parser(name, help=help_)
        c.add_argument("url", help="abb://HOST[:PORT] or ur://HOST")
        if name == "move":
            c.add_argument("pose", nargs=6, metavar="X Y Z ROLL PITCH YAW", help="TCP target, mm and degrees")
            c.add_argument("--speed-mm-s", type=float, default=50.0, help="TCP speed (default 50 mm/s)")
            c.add_argument("--speed-scale", type=_speed_scale, default=1.0, help="scale every speed by 0-1")
            c.add_argument("--yes", action="store_true", help="do not ask for confirmation")
        c.add_argument("--cell", help="cell profile: its workspace, speed limit and tools are checked")
        c.add_argument("--tool", help="the tool on the flange (a tool of --cell; default its only tool)")
        c.set_defaults(func=func)
    u = rsub.add_parser("unlock", help="after a protective stop's cause is cleared: release it (UR)")
    u.add_argument("url", help="ur://HOST")
    u.set_defaults(func=_cmd_robot_unlock)

    cam = sub.add_parser("camera", help="RealSense cameras and recordings: info, record, export")
    csub = cam.add_subparsers(dest="camera_command", parser_class=_Parser, metavar="CAMERA_COMMAND", required=True)
    ci = csub.add_parser("info", help="list attached cameras (serial, firmware, stream profiles) as JSON")
    ci.add_argument("--recording", help="list the streams of this recording instead")
    ci.set_defaults(func=_cmd_camera_info)
    cr = csub.add_parser("record", help="record a live camera to a .db3 recording")
    cr.add_argument("output", help="recording to write (.db3)")
    cr.add_argument("--seconds", type=float, required=True, help="how long to record")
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
    for c, default in ((cr, "1280x720 at 30 fps"), (ce, "the recording's")):
        c.add_argument("--width", type=int, help=f"stream width (default {default})")
        c.add_argument("--height", type=int, help="stream height")
        c.add_argument("--fps", type=int, help="frames per second")
    cr.set_defaults(func=_cmd_camera_record)
    ce.set_defaults(func=_cmd_camera_export)

    v = sub.add_parser("validate", help="check a recipe and its cell profile; exit 0 or 2")
    v.add_argument("recipe")
    v.set_defaults(func=_cmd_validate)

    sc = sub.add_parser("schema", help="print the JSON Schema of recipes and cell profiles")
    sc.set_defaults(func=_cmd_schema)

    ins = sub.add_parser("inspect", help="offline inspection: fibre orientation from frames, tape from profiles")
    isub = ins.add_subparsers(dest="inspect_command", parser_class=_Parser, metavar="WHAT", required=True)
    fi = isub.add_parser("fibre", help="fibre orientation per surface element from frame files (.npz)")
    fi.add_argument("frames", nargs="+", help="frame files (each with its T_base_cam), from one or more views")
    fi.add_argument("--element-mm", type=float, default=10.0, help="element size of the surface mesh, mm")
    fi.add_argument(
        "--space",
        type=float,
        nargs=6,
        metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
        help="the space of interest in the base frame, mm (default: every point)",
    )
    fi.add_argument("--good-deg", type=float, default=45.0, help="view angle up to which an element is good")
    fi.add_argument("--acceptable-deg", type=float, default=65.0, help="... acceptable (else not evaluated)")
    fi.add_argument("-o", "--output", required=True, help="folder for the CSV, JSON, VTK, Abaqus and overlays")
    fi.add_argument("--json", action="store_true", help="print the elements as JSON")
    fi.set_defaults(func=_cmd_inspect_fibre)
    ti = isub.add_parser("tape", help="tape geometry from a laser profile recording (.npz)")
    ti.add_argument("profiles", help="recording: t (N,) s and points (N, P, 3) mm in the base frame")
    ti.add_argument("--path", help="the planned centreline, x,y,z rows in mm (default: the tape's own line)")
    ti.add_argument("--window-s", type=float, default=2.0, help="analysis window, seconds (the paper: 2)")
    ti.add_argument("--json", action="store_true", help="print the windows as JSON")
    ti.set_defaults(func=_cmd_inspect_tape)

    m = sub.add_parser("machine", help="print the state diagram (Mermaid)")
    m.set_defaults(func=_cmd_machine)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``cell`` command line; returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "command", None):
            parser.print_help()
            return 2
        return int(args.func(args))
    except CellError as exc:
        msg = str(exc).strip().replace("\n", "; ")
        print(f"{type(exc).__name__}: {msg}", file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help
        return int(exc.code or 0) if isinstance(exc.code, int) or exc.code is None else 2
    except KeyboardInterrupt as exc:  # Ctrl-C, or a stop signal outside a run's machine (cell.stopping)
        print("Interrupted", file=sys.stderr)
        return int(getattr(exc, "exit_status", 130))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
