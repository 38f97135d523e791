"""``cell sim-frame`` (render what the simulated camera sees) and ``cell detect`` (materials in a frame)."""

from __future__ import annotations

import argparse
from pathlib import Path

from cell.cli._common import UsageError, number, pose_arg, print_json, seed_arg

#: The largest image ``sim-frame`` renders, pixels a side.
MAX_SIDE_PX = 8192


def register(sub) -> None:
    """Add ``sim-frame`` and ``detect`` to the subcommands ``sub``."""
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
    s.add_argument("--seed", type=seed_arg, default=0, help="seed of the noise (default 0)")
    s.add_argument("--no-noise", action="store_true", help="ideal depth and colour, no sensor noise")
    side = number(0, MAX_SIDE_PX, integer=True)
    s.add_argument("--width", type=side, help="image width in pixels (default 1280)")
    s.add_argument("--height", type=side, help="image height in pixels (default 720)")
    s.add_argument(
        "--fx", type=number(0, 1e6, above=True), help="focal length in pixels (default: the D435's 909 px at 1280 wide)"
    )
    s.add_argument("--truth", help="also write the sim's ground truth of the parts (JSON) here")
    s.set_defaults(func=_cmd_sim_frame)

    d = sub.add_parser("detect", help="detect materials in a frame file; prints JSON")
    d.add_argument("frame", help="frame file (.npz with depth_mm, color, K, T_base_cam)")
    d.add_argument("--materials", required=True, help="YAML file with a top-level materials: block")
    d.add_argument("--overlay", help="write the colour image with the detections drawn on it (PNG)")
    d.add_argument(
        "--table-z",
        type=number(-1e6, 1e6),
        help="height of the table top in the base frame, mm (default: estimated)",
    )
    d.set_defaults(func=_cmd_detect)


def _cmd_sim_frame(args: argparse.Namespace) -> int:
    from cell.runs import json_text
    from drivers.world.layout import visible_parts
    from drivers.world.render import DepthNoise, Renderer, sim_intrinsics
    from vision.frame import MAX_FRAME_PIXELS

    scene = _load_scene(args.scene)
    T_base_cam = pose_arg(args.camera_pose, "--camera-pose")
    # the D435 colour camera, or its field of view at another size, or another focal length
    K, width, height = sim_intrinsics(args.width or None, args.height or None, args.fx or None)
    if width < 16 or height < 16 or K[0, 0] <= 0:
        raise UsageError("--width and --height must be at least 16 pixels and --fx positive")
    if width * height > MAX_FRAME_PIXELS:
        raise UsageError(
            f"--width and --height: {width} x {height} is more than the {MAX_FRAME_PIXELS} pixels of a frame"
        )
    noise = DepthNoise.none() if args.no_noise else DepthNoise()
    render = Renderer(scene).render(T_base_cam, K=K, width=width, height=height, noise=noise, seed=args.seed)
    try:
        out = render.frame.save(args.output)
    except OSError as exc:
        raise UsageError(f"-o {args.output}: {exc.strerror or type(exc).__name__}") from None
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
        try:
            Path(args.truth).write_text(json_text({"parts": truth}, indent=1) + "\n")
        except OSError as exc:
            raise UsageError(f"--truth {args.truth}: {exc.strerror or type(exc).__name__}") from None
        info["truth"] = str(args.truth)
    print_json(info)
    return 0


def _load_scene(path: str):
    """A scene file, read as recipes are (:func:`recipes.files.read_yaml`: a regular file of YAML within the
    loader's limits), then built (:func:`drivers.world.scene.scene_from_dict`); any problem is a SceneError."""
    from drivers.world.scene import SceneError, scene_from_dict
    from recipes.errors import RecipeError
    from recipes.files import read_yaml

    try:
        data, _lines = read_yaml(path)
    except RecipeError as exc:
        raise SceneError(str(exc)) from None
    try:
        scene = scene_from_dict(data, str(path))
    except SceneError:
        raise
    except (TypeError, ValueError, AttributeError, KeyError, IndexError, OverflowError) as exc:
        raise SceneError(f"{path}: not a scene ({type(exc).__name__})") from None
    problem = _scene_problem(scene)
    if problem:
        raise SceneError(f"{path}: {problem}")
    return scene


#: A scene ``sim-frame`` renders: at most this many boxes, everything within a kilometre (mm), a chessboard
#: of at most this many inner corners a side.
MAX_BOXES, MAX_SCENE_MM, MAX_BOARD_CORNERS = 1000, 1e6, 100


def _scene_problem(scene) -> str | None:
    import numpy as np

    if len(scene.boxes) > MAX_BOXES:
        return f"{len(scene.boxes)} boxes: at most {MAX_BOXES}"
    if abs(scene.table_z) > MAX_SCENE_MM:
        return f"table.z: beyond {MAX_SCENE_MM:g} mm"
    for i, b in enumerate(scene.boxes):
        if max(b.size) > MAX_SCENE_MM or not np.all(np.abs(b.T_base_box[:3, 3]) <= MAX_SCENE_MM):
            return f"boxes[{i}]: its size or pose is beyond {MAX_SCENE_MM:g} mm"
    board = scene.chessboard
    if board is not None:
        if max(board.pattern) > MAX_BOARD_CORNERS:
            return f"chessboard.pattern: more than {MAX_BOARD_CORNERS} inner corners a side"
        if board.square_mm * max(board.pattern) > MAX_SCENE_MM or not np.all(
            np.abs(board.T_base_board[:3, 3]) <= MAX_SCENE_MM
        ):
            return f"chessboard: its size or pose is beyond {MAX_SCENE_MM:g} mm"
    return None


def _cmd_detect(args: argparse.Namespace) -> int:
    from recipes.files import load_materials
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
    print_json(out)
    return 0
