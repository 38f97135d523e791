"""Tape geometry from simulated laser profiles, as JSON: a 500 mm scan of a 25.4 x 0.18 mm tape laid 0.3 mm left
of its planned path, with an in-plane buckle, a gap and an out-of-plane buckle, analysed in 2 s windows by
``vision.tape.analyse_window`` against the plan and scored against the sim's truth; the analysis time of a
200 x 1280 window on one core; and two probes of where the analysis stops working (in-plane buckles of
several sizes, a tool tilted across the laser line).

The sim (``drivers/sim/profiler.py`` over ``drivers/world/tape.py``): profiler at 100 Hz, 1280 points over
40 mm, 2 um noise, 30 um RMS vibration along the sensor's z (not in the poses), robot poses at 50 Hz,
25 mm/s (so a window is 50 mm of tape).

Usage: ``.venv/bin/python bench/tape.py [SEEDS]`` (default 1 seed: 0).
"""

from __future__ import annotations

import json
import os
import sys
import time

from _common import np  # first: it limits numpy and OpenCV to one thread

from makers.scan_rig import build_scan_cell
from drivers.world.tape import SimTape, TapeDefect
from vision.profiles import windows
from vision.tape import analyse_window

SPEED_MM_S = 25.0
STANDOFF_MM = 65.0
FOUND_WITHIN_MM = 5.0
TARGETS = {
    "width_error_um": 30.0,
    "thickness_error_um": 10.0,
    "lateral_offset_error_um": 50.0,
    "defect_located_within_mm": FOUND_WITHIN_MM,
    "analysis_ms_200x1280": 20.0,
}
DEFECTS = [
    TapeDefect("in_plane_buckle", 115.0, 20.0, 1.0),  # the edges bulge 1 mm sideways over 20 mm (window 2)
    TapeDefect("gap", 225.0, 3.0),  # 3 mm without tape (window 4)
    TapeDefect("out_of_plane_buckle", 372.5, 5.0, 0.3),  # lifted 0.3 mm over 5 mm (window 7)
    TapeDefect("doubled", 270.0, 10.0),  # two layers over 10 mm (window 5): an extra, no target
]


def _tape(length=500.0, yaw_deg=30.0, defects=(), seed=0, **kw) -> SimTape:
    d = np.array([np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg)), 0.0])
    start = np.array([200.0, -150.0, 10.0])
    kw.setdefault("tool_slope", (0.001, 0.0005))
    return SimTape(
        np.array([start, start + length * d]),
        offset_mm=0.3,
        tool_z=10.0,
        edge_waviness_mm=0.01,
        waviness_wavelength_mm=150.0,
        defects=list(defects),
        seed=seed,
        **kw,
    )


def _along(tape: SimTape, x, y):
    return tape.along(np.asarray(x, float), np.asarray(y, float))


def _distance_to(tape: SimTape, d: TapeDefect, x: float, y: float) -> float:
    """How far (mm, in x-y) a reported point is from a defect's stretch of the true centre line."""
    s, u = _along(tape, x, y)
    ds = max(0.0, d.s_mm - float(s), float(s) - (d.s_mm + d.length_mm))
    sc = float(np.clip(s, d.s_mm, d.s_mm + d.length_mm))
    return float(np.hypot(ds, float(u) - float(tape.centre_offset_at(np.array(sc)))))


def _window_truth(tape: SimTape, s: np.ndarray) -> dict:
    """The truth over a window's profiles (at arc lengths ``s``), leaving out those over a gap or an
    out-of-plane buckle, as the analysis does."""
    keep = np.ones(len(s), bool)
    for d in tape.defects:
        if d.kind in ("gap", "out_of_plane_buckle", "doubled"):
            keep &= ~d.inside(s)
    s = s[keep]
    return {
        "width_mm": float(np.mean(tape.width_across_at(s))),  # across the local direction, as eq. 1 is taken
        "thickness_mm": float(np.mean(tape.thickness_at(s))),
        "lateral_offset_mm": float(np.mean(tape.centre_offset_at(s))),
    }


def _um(v, truth):
    return None if v is None else round(1000.0 * (v - truth), 2)


def scan_and_score(tape: SimTape, seed: int) -> dict:
    cell = build_scan_cell(tape, seed=seed)
    t0 = time.perf_counter()
    rec = cell.scan(STANDOFF_MM, SPEED_MM_S)
    sim_s = time.perf_counter() - t0
    s_prof, _ = _along(tape, rec.T_base_sensor[:, 0, 3], rec.T_base_sensor[:, 1, 3])
    rows, reports = [], []
    for i, sl in enumerate(windows(rec.t)):
        t1 = time.perf_counter()
        w = analyse_window(rec.t[sl], rec.points[sl], path=tape.path)
        ms = 1000.0 * (time.perf_counter() - t1)
        truth = _window_truth(tape, s_prof[sl])
        kinds: dict[str, int] = {}
        for d in w.defects:
            kinds[d.kind] = kinds.get(d.kind, 0) + 1
            reports.append((i, d))
        rows.append(
            {
                "window": i,
                "profiles": sl.stop - sl.start,
                "s_mm": [round(float(s_prof[sl.start]), 1), round(float(s_prof[sl.stop - 1]), 1)],
                "width_mm": None if w.width_mm is None else round(w.width_mm, 5),
                "width_truth_mm": round(truth["width_mm"], 5),
                "width_error_um": _um(w.width_mm, truth["width_mm"]),
                "thickness_error_um": _um(w.thickness_mm, truth["thickness_mm"]),
                "lateral_offset_mm": None if w.lateral_offset_mm is None else round(w.lateral_offset_mm, 5),
                "lateral_offset_truth_mm": round(truth["lateral_offset_mm"], 5),
                "lateral_offset_error_um": _um(w.lateral_offset_mm, truth["lateral_offset_mm"]),
                "max_curvature_per_mm": w.max_curvature_per_mm,
                "defects": kinds,
                "analysis_ms": round(ms, 1),
            }
        )
    defects = []
    for d in tape.defects:
        mine = [(i, r) for i, r in reports if r.kind == d.kind]
        dist = [_distance_to(tape, d, r.x, r.y) for _, r in mine]
        near = [x for x in dist if x <= FOUND_WITHIN_MM]
        where = [round(float(_along(tape, r.x, r.y)[0]), 1) for _, r in mine]
        defects.append(
            {
                "kind": d.kind,
                "s_mm": [d.s_mm, d.s_mm + d.length_mm],
                "amount_mm": d.amount_mm,
                "reported": len(mine),
                "reported_at_s_mm": sorted(set(where))[:12],
                "nearest_mm": round(min(dist), 2) if dist else None,
                "found_within_5mm": bool(near),
                "all_reports_within_5mm": bool(mine) and len(near) == len(mine),
            }
        )
    false_pos: dict[str, int] = {}
    for _, r in reports:
        same = [d for d in tape.defects if d.kind == r.kind]
        if not same or min(_distance_to(tape, d, r.x, r.y) for d in same) > FOUND_WITHIN_MM:
            false_pos[r.kind] = false_pos.get(r.kind, 0) + 1

    def worst(key):
        v = [abs(r[key]) for r in rows if r[key] is not None]
        return {
            "max_abs": round(max(v), 2) if v else None,
            "mean_abs": round(float(np.mean(v)), 2) if v else None,
            "windows_measured": len(v),
        }

    return {
        "seed": seed,
        "profiles": len(rec),
        "sim_seconds": round(sim_s, 2),
        "windows": rows,
        "overall": {k: worst(k) for k in ("width_error_um", "thickness_error_um", "lateral_offset_error_um")},
        "defects": defects,
        "false_positives": false_pos,
        "_rec": rec,
    }


def timing(rec, repeats: int = 30) -> dict:
    sl = windows(rec.t)[0]
    t, pts = rec.t[sl], rec.points[sl]
    analyse_window(t, pts)  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        analyse_window(t, pts)
        times.append(time.perf_counter() - t0)
    return {
        "window": f"{pts.shape[0]} x {pts.shape[1]}",
        "load_average_1min": round(os.getloadavg()[0], 2),  # other work on the machine slows this down
        "median_ms": round(1000 * float(np.median(times)), 2),
        "p90_ms": round(1000 * float(np.percentile(times, 90)), 2),
        "runs": repeats,
    }


def in_plane_sweep(seed: int = 0) -> list[dict]:
    """In-plane buckles of several sizes in the middle of a 2 s window (s 50-100 mm): is the window flagged,
    and where does the analysis say the buckle is?"""
    out = []
    for amp in (0.25, 0.5, 1.0, 2.0):
        for length in (10.0, 20.0, 40.0):
            d = TapeDefect("in_plane_buckle", 75.0 - length / 2, length, amp)
            tape = _tape(length=100.0, defects=[d], seed=seed)
            rec = build_scan_cell(tape, seed=seed).scan(STANDOFF_MM, SPEED_MM_S)
            sl = windows(rec.t)[1]
            w = analyse_window(rec.t[sl], rec.points[sl], path=tape.path)
            hits = [r for r in w.defects if r.kind == "in_plane_buckle"]
            dist = [_distance_to(tape, d, r.x, r.y) for r in hits]
            out.append(
                {
                    "amplitude_mm": amp,
                    "length_mm": length,
                    "true_peak_curvature_per_mm": round(amp * 2 * np.pi**2 / length**2, 5),
                    "analysis_max_curvature_per_mm": w.max_curvature_per_mm,
                    "flagged": bool(hits),
                    "reported_at_s_mm": [round(float(_along(tape, r.x, r.y)[0]), 1) for r in hits],
                    "nearest_mm": round(min(dist), 2) if dist else None,
                }
            )
    return out


def cross_tilt(seed: int = 0) -> list[dict]:
    """A flat tape on a tool tilted across the laser line (the path along base x, the slope along y)."""
    out = []
    for slope in (0.0, 0.002, 0.004, 0.006, 0.01):
        tape = _tape(length=60.0, yaw_deg=0.0, seed=seed, tool_slope=(0.0, slope))
        rec = build_scan_cell(tape, seed=seed).scan(STANDOFF_MM, SPEED_MM_S)
        sl = windows(rec.t)[0]
        w = analyse_window(rec.t[sl], rec.points[sl], path=tape.path)
        s, _ = _along(tape, rec.T_base_sensor[sl, 0, 3], rec.T_base_sensor[sl, 1, 3])
        truth = _window_truth(tape, s)
        out.append(
            {
                "slope_across": slope,
                "tilt_deg": round(float(np.degrees(np.arctan(slope))), 3),
                "rise_over_line_um": round(1000 * slope * 40.0, 1),
                "profiles_with_tape": w.profiles_with_tape,
                "defects": sorted({r.kind for r in w.defects}),
                "width_error_um": _um(w.width_mm, truth["width_mm"]),
                "thickness_error_um": _um(w.thickness_mm, truth["thickness_mm"]),
            }
        )
    return out


def main(n_seeds: int = 1) -> dict:
    out: dict = {
        "benchmark": "tape_scan",
        "setup": {
            "tape": "25.4 mm x 0.18 mm, laid 0.3 mm left of a 500 mm straight path at 30 deg; edges wave 10 um "
            "over 150 mm; tool tilted 0.001 / 0.0005",
            "profiler": "100 Hz, 1280 points over 40 mm, noise 2 um, vibration 30 um RMS (sensor z), standoff 65 mm",
            "poses": "50 Hz, reported (no vibration)",
            "speed_mm_s": SPEED_MM_S,
            "window_s": 2.0,
            "defects": [
                {"kind": d.kind, "s_mm": [d.s_mm, d.s_mm + d.length_mm], "amount_mm": d.amount_mm} for d in DEFECTS
            ],
        },
        "runs": [],
    }
    rec = None
    for seed in range(n_seeds):
        run = scan_and_score(_tape(defects=DEFECTS, seed=seed), seed)
        rec = run.pop("_rec") if rec is None else rec
        run.pop("_rec", None)
        out["runs"].append(run)
    out["timing"] = timing(rec)
    runs = out["runs"]

    def across(key):
        v = [r["overall"][key]["max_abs"] for r in runs if r["overall"][key]["max_abs"] is not None]
        return max(v) if v else None

    summary = {
        "width_error_um_max": across("width_error_um"),
        "thickness_error_um_max": across("thickness_error_um"),
        "lateral_offset_error_um_max": across("lateral_offset_error_um"),
        "analysis_median_ms": out["timing"]["median_ms"],
    }
    for d in DEFECTS:
        summary[f"{d.kind}_found_within_5mm"] = all(
            x["found_within_5mm"] for r in runs for x in r["defects"] if x["kind"] == d.kind
        )
    out["summary"] = summary
    out["targets"] = TARGETS

    def within(key, target):
        return summary[key] is not None and summary[key] <= TARGETS[target]

    out["met"] = {
        "width": within("width_error_um_max", "width_error_um"),
        "thickness": within("thickness_error_um_max", "thickness_error_um"),
        "lateral_offset": within("lateral_offset_error_um_max", "lateral_offset_error_um"),
        "in_plane_buckle_located": summary["in_plane_buckle_found_within_5mm"],
        "gap_located": summary["gap_found_within_5mm"],
        "out_of_plane_buckle_located": summary["out_of_plane_buckle_found_within_5mm"],
        "analysis_time": within("analysis_median_ms", "analysis_ms_200x1280"),
    }
    out["in_plane_buckle_sweep"] = in_plane_sweep()
    out["cross_tilt"] = cross_tilt()
    return out


if __name__ == "__main__":
    print(json.dumps(main(*(int(a) for a in sys.argv[1:]))))
