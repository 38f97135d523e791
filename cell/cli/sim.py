"""``cell sim-frame`` (render what the simulated camera sees) and ``cell detect`` (materials in a frame)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cell.cli._common import UsageError, pose_arg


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


def _cmd_sim_frame(args: argparse.Namespace) -> int:
    from drivers.world.layout import visible_parts
    from drivers.world.render import DepthNoise, Renderer, sim_intrinsics
    from drivers.world.scene import load_scene

    scene = load_scene(args.scene)
    T_base_cam = pose_arg(args.camera_pose, "--camera-pose")
    # the D435 colour camera, or its field of view at another size, or another focal length
    K, width, height = sim_intrinsics(args.width or None, args.height or None, args.fx or None)
    if width < 16 or height < 16 or K[0, 0] <= 0:
        raise UsageError("--width and --height must be at least 16 pixels and --fx positive")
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
