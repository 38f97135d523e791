"""Dry runs of the example print (recipes/tensile_mesh_print.yaml, 121 crossings, leftover filament on the bed),
as JSON: the map against the sim's truth, crossings found within 1 mm, line width, the alignment of the clean runs,
and the bed moving: 3 mm shifts after moves 10, 60 and 300 with ``abort`` and with ``correct`` (caught at which
move, after how many moves and mm of travel since the shift; with ``correct``, the crossings' error on the sim's
truth), a 1 mm shift (below the limit) and a 2 degree turn.

Usage: ``.venv/bin/python bench/print_dry_run.py [SEEDS [SHIFTS]]`` (default 3 clean seeds: 0, 1, 2; SHIFTS 0 leaves
the bed-moving cases out).
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

from _common import np  # first: it limits numpy and OpenCV to one thread
import yaml

from cell.run import run_recipe

RECIPE = "recipes/tensile_mesh_print.yaml"
SHIFTS = [f"bed_shift=3@{n}" for n in (10, 60, 300)]  # during the first line, at its second turn, near its end
SMALL = "bed_shift=1@60"  # below the 1.5 mm limit: the print completes, the summary says by how much
TURN = "bed_shift=0,0,2@40"  # the bed turns 2 degrees about its centre


def _run(recipe: str, seed: int, root: str, faults=None) -> dict:
    r = run_recipe(recipe, sim=True, seed=seed, runs_root=root, frames="none", faults=faults)
    return r.summary


def _travel_since(summary: dict, after_move: int, until_move: int | None) -> float | None:
    """mm of bead the sim laid after move ``after_move`` up to ``until_move`` (its truth, from the checkpoint)."""
    if until_move is None:
        return None
    world = json.loads((Path(summary["run_dir"]) / "checkpoint.json").read_text())["world"]
    beads = world["bed"]["beads"]
    laid = [b for b in beads if after_move < b["move"] <= until_move]
    mm = sum(np.hypot(b["p1"][0] - b["p0"][0], b["p1"][1] - b["p0"][1]) for b in laid)
    return round(float(mm), 1)


def _shift_case(recipe: str, root: str, fault: str) -> dict:
    s = _run(recipe, 0, root, [fault])
    a = s.get("print", {}).get("alignment", {})
    at = int(fault.rsplit("@", 1)[1])
    found = a.get("detected_at_move")
    truth = s.get("sim_truth", {}).get("print", {})
    return {
        "fault": fault,
        "state": s["state"],
        "alignment": a,
        "detected_after_moves": found - at if found is not None else None,
        "detected_after_travel_mm": _travel_since(s, at, found),
        "crossing_error_mm": truth.get("crossing_error_mm"),
        "after_correction_error_mm": truth.get("after_correction_error_mm"),
        "reason": (s["faults"] or [None])[0],
    }


def _with_action(root: str, action: str) -> str:
    data = yaml.safe_load(Path(RECIPE).read_text())
    data["cell"] = str(Path("recipes/cells/sim_ur10_print.yaml").resolve())
    data["tasks"][0]["toolpath"]["csv"] = str(Path("recipes/tensile_mesh.csv").resolve())
    data["tasks"][0]["misalignment"]["action"] = action
    path = Path(root) / f"{action}.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def main(n_seeds: int = 3, shifts: int = 1) -> dict:
    out: dict = {"benchmark": "print_dry_run", "recipe": RECIPE, "runs": []}
    with tempfile.TemporaryDirectory() as root:
        for seed in range(n_seeds):
            s = _run(RECIPE, seed, root)
            p, t = s.get("print", {}), s.get("sim_truth", {})
            x = p.get("intersections", {})
            a = p.get("alignment", {})
            out["runs"].append(
                {
                    "seed": seed,
                    "state": s["state"],
                    "map": t.get("map"),
                    "intersections": x,
                    "found_within_1mm_of_in_view": round(x["within_1mm"] / x["in_view"], 4)
                    if x.get("in_view")
                    else None,
                    "line_width_mm": {
                        "measured_mean": p.get("line_width_mm", {}).get("measured_mean"),
                        "truth_mean": t.get("line_width_mm_mean"),
                    },
                    "alignment": {k: a.get(k) for k in ("action", "offset_mm", "rotation_deg", "checks")},
                    "wall_seconds": s["wall_seconds"],
                }
            )
        if shifts:
            abort, correct = RECIPE, _with_action(root, "correct")
            out["bed_shift_abort"] = [_shift_case(abort, root, f) for f in SHIFTS]
            out["bed_shift_correct"] = [_shift_case(correct, root, f) for f in SHIFTS]
            out["bed_shift_below_limit"] = _shift_case(abort, root, SMALL)
            out["bed_turn_abort"] = _shift_case(abort, root, TURN)
    maps = [r["map"] for r in out["runs"] if r["map"]]
    if maps:
        out["worst"] = {
            k: round(float(np.min([m[k] for m in maps])), 4) for k in ("accuracy", "sensitivity", "specificity")
        }
    out["targets"] = {
        "sensitivity": 0.95,
        "specificity": 0.99,
        "accuracy": 0.98,
        "found_within_1mm": 0.95,
        "clean_offset_mm_max": 0.3,
        "shift_offset_mm": "3 +- 0.5 (abort: Fault; correct: Done, crossing error mean <= 0.5)",
        "below_limit_offset_mm": "1 +- 0.3, Done",
    }
    out["met"] = _met(out)
    return out


def _met(out: dict) -> dict:
    clean = out["runs"]
    met = {
        "clean_runs_complete_without_action": all(
            r["state"] == "Done" and r["alignment"]["action"] == "none" and r["alignment"]["offset_mm"] <= 0.3
            for r in clean
        )
    }
    if "bed_shift_abort" in out:
        met["shifts_abort"] = all(
            c["state"] == "Fault" and abs(c["alignment"]["offset_mm"] - 3.0) <= 0.5 for c in out["bed_shift_abort"]
        )
        met["shifts_corrected"] = all(
            c["state"] == "Done"
            and c["alignment"]["action"] == "correct"
            and abs(c["alignment"]["offset_mm"] - 3.0) <= 0.5
            and c["crossing_error_mm"] is not None
            and c["crossing_error_mm"]["mean"] <= 0.5
            for c in out["bed_shift_correct"]
        )
        b = out["bed_shift_below_limit"]
        met["below_limit"] = b["state"] == "Done" and abs(b["alignment"]["offset_mm"] - 1.0) <= 0.3
        t = out["bed_turn_abort"]
        met["turn_abort"] = t["state"] == "Fault" and abs(abs(t["alignment"]["rotation_deg"]) - 2.0) <= 0.5
    return met


if __name__ == "__main__":
    print(json.dumps(main(*(int(a) for a in sys.argv[1:]))))
