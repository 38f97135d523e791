"""Render time of the simulated D435: a 1280x720 frame of 10 boxes (median of repeats), as JSON."""

from __future__ import annotations

import json
import time

from _common import SIZES, looking_down  # first: it limits numpy to one thread
import numpy as np

from drivers.world.layout import random_pickup_scene
from drivers.world.render import Renderer


def main(repeats: int = 7) -> dict:
    times, boxes = [], []
    for seed in range(3):
        scene = random_pickup_scene(SIZES, 10, seed, area=(-650, -360, 650, 360), stack_probability=0.2, gap_mm=10)
        boxes.append(len(scene.boxes))
        r = Renderer(scene)
        for k in range(repeats):
            t0 = time.perf_counter()
            r.render(looking_down(0, 0, 1000), seed=k)
            times.append(time.perf_counter() - t0)
    return {
        "benchmark": "render_1280x720_10_boxes",
        "median_s": round(float(np.median(times)), 4),
        "max_s": round(float(np.max(times)), 4),
        "runs": len(times),
        "boxes_per_scene": boxes,
    }


if __name__ == "__main__":
    print(json.dumps(main()))
