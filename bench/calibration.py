"""Benchmark of the eye-in-hand calibration on the simulated D435 (1280x720, default noise and renderer).

Prints one JSON object: corner accuracy of both chessboard detectors, single-shot errors (PnP and depth)
over ``--seeds`` random views, multi-pose hand-eye errors over ``--trials`` sets of ``--views`` views
(chosen method and every method), and run times. Errors are against the sim's true ``T_tcp_cam``.

    .venv/bin/python bench/calibration.py [--seeds 10] [--trials 3] [--views 12]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import _common  # noqa: F401  (one core, as the other benchmarks)
import numpy as np
from scipy.spatial.transform import Rotation

from drivers.world.render import Renderer
from drivers.world.scene import Chessboard, Scene
from vision.calibration import (
    ALL_METHODS,
    BoardSpec,
    calibrate_hand_eye,
    calibrate_single_shot,
    find_chessboard,
)
from vision.camera import project_from_base
from vision.errors import CalibrationError
from vision.frame import Frame
from vision.poses import invert, make_pose, pose_difference, pose_from_xyzrpy

TRUE_TCP_CAM = [32.0, -61.5, -118.0, 0.4, -0.3, 90.2]
T_TCP_CAM = pose_from_xyzrpy(TRUE_TCP_CAM)
BOARD = BoardSpec((9, 6), 25.0)
BOARD_POSE = [450.0, -100.0, 4.0, 0.0, 0.0, 15.0]  # on the table, printed face on top of a 4 mm plate
T_BASE_BOARD = pose_from_xyzrpy(BOARD_POSE)
SCENE = Scene(chessboard=Chessboard(BOARD.pattern, BOARD.square_mm, T_BASE_BOARD))
BOARD_CENTRE = (T_BASE_BOARD @ [100.0, 62.5, 0.0, 1.0])[:3]
DISTANCE_MM = (350.0, 550.0)
MAX_TILT_DEG = 25.0


def tool_pose(distance: float, tilt: float, tilt_dir: float, spin: float, aim: Sequence[float]) -> np.ndarray:
    """T_base_tcp: tool pointing down, tilted by `tilt` toward `tilt_dir`, turned by `spin` about its
    axis (degrees), camera `distance` mm from the board centre + `aim` along its optical axis."""
    R_tool = (
        Rotation.from_euler("z", tilt_dir, degrees=True)
        * Rotation.from_euler("x", tilt, degrees=True)
        * Rotation.from_euler("x", 180.0, degrees=True)
        * Rotation.from_euler("z", spin, degrees=True)
    )
    R_cam = R_tool * Rotation.from_matrix(T_TCP_CAM[:3, :3])
    centre = BOARD_CENTRE + np.array([aim[0], aim[1], 0.0]) - distance * R_cam.apply([0.0, 0.0, 1.0])
    return make_pose(R_cam, centre) @ invert(T_TCP_CAM)


def random_pose(rng: np.random.Generator, min_tilt: float = 0.0, tilt_dir: float | None = None) -> np.ndarray:
    return tool_pose(
        rng.uniform(*DISTANCE_MM),
        rng.uniform(min_tilt, MAX_TILT_DEG),
        rng.uniform(0.0, 360.0) if tilt_dir is None else tilt_dir + rng.uniform(-15.0, 15.0),
        rng.uniform(-180.0, 180.0),
        rng.uniform(-15.0, 15.0, 2),
    )


def stats(values: Sequence[float]) -> dict[str, float | None]:
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"mean": None, "max": None}
    return {"mean": round(float(v.mean()), 4), "max": round(float(v.max()), 4)}


class Clock:
    def __init__(self) -> None:
        self.totals: dict[str, list[float]] = {}

    def run(self, name: str, fn, *args, **kwargs):
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            self.totals.setdefault(name, []).append(time.perf_counter() - t)

    def summary(self) -> dict[str, float]:
        return {f"{k}_mean_s": round(float(np.mean(v)), 3) for k, v in self.totals.items()}


Render = Callable[[np.ndarray, int], Frame]


@dataclass
class SingleShot:
    """Per view: corner errors of each detector (px), and each single-shot method's errors."""

    corner_err: dict[str, list[float]] = field(default_factory=lambda: {"sb": [], "classic": []})
    corner_max: dict[str, list[float]] = field(default_factory=lambda: {"sb": [], "classic": []})
    methods: dict[str, dict[str, list[float]]] = field(
        default_factory=lambda: {
            m: {"mm": [], "deg": [], "rms_mm": [], "reprojection_px": []} for m in ("pnp", "depth")
        }
    )


@dataclass
class MultiPose:
    """Per trial: the chosen method and its errors, and every method's errors."""

    chosen: dict[str, list] = field(
        default_factory=lambda: {"method": [], "mm": [], "deg": [], "board_mm": [], "board_deg": []}
    )
    methods: dict[str, dict[str, list[float]]] = field(
        default_factory=lambda: {
            m: {"mm": [], "deg": [], "holdout_rms_mm": [], "holdout_rot_deg": [], "failed": []} for m in ALL_METHODS
        }
    )


def single_shot_views(seeds: int, render: Render, clock: Clock, failures: list[str]) -> SingleShot:
    """Corners of both detectors and both single-shot calibrations on ``seeds`` random views."""
    out = SingleShot()
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        T_base_tcp = random_pose(rng)
        frame = render(T_base_tcp, seed)
        truth, _ = project_from_base(SCENE.chessboard.corners_base(), frame.K, frame.T_base_cam)
        for detector in ("sb", "classic"):
            try:
                found = clock.run(f"find_chessboard_{detector}", find_chessboard, frame.color, BOARD.pattern, detector)
            except CalibrationError as exc:
                failures.append(f"seed {seed} {detector}: {exc}")
                continue
            err = np.linalg.norm(found - truth, axis=1)
            out.corner_err[detector].append(float(err.mean()))
            out.corner_max[detector].append(float(err.max()))
        for method in ("pnp", "depth"):
            try:
                result = clock.run(
                    "single_shot", calibrate_single_shot, frame, T_base_tcp, BOARD, T_BASE_BOARD, method=method
                )
            except CalibrationError as exc:
                failures.append(f"seed {seed} single-shot {method}: {exc}")
                continue
            d_mm, d_deg = pose_difference(T_TCP_CAM, result.T_tcp_cam)
            for key, value in (
                ("mm", d_mm),
                ("deg", d_deg),
                ("rms_mm", result.rms_mm),
                ("reprojection_px", result.reprojection_rms_px),
            ):
                out.methods[method][key].append(value)
    return out


def multi_pose_trials(
    trials: int, views_per_trial: int, render: Render, clock: Clock, failures: list[str]
) -> MultiPose:
    """``trials`` hand-eye calibrations of ``views_per_trial`` random tilted views each."""
    out = MultiPose()
    for trial in range(trials):
        rng = np.random.default_rng(1000 + trial)
        views = []
        for k in range(views_per_trial):
            T_base_tcp = random_pose(rng, min_tilt=10.0, tilt_dir=360.0 * k / views_per_trial)
            views.append((T_base_tcp, render(T_base_tcp, 1000 * (trial + 1) + k)))
        try:
            result = clock.run("hand_eye", calibrate_hand_eye, views, BOARD)
        except CalibrationError as exc:
            failures.append(f"trial {trial} hand-eye: {exc}")
            continue
        d_mm, d_deg = pose_difference(T_TCP_CAM, result.T_tcp_cam)
        b_mm, b_deg = pose_difference(T_BASE_BOARD, result.T_base_board)
        for key, value in (
            ("method", result.method),
            ("mm", d_mm),
            ("deg", d_deg),
            ("board_mm", b_mm),
            ("board_deg", b_deg),
        ):
            out.chosen[key].append(value)
        for name, r in result.residuals.items():
            if not r.ok or r.T_tcp_cam is None:
                out.methods[name]["failed"].append(1.0)
                continue
            e_mm, e_deg = pose_difference(T_TCP_CAM, r.T_tcp_cam)
            for key, value in (
                ("mm", e_mm),
                ("deg", e_deg),
                ("holdout_rms_mm", r.holdout_rms_mm),
                ("holdout_rot_deg", r.holdout_rot_deg),
            ):
                out.methods[name][key].append(value)
    return out


def setup(args: argparse.Namespace) -> dict:
    return {
        "camera": "sim D435 colour 1280x720, fx = fy = 909 px, DepthNoise() defaults, supersample 4",
        "true_T_tcp_cam_xyzrpy": TRUE_TCP_CAM,
        "board": {"pattern": list(BOARD.pattern), "square_mm": BOARD.square_mm, "T_base_board_xyzrpy": BOARD_POSE},
        "camera_to_board_mm": list(DISTANCE_MM),
        "tilt_deg": [0.0, MAX_TILT_DEG],
        "seeds": args.seeds,
        "trials": args.trials,
        "views_per_trial": args.views,
    }


def single_shot_summary(single: SingleShot) -> tuple[dict, dict]:
    """The ``corners_px`` and ``single_shot`` sections."""
    corners = {
        d: {"mean_of_view_means": stats(single.corner_err[d])["mean"], "max": stats(single.corner_max[d])["max"]}
        for d in single.corner_err
    }
    methods = {
        m: {
            "error_mm": stats(v["mm"]),
            "error_deg": stats(v["deg"]),
            "rms_mm": stats(v["rms_mm"]),
            "reprojection_px": stats(v["reprojection_px"]),
            "n": len(v["mm"]),
        }
        for m, v in single.methods.items()
    }
    return corners, methods


def multi_pose_summary(multi: MultiPose) -> dict:
    """The ``multi_pose`` section."""
    chosen = multi.chosen
    return {
        "chosen_methods": chosen["method"],
        "error_mm": stats(chosen["mm"]),
        "error_deg": stats(chosen["deg"]),
        "board_error_mm": stats(chosen["board_mm"]),
        "board_error_deg": stats(chosen["board_deg"]),
        "methods": {
            m: {
                "error_mm": stats(v["mm"]),
                "error_deg": stats(v["deg"]),
                "holdout_rms_mm": stats(v["holdout_rms_mm"]),
                "holdout_rot_deg": stats(v["holdout_rot_deg"]),
                "failed_trials": len(v["failed"]),
            }
            for m, v in multi.methods.items()
        },
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="single-shot views")
    parser.add_argument("--trials", type=int, default=3, help="multi-pose calibrations")
    parser.add_argument("--views", type=int, default=12, help="views per multi-pose calibration")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    clock = Clock()
    renderer = Renderer(SCENE)

    def render(T_base_tcp: np.ndarray, seed: int) -> Frame:
        return clock.run("render", renderer.render, T_base_tcp @ T_TCP_CAM, seed=seed).frame

    failures: list[str] = []
    single = single_shot_views(args.seeds, render, clock, failures)
    multi = multi_pose_trials(args.trials, args.views, render, clock, failures)
    corners, single_shot = single_shot_summary(single)
    out = {
        "benchmark": "calibration",
        "setup": setup(args),
        "corners_px": corners,
        "single_shot": single_shot,
        "multi_pose": multi_pose_summary(multi),
        "failures": failures,
        "time_s": {"total": round(time.perf_counter() - start, 1), **clock.summary()},
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
