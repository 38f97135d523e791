"""The dry run of the example recipe: placement accuracy by the sim's truth and wall time, as JSON.

Runs ``cell run recipes/spandrel_panel.yaml --sim --seed S`` for each seed (in-process, as the command
line does, keeping the decision frames) and prints one JSON object with each run's figures and the
worst over all; for each run, how many times it synced a file to the disk (``fsyncs``) and where its wall
time went (``split_s``: render, vision, store, sim, machine; sampled from the main thread's stack,
:mod:`_split`). One core (``OMP_NUM_THREADS=1``, as ``bench/_common.py`` sets). With ``--recording``:
each seed without and with the run's Rerun recording, in one run, and the recording's cost against the
dry run's wall time (the target: at most 10 %).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import np  # noqa: F401  first: it limits NumPy and OpenCV to one thread
from _split import StackSampler

from cell.run import run_recipe

ROOT = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def counting_fsyncs():
    """``[n]``: how many times the run synced a file to the disk (``os.fsync``) while the block ran."""
    count, real = [0], os.fsync

    def fsync(fd):
        count[0] += 1
        return real(fd)

    os.fsync = fsync
    try:
        yield count
    finally:
        os.fsync = real


def main(seeds: list[int], recipe: str) -> dict:
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            with StackSampler() as sampler, counting_fsyncs() as fsyncs:
                s = run_recipe(recipe, sim=True, seed=seed, runs_root=tmp).summary
            t = s["sim_truth"]
            runs.append(
                {
                    "seed": seed,
                    "state": s["state"],
                    "planned": s["planned"],
                    "placed": s["placed"],
                    "retries": s["retries"],
                    "placement_error_mm": t["placement_error_mm"],
                    "yaw_error_deg": t["yaw_error_deg"],
                    "missing": len(t["missing"]),
                    "double_placed": len(t["double_placed"]),
                    "sim_seconds": s["sim_seconds"],
                    "wall_seconds": s["wall_seconds"],
                    "split_s": sampler.split(),
                    "fsyncs": fsyncs[0],
                }
            )
            print(json.dumps(runs[-1]), file=sys.stderr)
    done = [r for r in runs if r["state"] == "Done"]
    return {
        "benchmark": "dry_run",
        "recipe": recipe,
        "targets": {
            "placement_error_mm_mean": 0.5,
            "placement_error_mm_max": 1.5,
            "yaw_error_deg_mean": 0.2,
            "wall_seconds": 20,  # one core (issue 21)
        },
        "all_done": len(done) == len(runs),
        "all_placed": all(r["placed"] == r["planned"] and r["missing"] == 0 for r in runs),
        "worst": {
            "placement_error_mm_mean": max(r["placement_error_mm"]["mean"] for r in done) if done else None,
            "placement_error_mm_max": max(r["placement_error_mm"]["max"] for r in done) if done else None,
            "yaw_error_deg_mean": max(r["yaw_error_deg"]["mean"] for r in done) if done else None,
            "wall_seconds": max(r["wall_seconds"] for r in runs),
        },
        "runs": runs,
    }


def recording_overhead(seeds: list[int], recipe: str) -> dict:
    """The cost of the run's Rerun recording (``run.rrd``): each seed run without it and with it, in turn, timed
    whole (the recorder's last writes at the end included); the issue's target is 10 % of the dry run's time."""
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            row: dict = {"seed": seed}
            for key, rrd in (("without_s", False), ("with_s", True)):
                t0, c0 = time.perf_counter(), time.process_time()
                s = run_recipe(recipe, sim=True, seed=seed, runs_root=Path(tmp) / key, rrd=rrd).summary
                row[key] = round(time.perf_counter() - t0, 2)
                row[key.replace("_s", "_cpu_s")] = round(time.process_time() - c0, 2)  # every thread's: less noisy
                row["state" if rrd else "state_without"] = s["state"]
                if rrd:
                    row["rrd_mb"] = round((Path(s["run_dir"]) / "run.rrd").stat().st_size / 1e6, 1)
            row["overhead"] = round(row["with_s"] / row["without_s"] - 1.0, 4)
            runs.append(row)
            print(json.dumps(row), file=sys.stderr)
    without = sum(r["without_s"] for r in runs)
    # a command line's recording also imports Rerun once (here only the first run does): that, alone
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import rerun"], check=True)
    imported = time.perf_counter() - t0
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "pass"], check=True)
    return {
        "benchmark": "dry_run_recording",
        "recipe": recipe,
        "target_overhead": 0.10,
        "all_done": all(r["state"] == r["state_without"] == "Done" for r in runs),  # else the times compare less
        "overhead": round(sum(r["with_s"] for r in runs) / without - 1.0, 4),
        "overhead_cpu": round(sum(r["with_cpu_s"] for r in runs) / sum(r["without_cpu_s"] for r in runs) - 1.0, 4),
        "rerun_import_s": round(imported - (time.perf_counter() - t0), 2),
        "runs": runs,
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--recipe", default=str(ROOT / "recipes" / "spandrel_panel.yaml"))
    ap.add_argument(
        "--recording",
        action="store_true",
        help="instead: each seed without and with the Rerun recording (run.rrd), and what the recording costs",
    )
    args = ap.parse_args()
    print(json.dumps(recording_overhead(args.seeds, args.recipe) if args.recording else main(args.seeds, args.recipe)))
