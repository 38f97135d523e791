"""Fibre orientation per surface element on rendered textile textures, as JSON: the angle error and the number
of fibre systems on elements ranked good, against the sim's known orientation field, for each weave on flat,
tilted (20 and 40 degrees), draped (a dome with shear) and curved parts; and the time to evaluate one
1920 x 1080 frame of about 2000 elements (median of 5, one core).

The sim (``drivers/world/textile.py``) renders D435-like frames: depth noise growing with distance, lens blur
0.7 px, colour noise. The textile must be resolved: about 10 pixels a yarn (6 yarns/cm at 1920 x 1080 from
about 220 mm, 3 yarns/cm at 1280 x 720 from 300 mm); the timing frame, from 420 mm, has 5 pixels a yarn and
its accuracy is reported too.

Usage: ``.venv/bin/python bench/fibre.py [quick]`` (quick: fewer cases).
"""

from __future__ import annotations

import json
import sys
import time

from _common import np  # first: it limits numpy and OpenCV to one thread

from drivers.world.truth import fibre_truth
from drivers.world.render import DepthNoise
from drivers.world.textile import curved_panel, draped_dome, flat_panel
from vision.camera import intrinsics
from vision.fibre_map import inspect_fibre
from vision.poses import pose_from_xyzrpy

TARGETS = {"angle_error_deg_mean": 1.0, "systems_right_fraction": 0.98, "seconds_per_frame_of_2000": 0.5}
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
    t0 = time.perf_counter()
    result = inspect_fibre([frame], _space(scene))
    seconds = time.perf_counter() - t0
    s = score(scene, result)
    s.update(case=name, camera=camera, seconds=round(seconds, 3))
    return s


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


def timing(repeats: int = 5) -> dict:
    """A 1920 x 1080 frame of about 2000 elements: a 700 x 500 mm twill panel from 420 mm."""
    scene = flat_panel("twill", 20.0, size_mm=(700.0, 500.0))
    K, w, h = _camera("1920x1080")
    frame = scene.render(pose_from_xyzrpy([500, 0, 425, 180, 0, 0]), K, w, h, noise=DepthNoise(), rng=0)
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = inspect_fibre([frame], _space(scene))
        times.append(time.perf_counter() - t0)
    s = score(scene, result)
    s.pop("_errors")
    return {
        "camera": "1920x1080",
        "evaluated": len(result.evaluated),
        "seconds_median": round(float(np.median(times)), 3),
        "seconds": [round(t, 3) for t in times],
        "accuracy_at_5_px_a_yarn": s,
    }


def main(quick: bool = False) -> dict:
    runs = [case(*c) for c in cases(quick)]
    errors = [e for r in runs for e in r.pop("_errors")]
    right = sum(r["systems_right"] for r in runs)
    scored = sum(r["scored"] for r in runs)
    t = timing()
    summary = {
        "good_elements": sum(r["good"] for r in runs),
        "angle_error_deg_mean": round(float(np.mean(errors)), 3),
        "angle_error_deg_p95": round(float(np.percentile(errors, 95)), 3),
        "systems_right_fraction": round(right / scored, 4),
        "worst_case_mean_deg": max(r["angle_error_deg"]["mean"] for r in runs if r["angle_error_deg"]),
        "seconds_per_frame_of_2000": t["seconds_median"],
    }
    met = {
        "angle_error": summary["angle_error_deg_mean"] <= TARGETS["angle_error_deg_mean"],
        "systems": summary["systems_right_fraction"] >= TARGETS["systems_right_fraction"],
        "time": summary["seconds_per_frame_of_2000"] <= TARGETS["seconds_per_frame_of_2000"],
    }
    return {"benchmark": "fibre", "cases": runs, "timing": t, "summary": summary, "targets": TARGETS, "met": met}


if __name__ == "__main__":
    print(json.dumps(main(quick="quick" in sys.argv[1:])))
