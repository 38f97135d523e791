"""Fibre orientation per surface element on rendered textile textures, as JSON lines.

Two parts, each method (``lattice``, the default, and ``hog``, the paper's histogram of gradient
orientations) on the same frames:

- **families**: the broad randomised textile family of :func:`drivers.world.textile.random_textile` (UD with
  binder threads, NCF with tricot stitching, plain, 2/2 and 3/1 twill, 5- and 8-harness satin, triaxial;
  3-10 yarns/cm, profiles, gaps, float boundaries, per-system sheen, streaks, crimp, carbon, glass, aramid,
  blur, noise, JPEG, lighting gradients) on a flat panel tilted up to 30 degrees, rendered at 5, 7, 9 and 12
  pixels a yarn (640 x 480 frames, the lens chosen for the resolution, 300 mm away). One JSON line per
  family and resolution, for the tuning seeds (0-7 of every family) and, separately, the held-out set
  (seeds 5000-5002 of :data:`~drivers.world.textile.HELD_OUT_SEEDS`, 5000-5099, of every family), which no
  parameter was tuned on nor looked at while tuning (the first round's held-out seeds, 1000-1099 and
  every seed of the 3/1 twill and the 8-harness satin, were looked at: they are tuning seeds now): on elements ranked
  good, the mean angle error (over elements with the right number of systems), the fraction with the right
  number of systems, and coverage (the fraction of the good elements read at all);
- **project**: the project's own textiles (``flat_panel`` etc., D435-like frames) on flat, tilted, draped and
  curved parts, as before; and the time to evaluate one 1920 x 1080 frame of about 2000 elements (median of
  5, one core), with its accuracy at 5 px a yarn, and of ``cell inspect fibre`` on that frame as a whole
  process (``process_seconds_median``: imports, analysis and outputs).

The per-family tables (each method side by side) go to stderr. The last line is the summary, with the targets
(issue 17): held-out mean error <= 1 deg and systems right >= 98 % for every family except satin (>= 90 %,
angles <= 1 deg) at every resolution, coverage >= 50 %, <= 0.5 s for the 2000-element frame and <= 2 s for the
whole process.

Usage: ``.venv/bin/python bench/fibre.py [quick] [tuning] [families] [project] [timing] [family=F,...]
[res=R,...]`` (quick: fewer seeds and cases; tuning: the tuning seeds only, no held-out rows, for tuning; the
parts named, default all three; ``family=ud,ncf``: those families only, ``res=5,7``: those pixels a yarn
only: ``bench/fibre.py tuning families family=ud res=5`` ranks a change on one family in under a minute).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import np  # first: it limits numpy and OpenCV to one thread

from drivers.world.truth import fibre_truth
from drivers.world.render import DepthNoise
from drivers.world.textile import (
    FAMILIES,
    HELD_OUT_FAMILIES,
    HELD_OUT_SEEDS,
    TextilePart,
    TextileScene,
    curved_panel,
    degrade,
    draped_dome,
    flat_panel,
    random_textile,
)
from vision.camera import intrinsics
from vision.fibre import METHODS
from vision.fibre_map import inspect_fibre
from vision.poses import pose_from_xyzrpy

TARGETS = {
    "angle_error_deg_mean": 1.0,
    "systems_right_fraction": 0.98,
    "systems_right_fraction_satin": 0.90,
    "coverage": 0.5,
    "seconds_per_frame_of_2000": 0.5,
    "process_seconds_per_frame": 2.0,
}
RESOLUTIONS = (5.0, 7.0, 9.0, 12.0)  # pixels a yarn
TUNING = range(0, 8)  # the tuning seeds the benchmark shows (of every family; 0-2 until the third round)
HELD_OUT = HELD_OUT_SEEDS[:3]  # 5000-5002
CAMERAS = {"1920x1080": (1920, 1080, 1364.0), "1280x720": (1280, 720, 909.0)}


def _camera(name: str):
    w, h, f = CAMERAS[name]
    return intrinsics(f, f, (w - 1) / 2.0, (h - 1) / 2.0), w, h


def _space(scene) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = scene.footprint_box()
    pad = np.array([0.0, 0.0, 3.0])
    return np.asarray(lo) - pad, np.asarray(hi) + pad


def score(scene, result) -> dict:
    """Good elements against the scene's true field (:func:`drivers.world.truth.fibre_truth`, as dry runs score
    them), with every angle error kept as ``_errors`` to pool over the cases."""
    s = fibre_truth(scene, result, with_errors=True)
    s["_errors"] = s.pop("errors")
    return {"elements": len(result.results), **s}


def case(name, scene, camera, T_base_cam, seed=0) -> dict:
    K, w, h = _camera(camera)
    frame = scene.render(T_base_cam, K, w, h, noise=DepthNoise(), rng=seed)
    out = {"case": name, "camera": camera}
    for method in METHODS:
        t0 = time.perf_counter()
        result = inspect_fibre([frame], _space(scene), method=method)
        seconds = time.perf_counter() - t0
        s = score(scene, result)
        s["seconds"] = round(seconds, 3)
        out[method] = s
    return out


def family_frame(family: str, seed: int, px_per_yarn: float):
    """A frame of a random textile of ``family`` (seed ``seed``) on a flat 300 x 300 mm panel tilted up to 30
    degrees about a random axis, 300 mm below a camera whose lens gives ``px_per_yarn`` on the panel."""
    spec, imaging = random_textile(family, seed)
    rng = np.random.default_rng([seed, int(px_per_yarn * 10), 17])
    tilt, axis = rng.uniform(0.0, 30.0), rng.uniform(0.0, 2.0 * np.pi)
    pose = pose_from_xyzrpy([500.0, 0.0, 60.0, tilt * np.cos(axis), tilt * np.sin(axis), 0.0])
    scene = TextileScene([TextilePart("flat", pose, (300.0, 300.0), spec)])
    pitch_mm = 10.0 / spec.yarns_per_cm
    f = px_per_yarn * 300.0 / pitch_mm
    K = intrinsics(f, f, 319.5, 239.5)
    T = pose_from_xyzrpy([500.0, 0.0, 360.0, 180.0, 0.0, float(rng.uniform(-180.0, 180.0))])
    frame = scene.render(T, K, 640, 480, noise=imaging.noise(), rng=seed, light=imaging.light)
    return scene, degrade(frame, imaging)


def family_runs(seeds, families=FAMILIES, resolutions=RESOLUTIONS) -> list[dict]:
    """Every family at every resolution over ``seeds``: one record each, per method."""
    out = []
    for family in families:
        for ppy in resolutions:
            rec = {"family": family, "px_per_yarn": ppy, "frames": len(seeds)}
            pooled = {m: {"errors": [], "right": 0, "scored": 0, "good": 0, "read": 0} for m in METHODS}
            for seed in seeds:
                scene, frame = family_frame(family, seed, ppy)
                for m in METHODS:
                    result = inspect_fibre([frame], _space(scene), method=m)
                    s = fibre_truth(scene, result, with_errors=True)
                    good = [r for r in result.results if r.rank == "good"]
                    p = pooled[m]
                    p["errors"] += s["errors"]
                    p["right"] += s["systems_right"]
                    p["scored"] += s["scored"]
                    p["good"] += len(good)
                    p["read"] += sum(r.n_systems > 0 for r in good)
            for m, p in pooled.items():
                rec[m] = {
                    "good": p["good"],
                    "angle_error_deg_mean": round(float(np.mean(p["errors"])), 3) if p["errors"] else None,
                    "systems_right_fraction": round(p["right"] / p["scored"], 4) if p["scored"] else None,
                    "coverage": round(p["read"] / p["good"], 4) if p["good"] else None,
                }
            out.append(rec)
    return out


def _met(rec: dict) -> bool:
    """Whether a family's record meets the targets (the lattice method)."""
    r = rec["lattice"]
    need = TARGETS["systems_right_fraction_satin" if rec["family"].startswith("satin") else "systems_right_fraction"]
    return (
        r["angle_error_deg_mean"] is not None
        and r["angle_error_deg_mean"] <= TARGETS["angle_error_deg_mean"]
        and (r["systems_right_fraction"] or 0.0) >= need
        and (r["coverage"] or 0.0) >= TARGETS["coverage"]
    )


def table(label: str, recs: list[dict]) -> str:
    """The records of one set as a text table: per family and resolution, each method's mean angle error (deg),
    systems right and coverage, and whether the lattice method meets the targets."""

    def cell(r: dict) -> str:
        err = "-" if r["angle_error_deg_mean"] is None else f"{r['angle_error_deg_mean']:.2f}"
        right = "-" if r["systems_right_fraction"] is None else f"{100 * r['systems_right_fraction']:.0f} %"
        cov = "-" if r["coverage"] is None else f"{100 * r['coverage']:.0f} %"
        return f"{err:>6} {right:>6} {cov:>6}"

    lines = [
        f"{label}: mean angle error (deg), systems right, coverage, on the elements ranked good",
        f"{'family':<9} {'px/yarn':>7}  {'lattice':^20}  {'hog':^20}  met",
    ]
    for r in recs:
        met = "yes" if _met(r) else "no"
        lines.append(f"{r['family']:<9} {r['px_per_yarn']:>7g}  {cell(r['lattice'])}  {cell(r['hog'])}  {met}")
    return "\n".join(lines)


def cases(quick: bool) -> list[tuple]:
    down = lambda x, y, z: pose_from_xyzrpy([x, y, z, 180, 0, 0])  # noqa: E731
    out = [
        ("twill 6/cm flat", flat_panel("twill", 20.0), "1920x1080", down(500, 0, 225)),
        (
            "twill 6/cm tilted 20",
            flat_panel("twill", 20.0, pose=(500, 0, 80, 20, 0, 0)),
            "1920x1080",
            down(500, 0, 300),
        ),
        (
            "twill 6/cm tilted 40",
            flat_panel("twill", 20.0, pose=(500, 0, 120, 40, 0, 0)),
            "1920x1080",
            down(500, 0, 340),
        ),
        (
            "twill 6/cm dome, shear 8",
            draped_dome("twill", 0.0, 8.0, 200.0, 50.0, (300, 300)),
            "1920x1080",
            down(500, 0, 290),
        ),
        ("ud 6/cm flat", flat_panel("ud", -35.0), "1920x1080", down(500, 0, 225)),
        ("plain 6/cm flat", flat_panel("plain", 20.0), "1920x1080", down(500, 0, 225)),
        ("triaxial 6/cm flat", flat_panel("triaxial", 20.0), "1920x1080", down(500, 0, 225)),
        ("twill 3/cm flat", flat_panel("twill", 20.0, yarns_per_cm=3.0), "1280x720", down(500, 0, 305)),
        (
            "twill 3/cm tilted 40",
            flat_panel("twill", 20.0, pose=(500, 0, 120, 40, 0, 0), yarns_per_cm=3.0),
            "1280x720",
            down(500, 0, 420),
        ),
    ]
    if not quick:
        out += [
            ("twill 6/cm curved panel", curved_panel("twill", 10.0, radius_mm=400.0), "1920x1080", down(500, 0, 290)),
            (
                "plain 6/cm dome, shear 8",
                draped_dome("plain", 0.0, 8.0, 200.0, 50.0, (300, 300)),
                "1920x1080",
                down(500, 0, 290),
            ),
            (
                "ud 3/cm tilted 20",
                flat_panel("ud", 60.0, pose=(500, 0, 80, 20, 0, 0), yarns_per_cm=3.0),
                "1280x720",
                down(500, 0, 380),
            ),
        ]
    return out


def process_seconds(frame, space, repeats: int) -> list[float]:
    """Wall time of ``cell inspect fibre FRAME --json`` on ``frame``, as a whole process (imports, analysis and
    every output written), ``repeats`` times."""
    lo, hi = space
    times = []
    with tempfile.TemporaryDirectory() as tmp:
        path = frame.save(Path(tmp) / "frame.npz")
        cmd = [sys.executable, "-m", "cell.cli", "inspect", "fibre", str(path), "-o", str(Path(tmp) / "out")]
        cmd += ["--space", *(f"{v:g}" for v in (*lo, *hi)), "--json"]
        for _ in range(repeats):
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
            times.append(time.perf_counter() - t0)
    return times


def timing(repeats: int = 5) -> dict:
    """A 1920 x 1080 frame of about 2000 elements: a 700 x 500 mm twill panel from 420 mm; in-process per method,
    and ``cell inspect fibre`` on it as a whole process."""
    scene = flat_panel("twill", 20.0, size_mm=(700.0, 500.0))
    K, w, h = _camera("1920x1080")
    frame = scene.render(pose_from_xyzrpy([500, 0, 425, 180, 0, 0]), K, w, h, noise=DepthNoise(), rng=0)
    process = process_seconds(frame, _space(scene), repeats)
    out = {"camera": "1920x1080", "process_seconds_median": round(float(np.median(process)), 3)}
    for method in METHODS:
        times, result = [], None
        for _ in range(repeats):
            t0 = time.perf_counter()
            result = inspect_fibre([frame], _space(scene), method=method)
            times.append(time.perf_counter() - t0)
        s = score(scene, result)
        s.pop("_errors")
        out[method] = {
            "evaluated": len(result.evaluated),
            "seconds_median": round(float(np.median(times)), 3),
            "seconds": [round(t, 3) for t in times],
            "accuracy_at_5_px_a_yarn": s,
        }
    return out


def _pool(runs: list[dict], method: str) -> dict:
    errors = [e for r in runs for e in r[method]["_errors"]]
    right = sum(r[method]["systems_right"] for r in runs)
    scored = sum(r[method]["scored"] for r in runs)
    return {
        "angle_error_deg_mean": round(float(np.mean(errors)), 3) if errors else None,
        "angle_error_deg_p95": round(float(np.percentile(errors, 95)), 3) if errors else None,
        "systems_right_fraction": round(right / scored, 4) if scored else None,
    }


def main(
    quick: bool = False,
    parts: tuple[str, ...] = ("families", "project", "timing"),
    held_out: bool = True,
    only: tuple[str, ...] = (),
    resolutions: tuple[float, ...] = RESOLUTIONS,
) -> dict:
    """``only``: these families alone (all if empty); ``resolutions``: pixels a yarn."""
    summary: dict = {"benchmark": "fibre", "targets": TARGETS}
    if "families" in parts:
        chosen = [f for f in FAMILIES if not only or f in only]
        tuning = [f for f in chosen if f not in HELD_OUT_FAMILIES]
        sets = [("tuning", TUNING[:1] if quick else TUNING, tuning)]
        if held_out:
            sets.append(("held_out", HELD_OUT[:1] if quick else HELD_OUT, chosen))
        for label, seeds, families in sets:
            recs = family_runs(list(seeds), families, resolutions)
            for rec in recs:
                print(json.dumps({"part": f"families/{label}", **rec, "met": _met(rec)}), flush=True)
            print(table(label, recs), file=sys.stderr, flush=True)
            summary[label] = {
                "records": len(recs),
                "met": sum(_met(r) for r in recs),
                "failed": [f"{r['family']}@{r['px_per_yarn']:g}" for r in recs if not _met(r)],
                **{
                    m: {
                        "angle_error_deg_mean": round(
                            float(
                                np.mean([r[m]["angle_error_deg_mean"] for r in recs if r[m]["angle_error_deg_mean"]])
                            ),
                            3,
                        ),
                        "systems_right_fraction_mean": round(
                            float(np.mean([r[m]["systems_right_fraction"] or 0.0 for r in recs])), 4
                        ),
                    }
                    for m in METHODS
                },
            }
    if "project" in parts:
        runs = [case(*c) for c in cases(quick)]
        summary["project"] = {m: _pool(runs, m) for m in METHODS}
        for r in runs:
            for m in METHODS:
                r[m].pop("_errors")
            print(json.dumps({"part": "project", **r}), flush=True)
    if "timing" in parts:
        t = timing(3 if quick else 5)
        print(json.dumps({"part": "timing", **t}), flush=True)
        summary["seconds_per_frame_of_2000"] = {m: t[m]["seconds_median"] for m in METHODS}
        summary["met_time"] = t["lattice"]["seconds_median"] <= TARGETS["seconds_per_frame_of_2000"]
        summary["process_seconds_per_frame"] = t["process_seconds_median"]
        summary["met_process_time"] = t["process_seconds_median"] <= TARGETS["process_seconds_per_frame"]
    return summary


def _parse(args: list[str]) -> dict:
    """The command line's words as :func:`main`'s arguments (see the module docstring)."""
    known = ("quick", "tuning", "families", "project", "timing")
    out: dict = {"quick": "quick" in args, "held_out": "tuning" not in args}
    out["parts"] = tuple(a for a in args if a in ("families", "project", "timing")) or ("families", "project", "timing")
    for a in args:
        key, _, value = a.partition("=")
        if key == "family" and value:
            bad = [f for f in value.split(",") if f not in FAMILIES]
            if bad:
                raise SystemExit(f"bench/fibre.py: unknown family {', '.join(bad)} (one of {', '.join(FAMILIES)})")
            out["only"] = tuple(value.split(","))
        elif key == "res" and value:
            try:
                out["resolutions"] = tuple(float(v) for v in value.split(","))
            except ValueError:
                raise SystemExit(f"bench/fibre.py: res= takes pixels a yarn, comma-separated, got {value!r}") from None
        elif a not in known:
            raise SystemExit(f"bench/fibre.py: unknown argument {a!r} (see the module docstring)")
    return out


if __name__ == "__main__":
    print(json.dumps({"part": "summary", **main(**_parse(sys.argv[1:]))}))
