"""Benchmark of ``cell calibrate`` in the simulated cell: the bring-up of a camera mounted well off its nominal pose.

For each of ``--seeds`` seeds, ``cell calibrate recipes/cells/sim_abb_irb4600.yaml --sim --seed N --json`` runs as a
command of its own (its wall time is what an operator waits, start-up included), with the sim's camera mounted
``--mounting MM DEG`` off its nominal pose and the board laid ``--board MM DEG`` from where the profile says
(the issue's 20 mm, 5 deg and 50 mm, 10 deg by default). Its errors are against the sim's truth.

Then the example recipe runs with what the calibration wrote (``--recipe-seeds``; 0 of them: skipped): a copy of
the cell profile with the lines ``profile_update.yaml`` offers merged in (the calibration file, the board's pose
as found, the calibration view over it), in the world the calibration found (the sim's true mounting and board),
against the same recipe run as it ships (``cell run --sim``), for the placement accuracy.

    .venv/bin/python bench/calibrate.py [--seeds 5] [--recipe-seeds 1] [--recipe recipes/spandrel_panel.yaml]

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import _common  # noqa: F401  (one core, as the other benchmarks)
import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
PROFILE = ROOT / "recipes" / "cells" / "sim_abb_irb4600.yaml"
RECIPE = ROOT / "recipes" / "spandrel_panel.yaml"
#: The issue's targets: the mounting within 0.5 mm and 0.1 deg, the board within 1 mm and 0.2 deg, 60 s a run.
TARGETS = {"error_mm": 0.5, "error_deg": 0.1, "board_error_mm": 1.0, "board_error_deg": 0.2, "wall_s": 60.0}


def stats(values: Sequence[float]) -> dict[str, float | None]:
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"mean": None, "max": None}
    return {"mean": round(float(v.mean()), 4), "max": round(float(v.max()), 4)}


def calibrate(seed: int, runs: Path, mounting: Sequence[float], board: Sequence[float]) -> dict:
    """One ``cell calibrate --sim`` as its own process: its summary and wall time."""
    argv = [str(ROOT / ".venv" / "bin" / "cell"), "calibrate", str(PROFILE), "--sim", "--seed", str(seed), "--json"]
    argv += ["--runs", str(runs), "--sim-mounting", *map(str, mounting), "--sim-board", *map(str, board)]
    t = time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True, cwd=ROOT, check=False)
    wall = time.perf_counter() - t
    lines = done.stdout.strip().splitlines()
    summary = json.loads(lines[-1]) if lines else {}
    return {"exit": done.returncode, "wall_s": round(wall, 2), "summary": summary, "stderr": done.stderr[-300:]}


def calibrated_profile(summary: dict, folder: Path) -> Path:
    """A copy of the cell profile in ``folder`` with ``profile_update``'s lines merged in and the calibration file
    beside it (as the README tells an operator to do)."""
    cells = folder / "cells"
    cells.mkdir(parents=True)
    data = yaml.safe_load(PROFILE.read_text())
    update = summary["profile_update"]
    shutil.copy(summary["file"], cells / "calibration.json")
    data["camera"].update({k: v for k, v in update["camera"].items() if v is not None})
    data["camera"]["calibration"] = "calibration.json"
    data["chessboard"] = update["chessboard"]
    data["poses"]["calibration"] = update["poses"]["calibration"]
    out = cells / PROFILE.name
    out.write_text(yaml.safe_dump(data, default_flow_style=None, sort_keys=False))
    return out


def recipe_copy(recipe: Path, profile: Path, folder: Path) -> Path:
    data = yaml.safe_load(recipe.read_text())
    data["cell"] = str(profile.relative_to(folder))
    out = folder / recipe.name
    out.write_text(yaml.safe_dump(data, default_flow_style=None, sort_keys=False))
    return out


def run_in_the_calibrated_world(recipe: Path, seed: int, truth: dict, runs: Path) -> dict:
    """The recipe's dry run in the world the calibration found: the sim's true camera mounting and board pose
    (the controller believes the calibration file and the board's pose as found)."""
    from cell.devices import RobotURL, build_devices, start_devices
    from cell.run import _execute
    from cell.runs import RunStore, write_json_atomic
    from cell.stopping import stop_signals
    from drivers.world.build import build_sim
    from drivers.world.faults import FaultPlan
    from states.context import Progress
    from states.preflight import load_checked
    from vision.poses import pose_from_xyzrpy

    loaded = load_checked(recipe)
    world = build_sim(loaded, seed, FaultPlan())
    cam_tool = loaded.profile.cameras[0].tool
    world.T_flange_cam = pose_from_xyzrpy(loaded.profile.tool(cam_tool).tcp) @ pose_from_xyzrpy(truth["T_tcp_cam"])
    world.scene.chessboard.T_base_board = pose_from_xyzrpy(truth["board_pose"])
    with stop_signals() as stops:
        devices = build_devices(loaded, RobotURL("sim"), world, seed, 1.0)
        progress = Progress(active_tool=world.active_tool)
        start_devices(devices, loaded, progress)
        store = RunStore.create(runs, loaded.recipe.name)
        write_json_atomic(store.path / "run.json", {"recipe": str(recipe), "sim": True, "seed": seed})
        return _execute(loaded, store, devices, progress, None, stops).summary


def placement(summary: dict) -> dict:
    t = summary.get("sim_truth") or {}
    return {
        "state": summary.get("state"),
        "placed": summary.get("placed"),
        "planned": summary.get("planned"),
        "placement_error_mm": t.get("placement_error_mm"),
        "yaw_error_deg": t.get("yaw_error_deg"),
        "missing": len(t.get("missing", [])),
        "wall_s": round(float(summary.get("wall_seconds") or 0.0), 1),
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="calibrations, seeds 1..N")
    parser.add_argument("--recipe-seeds", type=int, default=1, help="recipe runs with the result (0: none)")
    parser.add_argument("--recipe", type=Path, default=RECIPE, help="the recipe (default the example)")
    parser.add_argument("--mounting", nargs=2, type=float, default=[20.0, 5.0], metavar=("MM", "DEG"))
    parser.add_argument("--board", nargs=2, type=float, default=[50.0, 10.0], metavar=("MM", "DEG"))
    args = parser.parse_args(argv)
    start = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix="bench-calibrate-"))
    try:
        rows, failures = [], []
        for seed in range(1, args.seeds + 1):
            r = calibrate(seed, tmp / "runs", args.mounting, args.board)
            s = r["summary"]
            if r["exit"] != 0 or "sim_truth" not in s:
                failures.append({"seed": seed, "exit": r["exit"], "stderr": r["stderr"]})
                continue
            t = s["sim_truth"]
            rows.append(
                {
                    "seed": seed,
                    "views": s["views"],
                    "used": s["used"],
                    "method": s["method"],
                    "residual": s["residual"],
                    "conditioning": s["conditioning"],
                    "error_mm": t["error_mm"],
                    "error_deg": t["error_deg"],
                    "board_error_mm": t["board_error_mm"],
                    "board_error_deg": t["board_error_deg"],
                    "wall_s": r["wall_s"],
                    "summary": s,
                }
            )
        agg = {k: stats([row[k] for row in rows]) for k in TARGETS}
        within = bool(rows) and not failures and all(agg[k]["max"] <= v for k, v in TARGETS.items())
        recipe_runs = []
        for row in rows[: max(args.recipe_seeds, 0)]:
            from cell.run import run_recipe

            seed = row["seed"]
            folder = tmp / f"recipe-{seed}"
            folder.mkdir()
            profile = calibrated_profile(row["summary"], folder)
            recipe = recipe_copy(args.recipe, profile, folder)
            with_file = run_in_the_calibrated_world(recipe, seed, row["summary"]["sim_truth"], tmp / "runs")
            plain = run_recipe(args.recipe, sim=True, seed=seed, runs_root=tmp / "runs", frames="none").summary
            recipe_runs.append(
                {"seed": seed, "as_shipped": placement(plain), "with_the_calibration": placement(with_file)}
            )
        out = {
            "benchmark": "calibrate",
            "setup": {
                "profile": str(PROFILE.relative_to(ROOT)),
                "sim_mounting_error": {"mm": args.mounting[0], "deg": args.mounting[1]},
                "sim_board_error": {"mm": args.board[0], "deg": args.board[1]},
                "views": "default (15)",
                "targets": TARGETS,
            },
            "calibrations": [{k: v for k, v in row.items() if k != "summary"} for row in rows],
            "summary": agg | {"within_targets": within},
            "recipe": {"recipe": str(args.recipe), "runs": recipe_runs},
            "failures": failures,
            "time_s": round(time.perf_counter() - start, 1),
        }
        print(json.dumps(out))
        return 0 if within else 1
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
