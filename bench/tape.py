"""Tape geometry from simulated laser profiles, as JSON: a 500 mm scan of a 25.4 x 0.18 mm tape laid 0.3 mm left
of its planned path, with an in-plane buckle, a gap and an out-of-plane buckle, analysed in 2 s windows by
``vision.tape.analyse_window`` against the plan and scored against the sim's truth; the analysis time of a
200 x 1280 window on one core; and two probes of where the analysis stops working (in-plane buckles of
several sizes, a tool tilted across the laser line).

The sim (``drivers/sim/profiler.py`` over ``drivers/world/tape.py``): profiler at 100 Hz, 1280 points over
40 mm, 2 um noise, 30 um RMS vibration along the sensor's z (not in the poses), robot poses at 50 Hz,
25 mm/s (so a window is 50 mm of tape).

Real layups (issue 19), reported beside the flat tape: ``layups`` scores windows of curved, tilted and
multi-course layups against their truth, in four sets:

- ``sim_tuning``: the sim's random layups (``drivers.world.tape.random_layup``, seeds 0-9: looked at while
  the analysis was written) scanned by the sim profiler;
- ``sim_held_out``: the same generator, seeds 7000-7009, never looked at while tuning;
- ``maker_cases``: recordings made by an independent generator (``tests/makers/afp_layup.py``: its own
  moulds, ray casting and layers, no code of the sim) of the issue's cases: tilts to 15 degrees, concave
  and convex cylinders (radius 100-300 mm) across, along and oblique to the course, domes, a saddle,
  courses side by side with gaps and overlaps, plies below at 45 and 90 degrees;
- ``maker_held_out``: that generator's random layups, seeds 0-19, never looked at while tuning.

Per set the largest and mean errors of width, thickness, lateral offset and the gaps to the neighbours
(negative: overlaps), and every gap past ``max_gap_mm`` (0.76 mm) and every overlap: reported
(``course_gap`` / ``course_overlap`` on that side in the window) or missed, and those reported where
there is none (a truth within 50 um of the limit counts neither way); the analysis time of a 200 x 1280
window of three courses.

Usage: ``.venv/bin/python bench/tape.py [SEEDS]`` (default 1 seed: 0).
"""

from __future__ import annotations

import json
import os
import sys
import time

from _common import np  # first: it limits numpy and OpenCV to one thread

from makers import afp_layup
from makers.scan_rig import build_scan_cell
from drivers.world.tape import Mould, SimTape, TapeDefect, random_layup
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
    "gap_error_um": 50.0,
}
MAX_GAP_MM = 0.76
MAX_OVERLAP_MM = 0.0
UNDECIDED_MM = 0.05  # a true gap (overlap) this near its limit counts neither as to be reported nor not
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
    return _timed(lambda: analyse_window(t, pts), pts.shape, repeats)


def _timed(f, shape, repeats: int = 30) -> dict:
    """Wall time (median, 90th percentile) and CPU time (least: the machine's other work shows less in it)
    of ``f()`` over ``repeats`` runs after a warm-up."""
    f()
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        f()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {
        "window": f"{shape[0]} x {shape[1]}",
        "load_average_1min": round(os.getloadavg()[0], 2),  # other work on the machine slows this down
        "median_ms": round(1000 * float(np.median(times)), 2),
        "p90_ms": round(1000 * float(np.percentile(times, 90)), 2),
        "cpu_min_ms": round(1000 * float(np.min(cpu)), 2),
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
    """A flat tape on a tool tilted across the laser line (the path along base x, the slope along y), up to
    15 degrees: laid on a tilted plane mould (:class:`~drivers.world.tape.Mould`), so the true width is along
    the surface (the old sloped tool's is across in x-y, 0.9 mm less at 15 degrees)."""
    out = []
    for slope in (0.0, 0.002, 0.004, 0.006, 0.01, 0.05, 0.27):
        mould = Mould("plane", (200.0, -150.0, 10.0), slope=(0.0, slope))
        tape = _tape(length=60.0, yaw_deg=0.0, seed=seed, mould=mould)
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


def _score_window(w, truth: dict) -> dict:
    """One window of a layup against its truth (means over its profiles): errors in um, and per side whether
    a course gap or overlap was due, reported, or reported where there is none."""
    row = {
        "width_error_um": _um(w.width_mm, truth["width_mm"]),
        "thickness_error_um": _um(w.thickness_mm, truth["thickness_mm"]),
        "lateral_offset_error_um": _um(w.lateral_offset_mm, truth["offset_mm"]),
        "defects": sorted({d.kind for d in w.defects}),
        "missed": [],
        "false": [],
    }
    for side in ("left", "right"):
        g = truth[f"gap_{side}_mm"]
        got = getattr(w, f"gap_{side}_mm")
        row[f"gap_{side}_mm"] = None if not np.isfinite(g) else round(g, 3)
        row[f"gap_{side}_error_um"] = None if got is None or not np.isfinite(g) else _um(got, g)
        if np.isfinite(g) and got is None:
            row["missed"].append(f"{side} neighbour")
        for kind, excess in (("course_gap", g - MAX_GAP_MM), ("course_overlap", -g - MAX_OVERLAP_MM)):
            said = any(d.kind == kind and d.side == side for d in w.defects)
            due = np.isfinite(excess) and excess > UNDECIDED_MM
            clear = not np.isfinite(excess) or excess < -UNDECIDED_MM
            if due and not said:
                row["missed"].append(f"{kind} {side}")
            if clear and said:
                row["false"].append(f"{kind} {side}")
    return row


def _sim_layup(seed: int) -> tuple[dict, list[dict], tuple]:
    lay = random_layup(seed, length_mm=70.0)
    rec = build_scan_cell(lay.course, surface=lay.surface, seed=seed).scan(STANDOFF_MM, SPEED_MM_S)
    c = lay.course
    s_prof, _ = c.along(rec.T_base_sensor[:, 0, 3], rec.T_base_sensor[:, 1, 3])
    rows = []
    for sl in windows(rec.t):
        if sl.stop - sl.start < 150:
            continue
        w = analyse_window(rec.t[sl], rec.points[sl], c.path, max_gap_mm=MAX_GAP_MM, max_overlap_mm=MAX_OVERLAP_MM)
        s = s_prof[sl]
        truth = {
            "width_mm": float(np.mean(c.width_across_at(s))),
            "thickness_mm": c.thickness_mm,
            "offset_mm": float(np.mean(c.centre_offset_xy_at(s))),
            "gap_left_mm": float(np.mean(lay.gap_at(s, "left"))),
            "gap_right_mm": float(np.mean(lay.gap_at(s, "right"))),
        }
        rows.append(_score_window(w, truth))
    return lay.describe(), rows, (rec.t, rec.points, c.path)


def _maker_layup(layup) -> tuple[dict, list[dict], tuple]:
    rec = afp_layup.record(layup, length_mm=60.0, speed_mm_s=SPEED_MM_S)
    rows = []
    for sl in windows(rec.t):
        if sl.stop - sl.start < 150:
            continue
        w = analyse_window(rec.t[sl], rec.points[sl], rec.path, max_gap_mm=MAX_GAP_MM, max_overlap_mm=MAX_OVERLAP_MM)
        truth = {k: float(np.mean(v[sl])) for k, v in rec.truth.items()}
        rows.append(_score_window(w, truth))
    return afp_layup.describe(layup), rows, (rec.t, rec.points, rec.path)


def maker_cases() -> list[tuple[str, object]]:
    """The issue's cases, made by the independent generator."""
    L, C, B = afp_layup.Layup, afp_layup.Course, afp_layup.PlyBelow
    cases = [(f"flat, tilted {a} deg across", L(tilt_across_deg=a)) for a in (1.0, 3.0, 10.0, 15.0)]
    cases += [
        ("flat, tilted 15 deg along", L(tilt_along_deg=15.0)),
        ("concave cylinder R 300 across", L(mould="cylinder", radius_mm=-300.0)),
        ("convex cylinder R 150 across", L(mould="cylinder", radius_mm=150.0)),
        ("convex cylinder R 100 across", L(mould="cylinder", radius_mm=100.0)),
        ("concave cylinder R 100 across", L(mould="cylinder", radius_mm=-100.0)),
        ("convex cylinder R 100 along", L(mould="cylinder", radius_mm=100.0, axis_deg=90.0)),
        ("convex cylinder R 100 at 45 deg", L(mould="cylinder", radius_mm=100.0, axis_deg=45.0)),
        ("dome R 100", L(mould="sphere", radius_mm=100.0)),
        ("bowl R 100", L(mould="sphere", radius_mm=-100.0)),
        ("saddle R 100 x 100", L(mould="saddle", radius_mm=100.0, radius_along_mm=100.0)),
        ("dome R 150 tilted 15 deg", L(mould="sphere", radius_mm=150.0, tilt_across_deg=15.0)),
        ("flat, a course 0.8 mm left", L(courses=[C(26.5), C(0.3)], current=1)),
        ("flat, gaps 0.8 and 0.2 mm", L(courses=[C(26.5), C(-25.3), C(0.3)], current=2)),
        ("flat, overlap 0.5 mm right", L(courses=[C(-24.6), C(0.3)], current=1)),
        (
            "cylinder R 100, overlap 0.4 left, gap 0.3 right",
            L(mould="cylinder", radius_mm=100.0, courses=[C(25.3), C(-25.4), C(0.3)], current=2),
        ),
        (
            "tilted 10 deg, overlap 1.0 left, touching right",
            L(tilt_across_deg=10.0, courses=[C(24.7), C(-25.1), C(0.3)], current=2),
        ),
        ("flat, a ply below at 90 deg", L(below=B(90.0))),
        ("flat, a ply below at 45 deg", L(below=B(45.0))),
        (
            "cylinder R 150 tilted 10 deg, a ply below at 45",
            L(mould="cylinder", radius_mm=150.0, tilt_across_deg=10.0, below=B(45.0)),
        ),
    ]
    return cases


def _summarise(cases: list[dict]) -> dict:
    rows = [r for c in cases for r in c["windows"]]

    def stat(key):
        v = [abs(r[key]) for r in rows if r.get(key) is not None]
        return {"max_abs": round(max(v), 1) if v else None, "mean_abs": round(float(np.mean(v)), 1) if v else None}

    gaps = [abs(r[k]) for r in rows for k in ("gap_left_error_um", "gap_right_error_um") if r.get(k) is not None]
    out = {
        "cases": len(cases),
        "windows": len(rows),
        "windows_measured": sum(r["width_error_um"] is not None for r in rows),
        "width_error_um": stat("width_error_um"),
        "thickness_error_um": stat("thickness_error_um"),
        "lateral_offset_error_um": stat("lateral_offset_error_um"),
        "gap_error_um": {
            "max_abs": round(max(gaps), 1) if gaps else None,
            "mean_abs": round(float(np.mean(gaps)), 1) if gaps else None,
        },
        "missed": sum(len(r["missed"]) for r in rows),
        "false": sum(len(r["false"]) for r in rows),
    }
    out["within_targets"] = {
        "width": out["width_error_um"]["max_abs"] is not None and out["width_error_um"]["max_abs"] <= 30.0,
        "thickness": out["thickness_error_um"]["max_abs"] is not None and out["thickness_error_um"]["max_abs"] <= 10.0,
        "lateral_offset": out["lateral_offset_error_um"]["max_abs"] is not None
        and out["lateral_offset_error_um"]["max_abs"] <= 50.0,
        "gaps": out["gap_error_um"]["max_abs"] is None or out["gap_error_um"]["max_abs"] <= 50.0,
        "every_gap_and_overlap_reported": out["missed"] == 0,
        "none_where_there_is_none": out["false"] == 0,
    }
    return out


def layups() -> dict:
    """The four sets of real layups (module docstring) and the time of a window of three courses."""
    sets: dict = {}
    timed = None
    for name, items in (
        ("sim_tuning", [(f"sim seed {k}", lambda k=k: _sim_layup(k)) for k in range(10)]),
        ("sim_held_out", [(f"sim seed {k}", lambda k=k: _sim_layup(k)) for k in range(7000, 7010)]),
        ("maker_cases", [(n, lambda lay=lay: _maker_layup(lay)) for n, lay in maker_cases()]),
        (
            "maker_held_out",
            [(f"maker seed {k}", lambda k=k: _maker_layup(afp_layup.random_layup(k))) for k in range(20)],
        ),
    ):
        cases = []
        for label, make in items:
            desc, rows, rec = make()
            cases.append({"case": label, "layup": desc, "windows": rows})
            if label.startswith("flat, gaps 0.8"):
                timed = rec
        sets[name] = {"summary": _summarise(cases), "cases": cases}
    sets["timing_three_courses"] = timing_three_courses(timed)
    return sets


def timing_three_courses(rec=None) -> dict:
    """The analysis time of a 200 x 1280 window of three courses side by side (the independent
    generator's, gaps of 0.8 and 0.2 mm)."""
    if rec is None:
        r = afp_layup.record(dict(maker_cases())["flat, gaps 0.8 and 0.2 mm"], length_mm=60.0, speed_mm_s=SPEED_MM_S)
        rec = (r.t, r.points, r.path)
    t, pts, path = rec
    t, pts = t[:200], pts[:200]
    return _timed(lambda: analyse_window(t, pts, path), pts.shape)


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
    out["layups"] = layups()
    out["met"]["layups_analysis_time"] = out["layups"]["timing_three_courses"]["median_ms"] <= 20.0
    for name in ("sim_tuning", "sim_held_out", "maker_cases", "maker_held_out"):
        out["met"][f"layups_{name}"] = all(out["layups"][name]["summary"]["within_targets"].values())
    return out


if __name__ == "__main__":
    print(json.dumps(main(*(int(a) for a in sys.argv[1:]))))
