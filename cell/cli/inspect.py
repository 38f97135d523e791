"""``cell inspect fibre|tape``: offline inspection of frame files and laser profile recordings."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from cell.cli._common import MAX_POSITION_MM, Parser, UsageError, number, print_json

#: At most this many frame files in one ``inspect fibre``.
MAX_FRAMES = 64


def register(sub) -> None:
    """Add ``inspect`` and its subcommands to the subcommands ``sub``."""
    ins = sub.add_parser("inspect", help="offline inspection: fibre orientation from frames, tape from profiles")
    isub = ins.add_subparsers(dest="inspect_command", parser_class=Parser, metavar="WHAT", required=True)
    fi = isub.add_parser("fibre", help="fibre orientation per surface element from frame files (.npz)")
    fi.add_argument("frames", nargs="+", help="frame files (each with its T_base_cam), from one or more views")
    fi.add_argument(
        "--element-mm",
        type=number(0, 1000, above=True),
        default=10.0,
        help="element size of the surface mesh, mm (0 .. 1000; the mesh may have at most a few million elements)",
    )
    fi.add_argument(
        "--space",
        type=number(-MAX_POSITION_MM, MAX_POSITION_MM),
        nargs=6,
        metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
        help="the space of interest in the base frame, mm (default: every point)",
    )
    angle = number(0, 90, above=True)
    fi.add_argument("--good-deg", type=angle, default=45.0, help="view angle up to which an element is good")
    fi.add_argument("--acceptable-deg", type=angle, default=65.0, help="... acceptable (else not evaluated)")
    fi.add_argument(
        "--method",
        choices=("lattice", "hog"),
        default="lattice",
        help="lattice: the weave's lattice in the spectrum (default); hog: the paper's gradient histogram alone",
    )
    fi.add_argument("-o", "--output", required=True, help="folder for the CSV, JSON, VTK, Abaqus and overlays")
    fi.add_argument("--json", action="store_true", help="print the elements as JSON")
    fi.add_argument(
        "--rrd",
        action="store_true",
        help="also record it in Rerun (OUTDIR/run.rrd: the frames, the mesh and the fibre directions); off by "
        "default, as Rerun's import takes longer than the inspection itself",
    )
    fi.set_defaults(func=_cmd_inspect_fibre)
    ti = isub.add_parser("tape", help="tape geometry from a laser profile recording (.npz)")
    ti.add_argument("profiles", help="recording: t (N,) s and points (N, P, 3) mm in the base frame")
    ti.add_argument("--path", help="the planned centreline, x,y,z rows in mm (default: the tape's own line)")
    ti.add_argument(
        "--window-s",
        type=number(0, 86400, above=True),
        default=2.0,
        help="analysis window, seconds (the paper: 2)",
    )
    limit = number(0, 1000)
    ti.add_argument(
        "--max-gap-mm",
        type=limit,
        default=0.76,
        help="a gap to a neighbouring course wider than this is a course_gap defect, mm (default 0.76)",
    )
    ti.add_argument(
        "--max-overlap-mm",
        type=limit,
        default=0.0,
        help="an overlap with a neighbouring course wider than this is a course_overlap defect, mm (default 0)",
    )
    ti.add_argument("--json", action="store_true", help="print the windows as JSON")
    ti.set_defaults(func=_cmd_inspect_tape)


def _cmd_inspect_fibre(args: argparse.Namespace) -> int:
    from vision.fibre_export import export, inspect_frames, require_depth
    from vision.frame import Frame
    from vision.surface import MAX_MESH_NODES, grid_nodes

    if len(args.frames) > MAX_FRAMES:
        raise UsageError(f"{len(args.frames)} frame files: at most {MAX_FRAMES} at once")
    space = None
    if args.space is not None:
        space = np.array(args.space[:3]), np.array(args.space[3:])
        if np.any(space[0] >= space[1]):
            raise UsageError("--space: give XMIN YMIN ZMIN XMAX YMAX ZMAX with each minimum below its maximum")
    if not 0 < args.element_mm <= 1000:
        raise UsageError(f"--element-mm {args.element_mm}: give a size in mm, above 0")
    if not 0 < args.good_deg <= args.acceptable_deg < 90:
        raise UsageError("--good-deg and --acceptable-deg: need 0 < good <= acceptable < 90")
    if space is not None:
        nodes = grid_nodes(*(space[1] - space[0])[:2], args.element_mm)
        if nodes > MAX_MESH_NODES:
            raise UsageError(
                f"--element-mm {args.element_mm:g} over --space: {nodes:.3g} mesh nodes, more than {MAX_MESH_NODES}"
            )
    frames = [Frame.load(f) for f in args.frames]
    require_depth(frames, args.frames)
    out = Path(args.output)
    recorder = _recorder(out, args.rrd, frames, args.frames)
    t0 = time.perf_counter()
    try:
        result = inspect_frames(frames, args.element_mm, space, args.good_deg, args.acceptable_deg, method=args.method)
        seconds = time.perf_counter() - t0
        try:
            export(result, frames, out)
        except OSError as exc:
            raise UsageError(f"-o {out}: {exc}") from None
        if recorder is not None:
            recorder.fibre(out / "surface.vtk")
    finally:
        if recorder is not None:
            recorder.close()
    if args.json:
        doc = result.to_json()
        try:  # plain finite data, as print_json writes it, without importing what print_json needs (0.5 s)
            text = json.dumps(doc, allow_nan=False)
        except (TypeError, ValueError):
            print_json(doc)
        else:
            print(text)
    else:
        ev = result.evaluated
        systems = np.bincount([r.n_systems for r in ev], minlength=4) if ev else np.zeros(4, int)
        print(
            f"{len(result.results)} elements, {len(ev)} evaluated by {result.method} "
            f"({sum(r.rank == 'good' for r in ev)} good) in {seconds:.2f} s; fibre systems 0/1/2/3: "
            f"{'/'.join(str(int(n)) for n in systems[:4])}; written to {out}"
        )
    return 0


def _recorder(out: Path, enabled: bool, frames: list, names: list[str]):
    """The inspection's recording (``OUTDIR/run.rrd``, :mod:`cell.recording`), the frames logged first."""
    if not enabled:
        return None
    from cell.recording import open_recorder

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"-o {out}: {exc}") from None
    recorder = open_recorder(out)
    if recorder is not None:
        for name, frame in zip(names, frames, strict=True):
            recorder.frame(Path(name).stem, frame, True, 0.0)
    return recorder


def _planned_path(name: str) -> np.ndarray:
    """``--path``: the planned centreline from its CSV file (:func:`recipes.loader.read_points_csv`)."""
    from recipes.errors import RecipeError
    from recipes.loader import describe_read_error, read_points_csv

    try:
        (path,) = read_points_csv(name, quote=False)  # the file's lines are never shown
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise UsageError(f"--path {name}: {describe_read_error(exc)}") from None
    except RecipeError as exc:
        raise UsageError(str(exc)) from None
    return path


def _cmd_inspect_tape(args: argparse.Namespace) -> int:
    from vision.profiles import ProfileRecording
    from vision.tape import analyse_recording

    if args.window_s <= 0:
        raise UsageError(f"--window-s {args.window_s}: give a positive number of seconds")
    rec = ProfileRecording.load(args.profiles)
    path = _planned_path(args.path) if args.path else None
    doc = analyse_recording(
        rec, path, args.window_s, max_gap_mm=args.max_gap_mm, max_overlap_mm=args.max_overlap_mm
    ).to_json()
    if args.json:
        print_json(doc)
        return 0
    for w in doc["windows"]:
        defects = ", ".join(f"{d['kind']} at ({d['x']}, {d['y']})" for d in w["defects"]) or "none"
        width = "-" if w["width_mm"] is None else f"{w['width_mm']:.3f}"
        thick = "-" if w["thickness_mm"] is None else f"{w['thickness_mm']:.4f}"
        lateral = "-" if w["lateral_offset_mm"] is None else f"{w['lateral_offset_mm']:+.3f}"
        gaps = "/".join("-" if w[k] is None else f"{w[k]:+.3f}" for k in ("gap_left_mm", "gap_right_mm"))
        print(
            f"{w['t0']:7.2f}-{w['t1']:7.2f} s  width {width} mm  thickness {thick} mm  "
            f"lateral {lateral} mm  gaps left/right {gaps} mm  defects: {defects}"
        )
    return 0
