"""Detection speed: median time to detect in a 1280x720 frame on one core, as JSON."""

from __future__ import annotations

import json
import time

from _common import MATERIALS, SIZES, looking_down  # first: it limits numpy to one thread
import numpy as np

from drivers.world.layout import random_pickup_scene
from drivers.world.render import Renderer
from vision.detect import detect_materials


def main(frames: int = 6, repeats: int = 10) -> dict:
    out: dict[str, object] = {"benchmark": "detect_1280x720_one_core", "target_ms": 30.0}
    for name, height in (("overview_1000mm", 1000.0), ("verification_450mm", 450.0)):
        times, counts = [], []
        for seed in range(frames):
            scene = random_pickup_scene(SIZES, 10, seed)
            frame = Renderer(scene).render(looking_down(0, 0, height), seed=seed).frame
            counts.append(len(detect_materials(frame, MATERIALS).detections))  # warm-up
            for _ in range(repeats):
                t0 = time.perf_counter()
                detect_materials(frame, MATERIALS)
                times.append(time.perf_counter() - t0)
        out[name] = {
            "median_ms": round(1000 * float(np.median(times)), 2),
            "p90_ms": round(1000 * float(np.percentile(times, 90)), 2),
            "mean_detections_per_frame": round(float(np.mean(counts)), 1),
            "runs": len(times),
        }
    return out


if __name__ == "__main__":
    print(json.dumps(main()))
