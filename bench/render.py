"""Render time of the simulated D435, today's rasteriser beside the ray caster it replaced, as JSON.

A 1280x720 frame of a pickup zone with 20 parts (three layouts, piles among them), seen from 1 m above
as the sim's capture pose does. For each renderer: the noise-free view (``render_clean``: what the
rasteriser draws; the ray caster's figure is the same call) and the whole frame with the D435's noise
(``render``), median and max of repeats, wall and CPU time (the machine may be shared: CPU time is the
process's own, all its threads). The rasteriser keeps the static layer (table, chessboard) per camera pose:
``first_ms`` is its first frame of a pose, the medians a pose seen again, as the sim's captures are. ``agreement``
compares the two renderers' noise-free views: object ids and faces, depth on the pixels both see the same
surface at, colour. The issue's target is ``clean`` <= 15 ms on one core.
"""

from __future__ import annotations

import json
import time

from _common import SIZES, looking_down  # first: it limits numpy to one thread
import numpy as np

from drivers.world.layout import random_pickup_scene
from drivers.world.render import RayCastRenderer, Renderer

PARTS = 20
TARGET_MS = 15.0


def pickup_zone(seed: int):
    """A pickup zone with exactly :data:`PARTS` parts: the layout asks for more until that many find room."""
    for n in range(PARTS, 3 * PARTS):
        scene = random_pickup_scene(
            SIZES, n, seed, area=(-650, -360, 650, 360), stack_probability=0.3, gap_mm=10, max_stack=3
        )
        if len(scene.boxes) >= PARTS:
            scene.boxes = scene.boxes[:PARTS]
            return scene
    raise RuntimeError(f"no layout of {PARTS} parts for seed {seed}")


def _timed(fn, *args, **kw) -> tuple[float, float]:
    w0, c0 = time.perf_counter(), time.process_time()
    fn(*args, **kw)
    return (time.perf_counter() - w0) * 1e3, (time.process_time() - c0) * 1e3


def _stats(samples: list[tuple[float, float]]) -> dict:
    wall = np.array([s[0] for s in samples])
    cpu = np.array([s[1] for s in samples])
    return {
        "median_ms": round(float(np.median(wall)), 2),
        "max_ms": round(float(wall.max()), 2),
        "cpu_median_ms": round(float(np.median(cpu)), 2),
    }


def _agreement(a, b) -> dict:
    """How the ray caster's noise-free view ``a`` and the rasteriser's ``b`` differ."""
    same = (a.object_id == b.object_id) & (a.face == b.face)
    both = same & (a.depth_mm > 0)
    colour = np.abs(a.rgb - b.rgb).max(axis=2)
    return {
        "id_or_face_differs_px": int((~same).sum()),
        "depth_max_abs_diff_mm": round(float(np.abs(a.depth_mm - b.depth_mm)[both].max()), 5),
        "colour_mean_abs_diff": round(float(colour.mean()), 3),
        "colour_px_differing_by_over_20": int((colour > 20).sum()),
    }


def main(repeats: int = 7, reference_repeats: int = 2) -> dict:
    T = looking_down(0, 0, 1000)
    out: dict = {"benchmark": "render_1280x720_20_parts", "target_clean_ms": TARGET_MS, "parts": PARTS}
    new_clean, new_full, new_first, old_clean, old_full = [], [], [], [], []
    agreement = []
    for seed in range(3):
        scene = pickup_zone(seed)
        new, old = Renderer(scene), RayCastRenderer(scene)
        T_seed = T.copy()
        T_seed[0, 3] += 0.01 * seed  # a pose of its own: the first frame builds its static layer
        new_first.append(_timed(new.render_clean, T_seed))
        for k in range(repeats):
            new_clean.append(_timed(new.render_clean, T_seed))
            new_full.append(_timed(new.render, T_seed, seed=k))
        for k in range(reference_repeats):
            old_clean.append(_timed(old.render_clean, T_seed))
            old_full.append(_timed(old.render, T_seed, seed=k))
        agreement.append({"seed": seed, **_agreement(old.render_clean(T_seed), new.render_clean(T_seed))})
    out["raster"] = {
        "clean": _stats(new_clean),
        "first_ms": round(float(np.median([s[0] for s in new_first])), 2),
        "with_noise": _stats(new_full),
    }
    out["ray_cast"] = {"clean": _stats(old_clean), "with_noise": _stats(old_full)}
    out["speedup_clean"] = round(out["ray_cast"]["clean"]["median_ms"] / out["raster"]["clean"]["median_ms"], 1)
    out["meets_target"] = out["raster"]["clean"]["median_ms"] <= TARGET_MS
    out["agreement"] = agreement
    return out


if __name__ == "__main__":
    print(json.dumps(main()))
