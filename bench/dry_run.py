"""The dry run of the example recipe: placement accuracy by the sim's truth and wall time, as JSON.

Runs ``cell run recipes/spandrel_panel.yaml --sim --seed S`` for each seed (in-process, as the command
line does, keeping the decision frames) and prints one JSON object with each run's figures and the
worst over all.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from cell.run import run_recipe

ROOT = Path(__file__).resolve().parents[1]


def main(seeds: list[int], recipe: str) -> dict:
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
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
            "wall_seconds": 60,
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


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--recipe", default=str(ROOT / "recipes" / "spandrel_panel.yaml"))
    args = ap.parse_args()
    print(json.dumps(main(args.seeds, args.recipe)))
